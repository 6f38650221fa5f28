"""``actprobe secure init``: the fleet description is checked, the ACL says DESIGN §11 per robot,
secrets are written 0600, the configs load in Zenoh, and deploy/secure/ is what it writes."""

from __future__ import annotations

import contextlib
import io
import json
import stat
from pathlib import Path

import pytest
import zenoh

from actprobe.clients import protocol as proto
from actprobe.deploy.secure import Fleet, FleetError, access_control, init

EXAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "secure"


def fleet(**overrides) -> Fleet:
    settings = {"robots": ["arm-1", "arm-2"], "sidecars": ["sidecar-1"], "operators": ["ops"]}
    return Fleet(**{**settings, **overrides})


def rules_of(acl: dict, identity: str) -> list[dict]:
    (policy,) = [p for p in acl["policies"] if p["subjects"] == [identity]]
    return [r for r in acl["rules"] if r["id"] in policy["rules"]]


def allowed(acl: dict, identity: str, message: str, flow: str) -> set[str]:
    return {k for r in rules_of(acl, identity) if message in r["messages"] and flow in r["flows"] for k in r["key_exprs"]}


def json5(path: Path) -> dict:
    return json.loads("".join(line for line in path.read_text().splitlines(True) if not line.startswith("//")))


def test_a_robot_may_put_only_its_own_chunks_and_ends():
    acl = access_control(fleet())
    sh = proto.shard("arm-1")
    assert allowed(acl, "arm-1", "put", "ingress") == {f"actprobe/{sh}/arm-1/*/chunk", f"actprobe/{sh}/arm-1/*/end"}
    assert allowed(acl, "arm-1", "put", "egress") == {f"actprobe/{sh}/arm-1/*/score", f"actprobe/{sh}/arm-1/*/alert"}
    assert allowed(acl, "arm-1", "liveliness_token", "ingress") == {"actprobe/@robot/arm-1"}
    assert allowed(acl, "arm-1", "query", "ingress") == {proto.flush_key("actprobe", "arm-1")}


def test_only_sidecars_may_put_scores_and_declare_sidecar_tokens():
    acl = access_control(fleet())
    for identity in ("arm-1", "arm-2", "ops"):
        assert not any(k.endswith(("/score", "/alert")) for k in allowed(acl, identity, "put", "ingress"))
        assert not any("@sidecar" in k for k in allowed(acl, identity, "liveliness_token", "ingress"))
    assert allowed(acl, "sidecar-1", "put", "ingress") == {"actprobe/*/*/*/score", "actprobe/*/*/*/alert"}


def test_the_sidecars_all_shards_subscription_is_allowed_as_it_declares_it():
    subscriptions = allowed(access_control(fleet(prefix="plant7")), "sidecar-1", "declare_subscriber", "ingress")
    assert proto.chunk_and_end_key("plant7") in subscriptions


def test_the_fleet_status_is_for_operators_only():
    acl = access_control(fleet())
    status = proto.status_key("actprobe")
    assert status in allowed(acl, "ops", "query", "ingress")
    assert all(status not in allowed(acl, robot, "query", "ingress") for robot in ("arm-1", "arm-2"))


def test_an_identity_is_its_certificate_name_and_its_username_or_either_alone():
    assert {"id": "arm-1", "cert_common_names": ["arm-1"], "usernames": ["arm-1"]} in access_control(fleet())["subjects"]
    assert {"id": "arm-1", "cert_common_names": ["arm-1"]} in access_control(fleet(identity="certificate"))["subjects"]
    assert {"id": "arm-1", "usernames": ["arm-1"]} in access_control(fleet(identity="password"))["subjects"]


@pytest.mark.parametrize("change, reason", [
    ({"robots": ["arm-1", "ops"]}, "used twice"),
    ({"robots": ["bad/name"]}, "is not"),
    ({"robots": ["@robot"]}, "is not"),
    ({"sidecars": []}, "at least one"),
    ({"identity": "none"}, "identity"),
    ({"prefix": "a/*"}, "prefix"),
    ({"router": {"hosts": []}}, "hosts"),
    ({"router": {"hosts": "10.0.0.2"}}, "hosts"),
    ({"router": {"listen": 5}}, "listen"),
    ({"router": "10.0.0.2"}, "router"),
    ({"prefix": "a//b"}, "prefix"),
    ({"prefix": "site 1"}, "prefix"),
])
def test_a_fleet_that_cannot_be_secured_is_refused_with_the_reason(change, reason):
    with pytest.raises(FleetError, match=reason):
        fleet(**change)


