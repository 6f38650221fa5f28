"""The thin ActProbe client (``actprobe.clients``): zenoh, msgpack and numpy only, no torch (and
an optional compiled codec for the common chunk and reply, ``compiled_wire``).

``ProbeClient`` and ``Episode`` are documented in ``actprobe.clients.client``; the wire protocol
in ``actprobe.clients.protocol`` and ``docs/protocol.md``; ``EarlyStop`` (cut an RL rollout on the
sidecar's alert, gymnasium-style) in ``actprobe.clients.early_stop``.
"""

from .client import Alert, Episode, ProbeClient, ProbeConnectError, ProbeError, ProbeTimeout, Score
from .early_stop import EarlyStop
from .protocol import ProtocolError

__all__ = ["Alert", "EarlyStop", "Episode", "ProbeClient", "ProbeConnectError", "ProbeError", "ProbeTimeout", "ProtocolError", "Score"]
