"""The argparse pieces the ``actprobe sim`` commands share, in one place.

Every sim command module (``cli``, ``collect``, ``early_stop_eval``) imports its
shared flags from here and nothing from the others, so the commands do not import each other.
This module imports no torch and no robosuite: ``actprobe --help`` builds every parser from it in
a thin-client install.

- ``tasks_arg`` / ``add_tasks_argument``: ``--tasks lift,stack`` or ``all``, checked against the
  task registry;
- ``add_policy_arguments``: ``--policy`` and ``--stride``;
- ``add_perturbation_arguments`` / ``perturbation_settings``: the four perturbation flags of
  ``rollout.Perturbations`` (all off by default) and the settings dict built from them;
- ``add_fleet_arguments``: what ``sim run`` and ``sim early-stop-eval`` share (the sidecar to
  use or start, the client's prefix and timeout, the episode cap, ``--json``), and
  ``fleet_argument_error``: what of them cannot apply together.
"""

from __future__ import annotations

import argparse

from ..protocol import DEFAULT_PREFIX
from .tasks import TASK_NAMES, get_task

TASKS_HELP = f"comma-separated tasks or 'all' ({', '.join(TASK_NAMES)})"

# The flags of rollout.Perturbations (push_steps has none): name -> help. Every sim command that
# runs episodes takes them, and an episode records the settings with these keys.
PERTURBATION_FLAGS: dict[str, str | None] = {
    "obs_noise": None,
    "action_noise": None,
    "push": "push force on the hand in N (0 = off)",
    "obj_shift": "extra object x/y shift half-range in m",
}


def tasks_arg(value: str) -> list[str]:
    """argparse type of ``--tasks``: 'all' (or '') = every task, else known task ids."""
    if value in ("all", ""):
        return list(TASK_NAMES)
    names = [v.strip() for v in value.split(",") if v.strip()]
    for n in names:
        try:
            get_task(n)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return names


def add_tasks_argument(p: argparse.ArgumentParser, *, all_by_default: bool = True) -> None:
    """``--tasks``; the default is the full list, or None (= all, left to the command) when
    ``all_by_default`` is False."""
    if all_by_default:
        p.add_argument("--tasks", type=tasks_arg, default=list(TASK_NAMES), help=TASKS_HELP)
    else:
        p.add_argument("--tasks", type=tasks_arg, default=None, help=TASKS_HELP + " (default all)")


def add_policy_arguments(p: argparse.ArgumentParser) -> None:
    """``--policy`` (the chunk policy folder) and ``--stride`` (s)."""
    p.add_argument("--policy", default=None, help="sim policy folder (default: the shipped one)")
    p.add_argument("--stride", type=int, default=None, help="s, actions executed per chunk (default: the policy's)")


def add_perturbation_arguments(p: argparse.ArgumentParser) -> None:
    """``--obs-noise``, ``--action-noise``, ``--push``, ``--obj-shift`` (all 0 = off)."""
    for name, help_text in PERTURBATION_FLAGS.items():
        p.add_argument("--" + name.replace("_", "-"), type=float, default=0.0, help=help_text)


def perturbation_settings(args: argparse.Namespace | None = None, **settings: float) -> dict[str, float]:
    """The perturbation settings: every flag, 0.0 unless given in ``args`` or ``settings``."""
    out = {name: 0.0 for name in PERTURBATION_FLAGS}
    if args is not None:
        out.update({name: getattr(args, name) for name in PERTURBATION_FLAGS})
    out.update(settings)
    return out


def add_fleet_arguments(p: argparse.ArgumentParser, *, perturbations: bool = True, log_dir_default: str = "demo") -> None:
    """Flags shared by ``sim run`` and ``sim early-stop-eval``: tasks, seed, the sidecar (connect to
    one, or the model, alpha and log folder of the one started here), policy, client, and the
    perturbations where the command applies them (``early-stop-eval``'s gym-style env does not)."""
    add_tasks_argument(p, all_by_default=False)
    p.add_argument("--seed", type=int, default=0, help="first episode seed")
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="use the sidecar at this endpoint (default: start one on a free loopback port)")
    p.add_argument("--zenoh-config", dest="zenoh_config", default=None, metavar="JSON5",
                   help="the robots' Zenoh config file, used as written (TLS, credentials, endpoints); with it, "
                        "the robots use the sidecar it reaches instead of starting one (--connect overrides its endpoints)")
    p.add_argument("--model", default=None, help="model artifact for the sidecar started here (default models/pretrained/default; "
                                                 "refused with --connect: that sidecar serves its own)")
    p.add_argument("--alpha", type=float, default=None, help="false-alert level for the sidecar started here (default 0.15; "
                                                             "refused with --connect)")
    p.add_argument("--log-dir", default=None, help=f"MCAP log folder of the sidecar started here (default runs/{log_dir_default}-"
                                                   "<timestamp>/logs); with --connect, where that sidecar logs, to list its files")
    p.add_argument("--max-steps", type=int, default=None, help="cap every episode at this many env steps (smoke tests)")
    add_policy_arguments(p)
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help="key-expression prefix")
    p.add_argument("--reply-timeout", type=float, default=10.0, help="seconds to wait for a score")
    if perturbations:
        add_perturbation_arguments(p)
    p.add_argument("--json", default=None, metavar="OUT", help="write the episodes and the summary here")


def fleet_argument_error(args: argparse.Namespace) -> str | None:
    """What in ``add_fleet_arguments``' flags cannot apply, in words (None: nothing): the model
    and alpha are the started sidecar's, and a sidecar reached with ``--connect`` /
    ``--zenoh-config`` serves its own (they had been ignored without a word)."""
    if not (args.connect or args.zenoh_config):
        return None
    given = [flag for flag, value in (("--model", args.model), ("--alpha", args.alpha)) if value is not None]
    if given:
        return (f"{' and '.join(given)} set the sidecar this command starts; the one it reaches with --connect/"
                "--zenoh-config serves its own (set them on its actprobe serve)")
    return None
