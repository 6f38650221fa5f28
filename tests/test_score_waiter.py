"""``Episode.score``'s waiter (``clients/client._Waiter``): what it does where a Future would."""

from __future__ import annotations

import concurrent.futures
import threading
import time

import pytest

from actprobe.clients.client import ProbeError, _Waiter


def test_the_waiter_times_out_before_its_reply_and_returns_it_after():
    w = _Waiter()
    t0 = time.monotonic()
    with pytest.raises(concurrent.futures.TimeoutError):
        w.result(0.05)
    assert time.monotonic() - t0 >= 0.04 and not w.done()
    threading.Timer(0.02, w.set_result, ("score",)).start()
    assert w.result(5) == "score" and w.done()
    assert w.result(0) == "score"  # resolved for good


def test_the_waiter_raises_the_error_it_was_given_and_refuses_a_second_resolution():
    w = _Waiter()
    w.set_exception(ProbeError("bad_step", "no", 3))
    with pytest.raises(ProbeError, match="bad_step"):
        w.result(1)
    with pytest.raises(concurrent.futures.InvalidStateError):
        w.set_result("late")
    with pytest.raises(ProbeError):
        w.result(1)
