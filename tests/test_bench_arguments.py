"""A speed benchmark given a count or a time it cannot run with says so before it starts
anything: 0 chunks printed NaN figures, 0 episodes a traceback, a bad --rate failed a minute in,
after the saturation run."""

from pathlib import Path

import pytest

from actprobe.bench.common import non_negative_float, positive_float, positive_int
from actprobe.cli import main


@pytest.mark.parametrize("argv, says", [
    (["latency", "--chunks", "0"], "argument --chunks: must be at least 1, got 0"),
    (["latency", "--block", "-5"], "argument --block: must be at least 1, got -5"),
    (["throughput", "--episodes", "0"], "argument --episodes: must be at least 1, got 0"),
    (["throughput", "--seconds", "0"], "argument --seconds: must be above 0, got 0"),
    (["throughput", "--rate", "20000,fast"], "argument --rate: 'fast': not a number"),
    (["throughput", "--rate", "-1"], "argument --rate: '-1': must be above 0"),
    (["memory", "--episodes", "-1"], "argument --episodes: must be at least 1, got -1"),
    (["isolation", "--task-rate", "nan"], "argument --task-rate: must be above 0, got nan"),
    (["failover", "--kill-at", "-1"], "argument --kill-at: must be at least 0, got -1"),
    (["offline", "--repeat", "0"], "argument --repeat: must be at least 1, got 0"),
    (["throughput", "--replicas", "0"], "argument --replicas: must be at least 1, got 0"),
    (["throughput", "--replica", "2"], "write --replicas in full"),
    (["tap", "--requests", "0"], "argument --requests: must be at least 1, got 0"),
    (["latency", "--horizon", "0"], "argument --horizon: must be at least 1, got 0"),
])
def test_a_count_or_time_a_benchmark_cannot_run_with_is_refused_before_it_starts(argv, says, capsys):
    before = _children()
    with pytest.raises(SystemExit) as exit_:
        main(["bench", *argv])
    assert exit_.value.code == 2 and says in capsys.readouterr().err
    assert _children() == before  # no server started (one started was left running after the error)


def _children() -> set[int]:
    """This process's child processes (from every thread's /proc children list)."""
    out: set[int] = set()
    for task in Path("/proc/self/task").iterdir():
        out.update(int(pid) for pid in (task / "children").read_text().split())
    return out


def test_the_bounded_types_take_their_limits_and_refuse_past_them():
    assert positive_int("1") == 1 and non_negative_float("0") == 0.0 and positive_float("0.001") == 0.001
    for parse, text in ((positive_int, "0"), (positive_int, "1.5"), (positive_float, "0"), (non_negative_float, "-0.1"),
                        (positive_float, "inf-ish")):
        with pytest.raises(Exception, match="must be|not a number"):
            parse(text)


def test_bench_help_lists_every_benchmark_and_exits_zero(capsys):
    from actprobe.bench.cli import SPEED_BENCHMARKS

    assert main(["bench", "--help"]) == 0
    out = capsys.readouterr().out
    assert "paper DATA_DIR" in out and all(f"  {name} " in out for name in SPEED_BENCHMARKS)
