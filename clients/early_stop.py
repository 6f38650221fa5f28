"""Early termination of RL-style rollouts of a chunk policy on the sidecar's alert.

``EarlyStop(env, client, robot=..., task=...)`` wraps a *chunk-policy environment* (an env whose
action is a whole chunk, H x D, of which it executes the first s actions) in the gymnasium API,
without depending on gymnasium:

- ``reset(seed=None, options=None) -> (obs, info)``;
- ``step(chunk) -> (obs, reward, terminated, truncated, info)``.

Every chunk goes to the sidecar before it is executed. When the sidecar alerts (p_max >= tau),
the chunk is *not* executed and the step returns ``truncated=True`` (a time-limit-style cut: the
episode did not reach a terminal state, so value bootstrapping stays valid), with
``info["actprobe"]`` = ``{"step", "p", "p_max", "tau", "alert", "stopped": True}``. The sidecar
episode then ends as ``unknown`` with meta ``{"stopped_on_alert": true}``: the true outcome of a
cut episode is not known. An episode that runs to its end is closed with ``success`` or
``failure`` (from ``info["is_success"]`` / ``info["success"]``).

With ``autoreset=True`` (default) a finished episode (terminated or truncated, by the env or by
an alert) is reset inside the same ``step`` call, like gymnasium's ``AutoResetWrapper``: the
returned ``obs`` is the new episode's first observation, the last observation is in
``info["final_observation"]`` and the last step's info in ``info["final_info"]``.
``stop=False`` streams and reports the scores but never cuts (the baseline of an evaluation).
If no score comes (the sidecar is gone or refused the chunk, or the client refused it: a NaN, a
value past 1e6), the chunk is executed anyway and ``info["actprobe"]["error"]`` says why, unless
``strict=True`` (then the ProbeError/ProbeTimeout/ProtocolError is raised, as ``sim
early-stop-eval`` wants). Such an episode's log misses chunks (after a timeout the rest of it is
not sent at all), so it ends as ``unknown`` with meta ``{"unscored_from": k, "env_outcome":
"success" | "failure"}``: a labelled episode of a few chunks would train and calibrate the probe
on less than the policy did.

It is part of the thin client (``from actprobe.clients import EarlyStop``): the client, no torch,
no simulator. ``actprobe.clients.sim.chunk_env.ChunkEnv`` is a robosuite task as such an
environment, and ``actprobe sim early-stop-eval`` measures what stopping saves.
"""

from __future__ import annotations

from typing import Any, Callable

from .client import ProbeClient, ProbeError, ProbeTimeout
from .protocol import ProtocolError

__all__ = ["EarlyStop", "default_outcome", "partial_episode_end"]


def partial_episode_end(outcome: str, meta: dict, unscored_from: int | None) -> tuple[str, dict]:
    """The end of an episode whose chunks from step ``unscored_from`` on got no score (None: all
    did): ``unknown``, with that step and the env's own outcome in the meta, in place of a
    ``success`` or ``failure``. Its log misses chunks, and a labelled part of an episode would
    train and calibrate the probe on less than the policy did."""
    if unscored_from is None or outcome not in ("success", "failure"):
        return outcome, meta
    return "unknown", {**meta, "unscored_from": unscored_from, "env_outcome": outcome}


def default_outcome(terminated: bool, truncated: bool, info: dict) -> str:
    """The outcome of an episode that ran to its end, from the last step's info: ``is_success`` (or
    ``success``) true/false -> success/failure; ``capped`` (cut before its real budget) or no
    success key -> unknown."""
    if info.get("capped"):
        return "unknown"
    ok = info.get("is_success", info.get("success"))
    if ok is None:
        return "unknown"
    return "success" if ok else "failure"


