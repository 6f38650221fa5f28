"""The live fleet page (``serve --http``, ``/``) in a real headless Chromium while robots stream.

A sidecar subprocess scores three robots' episodes sent by a ProbeClient (one of them fails); the
page, driven over the DevTools protocol (``tests/chromium.py``), must show each robot's curve and
grow it as chunks arrive, mark the alert at the step the client was alerted, and show the
outcomes and the fleet summary once the episodes end; it must fit a laptop and a wall screen.
With ``ACTPROBE_UPDATE_SCREENSHOTS=1`` the screenshot is also written to docs/img/fleet_page.png.

The page's history (``FleetHistory``) is also driven directly: it is bounded, and one robot opening
episode after episode must not evict another robot's traces (DESIGN §9, §13): eviction takes from
the robot holding the most traces, its finished episodes first and its open alerting ones last.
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
from actprobe.sidecar.fleet import FleetHistory, documents  # noqa: E402
from actprobe.sidecar.launcher import SidecarProcess, free_endpoint  # noqa: E402

from chromium import Chromium, chromium_path  # noqa: E402
from conftest import ROOT  # noqa: E402
from fleet_history_helpers import Info as _Info, score as _score, score_round  # noqa: E402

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


def test_a_page_of_many_live_robots_redraws_only_some_cards_a_frame_and_all_in_time(inproc_sidecar):
    """Redrawn all at every update, 1,000 live robots took 358 ms of script a frame and the page
    froze (a review's run: 3 frames in 5 s). Cards out of view are redrawn at most every few
    seconds and a few dozen a frame; every card is still drawn, and one scrolled into view is
    current."""
    robots, stop = 400, threading.Event()
    sc, _ = inproc_sidecar(http="127.0.0.1:" + free_endpoint().rsplit(":", 1)[1])
    history = sc._http.history
    infos = [_Info(f"r{i:03d}", "e0") for i in range(robots)]

    def live() -> None:  # every robot scores a chunk every 0.2 s
        k = 0
        while not stop.is_set():
            sc.run_on_serving_thread(lambda k=k: score_round(history, infos, k, 0.2), timeout=10)
            k += 1
            stop.wait(0.2)

    feeder = threading.Thread(target=live, daemon=True)
    feeder.start()
    host, port = sc.http_address
    try:
        with Chromium(1366, 768) as browser:
            browser.goto(f"http://{host}:{port}/")
            assert browser.wait_for(f"document.querySelectorAll('section.robot polyline.current').length === {robots}",
                                    timeout=30)
            time.sleep(2)  # updates keep coming
            most = browser.js("+document.body.dataset.mostDrawn")
            assert most <= robots // 4, f"{most} of {robots} cards redrawn in one frame"
            step_of = "+document.querySelector('section[data-robot=\"r399\"] polyline.current').dataset.lastStep"
            browser.js("document.querySelector('section[data-robot=\"r399\"]').scrollIntoView()")
            time.sleep(0.5)
            shown = browser.js(step_of)
            assert browser.wait_for(f"{step_of} > {shown}", timeout=5)  # in view: redrawn at each update
    finally:
        stop.set()
        feeder.join(10)


def test_the_log_banner_shows_while_the_log_cannot_be_written_and_clears_once_it_can(inproc_sidecar, tmp_path):
    """The banner had shown any write error since start, for good: an operator could not tell a
    log that works again from one that does not."""
    logs = tmp_path / "logs"
    sc, _ = inproc_sidecar(http="127.0.0.1:" + free_endpoint().rsplit(":", 1)[1], log_dir=str(logs))
    host, port = sc.http_address
    banner = "(() => { const b = document.getElementById('banner'); return b.hidden ? '' : b.textContent; })()"
    with Chromium(1366, 768) as browser:
        browser.goto(f"http://{host}:{port}/")
        assert browser.wait_for("document.getElementById('conn').dataset.state === 'live'")
        assert browser.js(banner) == ""
        shutil.rmtree(logs)
        logs.write_text("not a folder")  # the file is gone, and no new one can be made
        assert "log" in browser.wait_for(f"{banner} || null", timeout=15)
        logs.unlink()  # room again: the next retry opens a file (within 5 s)
        assert browser.wait_for(f"{banner} === ''", timeout=15), browser.js(banner)


# ---- FleetHistory: bounded, and fair across robots -------------------------------------------------


def _close(h: FleetHistory, robot: str, episode: str, outcome: str = "success", alerted: bool = False) -> None:
    h.closed(_Info(robot, episode), outcome, "end", 1, 0.5, alerted)


def _kept(h: FleetHistory) -> list[dict]:
    return documents(h.snapshot(0))["changed"]


def _cls(doc: dict) -> int:
    """Eviction order within a robot: 0 closed, 1 open, 2 open and alerting."""
    return 0 if doc["outcome"] is not None else 2 if doc["alert_step"] is not None else 1


def _consistent(h: FleetHistory) -> None:
    """The eviction index agrees with the traces (white-box: it is what keeps eviction O(1))."""
    assert sum(r.count for r in h._robots.values()) == len(h.traces) <= h.max_episodes
    assert all(r.count == r.level == sum(map(len, r.by_class)) > 0 for r in h._robots.values())
    assert h._top == max((r.count for r in h._robots.values()), default=0)
    filed = [name for b in h._levels.values() for od in b for name in od]
    assert sorted(filed) == sorted(h._robots) and set(h._open.values()) <= set(h.traces.values())


def test_one_robot_churning_episodes_evicts_none_of_another_robots_traces():
    """The security finding: arm-2 opening and ending 1,100 one-chunk episodes evicted every
    trace of arm-1, even its live alerting episode left open when the robot stopped on the alert."""
    h = FleetHistory()  # the server's: MAX_EPISODES traces
    for e, outcome in enumerate(["success", "failure"]):
        for k in range(4):
            _score(h, "arm-1", f"done{e}", k, 0.2 + 0.2 * e * k, alert=outcome == "failure" and k == 3)
        _close(h, "arm-1", f"done{e}", outcome, alerted=outcome == "failure")
    for k, p in enumerate([0.1, 0.3, 0.6, 0.841]):
        _score(h, "arm-1", "victim", k, p, alert=k == 3)  # alerted; the robot stopped, the episode stays open
    for e in range(1100):
        _score(h, "arm-2", f"churn-{e}", 0, 0.05)
        _close(h, "arm-2", f"churn-{e}")
    kept = _kept(h)
    assert len(kept) == len(h.traces) <= h.max_episodes
    mine = {d["episode"]: d for d in kept if d["robot"] == "arm-1"}
    assert set(mine) == {"done0", "done1", "victim"}, f"arm-1 traces left: {sorted(mine)}"
    victim = mine["victim"]
    assert victim["outcome"] is None and victim["alert_step"] == 3 and victim["p_max"] == pytest.approx(0.841)
    assert victim["steps"] == [0, 1, 2, 3] and mine["done1"]["outcome"] == "failure"
    # arm-2 keeps the rest of the page, its most recent episodes
    churn = [d["episode"] for d in kept if d["robot"] == "arm-2"]
    assert churn == [f"churn-{e}" for e in range(1100 - len(churn), 1100)] and len(churn) == h.max_episodes - 3
    assert h.summary()["episodes_finished"] == 1102  # the counters count every episode, kept or not
    _consistent(h)


def test_a_robots_own_eviction_takes_closed_then_open_then_alerting_episodes():
    h = FleetHistory(max_episodes=3, max_points=8)
    _score(h, "r", "A", 0, 0.9, alert=True)  # open, alerting: the oldest
    _score(h, "r", "B", 0, 0.1)  # open
    _score(h, "r", "C", 0, 0.1)
    _close(h, "r", "C")  # closed, the most recent
    names = lambda: [d["episode"] for d in _kept(h)]  # noqa: E731
    _score(h, "r", "D", 0, 0.1)
    assert names() == ["A", "B", "D"]  # closed first, though the newest
    _score(h, "r", "E", 0, 0.1)
    assert names() == ["A", "D", "E"]  # then the least recently updated open one
    _score(h, "r", "D", 1, 0.1)  # D updated: E is now the staler
    _score(h, "r", "F", 0, 0.1)
    assert names() == ["A", "D", "F"]
    _score(h, "r", "F", 1, 0.95, alert=True)  # F alerts: protected like A
    _score(h, "r", "G", 0, 0.1)
    assert names() == ["A", "F", "G"]
    _score(h, "r", "H", 0, 0.1)  # G and H open: G goes, not an alerting one
    assert names() == ["A", "F", "H"]
    _score(h, "r", "I", 0, 0.9, alert=True)  # alerting from its first chunk: H (open, not alerting) goes
    assert names() == ["A", "F", "I"]
    _score(h, "r", "J", 0, 0.1)  # only alerting ones beside it: the new open one is the one to go
    assert names() == ["A", "F", "I"]
    _score(h, "r", "K", 0, 0.9, alert=True)  # all alerting: the least recently updated goes
    assert names() == ["F", "I", "K"]


def test_ten_thousand_robots_with_one_trace_each_keep_every_open_alert():
    """More robots than traces: the page keeps every robot's open alerting episode (up to the
    cap), then the most recently finished; a robot churning episodes takes one slot, no more."""
    h = FleetHistory()
    n, cap = 10_000, h.max_episodes
    alerting = {f"robot-{i}" for i in range(0, n, 97)}  # 104 robots stopped on an alert
    for i in range(n):
        name = f"robot-{i}"
        _score(h, name, "ep", 0, 0.2)
        _score(h, name, "ep", 1, 0.9 if name in alerting else 0.3, alert=name in alerting)
        if name not in alerting:
            _close(h, name, "ep")
        assert len(h.traces) <= cap
    kept = _kept(h)
    assert len(kept) == cap
    assert {d["robot"] for d in kept if d["outcome"] is None} == alerting
    closed = [d["robot"] for d in kept if d["outcome"] is not None]
    finished = [f"robot-{i}" for i in range(n) if f"robot-{i}" not in alerting]
    assert sorted(closed) == sorted(finished[-(cap - len(alerting)):])  # the most recently finished
    before = {d["uid"] for d in kept}
    for e in range(3000):
        _score(h, "churner", f"c{e}", 0, 0.1)
        _close(h, "churner", f"c{e}")
    after = _kept(h)
    assert len(after) == cap and [d["episode"] for d in after if d["robot"] == "churner"] == ["c2999"]
    assert len(before - {d["uid"] for d in after}) == 1  # the churner took one slot (the stalest finished episode)
    assert {d["robot"] for d in after if d["outcome"] is None} == alerting
    _consistent(h)
    assert len(h._robots) <= cap  # robots without a trace are forgotten: bounded however big the fleet


def test_eviction_is_always_from_a_robot_holding_the_most_traces_in_its_order():
    """Random fleets against the rule itself: a trace is evicted only from a robot holding as many
    traces as any other (counting the new one), of the lowest class held by any such robot, and the
    least recently updated of its robot's in that class; the total never exceeds the cap."""
    rng = np.random.default_rng(7)
    for trial in range(30):
        cap = int(rng.integers(1, 16))
        h = FleetHistory(max_episodes=cap, max_points=4)
        robots = [f"r{i}" for i in range(int(rng.integers(1, 8)))]
        weights = rng.dirichlet(np.ones(len(robots)) * 0.3)  # some robots far busier than others
        nxt = {r: 0 for r in robots}
        step: dict[tuple[str, str], int] = {}
        for _ in range(300):
            before = {d["uid"]: d for d in _kept(h)}
            robot = robots[int(rng.choice(len(robots), p=weights))]
            open_eps = [d["episode"] for d in before.values() if d["robot"] == robot and d["outcome"] is None]
            roll = rng.random()
            if open_eps and roll < 0.3:
                _close(h, robot, open_eps[int(rng.integers(len(open_eps)))])
                assert {d["uid"] for d in _kept(h)} == set(before)  # a close evicts nothing
                continue
            if open_eps and roll < 0.7:
                ep = open_eps[int(rng.integers(len(open_eps)))]
            else:
                ep, nxt[robot] = f"e{nxt[robot]}", nxt[robot] + 1
            k = step.get((robot, ep), -1) + 1 if ep in open_eps else 0
            step[(robot, ep)] = k
            alert = rng.random() < 0.15
            _score(h, robot, ep, k, 0.5, alert=alert)
            after = {d["uid"]: d for d in _kept(h)}
            assert len(after) <= cap
            if ep in open_eps:  # a chunk of a kept episode: nothing is evicted
                assert set(after) == set(before)
                continue
            if len(after) > len(before):  # a new trace, and room for it
                continue
            gone = set(before) - set(after)
            assert len(gone) <= 1
            # what eviction chose from: the old traces as they are now, and the new trace
            pool = {u: after.get(u, d) for u, d in before.items()}
            new = [d for u, d in after.items() if u not in before]
            candidates = list(pool.values()) + (new or [{"robot": robot, "outcome": None,
                                                         "alert_step": 0 if alert else None, "rev": h.seq}])
            if gone:
                (v,) = gone
                victim_robot, victim_cls, victim_rev = pool[v]["robot"], _cls(pool[v]), pool[v]["rev"]
            else:  # the new trace itself was the one to go
                victim_robot, victim_cls, victim_rev = robot, 2 if alert else 1, h.seq
            counts: dict[str, int] = {}
            for d in candidates:
                counts[d["robot"]] = counts.get(d["robot"], 0) + 1
            top = max(counts.values())
            assert counts[victim_robot] == top, (trial, counts, victim_robot)
            assert victim_cls == min(_cls(d) for d in candidates if counts[d["robot"]] == top)
            assert victim_rev == min(d["rev"] for d in candidates if d["robot"] == victim_robot and _cls(d) == victim_cls)
        _consistent(h)
