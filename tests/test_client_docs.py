"""The thin client's module docstring is its API reference: the calls it documents exist with
the parameters it names (a renamed parameter left the docs pointing at one that did not)."""

from __future__ import annotations

import inspect
import re

import actprobe.clients.client as client_module
from actprobe.clients import ProbeClient


def documented_parameters(call: str) -> list[str]:
    """Parameter names in the docstring's ``call(a=..., b, *, c=...)`` entry."""
    doc = " ".join(client_module.__doc__.split())
    match = re.search(re.escape("``" + call) + r"\(([^)]*)\)", doc)  # the reference entry, not the example
    assert match, f"{call}(...) is not documented"
    names = []
    for part in match.group(1).split(","):
        name = part.strip().split("=")[0].split("|")[0].strip()
        if name and name != "*" and re.fullmatch(r"[a-z_]+", name):
            names.append(name)
    return names


def test_every_documented_probe_client_parameter_exists():
    real = inspect.signature(ProbeClient.__init__).parameters
    documented = documented_parameters("ProbeClient")
    assert documented, "no parameters found in the ProbeClient entry"
    assert [n for n in documented if n not in real] == []


def test_every_documented_episode_parameter_exists():
    real = inspect.signature(ProbeClient.episode).parameters
    documented = documented_parameters("client.episode")
    assert documented
    assert [n for n in documented if n not in real] == []


def test_the_byte_dump_in_the_protocol_page_is_what_the_client_packs():
    from pathlib import Path

    import numpy as np

    from actprobe.clients import protocol as proto
    from actprobe.clients.msgpack_numpy import packb

    page = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    count, dump = re.search(r"The exact bytes \((\d+)\).*?```\n(.*?)```", page, re.S).groups()
    documented = bytes.fromhex(" ".join(dump.split()))
    packed = packb(proto.chunk_message(0, np.array([[0.1, 0.2], [0.3, 0.4]], np.float32), 1, 1700000000000000000,
                                       task="open the drawer"))
    assert documented == packed and int(count) == len(packed)
