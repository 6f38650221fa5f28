"""The episode table's Python records: one robot's open episodes share one copy of its name and
one task's one copy of its text, and closing them gives the copies up; nothing else changes."""

from __future__ import annotations

from actprobe.sidecar.episodes import EpisodeTable


def _copy(s: str) -> str:
    return "".join(list(s))  # an equal string, another object (what each decoded message carries)


def _open(table, robot, episode, task):
    return table.open(robot, episode, task, False, 0, None, {}, 0.0, 0.5)


def test_open_episodes_of_one_robot_and_task_share_one_copy_of_each():
    table = EpisodeTable(members=1, hidden=4, max_episodes=16)
    a = _open(table, _copy("robot-1"), "e1", _copy("pick the cube"))
    b = _open(table, _copy("robot-1"), "e2", _copy("pick the cube"))
    c = _open(table, _copy("robot-2"), "e3", _copy("open the door"))
    assert a.robot is b.robot and a.task is b.task and c.robot == "robot-2" and c.task == "open the door"
    assert table.get("robot-1", "e2") is b and table.by_robot == {"robot-1": {"e1", "e2"}, "robot-2": {"e3"}}
    assert all(key[0] is info.robot for key, info in table.info.items())


def test_closing_the_last_episode_of_a_task_gives_its_text_up():
    table = EpisodeTable(members=1, hidden=4, max_episodes=16)
    _open(table, "r", "e1", "pick the cube")
    _open(table, "r", "e2", "pick the cube")
    _open(table, "r", "e3", None)  # a caller-sent vector: no text
    table.close("r", "e1")
    assert table._tasks == {"pick the cube": ["pick the cube", 1]}
    table.close("r", "e2")
    table.close("r", "e3")
    assert table._tasks == {} and table.by_robot == {} and len(table) == 0
    again = _open(table, _copy("r"), "e4", _copy("pick the cube"))  # a fresh start after all closed
    assert again.task == "pick the cube" and table._tasks["pick the cube"][1] == 1
