"""``actprobe serve`` configuration: one dataclass, loadable from a TOML file, with CLI flags that
mirror its fields (a flag given on the command line wins over the file; ``-v``, the log level, is
the command's own, not a setting).

Example ``actprobe.toml``::

    model = "/opt/actprobe/models/my-probe"   # omit: the shipped default model
    alpha = 0.15
    # listen = ["tcp/127.0.0.1:7447"]   # unset: the --zenoh-config file's endpoints, else this one
    connect = []            # routers to join, e.g. ["tcp/10.0.0.2:7447"]
    router = false          # true: this session is a Zenoh router (machines without zenohd)
    prefix = "actprobe"
    shards = []             # [] = shared with the other replicas automatically; ["00", "01"]: only these
    log_dir = "/var/lib/actprobe/logs"  # where the systemd unit may write
    idle_timeout = 300.0    # seconds without a chunk before an episode is closed as aborted
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: tomli is tomllib's origin, same API (a dependency there)
    import tomli as tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..clients.protocol import (DEFAULT_ENDPOINT, DEFAULT_PREFIX, MAX_PAYLOAD, ProtocolError, check_key_chunk, check_prefix,
                                max_message_bytes)
from ..clients.session import DEFAULT_REPLY_WAIT, ZENOH_CONFIG_HELP, EndpointError, check_endpoint
from ..logs.files import DEFAULT_FLUSH_SECONDS, DEFAULT_MAX_BYTES, DEFAULT_MAX_SECONDS
from ..models.calibrate import DEFAULT_ALPHA
from ..models.default_model import default_model_dir

# The pretrained default shipped inside the package (models/pretrained/default).
DEFAULT_MODEL = str(default_model_dir())


class ConfigError(ValueError):
    """A configuration that cannot be served, with the reason."""


@dataclass
class ServeConfig:
    model: str = DEFAULT_MODEL  # model artifact folder
    alpha: float = DEFAULT_ALPHA  # operating point: tau = the artifact's tau for this alpha
    # None: the zenoh_config file's listen endpoints, else [DEFAULT_ENDPOINT]
    listen: list[str] | None = None
    connect: list[str] = field(default_factory=list)  # [] = the zenoh_config file's, else none
    router: bool = False  # router mode (joins machines, like a zenohd); false: the file's mode, else peer
    zenoh_config: str | None = None  # a Zenoh JSON5 config file, used as written; the fields above override only what they set
    multicast_scouting: bool = False
    prefix: str = DEFAULT_PREFIX
    # [] = the 256 shards shared with the other live replicas of the prefix (rendezvous hashing,
    # docs/replicas.md); a list pins this replica to those shards
    shards: list[str] = field(default_factory=list)
    sidecar_id: str | None = None  # default: random per process start
    log_dir: str | None = None  # MCAP logs; None = no logging
    log_max_bytes: int = DEFAULT_MAX_BYTES
    log_max_seconds: float = DEFAULT_MAX_SECONDS
    # Retention: the log folder's files are kept under this many bytes, the oldest deleted first
    # when a file is opened (logs/writer.py). 0 = keep everything (nothing a user relies on is
    # deleted unless asked; a full disk then stops logging, not scoring).
    log_keep_bytes: int = 0
    log_flush_seconds: float = DEFAULT_FLUSH_SECONDS
    idle_timeout: float = 300.0
    max_payload: int = MAX_PAYLOAD
    max_batch: int = 512  # chunks taken per serving-loop turn: a turn is what a calm robot's chunk waits behind
    max_episodes: int = 100_000
    # Largest chunk accepted (ACT emits 100 x 14, π0 50 x 7, GR00T 16 x D). Each chunk shape has
    # its own block of previous chunks (sidecar/prev_chunks.py), so a long-chunk policy costs only
    # its own episodes memory; the limit bounds what one episode can cost.
    max_horizon: int = 128
    max_dim: int = 64
    # Threads of the math libraries' pools (sidecar/server.limit_threads): numpy's BLAS, which
    # embeds new task texts, and torch's where a model brings torch in. The name is kept for
    # existing configs: the default model is served without torch.
    torch_threads: int = 1
    # Score common rounds in compiled code (sidecar/_round.c) when it was built; false: always the
    # Python path, which defines the result (sidecar/compiled_round.py)
    compiled: bool = True
    # Isolation (docs/architecture.md, "Isolation"): what one robot may take of a shared sidecar.
    # A robot past a quota is refused with a clear code (rate_limited, too_many_episodes,
    # bad_field) and nothing else changes; memory stays bounded by these numbers for any input.
    max_episodes_per_robot: int = 1024  # open episodes of one robot name
    robot_rate: float = 5000.0  # chunk and end messages per second of one robot (burst: 2 s worth)
    max_new_tasks_per_minute: int = 60  # task texts one robot may bring that are not yet cached
    task_cache_size: int = 1024  # task embeddings kept (least recently used evicted)
    max_task_chars: int = 4096  # longest task text
    max_meta_bytes: int = 4096  # largest step-0 or end 'meta' (as JSON)
    fair_share: int = 256  # chunks/ends of one robot per serving-loop batch; the rest wait their turn
    # payload bytes of one robot per batch (its first message always goes): a message's cost grows
    # with its size, so a share of messages alone let big ones make a batch long for everyone
    fair_share_bytes: int = 32768
    # seconds a reply (put with DROP) may wait for room on a congested link before Zenoh drops it
    # (wait_before_drop; the client then resends the chunk): a peer that stops reading costs the
    # serving thread about this once, not Zenoh's 5 s BLOCK wait (clients/session.set_drop_wait)
    reply_wait: float = DEFAULT_REPLY_WAIT
    # seconds: the Zenoh transport lease this sidecar announces (clients/session.set_lease), so
    # the other replicas, the routers and the clients see it gone this soon when it freezes or
    # its machine vanishes (the failover target is 2 s; Zenoh's default lease is 10 s). Replaces
    # the Zenoh config file's transport/link/tx/lease.
    lease: float = 1.5
    # "HOST:PORT" ("[::1]:9464" for IPv6; port 0 = any free port): /metrics, /healthz, /readyz and
    # the live fleet page (sidecar/http.py). None = no HTTP server.
    http: str | None = None
    # host names (beside IP addresses and localhost) the fleet pages are served to, as the
    # browser's Host header names the sidecar: a guard against DNS rebinding (sidecar/http.py)
    http_allow_hosts: list[str] = field(default_factory=list)
    # a file holding the token the fleet's data pages (/, /api/fleet, /events) ask for: a bearer
    # token, a cookie, or ?token= once (sidecar/http.py). Unset, they are served only on a
    # loopback --http address: on any other every robot's episodes, task texts and p were open
    # to anyone who reached the port (a review). /metrics, /healthz, /readyz never ask.
    http_token_file: str | None = None
    # replicas on this machine, one process each, behind one router endpoint (sidecar/workers.py)
    workers: int = 1

    def __post_init__(self) -> None:
        self.validate()

    def max_message_bytes(self) -> int:
        """The largest Zenoh message this sidecar reads (``protocol.max_message_bytes`` of its
        max_payload; a Zenoh config file that sets ``transport/link/rx/max_message_size`` wins).
        Zenoh's own limit, 1 GiB, let one message cost the sidecar gigabytes. Derived, not set."""
        return max_message_bytes(self.max_payload)

    def max_objects(self, embed_dim: int) -> int:
        """The most msgpack objects a chunk or end message may hold: what the largest valid one
        holds (actions of max_horizon x max_dim as lists, the model's embedding as a list, a meta
        of max_meta_bytes, the fields) with room to spare. Derived, not set: raising a limit above
        raises it too. A message over it is refused ``too_large`` before it is decoded, since a
        1 MiB payload can hold a million objects (``protocol.count_objects``).

        The meta's share is 3 objects per byte of its JSON. A JSON value takes 3 bytes with its
        separator (``0, ``), so plain data stays far below it; an array in a meta is a map of 9 +
        ndim objects, and it covers arrays down to empty ones of 3 dimensions (12 objects,
        ``[], ``). A meta of many empty arrays of more dimensions can be refused ``too_large``
        within max_meta_bytes: a bound tighter for everyone is worth more than that."""
        return self.max_horizon * (self.max_dim + 1) + 3 * self.max_meta_bytes + embed_dim + 1024

    def validate(self) -> None:
        self._check_types()
        if not 0.0 < float(self.alpha) < 1.0:
            raise ConfigError(f"alpha must be in (0, 1), got {self.alpha}")
        for name in ("listen", "connect"):
            for endpoint in getattr(self, name) or ():
                try:
                    check_endpoint(endpoint)
                except EndpointError as exc:
                    raise ConfigError(f"{name}: {exc}") from None
        for s in self.shards:
            if not re.fullmatch(r"[0-9a-f]{2}", str(s)):
                raise ConfigError(f"shard {s!r} is not two lowercase hex digits")
        try:  # the protocol's rules, so a bad one is refused here rather than by Zenoh mid-start
            check_prefix(self.prefix)
            if self.sidecar_id is not None:
                check_key_chunk(self.sidecar_id, "sidecar_id")
        except ProtocolError as exc:
            raise ConfigError(exc.message) from None
        positive = ("idle_timeout", "max_payload", "max_batch", "max_episodes", "max_horizon", "max_dim",
                    "log_max_bytes", "log_max_seconds", "log_flush_seconds", "torch_threads", "max_episodes_per_robot",
                    "robot_rate", "max_new_tasks_per_minute", "task_cache_size", "max_task_chars", "max_meta_bytes",
                    "fair_share", "fair_share_bytes", "reply_wait", "lease")
        positive += ("workers",)
        bad = [n for n in positive if not getattr(self, n) > 0]
        if bad:
            raise ConfigError(f"{', '.join(bad)} must be positive")
        if self.log_keep_bytes != 0 and not self.log_keep_bytes >= self.log_max_bytes:  # else the file being
            # written alone would be over it, and every other file deleted at each rotation
            raise ConfigError(f"log_keep_bytes must be 0 (keep everything) or at least log_max_bytes "
                              f"({self.log_max_bytes}), got {self.log_keep_bytes}")
        if self.http is not None:
            parse_http_address(self.http)

    def _check_types(self) -> None:
        """Each setting has its field's type (TOML and dicts are not checked by the dataclass):
        ``router = "false"`` must be an error, not a truthy string."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            t = str(f.type)
            if v is None and "None" in t:
                continue
            if t.startswith("list"):
                ok = isinstance(v, list) and all(isinstance(x, str) for x in v)
                want = "a list of strings"
            elif t.startswith("bool"):
                ok, want = isinstance(v, bool), "true or false"
            elif t.startswith("int"):
                ok, want = isinstance(v, int) and not isinstance(v, bool), "an integer"
            elif t.startswith("float"):
                ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                want = "a finite number"
            else:
                ok, want = isinstance(v, str), "a string"
            if not ok:
                raise ConfigError(f"setting {f.name!r} must be {want}, got {v!r}")

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_toml(cls, path: str | Path, **overrides: Any) -> "ServeConfig":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {path}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML ({exc})") from None
        data = {k.replace("-", "_"): v for k, v in data.get("serve", data).items()}
        unknown = sorted(set(data) - set(cls.field_names()))
        if unknown:
            raise ConfigError(f"{path}: unknown settings {unknown}")
        data.update({k: v for k, v in overrides.items() if v is not None})
        return cls.from_dict(data)

    @classmethod
    def from_dict(cls, data: dict) -> "ServeConfig":
        try:
            return cls(**data)
        except TypeError as exc:
            raise ConfigError(str(exc)) from None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_HTTP_ADDRESS = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[^\s:\[\]/]+):([0-9]{1,5})")


def parse_http_address(value: str) -> tuple[str, int]:
    """(host, port) of an ``http`` setting "HOST:PORT" / "[IPv6]:PORT", or ConfigError."""
    m = _HTTP_ADDRESS.fullmatch(value)
    if m is None or int(m.group(2)) > 65535:
        raise ConfigError(f"http {value!r} is not HOST:PORT (e.g. 127.0.0.1:9464, [::1]:9464, 0.0.0.0:9464)")
    return m.group(1).strip("[]"), int(m.group(2))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The CLI flags of ``actprobe serve``: one per ServeConfig field."""
    parser.add_argument("--config", metavar="TOML", help="a TOML file of these settings (flags win)")
    parser.add_argument("--model", help=f"model artifact folder (default {DEFAULT_MODEL})")
    parser.add_argument("--alpha", type=float, help=f"false-alert level, one the model was calibrated for (its model.json lists them); picks tau from the artifact (default {ServeConfig.alpha})")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT", help=f"Zenoh endpoint to listen on (repeatable; default: the --zenoh-config file's, else {DEFAULT_ENDPOINT})")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh router/peer to join (repeatable)")
    parser.add_argument("--router", action=argparse.BooleanOptionalAction, default=None, help="run the session as a Zenoh router (for machines with no zenohd; --no-router overrides a --config TOML's true, not a --zenoh-config file's mode)")
    parser.add_argument("--zenoh-config", dest="zenoh_config", metavar="JSON5", help=ZENOH_CONFIG_HELP)
    parser.add_argument("--multicast-scouting", dest="multicast_scouting", action=argparse.BooleanOptionalAction, default=None, help="turn multicast scouting on (off by default; --no-multicast-scouting overrides a --config TOML's true)")
    parser.add_argument("--prefix", help=f"key-expression prefix (default {DEFAULT_PREFIX})")
    parser.add_argument("--shard", dest="shards", action="append", metavar="XX", help="serve only this shard (repeatable; default: the shards shared with the other live replicas)")
    parser.add_argument("--id", dest="sidecar_id", help="sidecar id in key expressions (default random)")
    parser.add_argument("--log-dir", dest="log_dir", help="write MCAP logs here (default: no logs)")
    parser.add_argument("--log-max-bytes", dest="log_max_bytes", type=int, help=f"rotate log files at this size in bytes, checked at each flush; the file's index comes on top (default {ServeConfig.log_max_bytes})")
    parser.add_argument("--log-max-seconds", dest="log_max_seconds", type=float, help=f"rotate log files after this many seconds (default {ServeConfig.log_max_seconds:g})")
    parser.add_argument("--log-keep-bytes", dest="log_keep_bytes", type=int, help=f"delete the log folder's oldest files when a file is opened, to keep its finished log files under this many bytes (the file being written comes on top: up to --log-max-bytes more; default {ServeConfig.log_keep_bytes}: keep everything)")
    parser.add_argument("--log-flush-seconds", dest="log_flush_seconds", type=float,
                        help="seconds of log records held before they are handed to the OS: what a SIGKILL can "
                             f"lose (default {ServeConfig.log_flush_seconds})")
    parser.add_argument("--idle-timeout", dest="idle_timeout", type=float, help=f"close an episode as aborted after this many idle seconds (default {ServeConfig.idle_timeout:g})")
    parser.add_argument("--max-payload", dest="max_payload", type=int, help=f"largest accepted chunk message in bytes (default {ServeConfig.max_payload})")
    parser.add_argument("--max-batch", dest="max_batch", type=int, help=f"most chunks per serving-loop turn (default {ServeConfig.max_batch})")
    parser.add_argument("--max-episodes", dest="max_episodes", type=int, help=f"most open episodes (default {ServeConfig.max_episodes})")
    parser.add_argument("--max-horizon", dest="max_horizon", type=int, help=f"largest accepted chunk length H (default {ServeConfig.max_horizon})")
    parser.add_argument("--max-dim", dest="max_dim", type=int, help=f"largest accepted action dimension D (default {ServeConfig.max_dim})")
    parser.add_argument("--torch-threads", dest="torch_threads", type=int, help=f"threads of numpy's BLAS (task embedding) and of torch where the model loads it (default {ServeConfig.torch_threads})")
    parser.add_argument("--no-compiled", dest="compiled", action="store_false", default=None,
                        help="score every round through the Python path, not the compiled one (default: compiled when built)")
    parser.add_argument("--max-episodes-per-robot", dest="max_episodes_per_robot", type=int, help=f"most open episodes of one robot (default {ServeConfig.max_episodes_per_robot})")
    parser.add_argument("--robot-rate", dest="robot_rate", type=float, help=f"most messages per second of one robot (default {ServeConfig.robot_rate:g})")
    parser.add_argument("--max-new-tasks-per-minute", dest="max_new_tasks_per_minute", type=int, help=f"new task texts one robot may bring per minute (default {ServeConfig.max_new_tasks_per_minute})")
    parser.add_argument("--task-cache-size", dest="task_cache_size", type=int, help=f"task embeddings kept, least recently used evicted (default {ServeConfig.task_cache_size})")
    parser.add_argument("--max-task-chars", dest="max_task_chars", type=int, help=f"longest task text (default {ServeConfig.max_task_chars})")
    parser.add_argument("--max-meta-bytes", dest="max_meta_bytes", type=int, help=f"largest 'meta' map, as JSON bytes (default {ServeConfig.max_meta_bytes})")
    parser.add_argument("--fair-share", dest="fair_share", type=int, help=f"most chunks of one robot per serving batch (default {ServeConfig.fair_share})")
    parser.add_argument("--fair-share-bytes", dest="fair_share_bytes", type=int,
                        help=f"most payload bytes of one robot per serving batch, its first message always taken (default {ServeConfig.fair_share_bytes})")
    parser.add_argument("--reply-wait", dest="reply_wait", type=float, metavar="SECONDS",
                        help="how long a reply may wait on a congested link before it is dropped and left to the "
                             f"client's resend (default {ServeConfig.reply_wait:g})")
    parser.add_argument("--lease", type=float, metavar="SECONDS",
                        help="how soon the other replicas, routers and clients see this sidecar gone when it freezes "
                             f"or its machine vanishes: the Zenoh transport lease it announces (default {ServeConfig.lease:g})")
    parser.add_argument("--workers", type=int, help="run N replicas on this machine, one process each, behind one "
                        f"router on the listen endpoint; they share the shards and take over each other's (default {ServeConfig.workers})")
    parser.add_argument("--http", metavar="HOST:PORT", help="serve /metrics (Prometheus), /healthz, /readyz and the "
                        "live fleet page at / on this address (default: off)")
    parser.add_argument("--http-allow-host", dest="http_allow_hosts", action="append", metavar="NAME",
                        help="serve the fleet page to a browser that reaches the sidecar by this host name too "
                             "(repeatable; IP addresses and localhost always are)")
    parser.add_argument("--http-token-file", dest="http_token_file", metavar="FILE",
                        help="a file holding the token the fleet page, /api/fleet and /events ask for (Authorization: "
                             "Bearer, or open /?token=...); without one they are served only on a loopback --http "
                             "address (default: none)")


def from_args(args: argparse.Namespace) -> ServeConfig:
    overrides = {name: getattr(args, name, None) for name in ServeConfig.field_names()}
    if args.config:
        return ServeConfig.from_toml(args.config, **overrides)
    return ServeConfig.from_dict({k: v for k, v in overrides.items() if v is not None})
