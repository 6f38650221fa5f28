"""``ProbedPolicy``: one line of code to monitor any policy with openpi's ``infer`` interface.

::

    from openpi_client import action_chunk_broker, websocket_client_policy
    from actprobe.clients.taps import ProbedPolicy

    policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", 8000)
    policy = ProbedPolicy(policy, robot="arm-1", stride=5, connect="tcp/127.0.0.1:7447",
                          on_alert=lambda alert: robot.stop())
    policy = action_chunk_broker.ActionChunkBroker(policy, action_horizon=5)   # stride = action_horizon

It goes *below* ``ActionChunkBroker`` (which hands out one action at a time) so that it sees
whole chunks: ``infer(obs)`` calls the wrapped policy, queues the response's ``actions`` for the
sidecar and returns the response untouched; the sending runs on a background thread, so a slow
or absent sidecar never delays the control loop. The episode rules are the taps' (``reporter``):
a new prompt, an idle gap, the ``actprobe/episode_end`` observation key, and also ``reset()``
(openpi's runtime calls it at every episode start) and ``end_episode(outcome)``.

Any object with ``infer(obs: dict) -> dict`` (and optionally ``reset()``) can be wrapped: a
local openpi ``Policy``, a LeRobot or GR00T client in an adapter that returns
``{"actions": (H, D)}`` (see ``docs/taps.md``).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, Sequence

import numpy as np

from ..client import Alert, ProbeClient, Score
from ..protocol import DEFAULT_PREFIX
from .reporter import ACTIONS_KEY, OBS_EPISODE_END, PROMPT_KEY, ChunkReporter, EpisodeRules, turn_from_values


class ProbedPolicy:
    """Wraps ``policy`` (anything with ``infer(obs) -> {"actions": ...}``); see the module docstring."""

    def __init__(self, policy: Any, robot: str, *, stride: int, client: ProbeClient | None = None,
                 connect: str | Sequence[str] | None = None, prefix: str = DEFAULT_PREFIX,
                 zenoh_config_file: str | None = None, task: str | None = None, idle_gap: float = EpisodeRules.idle_gap,
                 episode_timeout: int | None = None, max_chunks: int = EpisodeRules.max_chunks,
                 on_alert: Callable[[Alert], Any] | None = None,
                 max_pending: int = 256) -> None:
        self.policy = policy
        self._own_client = client is None
        self.client = client if client is not None else ProbeClient(connect, prefix=prefix,
                                                                    zenoh_config_file=zenoh_config_file)
        rules = EpisodeRules(stride=stride, idle_gap=idle_gap, task=task, episode_timeout=episode_timeout,
                             max_chunks=max_chunks)
        self.reporter = ChunkReporter(self.client, rules, max_pending=max_pending, on_alert=on_alert)
        self._stream = self.reporter.open_stream(robot, meta={"source": "actprobe ProbedPolicy"})

    def infer(self, obs: dict) -> dict:
        """The wrapped policy's response, unchanged; its chunk goes to the sidecar in the background."""
        asked = time.monotonic()  # the idle gap runs from the request, as the tap's: a policy slower than
        result = self.policy.infer(obs)  # the gap had made every chunk an episode of its own
        actions = result.get(ACTIONS_KEY) if isinstance(result, dict) else None
        if isinstance(actions, np.ndarray):
            actions = actions.copy()  # the caller may reuse the buffer before the worker sends it
        get = obs.get if isinstance(obs, dict) else (lambda _key: None)
        turn = turn_from_values(get(PROMPT_KEY), get(OBS_EPISODE_END), actions)
        self.reporter.submit(self._stream, dataclasses.replace(turn, asked=asked))
        return result

    def reset(self) -> None:
        """openpi's episode start: the open episode ends (``unknown``), then the policy resets."""
        self.reporter.end_episode(self._stream, "unknown", reason="reset")
        reset = getattr(self.policy, "reset", None)
        if callable(reset):
            reset()

    def end_episode(self, outcome: str = "unknown") -> None:
        """End the open episode with ``outcome`` (success / failure / unknown / aborted)."""
        self.reporter.end_episode(self._stream, outcome)

    @property
    def last_score(self) -> Score | None:
        """The newest score of the open episode (None before the first one)."""
        return self._stream.latest

    def stats(self) -> dict[str, int]:
        return self.reporter.stats()

    def close(self) -> None:
        """End the open episode, stop the background sender, close the client if this made it."""
        self.reporter.close_stream(self._stream)
        self.reporter.close()
        if self._own_client:
            self.client.close()

    def __getattr__(self, name: str) -> Any:
        # everything else (get_server_metadata, ...) is the wrapped policy's
        if name == "policy":
            raise AttributeError(name)
        return getattr(self.policy, name)

    def __enter__(self) -> "ProbedPolicy":
        return self

    def __exit__(self, *_: object) -> None:
        self.close()
