"""The thin ActProbe client (``actprobe.clients``): zenoh, msgpack and numpy only, no torch.

``ProbeClient`` and ``Episode`` are documented in ``actprobe.clients.client``; the wire protocol
in ``actprobe.clients.protocol`` and ``docs/protocol.md``.
"""

from .client import Alert, Episode, ProbeClient, ProbeError, ProbeTimeout, Score
from .protocol import ProtocolError

__all__ = ["Alert", "Episode", "ProbeClient", "ProbeError", "ProbeTimeout", "ProtocolError", "Score"]
