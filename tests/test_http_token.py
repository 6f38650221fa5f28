"""Who may read the fleet's data pages (``/``, ``/api/fleet``, ``/events``: every robot's episodes,
task texts and p) over ``--http``: anyone who reached the port, before. Now a loopback address
serves them as before; any other needs ``--http-token-file``, and with a token every request
must carry it. ``/metrics``, ``/healthz`` and ``/readyz`` hold no robot's data and never ask."""

from __future__ import annotations

import urllib.error
import urllib.request

import pytest

pytest.importorskip("prometheus_client")

from actprobe.cli import main  # noqa: E402
from actprobe.sidecar.http import data_pages_open  # noqa: E402
from actprobe.sidecar.launcher import free_endpoint  # noqa: E402

from chromium import Chromium, chromium_path  # noqa: E402

TOKEN = "k3x9-fleet-token-0123456789"


def get(url: str, headers: dict | None = None) -> tuple[int, str, dict]:
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers or {}), timeout=10) as r:
            return r.status, r.read().decode(), dict(r.headers)
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode(), dict(e.headers)


@pytest.fixture
def token_sidecar(inproc_sidecar, tmp_path):
    token_file = tmp_path / "http-token"
    token_file.write_text(TOKEN + "\n")
    sc, _ = inproc_sidecar(http="127.0.0.1:" + free_endpoint().rsplit(":", 1)[1], http_token_file=str(token_file))
    host, port = sc.http_address
    return f"http://{host}:{port}"


@pytest.mark.parametrize("host, open_", [("127.0.0.1", True), ("127.0.0.9", True), ("::1", True), ("localhost", True),
                                         ("0.0.0.0", False), ("::", False), ("10.0.0.2", False), ("sidecar-1", False)])
def test_without_a_token_the_data_pages_are_served_only_on_a_loopback_address(host, open_):
    assert data_pages_open(host) is open_


@pytest.mark.parametrize("path", ["/", "/index.html", "/api/fleet", "/events"])
def test_with_a_token_file_a_data_page_without_the_token_is_refused(token_sidecar, path):
    status, body, headers = get(token_sidecar + path)
    assert status == 401 and "need a token" in body and headers.get("WWW-Authenticate", "").startswith("Bearer")
    assert get(token_sidecar + path, {"Authorization": "Bearer not-the-token-at-all-0000"})[0] == 401


def test_with_a_token_file_the_metrics_health_and_assets_ask_for_none(token_sidecar):
    for path in ("/metrics", "/healthz", "/readyz", "/fleet.js", "/fleet.css"):
        assert get(token_sidecar + path)[0] == 200, path


def test_the_bearer_token_or_the_cookie_set_by_opening_the_page_with_it_reads_the_data(token_sidecar):
    assert get(token_sidecar + "/api/fleet", {"Authorization": f"Bearer {TOKEN}"})[0] == 200
    status, html, headers = get(token_sidecar + f"/?token={TOKEN}")
    assert status == 200 and "fleet.js" in html
    cookie = headers["Set-Cookie"].split(";", 1)[0]
    assert "HttpOnly" in headers["Set-Cookie"] and "SameSite=Strict" in headers["Set-Cookie"]
    assert get(token_sidecar + "/api/fleet", {"Cookie": cookie})[0] == 200


@pytest.mark.skipif(chromium_path() is None, reason="needs chromium (apt-get install chromium)")
def test_a_browser_opening_the_page_with_the_token_gets_the_live_fleet(token_sidecar):
    with Chromium(1366, 768) as browser:
        browser.goto(token_sidecar + f"/?token={TOKEN}")
        assert browser.wait_for("document.getElementById('conn').dataset.state === 'live'")
        assert browser.js("location.search") == ""  # the token is out of the address bar and history


@pytest.mark.skipif(chromium_path() is None, reason="needs chromium (apt-get install chromium)")
def test_a_browser_without_the_token_is_shown_why_it_gets_no_page(token_sidecar):
    with Chromium(1366, 768) as browser:
        browser.goto(token_sidecar + "/")
        assert "need a token" in browser.js("document.body.innerText")  # the 401's own text
        assert browser.js("document.getElementById('conn')") is None  # no page, no data


@pytest.mark.parametrize("token", ["1234", "k3x9-fleet-token+0123456789=="],
                         ids=["too short to guess at", "base64, whose + reads as a space in ?token="])
def test_a_token_that_cannot_work_is_refused_at_start(tiny_model, tmp_path, capsys, token):
    bad = tmp_path / "http-token"
    bad.write_text(token)
    assert main(["serve", "--model", str(tiny_model), "--listen", free_endpoint(), "--http",
                 "127.0.0.1:" + free_endpoint().rsplit(":", 1)[1], "--http-token-file", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"--http-token-file {bad}: the token must be at least 16 characters of A-Z a-z 0-9 - . _ ~" in err


@pytest.mark.skipif(chromium_path() is None, reason="needs chromium (apt-get install chromium)")
def test_an_open_page_whose_sidecar_comes_back_with_another_token_says_it_needs_the_token(inproc_sidecar, tmp_path):
    first, second = tmp_path / "token-1", tmp_path / "token-2"
    first.write_text(TOKEN)
    second.write_text(TOKEN[::-1])
    http = "127.0.0.1:" + free_endpoint().rsplit(":", 1)[1]
    sc, endpoint = inproc_sidecar(http=http, http_token_file=str(first))
    with Chromium(1366, 768) as browser:
        browser.goto(f"http://{http}/?token={TOKEN}")
        assert browser.wait_for("document.getElementById('conn').dataset.state === 'live'")
        sc.stop()
        sc.close()  # the page's stream ends; it reconnects to a sidecar that no longer takes its cookie
        inproc_sidecar(endpoint=endpoint, http=http, http_token_file=str(second))
        assert browser.wait_for("document.getElementById('conn').dataset.state === 'token'", timeout=20)
        assert "token" in browser.js("document.getElementById('conn').textContent")
