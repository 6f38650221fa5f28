"""Scripted experts: a small state machine per task over object and end-effector poses.

They exist only to produce demonstrations for the generative policy. They may read simulator
state the policy never sees (finger geometry, joint anchors), since they are never deployed.
Every expert is reactive: the action at each step is a function of the current state and the
phase, so demonstrations are smooth and chunks of them are coherent.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .tasks import BIN_TARGETS, PEGS, get_task, nut_handle, quat_yaw

if TYPE_CHECKING:
    from robosuite.environments.base import MujocoEnv

OPEN, CLOSE = -1.0, 1.0


def _wrap(angle: float, period: float) -> float:
    """Angle wrapped to [-period/2, period/2)."""
    return float((angle + period / 2) % period - period / 2)


def _axis_angle(r: np.ndarray) -> np.ndarray:
    """Rotation matrix to axis-angle vector."""
    cos = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    ang = np.arccos(cos)
    if ang < 1e-6:
        return np.zeros(3)
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    n = np.linalg.norm(v)
    if n < 1e-9:
        return np.zeros(3)
    return v / n * ang


def _rotz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Expert:
    """Base: servo the gripper site to a target position with a target yaw about world z."""

    pos_gain = 12.0
    rot_gain = 1.5
    max_speed = 1.0

    def __init__(self, env):
        self.env = env
        robot = env.robots[0]
        self.site_id = robot.eef_site_id["right"]
        gripper = robot.gripper["right"]
        model = env.sim.model
        self.pad_ids = [
            model.geom_name2id(gripper.important_geoms["left_fingerpad"][0]),
            model.geom_name2id(gripper.important_geoms["right_fingerpad"][0]),
        ]
        self.reset()

    def reset(self) -> None:
        self.phase = 0
        self.t_phase = 0
        self.memo: dict = {}
        self.r0 = self.eef_rot().copy()  # keep the initial (pointing down) orientation, adjust yaw

    # -- state ---------------------------------------------------------------------------------
    def eef_pos(self) -> np.ndarray:
        return np.array(self.env.sim.data.site_xpos[self.site_id])

    def eef_rot(self) -> np.ndarray:
        return np.array(self.env.sim.data.site_xmat[self.site_id]).reshape(3, 3)

    def finger_yaw(self) -> float:
        """Yaw of the axis along which the fingers close."""
        a, b = (np.array(self.env.sim.data.geom_xpos[i]) for i in self.pad_ids)
        d = b - a
        return float(np.arctan2(d[1], d[0]))

    def next_phase(self) -> None:
        self.phase += 1
        self.t_phase = -1  # act() counts this step, so the new phase starts at 0

    # -- control -------------------------------------------------------------------------------
    def servo(self, target: np.ndarray, grip: float, dyaw: float = 0.0, speed: float | None = None) -> np.ndarray:
        """Action moving toward ``target`` and rotating by ``dyaw`` about world z."""
        err = np.asarray(target) - self.eef_pos()
        dpos = err * self.pos_gain
        n = np.linalg.norm(dpos)
        vmax = self.max_speed if speed is None else speed
        if n > vmax:
            dpos *= vmax / n
        r_target = _rotz(dyaw) @ self.r_goal()
        drot = np.clip(_axis_angle(r_target @ self.eef_rot().T) * self.rot_gain, -1, 1)
        return np.concatenate([dpos, drot, [grip]]).astype(np.float64)

    def r_goal(self) -> np.ndarray:
        """Rotation the yaw command is relative to: the current one, leveled to the initial tilt."""
        cur = self.eef_rot()
        yaw_cur = np.arctan2(cur[1, 0], cur[0, 0])
        yaw0 = np.arctan2(self.r0[1, 0], self.r0[0, 0])
        return _rotz(yaw_cur - yaw0) @ self.r0

    def act(self, obs: dict) -> np.ndarray:
        a = self._act(obs)
        self.t_phase += 1
        return np.clip(a, -1.0, 1.0)

    def _act(self, obs: dict) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    # -- reusable pick sub-machine -------------------------------------------------------------
    def pick(self, obj: np.ndarray, yaw_err: float, z_grasp_off: float = 0.0, hover: float = 0.08,
             lift_to: float = 0.1, close_steps: int = 8) -> np.ndarray | None:
        """Phases 0-3: hover over, descend, close, lift. Returns an action, or None once lifted."""
        grasp = obj + np.array([0.0, 0.0, z_grasp_off])
        if self.phase == 0:  # hover above with the fingers aligned
            target = grasp + np.array([0.0, 0.0, hover])
            a = self.servo(target, OPEN, dyaw=yaw_err)
            if np.linalg.norm((target - self.eef_pos())[:2]) < 0.01 and abs(yaw_err) < 0.06 or self.t_phase > 80:
                self.next_phase()
            return a
        if self.phase == 1:  # descend
            a = self.servo(grasp, OPEN, dyaw=yaw_err, speed=0.6)
            if np.linalg.norm(grasp - self.eef_pos()) < 0.01 or self.t_phase > 50:
                self.next_phase()
            return a
        if self.phase == 2:  # close
            if self.t_phase == 0:
                self.memo["grasp_at"] = self.eef_pos()
            a = self.servo(self.memo["grasp_at"], CLOSE)
            if self.t_phase >= close_steps:
                self.next_phase()
            return a
        if self.phase == 3:  # lift
            target = self.memo["grasp_at"] + np.array([0.0, 0.0, lift_to])
            a = self.servo(target, CLOSE, speed=0.7)
            if self.eef_pos()[2] > target[2] - 0.015 or self.t_phase > 60:
                self.next_phase()
            return a
        return None

    def release(self, back_off: float, speed: float) -> np.ndarray:
        """Phases 6+: open where the gripper is, then back off ``back_off`` m upwards."""
        if self.phase == 6:
            if self.t_phase == 0:
                self.memo["release_at"] = self.eef_pos()
            a = self.servo(self.memo["release_at"], OPEN)
            if self.t_phase >= 6:
                self.next_phase()
            return a
        return self.servo(self.memo["release_at"] + [0, 0, back_off], OPEN, speed=speed)


class LiftExpert(Expert):
    def _act(self, obs):
        cube = obs["cube_pos"]
        yaw_err = _wrap(quat_yaw(obs["cube_quat"]) - self.finger_yaw(), np.pi / 2)
        a = self.pick(cube, yaw_err, lift_to=0.15)
        if a is None:
            a = self.servo(self.memo["grasp_at"] + [0, 0, 0.15], CLOSE)
        return a


class StackExpert(Expert):
    def _act(self, obs):
        a_pos, b_pos = obs["cubeA_pos"], obs["cubeB_pos"]
        yaw_err = _wrap(quat_yaw(obs["cubeA_quat"]) - self.finger_yaw(), np.pi / 2)
        a = self.pick(a_pos, yaw_err, lift_to=0.1)
        if a is not None:
            return a
        eef = self.eef_pos()
        hold = eef - a_pos  # gripper offset from the held cube
        above = b_pos + np.array([0.0, 0.0, 0.045 + 0.03]) + hold
        if self.phase == 4:  # carry over B
            a = self.servo(above, CLOSE, speed=0.7)
            if np.linalg.norm((above - eef)[:2]) < 0.008 or self.t_phase > 80:
                self.next_phase()
            return a
        if self.phase == 5:  # lower onto B
            place = b_pos + np.array([0.0, 0.0, 0.045 + 0.004]) + hold
            a = self.servo(place, CLOSE, speed=0.4)
            if a_pos[2] - b_pos[2] < 0.05 or self.t_phase > 40:
                self.next_phase()
            return a
        return self.release(back_off=0.08, speed=0.5)


class PickPlaceExpert(Expert):
    """Pick the object from the left bin, carry it high, lower it over its target bin, release."""

    obj = "Can"
    yaw_sym = None  # None: any grasp yaw (cylinder); else the object's symmetry period (radians)
    grasp_z = 0.015

    def _act(self, obs):
        p = obs[f"{self.obj}_pos"]
        yaw_err = 0.0
        if self.yaw_sym:
            yaw_err = _wrap(quat_yaw(obs[f"{self.obj}_quat"]) + np.pi / 2 - self.finger_yaw(), self.yaw_sym)
        a = self.pick(p, yaw_err, z_grasp_off=self.grasp_z, hover=0.1, lift_to=0.2)
        if a is not None:
            return a
        eef = self.eef_pos()
        goal = BIN_TARGETS[self.obj]
        above = np.array([goal[0], goal[1], self.memo["grasp_at"][2] + 0.2])
        if self.phase == 4:
            a = self.servo(above, CLOSE, speed=0.8)
            if np.linalg.norm((above - eef)[:2]) < 0.02 or self.t_phase > 100:
                self.next_phase()
            return a
        if self.phase == 5:
            low = np.array([goal[0], goal[1], goal[2] + 0.12])
            a = self.servo(low, CLOSE, speed=0.6)
            if eef[2] < low[2] + 0.02 or self.t_phase > 40:
                self.next_phase()
            return a
        return self.release(back_off=0.12, speed=0.6)


class CanExpert(PickPlaceExpert):
    obj = "Can"


class BreadExpert(PickPlaceExpert):
    obj = "Bread"
    yaw_sym = np.pi  # close across the loaf's short side
    grasp_z = 0.0


class NutExpert(Expert):
    """Grasp the nut by its handle, carry the hole over the peg (a square hole is kept parallel
    to the square peg), lower it, release, back off."""

    nut = "SquareNut"
    align_period: float | None = np.pi / 2

    def _act(self, obs):
        nut, q = obs[f"{self.nut}_pos"], obs[f"{self.nut}_quat"]
        handle = nut_handle(obs, self.nut)
        nut_yaw = quat_yaw(q)
        yaw_err = _wrap(nut_yaw + np.pi / 2 - self.finger_yaw(), np.pi)
        a = self.pick(handle, yaw_err, hover=0.08, lift_to=0.16)
        if a is not None:
            return a
        eef = self.eef_pos()
        hold = eef - nut
        peg = PEGS[self.nut]
        above = np.array([peg[0], peg[1], 0.0]) + hold
        above[2] = self.memo["grasp_at"][2] + 0.16
        align = -_wrap(nut_yaw, self.align_period) if self.align_period else 0.0
        if self.phase == 4:
            a = self.servo(above, CLOSE, dyaw=align, speed=0.7)
            if np.linalg.norm((above - eef)[:2]) < 0.006 and abs(align) < 0.1 or self.t_phase > 50:
                self.next_phase()
            return a
        if self.phase == 5:
            low = above.copy()
            low[2] = self.memo["grasp_at"][2] + 0.005
            a = self.servo(low, CLOSE, dyaw=align, speed=0.4)
            if nut[2] < 0.855 or self.t_phase > 50:
                self.next_phase()
            return a
        return self.release(back_off=0.12, speed=0.6)


class SquareNutExpert(NutExpert):
    nut = "SquareNut"
    align_period = np.pi / 2


class RoundNutExpert(NutExpert):
    nut = "RoundNut"
    align_period = None


EXPERTS = {
    "lift": LiftExpert,
    "stack": StackExpert,
    "can": CanExpert,
    "bread": BreadExpert,
    "square": SquareNutExpert,
    "round": RoundNutExpert,
}


def make_expert(task: str, env: MujocoEnv) -> Expert:
    get_task(task)
    return EXPERTS[task](env)
