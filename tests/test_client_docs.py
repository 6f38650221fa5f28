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
