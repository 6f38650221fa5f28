"""Opening a Zenoh session the way ActProbe parts expect: the one place every command and the
client build their Zenoh config (DESIGN §6, §11).

A Zenoh config file is honoured as written; an argument overrides only what it names (``None``
means "not named"); what neither the file nor an argument says gets ActProbe's default:

- ``mode``: the caller's ``default_mode`` (the sidecar and the thin client: ``peer``; ``status``
  and ``watch``: ``client``). A peer does not fail when nothing answers yet (a robot may start
  before its sidecar) and keeps retrying in the background.
- ``listen``: the caller's ``default_listen`` (the sidecar: ``tcp/127.0.0.1:7447``; everyone else:
  none, so a policy process opens no port).
- ``connect``: the caller's ``default_connect`` (clients: the sidecar's default endpoint).
- multicast scouting: off (explicit endpoints only).
- ``connect/retry``: the first retry of a lost or refused connect endpoint after 0.1 s, then
  1.5 times longer each time, up to 0.5 s (``CONNECT_RETRY``). Zenoh's own (1 s, doubling up to
  4 s) left a replica that came back after a few seconds unreached by peer-mode robots for up to
  4 s, its moved episodes unanswered (a review: 3.5-3.9 s), and traffic through a restarted
  router resumed 0.8-1 s after it was back, where DESIGN §10 asks for 2 s and "well under a
  second". A connect to a loopback or LAN port nobody listens on fails at once, so trying twice
  a second costs little.
- ``transport/unicast/accept_timeout`` 2 s and ``accept_pending`` 1,024 (``ACCEPTING``), unless
  the file sets other values than Zenoh's defaults (a file that names 10,000 ms, Zenoh's own, is
  not told from one that names nothing, as for ``max_message_size``; a link whose TLS handshake
  takes seconds, a satellite or cellular one, needs a file that sets a longer one): how long a
  listener waits for a new connection's handshake, and how many such connections it holds. On Zenoh's own (10 s, 100), 100 idle TCP connections from anyone
  who could reach the port, reopened as they were dropped, refused every new session: robots,
  replicas and operators (a review: TLS router, 100 sockets; plain TCP, refused from the first
  second). A handshake takes milliseconds on a LAN. This raises the cost of that attack (1,024
  sockets reopened every 2 s), it does not end it: a per-source connection limit in the host's
  firewall does (docs/security.md).

So ``--zenoh-config router.json5`` listens where the file says (its TLS listener stays TLS), and
``--listen tcp/127.0.0.1:9000`` on top replaces only the listen endpoints. TLS, user/password
authentication and access control live in the file (``actprobe secure init`` writes them).

Commands owned elsewhere take the same flag through ``add_zenoh_config_argument`` (or
``add_client_session_arguments``) and build their session with ``client_config_from_args``.

With no file given, ``ACTPROBE_ZENOH_CONFIG`` (a file path), when set, is the file: how a command
hands one config to every session of its subprocesses (``actprobe bench ... --zenoh-config``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
from typing import Sequence

import zenoh

from .protocol import DEFAULT_ENDPOINT, max_message_bytes

MODES = ("client", "peer", "router")
CONFIG_ENV = "ACTPROBE_ZENOH_CONFIG"  # the config file of every session that is given none
ZENOH_CONFIG_HELP = ("a Zenoh config file (JSON5), used as written (TLS, authentication, endpoints, mode); "
                     "the other flags override only what they name (a sidecar also sets its lease and reply "
                     "wait, and its message-size limit unless the file has one)")


class EndpointError(ValueError):
    """An endpoint that is not ``PROTOCOL/ADDRESS`` (``tcp/127.0.0.1:7447``), with the reason."""


class ZenohConfigError(ValueError):
    """A Zenoh config file that cannot be read (missing, not JSON5, a key Zenoh refuses), named."""


_ENDPOINT = re.compile(r"[A-Za-z][A-Za-z0-9-]*/\S.*")
_RUST_LOCATION = re.compile(r"\s+at /\S+\.rs:\d+\.?")


def zenoh_reason(exc: BaseException) -> str:
    """Zenoh's error message without the Rust source locations it appends (one per layer:
    ``... (os error 98) at /root/.cargo/.../tcp.rs:61.] at /root/.cargo/.../unicast.rs:338.``)."""
    return _RUST_LOCATION.sub("", str(exc)).strip()


def check_endpoint(endpoint: object) -> str:
    """``endpoint`` if it has Zenoh's form ``PROTOCOL/ADDRESS``; else EndpointError saying so
    (Zenoh's own error is a Rust parser message and source path, and ``actprobe status`` had
    read it as "is one running there?")."""
    if not isinstance(endpoint, str) or not _ENDPOINT.fullmatch(endpoint):
        hint = f", e.g. tcp/{endpoint}" if isinstance(endpoint, str) and "/" not in endpoint and endpoint else ""
        raise EndpointError(f"endpoint {endpoint!r} is not PROTOCOL/ADDRESS{hint}")
    return endpoint


def _get(config: "zenoh.Config", path: str):
    return json.loads(config.get_json(path))


def _at_zenoh_default(config: "zenoh.Config", path: str) -> bool:
    """Whether ``path`` still holds Zenoh's built-in value: the file left it (or named that value,
    which cannot be told apart)."""
    return _get(config, path) == _get(zenoh.Config(), path)


def mode_of(config: "zenoh.Config") -> str | None:
    """The config's mode (client, peer, router; None when it names none)."""
    return _get(config, "mode")


