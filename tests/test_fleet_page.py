"""The live fleet page (``serve --http``, ``/``) in a real headless Chromium while robots stream.

A sidecar subprocess scores three robots' episodes sent by a ProbeClient (one of them fails); the
page, driven over the DevTools protocol (``tests/chromium.py``), must show each robot's curve and
grow it as chunks arrive, mark the alert at the step the client was alerted, and show the
outcomes and the fleet summary once the episodes end; it must fit a laptop and a wall screen.
With ``ACTPROBE_UPDATE_SCREENSHOTS=1`` the screenshot is also written to docs/img/fleet_page.png.
"""

from __future__ import annotations

import json
import os
import shutil
import threading
import time

import numpy as np
import pytest

pytest.importorskip("prometheus_client")

from actprobe.bench.synthetic import TASKS, random_walk_episode, train_tiny_model  # noqa: E402
from actprobe.clients import ProbeClient  # noqa: E402
from actprobe.sidecar.launcher import SidecarProcess, free_endpoint  # noqa: E402

from chromium import Chromium, chromium_path  # noqa: E402
from conftest import ROOT  # noqa: E402

pytestmark = pytest.mark.skipif(chromium_path() is None, reason="needs chromium (apt-get install chromium)")

STRIDE, STEPS, STEP_SECONDS = 8, 30, 0.05
# robot -> outcomes of its episodes, in order (a failing episode's p rises past tau)
PLAN = {"arm-1": ["success", "success"], "arm-2": ["success", "failure"], "arm-3": ["failure", "success"]}


@pytest.fixture(scope="module")
def page_model(tmp_path_factory):
    """The synthetic probe trained long enough to separate failing from successful episodes."""
    pytest.importorskip("torch")
    return train_tiny_model(tmp_path_factory.mktemp("page-model") / "probe", epochs=60)


def robot(client: ProbeClient, name: str, alerts: dict, done: threading.Event) -> None:
    rng = np.random.default_rng(sum(map(ord, name)))
    for i, outcome in enumerate(PLAN[name]):
        key = f"{name}/ep{i}"
        ep = client.episode(name, f"ep{i}", task=TASKS[f"task_{i % 3}"], stride=STRIDE,
                            on_alert=lambda a, key=key: alerts.setdefault(key, a.step))
        for chunk in random_walk_episode(rng, STEPS, fail=outcome == "failure"):
            ep.score(chunk)
            time.sleep(STEP_SECONDS)
        ep.end(outcome)
    done.set()


def js_points(browser: Chromium) -> dict:
    return browser.js("Object.fromEntries([...document.querySelectorAll('section.robot')].map(s => "
                      "[s.dataset.robot, +(s.querySelector('polyline.current')?.dataset.points || 0)]))")


def test_page_draws_every_robot_live_with_alerts_and_outcomes(page_model, tmp_path):
    address = "127.0.0.1:" + free_endpoint().rsplit(":", 1)[1]
    with SidecarProcess(page_model, extra=["--http", address], cwd=ROOT) as sc, \
            ProbeClient(sc.endpoint, reply_timeout=10) as client, Chromium(1366, 768) as browser:
        assert client.wait_for_sidecar(10)
        browser.goto(f"http://{address}/")
        alerts: dict[str, int] = {}
        done = {name: threading.Event() for name in PLAN}
        threads = [threading.Thread(target=robot, args=(client, name, alerts, done[name]), daemon=True) for name in PLAN]
        for t in threads:
            t.start()

        # every robot's curve appears, and grows while the robots stream
        assert browser.wait_for(f"document.querySelectorAll('section.robot polyline.current').length === {len(PLAN)}")
        first = json.dumps(js_points(browser))
        assert browser.wait_for("[...document.querySelectorAll('section.robot')].some(s => "
                                f"+s.querySelector('polyline.current').dataset.points > ({first})[s.dataset.robot])", timeout=5)
        assert browser.js("document.getElementById('conn').dataset.state") == "live"

        # the failing episode's alert is marked at the step the client was alerted
        marker = browser.wait_for("(() => { const m = document.querySelector("
                                  "'section[data-robot=\"arm-3\"] .alert-marker[data-episode=\"ep0\"]');"
                                  " return m && +m.dataset.step; })()", timeout=20)
        assert marker is not None and marker == alerts["arm-3/ep0"]
        # a second episode alerts while every robot shows its first one's outcome: the screenshot
        assert browser.wait_for("!!document.querySelector('section[data-robot=\"arm-2\"] .alert-marker[data-episode=\"ep1\"]')",
                                timeout=20)
        shot = browser.screenshot(tmp_path / "fleet_page.png")

        for t in threads:
            t.join(60)
        assert all(e.is_set() for e in done.values())
        n = sum(len(v) for v in PLAN.values())
        assert browser.wait_for("document.querySelector('.tile[data-k=\"episodes finished\"] .v').textContent === "
                                f"'{n}'", timeout=10)
        outcomes = browser.wait_for(
            "(() => { const o = Object.fromEntries([...document.querySelectorAll('section.robot')].map(s => [s.dataset.robot, "
            "[...s.querySelectorAll('.episodes li')].map(li => li.dataset.outcome).reverse()]));"
            " return Object.values(o).flat().includes('open') ? null : o; })()", timeout=10)
        assert outcomes == PLAN
        # the failing episodes are drawn as alerted, at the client's alert steps
        drawn = browser.js("Object.fromEntries([...document.querySelectorAll('.alert-marker')].map(m => "
                           "[m.closest('section').dataset.robot + '/' + m.dataset.episode, +m.dataset.step]))")
        assert drawn == alerts and {"arm-2/ep1", "arm-3/ep0"} <= set(drawn)

        # fits a laptop and a wall screen: no sideways scrolling; larger type on the larger screen
        font = {}
        for width, height in ((1366, 768), (3840, 2160)):
            browser.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
            assert browser.wait_for("document.documentElement.scrollWidth <= window.innerWidth", timeout=2)
            font[width] = browser.js("parseFloat(getComputedStyle(document.documentElement).fontSize)")
        assert font[3840] > 1.5 * font[1366]
        if os.environ.get("ACTPROBE_UPDATE_SCREENSHOTS"):
            shutil.copy(shot, ROOT / "docs" / "img" / "fleet_page.png")
