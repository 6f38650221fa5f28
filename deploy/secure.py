"""A fleet's security files from one description: ``actprobe secure init FLEET.toml --out DIR``
(DESIGN §11; the model and the steps are in docs/security.md and deploy/README.md).

From the robots, sidecars and operators of ``FLEET.toml`` it writes a certificate authority, one
certificate per identity (its common name is the identity), the user/password dictionary, and
the Zenoh configs: the router's (TLS listener, mutual TLS, user/password check, the access
control list) and one per robot, sidecar and operator (client mode, TLS to the router, its
certificate and credentials, no listener). Every message goes through the router, which enforces:

- a robot R may put only ``{prefix}/{shard(R)}/R/*/chunk|end``, declare the liveliness token
  ``{prefix}/@robot/R``, receive only ``{prefix}/{shard(R)}/R/*/score|alert``, and ask only its own
  flush barrier ``{prefix}/{shard(R)}/R/@flush``;
- only sidecars may put ``score``/``alert``, declare ``{prefix}/@sidecar/*`` and the status and
  flush queryables, and receive chunks and ends (their all-shards subscription
  ``{prefix}/*/*/*/$*n$*`` included);
- operators read (status, liveliness, scores and alerts) and write nothing.

FLEET.toml::

    prefix = "actprobe"                  # key-expression prefix (default actprobe)
    identity = "certificate+password"    # or "certificate" (TLS client certificate CN) or "password"
    days = 825                           # certificate lifetime (the CA's: 10 years)
    robots = ["arm-1", "arm-2"]
    sidecars = ["sidecar-1"]
    operators = ["ops"]

    [router]
    hosts = ["10.0.0.2", "router.plant.local"]   # names in the router's certificate; clients dial the first
    port = 7447
    listen = "0.0.0.0"                   # the address the router listens on

Imports ``cryptography`` only when writing certificates (``pip install 'actprobe[secure]'``).
"""

from __future__ import annotations

import dataclasses
import datetime
import ipaddress
import json
import os
import secrets
try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: tomli is tomllib's origin, same API (a dependency there)
    import tomli as tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..clients import protocol as proto
from ..clients.session import ACCEPTING, DEFAULT_REPLY_WAIT

IDENTITIES = ("certificate+password", "certificate", "password")
ROLES = ("robots", "sidecars", "operators")
CA_DAYS = 3650


class FleetError(ValueError):
    """A fleet description that cannot be secured, with the reason."""


@dataclass
class RouterSpec:
    hosts: list[str] = field(default_factory=lambda: ["127.0.0.1"])  # names in its certificate; the first is dialled
    port: int = 7447
    listen: str = "0.0.0.0"

    def endpoint(self, host: str) -> str:
        return f"tls/{'[' + host + ']' if ':' in host else host}:{self.port}"


