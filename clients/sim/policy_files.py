"""Where the sim chunk policy lives and what it was trained for, readable without torch.

A policy folder holds ``policy.json`` (its ``PolicyConfig``, tasks included) and
``policy.safetensors``. The commands check the tasks they are asked to run against the policy's
own before any process starts: a policy trained on some tasks had been given another one, and
that robot process died of a bare ``KeyError`` while the command still exited 0.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

POLICY_DISTRIBUTION = "actprobe-sim-policy"


def default_policy_dir() -> Path:
    """The shipped policy's folder (policy.json + policy.safetensors), from the actprobe-sim-policy
    distribution; FileNotFoundError naming the extra to install when it is not installed."""
    try:
        from actprobe_sim_policy import policy_dir
    except ImportError:
        raise FileNotFoundError(
            f"the simulator's default policy is not installed (distribution {POLICY_DISTRIBUTION}): "
            f"pip install 'actprobe[sim]' (from a checkout: pip install ./sim-policy), "
            f"or pass a policy folder (--policy)") from None
    return policy_dir()


def policy_config_path(folder: str | os.PathLike | None) -> Path:
    """``policy.json`` of ``folder`` (None: the shipped policy); FileNotFoundError if there is none."""
    folder = Path(folder) if folder is not None else default_policy_dir()
    path = folder / "policy.json"
    if not path.exists():
        raise FileNotFoundError(f"no sim policy at {folder} (train one with: actprobe sim train-policy)")
    return path


def policy_task_error(folder: str | os.PathLike | None, tasks: list[str]) -> str | None:
    """Why the policy in ``folder`` cannot run ``tasks`` (no such policy, or tasks it was not
    trained on), else None."""
    try:
        trained = json.loads(policy_config_path(folder).read_text()).get("tasks", [])
    except (FileNotFoundError, ValueError) as exc:
        return str(exc)
    missing = [t for t in tasks if t not in trained]
    if missing:
        return (f"the sim policy{' at ' + str(folder) if folder else ''} was trained on {', '.join(trained)}, not on "
                f"{', '.join(missing)} (choose --tasks among its tasks, or train one: actprobe sim train-policy)")
    return None