class EarlyStop:
    """Stream each chunk to the sidecar; cut the episode (``truncated=True``) when it alerts."""

    def __init__(self, env: Any, client: ProbeClient, robot: str, task: str | None = None, *, task_embedding=None,
                 stride: int | None = None, timeout: int | None = None, stop: bool = True, autoreset: bool = True,
                 episode_prefix: str = "ep", meta: dict | None = None, reply_timeout: float | None = None,
                 outcome: Callable[[bool, bool, dict], str] = default_outcome, strict: bool = False):
        self.env, self.client, self.robot = env, client, robot
        # strict=False: when no score comes (sidecar gone, chunk refused) the rollout goes on
        # unmonitored and info["actprobe"]["error"] says why; a monitor must not crash training.
        # After a timeout the rest of that episode is not sent (each send would wait again).
        self.strict = bool(strict)
        self._unscored = False
        self._unscored_from: int | None = None  # the episode's first chunk without a score
        self.task = task if task is not None else getattr(env, "instruction", None)
        self.task_embedding = task_embedding
        self.stride = int(stride if stride is not None else getattr(env, "stride", 1))
        self.timeout = timeout if timeout is not None else getattr(env, "timeout_chunks", None)
        self.stop, self.autoreset = bool(stop), bool(autoreset)
        self.episode_prefix, self.meta, self.reply_timeout = episode_prefix, dict(meta or {}), reply_timeout
        self.outcome = outcome
        self.episodes = 0  # episodes started
        self.ep = None  # the open sidecar episode
        self._obs = None
        self._reset_info: dict = {}
        self.k = 0  # chunks sent in this episode
        self.first_alert: int | None = None
        self.env_steps = 0  # env steps of this episode

    def __getattr__(self, name: str) -> Any:  # everything else comes from the wrapped env
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    @property
    def unwrapped(self) -> Any:
        return getattr(self.env, "unwrapped", self.env)

    # -- episodes ------------------------------------------------------------------------------
    def _open(self, info: dict) -> None:
        name = f"{self.episode_prefix}{self.episodes:05d}"
        self.episodes += 1
        meta = {**self.meta, **{k: v for k, v in info.items() if isinstance(v, (str, int, float, bool))}}
        self.ep = self.client.episode(self.robot, name, task=self.task, task_embedding=self.task_embedding,
                                      stride=self.stride, timeout=self.timeout, meta=meta,
                                      reply_timeout=self.reply_timeout)
        self.k, self.first_alert, self.env_steps = 0, None, 0
        self._unscored, self._unscored_from = False, None

    def _close(self, outcome: str, meta: dict | None = None) -> None:
        if self.ep is not None:
            self.ep.end(*partial_episode_end(outcome, {**(meta or {}), "env_steps": self.env_steps}, self._unscored_from))
            self.ep = None

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        if self.ep is not None:  # reset in the middle of an episode: its outcome is not known
            self._close("unknown", {"reset": True})
        obs, info = self.env.reset(seed=seed, options=options)
        self._open(info)
        self._obs, self._reset_info = obs, info
        return obs, info

    def step(self, chunk: Any) -> tuple[Any, float, bool, bool, dict]:
        if self.ep is None:
            raise RuntimeError("call reset() before step()")
        k = self.k
        self.k += 1
        sc, error = None, "not scored: no sidecar answered earlier in this episode" if self._unscored else None
        if not self._unscored:
            try:
                sc = self.ep.score(chunk, stride=self.stride)
            except (ProbeTimeout, ProbeError, ProtocolError) as exc:
                if self.strict:
                    raise
                error = f"{type(exc).__name__}: {exc}"
                self._unscored = isinstance(exc, ProbeTimeout)
        if sc is None and self._unscored_from is None:
            self._unscored_from = k
        if sc is None:
            probe = {"step": k, "error": error, "alert": False, "first_alert": self.first_alert, "stopped": False}
        else:
            if sc.alert and self.first_alert is None:
                self.first_alert = k
            probe = {"step": k, "p": sc.p, "p_max": sc.p_max, "tau": sc.tau, "alert": sc.alert,
                     "first_alert": self.first_alert, "stopped": False}
        if self.stop and sc is not None and sc.alert:
            probe["stopped"] = True
            obs, reward, terminated, truncated = self._obs, 0.0, False, True
            info = {"actprobe": probe, "env_steps": 0, "stopped_on_alert": True}
            self._close("unknown", {"stopped_on_alert": True, "stop_step": k})
        else:
            obs, reward, terminated, truncated, info = self.env.step(chunk)
            info = {**info, "actprobe": probe}
            self.env_steps += int(info.get("env_steps", self.stride))
            self._obs = obs
            if terminated or truncated:
                self._close(self.outcome(terminated, truncated, info))
        if self.autoreset and (terminated or truncated):
            final_obs, final_info = obs, info
            obs, reset_info = self.reset()
            info = {**reset_info, "final_observation": final_obs, "final_info": final_info,
                    "actprobe": probe, "episode_done": True}
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        self._close("aborted", {"closed": True})
        if hasattr(self.env, "close"):
            self.env.close()