@dataclass
class Fleet:
    robots: list[str] = field(default_factory=list)
    sidecars: list[str] = field(default_factory=list)
    operators: list[str] = field(default_factory=list)
    prefix: str = proto.DEFAULT_PREFIX
    identity: str = "certificate+password"
    days: int = 825
    router: RouterSpec = field(default_factory=RouterSpec)

    def __post_init__(self) -> None:
        if isinstance(self.router, dict):
            try:
                self.router = RouterSpec(**self.router)
            except TypeError as exc:
                raise FleetError(f"[router]: {exc}") from None
        if not isinstance(self.router, RouterSpec):
            raise FleetError(f"router must be a [router] table (hosts, port, listen), got {self.router!r}")
        self.validate()

    @property
    def certificates(self) -> bool:
        return "certificate" in self.identity

    @property
    def passwords(self) -> bool:
        return "password" in self.identity

    def validate(self) -> None:
        if self.identity not in IDENTITIES:
            raise FleetError(f"identity must be one of {', '.join(IDENTITIES)}, got {self.identity!r}")
        if not self.robots or not self.sidecars:
            raise FleetError("a fleet needs at least one robot and one sidecar")
        seen: dict[str, str] = {}
        for role in ROLES:
            names = getattr(self, role)
            if not isinstance(names, list):
                raise FleetError(f"{role} must be a list of names")
            for name in names:
                try:  # a key chunk, as the protocol's names are (a ':' would also break users.txt)
                    proto.check_key_chunk(name, f"{role[:-1]} name")
                except proto.ProtocolError as exc:
                    raise FleetError(exc.message) from None
                if name in seen or name == "router":
                    raise FleetError(f"the name {name!r} is used twice ({seen.get(name, 'router')} and {role}): "
                                     "an identity has exactly one role")
                seen[name] = role
        try:
            proto.check_prefix(self.prefix)  # the sidecars' and clients' own rule
        except proto.ProtocolError as exc:
            raise FleetError(exc.message) from None
        hosts = self.router.hosts
        if not isinstance(hosts, list) or not hosts or not all(isinstance(h, str) and h for h in hosts):
            raise FleetError(f"[router] hosts must list at least one host name or address, got {hosts!r}")
        if not isinstance(self.router.listen, str) or not self.router.listen:
            raise FleetError(f"[router] listen must be an address, got {self.router.listen!r}")
        if not (isinstance(self.router.port, int) and 0 < self.router.port < 65536):
            raise FleetError(f"[router] port must be 1..65535, got {self.router.port!r}")
        if not (isinstance(self.days, int) and self.days > 0):
            raise FleetError(f"days must be a positive integer, got {self.days!r}")

    @classmethod
    def from_toml(cls, path: str | Path) -> "Fleet":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise FleetError(f"fleet file not found: {path}") from None
        except tomllib.TOMLDecodeError as exc:
            raise FleetError(f"{path}: not valid TOML ({exc})") from None
        unknown = sorted(set(data) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise FleetError(f"{path}: unknown settings {unknown}")
        return cls(**data)


# ---- access control (DESIGN §11) --------------------------------------------------------------------

def _rule(rule_id: str, messages: list[str], flow: str, keys: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys}


def _role_rules(fleet: Fleet, role: str, name: str) -> list[dict]:
    """The allow rules of one identity (everything else is denied). Ingress = what it sends to
    the router, egress = what the router forwards to it. A message's key expression must be
    *included* in a rule's, declarations too: the sidecar's all-shards subscription
    ``{prefix}/*/*/*/$*n$*`` is not included in ``{prefix}/*/*/*/chunk``, so it is allowed as
    written, or the sidecar receives nothing. Clients need none of the declarations the router
    forwards (measured with eclipse-zenoh 1.10.2), so none is allowed to anyone."""
    p = fleet.prefix
    chunk_end = [f"{p}/*/*/*/chunk", f"{p}/*/*/*/end"]
    score_alert = [f"{p}/*/*/*/score", f"{p}/*/*/*/alert"]
    sidecar_subscriptions = [proto.chunk_and_end_key(p), *chunk_end]  # all-shards FIFO, or per-shard keys
    flush_any = proto.flush_queryable_keys(p)
    status_any = [proto.status_key(p)]
    sidecars, robots = [f"{p}/@sidecar/*"], [f"{p}/@robot/*"]
    replicas = [f"{p}/@sidecar/**"]  # a sidecar's token and the replicas' (e.g. .../ID/pinned: DESIGN §10)
    tag = f"{role[:-1]} {name}:"
    if role == "robots":
        sh = proto.shard(name)
        own = f"{p}/{sh}/{name}/*"
        flush = [proto.flush_key(p, name)]
        return [
            _rule(f"{tag} put its chunks and ends", ["put"], "ingress", [f"{own}/chunk", f"{own}/end"]),
            _rule(f"{tag} subscribe to its scores and alerts", ["declare_subscriber"], "ingress",
                  [f"{own}/score", f"{own}/alert"]),
            _rule(f"{tag} receive its scores and alerts", ["put"], "egress", [f"{own}/score", f"{own}/alert"]),
            _rule(f"{tag} its liveliness token", ["liveliness_token"], "ingress", [proto.robot_token_key(p, name)]),
            _rule(f"{tag} watch the sidecars' tokens", ["declare_liveliness_subscriber", "liveliness_query"], "ingress",
                  sidecars),
            _rule(f"{tag} see the sidecars' tokens", ["liveliness_token"], "egress", sidecars),
            _rule(f"{tag} ask its flush barrier", ["query"], "ingress", flush),
            _rule(f"{tag} its flush answers", ["reply"], "egress", flush),
        ]
    if role == "sidecars":
        return [
            _rule(f"{tag} subscribe to every chunk and end", ["declare_subscriber"], "ingress", sidecar_subscriptions),
            _rule(f"{tag} receive chunks and ends", ["put"], "egress", chunk_end),
            _rule(f"{tag} put scores and alerts", ["put"], "ingress", score_alert),
            _rule(f"{tag} its liveliness tokens", ["liveliness_token"], "ingress", replicas),
            _rule(f"{tag} watch robots and replicas", ["declare_liveliness_subscriber", "liveliness_query"], "ingress",
                  robots + replicas),
            _rule(f"{tag} see robots' and replicas' tokens", ["liveliness_token"], "egress", robots + replicas),
            _rule(f"{tag} declare the status and flush queryables", ["declare_queryable"], "ingress",
                  status_any + flush_any),
            _rule(f"{tag} receive status and flush queries", ["query"], "egress", status_any + flush_any),
            _rule(f"{tag} answer status and flush queries", ["reply"], "ingress", status_any + flush_any),
            # a supervisor of replicas (serve --workers) sees its workers ready by their status
            _rule(f"{tag} query the replicas' status", ["query"], "ingress", status_any),
            _rule(f"{tag} receive the replicas' status", ["reply"], "egress", status_any),
        ]
    if role == "operators":
        return [
            _rule(f"{tag} query the fleet status", ["query"], "ingress", status_any),
            _rule(f"{tag} receive the status", ["reply"], "egress", status_any),
            _rule(f"{tag} watch robots and sidecars", ["declare_liveliness_subscriber", "liveliness_query"], "ingress",
                  robots + sidecars),
            _rule(f"{tag} see robots' and sidecars' tokens", ["liveliness_token"], "egress", robots + sidecars),
            _rule(f"{tag} subscribe to scores and alerts", ["declare_subscriber"], "ingress", score_alert),
            _rule(f"{tag} receive scores and alerts", ["put"], "egress", score_alert),
        ]
    raise ValueError(f"unknown role {role!r}")


def access_control(fleet: Fleet) -> dict:
    """The router's ``access_control`` section: default deny, one subject and one policy per
    identity (certificate common name and/or username: both must match when both are used)."""
    rules, subjects, policies = [], [], []
    for role in ROLES:
        for name in getattr(fleet, role):
            own = _role_rules(fleet, role, name)
            rules += own
            subject: dict[str, Any] = {"id": name}
            if fleet.certificates:
                subject["cert_common_names"] = [name]
            if fleet.passwords:
                subject["usernames"] = [name]
            subjects.append(subject)
            policies.append({"id": f"{role[:-1]} {name}", "subjects": [name], "rules": [r["id"] for r in own]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# ---- Zenoh configs ----------------------------------------------------------------------------------

def router_config(fleet: Fleet, folder: str) -> dict:
    """The router's config; ``folder`` is where its files live on the router machine."""
    tls: dict[str, Any] = {
        "root_ca_certificate": f"{folder}/ca.pem",
        "listen_certificate": f"{folder}/cert.pem",
        "listen_private_key": f"{folder}/key.pem",
        "enable_mtls": fleet.certificates,
        "close_link_on_expiration": True,
    }
    # the sidecar's reply wait (clients/session.set_drop_wait): replies forwarded to a reader that
    # stopped are dropped after it instead of blocking the router's link from the sidecar
    drop = {"wait_before_drop": round(DEFAULT_REPLY_WAIT * 1e6)}
    transport: dict[str, Any] = {"link": {"protocols": ["tls"], "tls": tls,
                                          "tx": {"queue": {"congestion_control": {"drop": drop}}}}}
    # written out, not left to ActProbe's session defaults, so that a zenohd given this file
    # (deploy/compose.yaml) has them too: on Zenoh's own, 100 idle connections from anyone who
    # could reach the port refused every new session (clients/session.ACCEPTING)
    transport["unicast"] = {path.rsplit("/", 1)[1]: value for path, value in ACCEPTING.items()}
    if fleet.passwords:
        transport["auth"] = {"usrpwd": {"dictionary_file": f"{folder}/users.txt"}}
    return {
        "mode": "router",
        "listen": {"endpoints": [fleet.router.endpoint(fleet.router.listen)]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
        "transport": transport,
        "adminspace": {"enabled": False},
        "access_control": access_control(fleet),
    }


def member_config(fleet: Fleet, name: str, folder: str, password: str | None) -> dict:
    """A robot's, sidecar's or operator's config: a Zenoh client of the router (everything it
    sends and receives passes the router's access control), TLS only, no listener (a listener
    would let others reach it without the router)."""
    tls: dict[str, Any] = {"root_ca_certificate": f"{folder}/ca.pem", "verify_name_on_connect": True}
    if fleet.certificates:
        tls.update(enable_mtls=True, connect_certificate=f"{folder}/cert.pem", connect_private_key=f"{folder}/key.pem")
    transport: dict[str, Any] = {"link": {"protocols": ["tls"], "tls": tls}}
    if fleet.passwords:
        transport["auth"] = {"usrpwd": {"user": name, "password": password}}
    return {
        "mode": "client",
        "connect": {"endpoints": [fleet.router.endpoint(fleet.router.hosts[0])]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": transport,
    }


def _json5(header: str, config: dict) -> str:
    comments = "".join(f"// {line}\n" if line else "//\n" for line in header.splitlines())
    return comments + json.dumps(config, indent=2) + "\n"


# ---- certificates (cryptography) --------------------------------------------------------------------

class _Authority:
    """A fleet CA: EC P-256 keys, SHA-256 signatures."""

    def __init__(self, days: int) -> None:
        try:
            from cryptography import x509
            from cryptography.hazmat.primitives import hashes, serialization
            from cryptography.hazmat.primitives.asymmetric import ec
            from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
        except ModuleNotFoundError:
            raise FleetError("writing certificates needs the cryptography package: pip install 'actprobe[secure]'") from None
        self.x509, self.hashes, self.serialization, self.ec = x509, hashes, serialization, ec
        self.eku, self.name_oid = ExtendedKeyUsageOID, NameOID
        self.days = days
        self.key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "actprobe fleet CA")])
        now = datetime.datetime.now(datetime.timezone.utc)
        self.cert = (
            x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(self.key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=CA_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(self.key.public_key()), critical=False)
            .sign(self.key, hashes.SHA256())
        )

    def issue(self, common_name: str, server_hosts: list[str] = ()) -> tuple[bytes, bytes]:
        """(certificate PEM, private key PEM) for ``common_name``; a server certificate names its hosts."""
        x509 = self.x509
        key = self.ec.generate_private_key(self.ec.SECP256R1())
        now = datetime.datetime.now(datetime.timezone.utc)
        usages = [self.eku.CLIENT_AUTH] + ([self.eku.SERVER_AUTH] if server_hosts else [])
        builder = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(self.name_oid.COMMON_NAME, common_name)]))
            .issuer_name(self.cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=self.days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(self.key.public_key()), critical=False)
        )
        if server_hosts:
            names = []
            for host in server_hosts:
                try:
                    names.append(x509.IPAddress(ipaddress.ip_address(host)))
                except ValueError:
                    names.append(x509.DNSName(host))
            builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
        cert = builder.sign(self.key, self.hashes.SHA256())
        return self.pem(cert), self.key_pem(key)

    def pem(self, cert) -> bytes:
        return cert.public_bytes(self.serialization.Encoding.PEM)

    def key_pem(self, key) -> bytes:
        s = self.serialization
        return key.private_bytes(s.Encoding.PEM, s.PrivateFormat.PKCS8, s.NoEncryption())


