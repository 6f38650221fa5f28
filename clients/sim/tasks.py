"""Task registry for the simulated deployment: which robosuite environment, the instruction text,
the episode budget in env steps, and how an observation becomes the policy's fixed-size vector.

The policy sees only low-dimensional state that a real robot stack would have (end-effector
pose, gripper opening, object poses from a perception module), never simulator internals. Each
task picks its own features; they are zero-padded to the common size ``OBS_DIM`` so one
multi-task network serves every task.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

if TYPE_CHECKING:
    from robosuite.environments.base import MujocoEnv

OBS_DIM = 32
ACTION_DIM = 7


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """robosuite quaternion (x, y, z, w) to a 3x3 rotation matrix."""
    x, y, z, w = (float(v) for v in q)
    n = x * x + y * y + z * z + w * w
    if n < 1e-12:
        return np.eye(3)
    s = 2.0 / n
    return np.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
            [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
            [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
        ]
    )


def quat_yaw(q: np.ndarray) -> float:
    """Rotation about world z of an object that stands upright (x, y, z, w quaternion)."""
    m = quat_to_mat(q)
    return float(np.arctan2(m[1, 0], m[0, 0]))


def _common(obs: dict) -> list[np.ndarray]:
    rot = quat_to_mat(obs["robot0_eef_quat"])
    return [obs["robot0_eef_pos"], rot[:, 0], rot[:, 1], obs["robot0_gripper_qpos"] * 20.0]


def _yaw_feat(q: np.ndarray, sym: int) -> np.ndarray:
    y = quat_yaw(q) * sym
    return np.array([np.sin(y), np.cos(y)])


def _lift(obs: dict) -> list[np.ndarray]:
    cube = obs["cube_pos"]
    return [cube, cube - obs["robot0_eef_pos"], _yaw_feat(obs["cube_quat"], 4)]


def _stack(obs: dict) -> list[np.ndarray]:
    a, b, eef = obs["cubeA_pos"], obs["cubeB_pos"], obs["robot0_eef_pos"]
    return [a - eef, b - eef, b - a, a[2:3], _yaw_feat(obs["cubeA_quat"], 4), _yaw_feat(obs["cubeB_quat"], 4)]


# Target bin quadrant centres in PickPlace (fixed by the env's default layout, by object).
BIN_TARGETS = {"Can": np.array([0.1975, 0.4025, 0.80]), "Bread": np.array([0.1975, 0.1575, 0.80])}
# Pegs in NutAssembly (fixed by the env) and each nut's handle site along its local x axis.
PEGS = {"SquareNut": np.array([0.23, 0.10, 0.85]), "RoundNut": np.array([0.23, -0.10, 0.85])}
NUT_HANDLE_OFFSET = {"SquareNut": 0.054, "RoundNut": 0.06}


def _pick_place(obj: str):
    def feats(obs: dict) -> list[np.ndarray]:
        p = obs[f"{obj}_pos"]
        return [p, p - obs["robot0_eef_pos"], BIN_TARGETS[obj] - p, _yaw_feat(obs[f"{obj}_quat"], 2)]

    return feats


def nut_handle(obs: dict, nut: str) -> np.ndarray:
    return obs[f"{nut}_pos"] + quat_to_mat(obs[f"{nut}_quat"]) @ np.array([NUT_HANDLE_OFFSET[nut], 0.0, 0.0])


def _nut(nut: str):
    def feats(obs: dict) -> list[np.ndarray]:
        p, q = obs[f"{nut}_pos"], obs[f"{nut}_quat"]
        feats = [p, nut_handle(obs, nut) - obs["robot0_eef_pos"], PEGS[nut] - p, _yaw_feat(q, 1)]
        if nut == "SquareNut":
            feats.append(_yaw_feat(q, 4))  # alignment of the square hole with the square peg
        return feats

    return feats


@dataclass(frozen=True)
class TaskSpec:
    name: str  # short id used on the command line and in logs
    env_name: str  # robosuite environment
    instruction: str  # instruction text, sent to the sidecar as the episode's task
    horizon: int  # episode budget in env steps
    features: Callable[[dict], list]
    demos: int = 30  # default expert demos for the shipped policy (tuned for ~20-60 % natural failures)
    env_kwargs: dict = field(default_factory=dict)

    def obs_vector(self, obs: dict) -> np.ndarray:
        parts = [np.asarray(p, dtype=np.float64).ravel() for p in _common(obs) + self.features(obs)]
        v = np.concatenate(parts)
        assert v.size <= OBS_DIM, (self.name, v.size)
        out = np.zeros(OBS_DIM, dtype=np.float32)
        out[: v.size] = v
        return out


# Demo counts are deliberately small and uneven: the policy is meant to be imperfect, so that
# it fails naturally under the default initial-state randomisation (easy tasks get fewer demos).
TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in (
        TaskSpec("lift", "Lift", "lift the red cube off the table", 120, _lift, demos=6),
        TaskSpec("stack", "Stack", "stack the red cube on top of the green cube", 200, _stack, demos=25),
        TaskSpec("can", "PickPlaceCan", "pick up the can and place it in its bin", 260, _pick_place("Can"), demos=4),
        TaskSpec("bread", "PickPlaceBread", "pick up the bread and place it in its bin", 260, _pick_place("Bread"),
                 demos=4),
        TaskSpec("square", "NutAssemblySquare", "fit the square nut onto the square peg", 340, _nut("SquareNut"),
                 demos=50),
        TaskSpec("round", "NutAssemblyRound", "fit the round nut onto the round peg", 340, _nut("RoundNut"),
                 demos=40),
    )
}
TASK_NAMES = tuple(TASKS)


def get_task(name: str) -> TaskSpec:
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown sim task {name!r}; known: {', '.join(TASK_NAMES)}") from None


_ROBOSUITE_QUIET = False


def quiet_import_robosuite() -> None:
    """Import robosuite with its import-time warnings (optional robot models, IK) silenced, so a
    fleet of processes does not print them once per robot."""
    global _ROBOSUITE_QUIET
    if _ROBOSUITE_QUIET:
        return
    import contextlib
    import importlib

    os.environ.setdefault("MUJOCO_GL", "disable")
    # robosuite's log handler keeps the stream it was created with: leave this one open
    devnull = open(os.devnull, "w")
    with contextlib.redirect_stderr(devnull):
        importlib.import_module("robosuite")
    for name in ("robosuite", "robosuite_logs"):
        logging.getLogger(name).setLevel(logging.ERROR)
    _ROBOSUITE_QUIET = True


# robosuite draws some object properties when the env is built, from the env's seed (random when
# None): a fixed construction seed makes an episode seed reproduce the same episode in any process.
ENV_BUILD_SEED = 0


def make_env(task: TaskSpec | str, seed: int = ENV_BUILD_SEED, horizon: int | None = None) -> MujocoEnv:
    """A headless robosuite env for the task (Panda, OSC_POSE deltas, no cameras, fast resets).
    Episodes are seeded per reset with ``seed_env``; ``seed`` only fixes the construction."""
    spec = get_task(task) if isinstance(task, str) else task
    quiet_import_robosuite()
    import robosuite as suite

    cfg = suite.load_composite_controller_config(controller="BASIC", robot="Panda")
    cfg["body_parts"] = {"right": cfg["body_parts"]["right"]}
    env = suite.make(
        spec.env_name,
        robots="Panda",
        controller_configs=cfg,
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
        use_object_obs=True,
        reward_shaping=False,
        hard_reset=False,
        ignore_done=True,
        horizon=horizon or spec.horizon,
        seed=seed,
        **spec.env_kwargs,
    )
    return env


def seed_env(env: MujocoEnv, seed: int) -> None:
    """Make the next env.reset() draw its initial state from ``seed`` (object placement and robot
    joint noise both use env.rng, which the placement samplers share by reference)."""
    env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
