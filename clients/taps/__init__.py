"""Taps: monitoring policies that know nothing of ActProbe (DESIGN §12; recipes in docs/taps.md).

- ``actprobe tap openpi`` (``actprobe.clients.taps.openpi.OpenpiTap``): a websocket proxy in front
  of an openpi policy server; needs the ``tap`` extra (``websockets``).
- ``ProbedPolicy``: the same in-process, wrapping any object with openpi's ``infer`` interface.
- ``ChunkReporter`` / ``Turn`` / ``EpisodeRules``: the episode rules and the background sender
  both use, for frameworks whose chunks arrive some other way (LeRobot, GR00T: docs/taps.md).

Importing this package needs only the thin client (no ``websockets``).
"""

from .probed_policy import ProbedPolicy
from .reporter import OBS_EPISODE_END, ChunkReporter, EpisodeRules, Turn

__all__ = ["OBS_EPISODE_END", "ChunkReporter", "EpisodeRules", "ProbedPolicy", "Turn"]
