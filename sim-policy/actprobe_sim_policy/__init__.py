"""The weights of ActProbe's simulated-deployment chunk policy (policy.json + policy.safetensors).

Data only: ``actprobe.clients.sim.flow_policy`` loads it. A package of its own so that the
actprobe wheel does not carry the simulator's weights (the ``sim`` extra installs this one).
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["policy_dir"]


def policy_dir() -> Path:
    """The folder holding the shipped policy's ``policy.json`` and ``policy.safetensors``."""
    return Path(__file__).resolve().parent