def test_an_unknown_setting_in_the_fleet_file_is_named(tmp_path):
    (tmp_path / "fleet.toml").write_text('robots = ["r1"]\nsidecars = ["s1"]\nrobot = ["r2"]\n')
    with pytest.raises(FleetError, match=r"unknown settings \['robot'\]"):
        Fleet.from_toml(tmp_path / "fleet.toml")


def test_secrets_are_written_readable_by_their_owner_only(tmp_path):
    pytest.importorskip("cryptography")
    init(fleet(), tmp_path / "f")
    secrets = [tmp_path / "f" / p for p in ("ca/ca.key", "router/key.pem", "router/users.txt", "router/zenoh.json5",
                                            "robots/arm-1/key.pem", "robots/arm-1/zenoh.json5")]
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in secrets)
    users = (tmp_path / "f" / "router" / "users.txt").read_text().split()
    assert sorted(u.split(":")[0] for u in users) == ["arm-1", "arm-2", "ops", "sidecar-1"]


def test_secrets_rewritten_with_force_are_readable_by_their_owner_only(tmp_path):
    """The 0600 of a new file does not apply to one that exists: over a fleet folder whose
    secrets were 0644 (a copy, a checkout), --force had left the new keys and passwords 0644."""
    pytest.importorskip("cryptography")
    init(fleet(), tmp_path / "f")
    secrets = [tmp_path / "f" / p for p in ("ca/ca.key", "router/users.txt", "robots/arm-1/key.pem")]
    for p in secrets:
        p.chmod(0o644)
    init(fleet(), tmp_path / "f", force=True)
    assert [oct(stat.S_IMODE(p.stat().st_mode)) for p in secrets] == [oct(0o600)] * 3


def test_every_generated_config_loads_in_zenoh(tmp_path):
    pytest.importorskip("cryptography")
    written = init(fleet(), tmp_path / "f")
    modes = {name: json.loads(zenoh.Config.from_file(str(path)).get_json("mode")) for name, path in written.items()}
    assert modes == {"router": "router", "arm-1": "client", "arm-2": "client", "sidecar-1": "client", "ops": "client"}


def test_init_refuses_a_folder_that_holds_files(tmp_path):
    pytest.importorskip("cryptography")
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "ca.key").write_text("a fleet's CA")
    with pytest.raises(FleetError, match="not empty"):
        init(fleet(), tmp_path / "f")


def test_init_refuses_a_relative_install_root_before_writing_anything(tmp_path):
    """The configs name their certificates under the install root, and Zenoh reads a relative
    path from the process's folder: / for a systemd service."""
    with pytest.raises(FleetError, match="absolute path"):
        init(fleet(), tmp_path / "f", install_root="etc/actprobe/secure")
    assert not (tmp_path / "f").exists()


def test_the_command_writes_a_fleet_from_its_toml(tmp_path):
    pytest.importorskip("cryptography")
    from actprobe.cli import main

    (tmp_path / "fleet.toml").write_text('robots = ["r1"]\nsidecars = ["s1"]\n[router]\nhosts = ["127.0.0.1"]\n')
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["secure", "init", str(tmp_path / "fleet.toml"), "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "robots" / "r1" / "zenoh.json5").exists()
    assert main(["secure", "init", str(tmp_path / "fleet.toml"), "--out", str(tmp_path / "out")]) == 2


def test_the_shipped_example_is_what_the_generator_writes_for_its_fleet(tmp_path):
    pytest.importorskip("cryptography")
    root = json5(EXAMPLE / "router" / "zenoh.json5")["transport"]["link"]["tls"]["root_ca_certificate"].rsplit("/router/", 1)[0]
    written = init(Fleet.from_toml(EXAMPLE / "fleet.toml"), tmp_path / "f", install_root=root)
    shipped_files = {p.relative_to(EXAMPLE) for p in EXAMPLE.rglob("zenoh.json5")}
    assert {p.relative_to(tmp_path / "f") for p in written.values()} == shipped_files  # every member, no more
    for name, path in written.items():
        shipped = json5(EXAMPLE / path.relative_to(tmp_path / "f"))
        fresh = json5(path)
        for config in (shipped, fresh):  # the only random parts: passwords (and the keys beside)
            config.get("transport", {}).get("auth", {}).get("usrpwd", {}).pop("password", None)
        assert shipped == fresh, name
