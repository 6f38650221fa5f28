"""``actprobe plot``: an episode's logged p over steps, tau, alert and outcome, as a PNG.

Read from real MCAP files: one the sidecar wrote before the logs package (tests/data), and logs
written by ``McapLog`` with a sidecar restart (the episode rebuilt from replays), a restart
under the same name and an error reply.
"""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("mcap")
pytest.importorskip("matplotlib")

from actprobe.cli import main  # noqa: E402
from actprobe.logs.plot import scored_episodes, select  # noqa: E402
from actprobe.logs.writer import McapLog  # noqa: E402

OLD_LOG = Path(__file__).parent / "data" / "log_v0_1.mcap"
TAU = 0.6


def write_log(folder: Path) -> None:
    with McapLog(folder) as log:
        log.episode_start("r", "e", "open the drawer", False, None, 8, {}, 100)
        for k in range(4):
            log.score("r", "e", k, 0.1 * k, 0.1 * k, False, TAU, 100 + k, "ok")
        # the sidecar restarted: the client replays steps 0..3 (step 0 with its original t_ns)
        log.episode_start("r", "e", "open the drawer", False, None, 8, {}, 100)
        for k in range(8):
            p = 0.1 * k
            log.score("r", "e", k, p, p, p >= TAU, TAU, 100 + k, "ok")
        log.alert("r", "e", 6, 0.6, 0.6, TAU, "open the drawer", 106)
        log.score("r", "e", 8, None, None, False, TAU, 108, "error", "bad_step")
        log.episode_end("r", "e", "failure", 8, 0.7, True, 6, "end", {}, "open the drawer")
        log.episode_start("r", "e", "open the drawer", False, None, 8, {}, 500)  # the same name again
        for k in range(3):
            log.score("r", "e", k, 0.2, 0.2, False, TAU, 500 + k, "ok")
        log.episode_end("r", "e", "success", 3, 0.2, False, None, "end", {}, "open the drawer")


def test_an_old_layout_log_plots_its_scored_episode():
    (ep,) = scored_episodes([OLD_LOG])
    assert (ep.episode_id, ep.steps, ep.alert_step, ep.outcome) == ("r1/a", [0, 1, 2, 3, 4], 4, "failure")
    assert ep.tau == pytest.approx(0.7)


def test_a_rebuilt_episode_keeps_each_step_once_and_a_restart_is_a_new_episode(tmp_path):
    write_log(tmp_path)
    first, second = scored_episodes([tmp_path])
    assert first.episode_id == "r/e" and first.steps == list(range(8))
    assert first.p == pytest.approx([0.1 * k for k in range(8)])
    assert (first.first_alert(), first.outcome, first.errors, first.tau) == (6, "failure", 1, TAU)
    assert second.episode_id == "r/e#2" and second.steps == [0, 1, 2] and second.outcome == "success"
    assert second.first_alert() is None
    assert select([first, second], ["r/e#2", "r/e"], 1) == [second, first]
    assert select([first, second], None, 1) == [second]  # the latest
    for name in ("nope", "e"):  # no such episode; several episodes of that name
        with pytest.raises(LookupError):
            select([first, second], [name], 1)


def test_plot_command_writes_a_png_of_the_named_episode(tmp_path, capsys):
    write_log(tmp_path / "logs")
    out = tmp_path / "fig" / "e.png"
    assert main(["plot", str(tmp_path / "logs"), "--episode", "r/e#2", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "r/e#2" in capsys.readouterr().out
    grid = tmp_path / "grid.png"
    assert main(["plot", str(tmp_path / "logs"), str(OLD_LOG), "--latest", "3", "--out", str(grid)]) == 0
    assert grid.stat().st_size > out.stat().st_size  # three panels
    assert main(["plot", str(tmp_path / "logs"), "--episode", "x/y", "--out", str(out)]) == 1
    assert "no episode 'x/y'" in capsys.readouterr().err


def test_a_task_text_with_dollar_signs_plots_as_text_not_as_math(tmp_path):
    with McapLog(tmp_path / "logs") as log:
        log.episode_start("r", "e", "pick obj_a_1 worth $3 and obj_b_2 worth $4", False, None, 8, {}, 100)
        for k in range(3):
            log.score("r", "e", k, 0.1, 0.1, False, TAU, 100 + k, "ok")
    out = tmp_path / "e.png"
    assert main(["plot", str(tmp_path / "logs"), "--episode", "r/e", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