PLAIN_PROTOCOLS = ("tcp", "udp")  # links that neither encrypt nor authenticate


def security_settings(config: "zenoh.Config") -> list[str]:
    """What in a Zenoh config encrypts, authenticates or restricts its links, in words: endpoints
    of another protocol than plain TCP/UDP (tls, quic, unixsock-stream), TLS or key settings,
    user/password authentication, access control. [] for a file of plain links only."""
    found = []
    protocols = {e.split("/", 1)[0] for kind in ("listen", "connect") for e in _all_endpoints(config, kind)}
    found += [f"{p} endpoints" for p in sorted(protocols - set(PLAIN_PROTOCOLS))]
    for path, what in (("transport/link/tls", "TLS settings"), ("transport/auth/usrpwd", "user/password authentication"),
                       ("transport/auth/pubkey", "public-key authentication"), ("access_control/enabled", "access control")):
        if not _at_zenoh_default(config, path):
            found.append(what)
    return found


ACCEPTING = {"transport/unicast/accept_timeout": 2000, "transport/unicast/accept_pending": 1024}
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}
DROP_WAIT = "transport/link/tx/queue/congestion_control/drop/wait_before_drop"  # microseconds
DEFAULT_REPLY_WAIT = 0.1  # seconds: the sidecar's (ServeConfig.reply_wait) and its routers' drop wait


def set_drop_wait(config: "zenoh.Config", seconds: float) -> "zenoh.Config":
    """Let a message put with DROP congestion control wait up to ``seconds`` for room on a
    congested link before Zenoh drops it (its ``wait_before_drop``). The sidecar's replies need
    more than Zenoh's 1 ms: at saturation on 2 shared cores a reader merely busy for a moment had
    971 of its replies dropped in one run; 0.1 s dropped none. A reader that stops for good costs
    about that wait once, not per message (measured with a real SIGSTOP: docs/architecture.md,
    "Isolation"), where BLOCK cost Zenoh's 5 s wait_before_close."""
    config.insert_json5(DROP_WAIT, str(max(1, round(seconds * 1e6))))
    return config


def set_lease(config: "zenoh.Config", seconds: float) -> "zenoh.Config":
    """Announce a transport lease of ``seconds`` (a keep-alive each quarter of it): how long the
    other end waits for a word from this session before it takes it for gone. A process that
    freezes (SIGSTOP, a hung host) or a machine that vanishes keeps its TCP links open, so only
    the lease ends them; Zenoh's default is 10 s. Measured with a real SIGSTOP of a replica: the
    other replica took its shards after 10.0 s by default, 2.0 s with a 2 s lease."""
    ms = max(1, round(seconds * 1000))
    config.insert_json5("transport/link/tx/lease", str(ms))
    config.insert_json5("transport/link/tx/keep_alive", "4")
    return config


MAX_MESSAGE_SIZE = "transport/link/rx/max_message_size"  # bytes
SHARED_MEMORY = "transport/shared_memory/enabled"


def set_max_message_size(config: "zenoh.Config", nbytes: int) -> "zenoh.Config":
    """Read no Zenoh message over ``nbytes`` from any link (``max_message_size``), unless the
    Zenoh config file chose a size itself. Zenoh drops a bigger message while reassembling it,
    unanswered, and the link goes on (its other messages, and a router's other peers', still
    pass). Zenoh's own limit is 1 GiB: one peer putting 381 MB messages on a chunk key took a
    sidecar from 159 MB to 1.64 GB resident, where no message a sidecar serves is over a few MiB
    (``protocol.max_message_bytes``; docs/architecture.md, "Isolation").

    Zenoh's shared memory is turned off, whatever the file says: a process on the same machine
    put a big payload through its shared-memory segment, where the wire carries only a small
    descriptor and the size limit never applies (a 15 MiB chunk was read, and the sender chooses
    its own pool size). A file's ``enabled: true`` is Zenoh's default and cannot be told from
    silence, so this is a setting of ActProbe's own, as the lease is. What it costs: a chunk over
    Zenoh's 3 KiB threshold (H x D past about 750 float32 values) or a replay batch between two
    processes on one machine is copied through the socket (tens of KiB at most)."""
    if _at_zenoh_default(config, MAX_MESSAGE_SIZE):
        config.insert_json5(MAX_MESSAGE_SIZE, str(int(nbytes)))
    config.insert_json5(SHARED_MEMORY, "false")
    return config