# ---- writing a fleet's folder -----------------------------------------------------------------------

def _write(path: Path, data: str | bytes, secret: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if secret:  # created 0600, never readable by others even for a moment
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        # the mode above applies only to a new file: over one that exists (--force) the new key or
        # password kept the old file's mode (0644 in a review), readable by every local user
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
    else:
        path.write_bytes(data.encode() if isinstance(data, str) else data)


def init(fleet: Fleet, out: str | Path, install_root: str | None = None, force: bool = False) -> dict[str, Path]:
    """Write the fleet's files into ``out``; returns {identity: its Zenoh config path}.

    Layout (each member folder is self-contained: copy it to ``install_root/<role>/<name>/`` on
    that machine; ``install_root`` defaults to ``out`` itself, for trying it on one machine)::

        ca/ca.pem ca/ca.key                       the CA (keep ca.key offline)
        router/{ca.pem,cert.pem,key.pem,users.txt,zenoh.json5}
        {robots,sidecars,operators}/<name>/{ca.pem,cert.pem,key.pem,zenoh.json5}
    """
    out = Path(out)
    if install_root and not install_root.startswith("/"):  # "" (as None): the output folder itself  # Zenoh reads the paths from the process's folder
        raise FleetError(f"--install-root {install_root!r} must be an absolute path: the configs name certificates "
                         "under it, and a service's working folder is / (systemd)")
    if out.exists() and any(out.iterdir()) and not force:
        raise FleetError(f"{out} is not empty (it may hold a fleet's CA): choose another folder or pass --force")
    root = (install_root or str(out.resolve())).rstrip("/")
    ca = _Authority(fleet.days)  # whatever the identity: the router's TLS certificate is signed by it
    ca_pem = ca.pem(ca.cert)
    _write(out / "ca" / "ca.pem", ca_pem)
    _write(out / "ca" / "ca.key", ca.key_pem(ca.key), secret=True)
    written: dict[str, Path] = {}
    passwords = {name: secrets.token_urlsafe(24) for role in ROLES for name in getattr(fleet, role)}

    router_dir = out / "router"
    cert, key = ca.issue("router", fleet.router.hosts)
    _write(router_dir / "ca.pem", ca_pem)
    _write(router_dir / "cert.pem", cert)
    _write(router_dir / "key.pem", key, secret=True)
    if fleet.passwords:
        _write(router_dir / "users.txt", "".join(f"{n}:{pw}\n" for n, pw in passwords.items()), secret=True)
    header = (f"ActProbe fleet router (generated by `actprobe secure init`). Run it as a Zenoh router:\n"
              f"  zenohd -c {root}/router/zenoh.json5\n"
              f"or, on a machine without zenohd, inside a sidecar process:\n"
              f"  actprobe serve --router --zenoh-config {root}/router/zenoh.json5\n"
              f"Every robot, sidecar and operator is a client of this router; access_control below\n"
              f"is the fleet's authorization (docs/security.md).")
    _write(router_dir / "zenoh.json5", _json5(header, router_config(fleet, f"{root}/router")), secret=True)
    written["router"] = router_dir / "zenoh.json5"

    usage = {
        "robots": "ProbeClient(zenoh_config_file=\"{cfg}\")",
        "sidecars": "actprobe serve --zenoh-config {cfg} --model MODEL",
        "operators": "actprobe status --zenoh-config {cfg}   (or watch)",
    }
    for role in ROLES:
        for name in getattr(fleet, role):
            folder = out / role / name
            installed = f"{root}/{role}/{name}"
            _write(folder / "ca.pem", ca_pem)
            if fleet.certificates:
                cert, key = ca.issue(name)
                _write(folder / "cert.pem", cert)
                _write(folder / "key.pem", key, secret=True)
            header = (f"ActProbe {role[:-1]} {name!r} (generated by `actprobe secure init`): a client of the fleet "
                      f"router.\n  {usage[role].format(cfg=installed + '/zenoh.json5')}\n"
                      f"Secret (it holds this identity's password): keep it 0600.")
            config = member_config(fleet, name, installed, passwords[name] if fleet.passwords else None)
            _write(folder / "zenoh.json5", _json5(header, config), secret=True)
            written[name] = folder / "zenoh.json5"
    _write(out / "README.txt", _readme(fleet, root))
    return written


def _readme(fleet: Fleet, root: str) -> str:
    lines = [
        "ActProbe fleet security files (actprobe secure init). See docs/security.md.",
        "",
        f"prefix {fleet.prefix!r}, identity {fleet.identity}, router {fleet.router.endpoint(fleet.router.hosts[0])}",
        "",
        "Copy each folder to its machine, at the path its zenoh.json5 names:",
        f"  router/ -> the router, {root}/router/",
    ]
    for role in ROLES:
        for name in getattr(fleet, role):
            shard = f" (shard {proto.shard(name)})" if role == "robots" else ""
            lines.append(f"  {role}/{name}/ -> {role[:-1]} {name}{shard}, {root}/{role}/{name}/")
    lines += ["", "ca/ca.key signs new certificates: keep it offline, on no machine of the fleet.",
              "Every key.pem, users.txt and zenoh.json5 is secret (mode 0600)."]
    return "\n".join(lines) + "\n"