def read_config_file(path: str) -> "zenoh.Config":
    """The Zenoh config file as written; ZenohConfigError naming it when it cannot be read (Zenoh's
    own error named no file: "No such file or directory (os error 2) at /root/.cargo/...")."""
    if not os.path.isfile(path):
        raise ZenohConfigError(f"zenoh config {path}: no such file")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"zenoh config {path}: {zenoh_reason(exc)}") from None


def zenoh_config(
    mode: str | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    multicast_scouting: bool | None = None,
    config_file: str | None = None,
    *,
    default_mode: str = "client",
    default_listen: Sequence[str] = (),
    default_connect: Sequence[str] = (),
) -> "zenoh.Config":
    """A zenoh.Config: the file (if any) as written, the named settings on top, ActProbe's
    defaults for what neither says. ``listen=()`` names "no listen endpoints"; ``None`` names
    nothing."""
    for m in (mode, default_mode):
        if m is not None and m not in MODES:
            raise ValueError(f"zenoh mode must be client, peer or router, got {m!r}")
    config_file = config_file or os.environ.get(CONFIG_ENV) or None
    config = read_config_file(config_file) if config_file else zenoh.Config()
    if mode is not None or _get(config, "mode") is None:
        config.insert_json5("mode", json.dumps(mode or default_mode))
    if multicast_scouting is not None or _get(config, "scouting/multicast/enabled") is None:
        config.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    if listen is not None or _at_zenoh_default(config, "listen/endpoints"):  # Zenoh's default is per mode, not empty
        listen_to = [check_endpoint(e) for e in (default_listen if listen is None else listen)]
        config.insert_json5("listen/endpoints", json.dumps(listen_to))
    if _get(config, "connect/retry") is None:
        config.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    for path, value in ACCEPTING.items():
        if _at_zenoh_default(config, path):
            config.insert_json5(path, json.dumps(value))
    if connect is not None or not _get(config, "connect/endpoints"):
        endpoints = [check_endpoint(e) for e in (default_connect if connect is None else connect)]
        if endpoints or connect is not None:
            config.insert_json5("connect/endpoints", json.dumps(endpoints))
    return config


def endpoints(config: "zenoh.Config", kind: str) -> list[str]:
    """The ``listen`` or ``connect`` endpoints this config will use (a per-mode map resolved)."""
    value = _get(config, f"{kind}/endpoints")
    if isinstance(value, dict):
        value = value.get(_get(config, "mode") or "peer", [])
    return list(value or [])


def _all_endpoints(config: "zenoh.Config", kind: str) -> list[str]:
    """Every ``listen`` or ``connect`` endpoint the config names, for any mode (a per-mode map's
    lists all: the file may be opened in another mode than its own)."""
    value = _get(config, f"{kind}/endpoints")
    lists = value.values() if isinstance(value, dict) else [value or []]
    return [e for endpoints_of_a_mode in lists for e in endpoints_of_a_mode]


def open_session(**kwargs) -> "zenoh.Session":
    return zenoh.open(zenoh_config(**kwargs))


# ---- command-line flags, for every command that opens a session ------------------------------------

def add_zenoh_config_argument(parser: argparse.ArgumentParser) -> None:
    """``--zenoh-config FILE`` (dest ``zenoh_config``)."""
    parser.add_argument("--zenoh-config", dest="zenoh_config", metavar="JSON5", default=None, help=ZENOH_CONFIG_HELP)


def add_client_session_arguments(parser: argparse.ArgumentParser, *, what: str = "sidecar or router") -> None:
    """``--connect ENDPOINT`` (repeatable) and ``--zenoh-config FILE``: what a command that only
    talks to sidecars needs (status, watch, a benchmark's or a tap's client side)."""
    parser.add_argument("--connect", action="append", metavar="ENDPOINT", default=None,
                        help=f"{what} endpoint (repeatable; default: the Zenoh config file's, else {DEFAULT_ENDPOINT})")
    add_zenoh_config_argument(parser)


def client_config_from_args(args: argparse.Namespace, *, default_mode: str = "client",
                            default_connect: Sequence[str] = (DEFAULT_ENDPOINT,)) -> "zenoh.Config":
    """The session config of a command built with ``add_client_session_arguments``: the file as
    written, ``--connect`` over its endpoints, no listener unless the file has one. It reads no
    message over ``protocol.max_message_bytes()`` (a status document is a few hundred kB at
    most), so a peer answering the operator's status query with gigabytes costs the operator's
    process nothing; a Zenoh file that sets the size wins."""
    connect = getattr(args, "connect", None)
    if isinstance(connect, str):
        connect = [connect]
    config = zenoh_config(connect=connect or None, config_file=getattr(args, "zenoh_config", None),
                          default_mode=default_mode, default_connect=default_connect)
    return set_max_message_size(config, max_message_bytes())
