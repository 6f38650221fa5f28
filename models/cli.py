"""Offline subcommands: ``actprobe train``, ``calibrate``, ``eval``, ``score``, and the detection benchmarks of
``actprobe bench`` (``cmd_bench``; the command group is registered by ``actprobe.bench.cli``).

Flags mirror ``TrainConfig`` field by field (``--epochs``, ``--label``, ``--ensemble``, ...).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.util
import json
import sys
from pathlib import Path

DATA_HELP = "a reference-layout folder (metrics_logs/ + task_embeddings.npz) or MCAP logs"
STRICT_HELP = ("refuse the data if any episode cannot be used (a line that is not JSON, missing steps, a NaN action, "
               "...) or a log is damaged midway; by default such episodes are left out and listed on stderr")


def _has_torch() -> bool:
    return importlib.util.find_spec("torch") is not None


def _add_train_flags(p: argparse.ArgumentParser, *, without: tuple[str, ...] = ()) -> bool:
    """The TrainConfig flags, but for the fields in ``without`` (``bench`` sets ``seed`` from its
    ``--seeds``: a ``--seed`` of its own had been taken and silently overridden); False on an
    install without torch (the thin client), where the command cannot run but the others
    (status, watch, logs) must still start."""
    from .config import LABELS, VAL_METRICS, TrainConfig

    choices = {"label": LABELS, "val_metric": VAL_METRICS}
    g = p.add_argument_group("training (TrainConfig)")
    for f in dataclasses.fields(TrainConfig):
        if f.name in ("features", "progress", *without):
            continue
        default = f.default if f.default is not dataclasses.MISSING else None
        flag = "--" + f.name.replace("_", "-")
        if isinstance(default, bool):
            g.add_argument(flag, type=parse_bool, default=None, metavar="BOOL", help=f"default {default}")
        elif f.name in choices:  # refused with the list by TrainConfig's own check as well
            g.add_argument(flag, default=None, help=f"{' or '.join(choices[f.name])} (default {default})")
        else:
            kind = type(default) if default is not None else int
            g.add_argument(flag, type=kind, default=None, help=f"default {default}")
    g.add_argument("--acm", choices=("rms_executed", "l2_chunk"), default=None, help="ACM variant (default rms_executed)")
    g.add_argument("--time-input", choices=("absolute", "timeout"), default=None, help="time input (default absolute)")
    return _has_torch()


def parse_bool(text: str) -> bool:
    """A flag's true/false (also yes/no, 1/0); anything else is refused: ``--use-lstm ture``
    had trained the MLP baseline, every unknown word read as false."""
    word = text.strip().lower()
    if word in ("1", "true", "yes"):
        return True
    if word in ("0", "false", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _needs_torch(args: argparse.Namespace) -> int:
    print(f"actprobe {args.command}: needs torch, which this install lacks: pip install 'actprobe[server]'", file=sys.stderr)
    return 2


def _train_config(args: argparse.Namespace, command: str, **overrides):
    from .config import TrainConfig

    cfg = TrainConfig()
    changes = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(TrainConfig)
        if getattr(args, f.name, None) is not None
    }
    feats = {}
    if getattr(args, "acm", None):
        feats["acm"] = args.acm
    if getattr(args, "time_input", None):
        feats["time_input"] = args.time_input
    if feats:
        changes["features"] = dataclasses.replace(cfg.features, **feats)
    changes.update(overrides)
    try:
        return dataclasses.replace(cfg, **changes)
    except ValueError as exc:  # a flag's value TrainConfig refuses: one line, exit 2
        print(f"actprobe {command}: {exc}", file=sys.stderr)
        raise _Unusable from None


def _episode_vectors(dataset) -> dict:
    """task_id -> the vector of episodes that carried their own task embedding (MCAP logs of
    clients that send ``task_embedding``); the first one seen per task."""
    vectors: dict = {}
    for e in dataset.episodes:
        if e.embedding is not None:
            vectors.setdefault(e.task_id, e.embedding)
    return vectors


def _table_embedder(dataset):
    """The table a model trained without a text embedder is saved with: the dataset's table plus
    the vectors its episodes carried themselves."""
    from .embedders import TableEmbedder

    vectors = {**_episode_vectors(dataset), **dataset.embeddings}
    aliases = {text: key for key, text in dataset.instructions.items() if key in vectors}
    aliases.update({e.task: e.task_id for e in dataset.episodes if e.task and e.task_id in vectors})
    return TableEmbedder(vectors, aliases)


def _train_embedder(dataset, kind: str | None):
    """The embedder ``actprobe train`` uses, or ValueError when the data cannot be embedded by it.

    Default: the dataset's table; else, when every episode carried its own task embedding (a log
    of clients that send vectors), a table of those; else MiniLM on the task texts.
    """
    import numpy as np

    from .embedders import dataset_embedder

    own = _episode_vectors(dataset)
    if kind is None and not dataset.embeddings and own and all(e.embedding is not None for e in dataset.episodes):
        kind = "table"
    embedder = dataset_embedder(dataset, kind)
    if embedder is None:
        missing = [e for e in dataset.episodes if e.embedding is None and e.task_id not in dataset.embeddings]
        if missing:
            raise ValueError(f"{len(missing)} episodes (e.g. {missing[0].episode_id}) have no task embedding of their own "
                             f"and no entry in an embedding table: train with --embedder minilm (or PATH) to embed their task texts")
    else:
        dims = {int(np.asarray(v).size) for v in own.values()}
        if dims - {embedder.dim}:
            raise ValueError(f"episodes carry {sorted(dims)}-d task embeddings but the {embedder.kind} embedder gives "
                             f"{embedder.dim}-d ones: train with --embedder table to use the episodes' own vectors")
    return embedder


def _one_line_errors(command: str):
    """A model folder, dataset path or embedder that cannot be used is the caller's input, not a
    bug: ``actprobe COMMAND: reason`` on one line and exit code 2, never a traceback."""

    def wrap(fn):
        @functools.wraps(fn)
        def run(args: argparse.Namespace) -> int:
            from .artifact import ArtifactError
            from .dataset import DatasetError
            from .embedders import EmbeddingError
            from .outputs import OutputError

            try:
                return fn(args)
            except (ArtifactError, DatasetError, EmbeddingError, FileNotFoundError, OutputError) as exc:
                print(f"actprobe {command}: {exc}", file=sys.stderr)
                return 2
            except _Unusable:  # _usable said why
                return 2

        return run

    return wrap


# How many left-out episodes are named on stderr and in model.json (the count is always given).
LEFT_OUT_SHOWN = 20


class _Unusable(Exception):
    """``--strict`` and an episode was left out, or nothing is left: exit code 2."""


def _usable(command: str, args: argparse.Namespace, dataset, features, default_timeout):
    """``dataset.usable(...)``, what was left out reported on stderr (one line per reason, the
    first ``LEFT_OUT_SHOWN``; logs read in part; records the log reader could not use): a bad
    episode among many is left out rather than stopping the command; with ``--strict`` any of
    these is an error (exit code 2), and so is a dataset with nothing usable."""
    from ..clients.protocol import printable

    dataset = dataset.usable(features, default_timeout)
    refused = "refused (--strict)" if args.strict else None
    for path, why in dataset.unread:  # damage the readers stop at: the episodes after it are missing
        print(f"actprobe {command}: {refused or 'read in part'}: {path}: {why}", file=sys.stderr)
    if dataset.log_drops:  # records of the logs the reader could not use (an episode cut at a gap is kept to it)
        print(f"actprobe {command}: {args.data}: {refused or 'left out'}: records of the logs that cannot be used: "
              + ", ".join(f"{n} {kind}" for kind, n in sorted(dataset.log_drops.items())), file=sys.stderr)
    if (dataset.unread or dataset.log_drops) and args.strict:
        raise _Unusable
    left = dataset.left_out
    if left:
        total = len(dataset.episodes) + len(left)
        verdict = refused or ("left out" if dataset.episodes else "none usable")
        lines = [f"actprobe {command}: {args.data}: {verdict}: {len(left)} of {total} episodes, whose data cannot be used:"]
        groups: dict[str, list] = {}  # one line per reason: a setting no episode can give is one line, not N
        for x in left:
            groups.setdefault(x.reason.replace(x.episode_id, "<episode>"), []).append(x)
        for reason, xs in list(groups.items())[:LEFT_OUT_SHOWN]:
            if len(xs) == 1:
                lines.append(f"  {xs[0].episode_id} ({xs[0].source}): {xs[0].reason}")
            else:
                names = ", ".join(x.episode_id for x in xs[:3]) + (", ..." if len(xs) > 3 else "")
                lines.append(f"  {len(xs)} episodes ({names}): {reason}")
        if len(groups) > LEFT_OUT_SHOWN:
            lines.append(f"  ... and {sum(len(xs) for xs in list(groups.values())[LEFT_OUT_SHOWN:])} more")
        print("\n".join(map(printable, lines)), file=sys.stderr)  # the names are the logs' (a peer's) text
        if args.strict or not dataset.episodes:
            raise _Unusable
    return dataset


def _left_out_record(dataset) -> dict:
    """What model.json says of the episodes left out (count, and the first ones with reasons)."""
    return {"count": len(dataset.left_out), "episodes": [x.to_dict() for x in dataset.left_out[:LEFT_OUT_SHOWN]]}


@_one_line_errors("train")
def cmd_train(args: argparse.Namespace) -> int:
    from .artifact import save_probe
    from .outputs import check_output_folder, finite_or_null
    from .calibrate import DEFAULT_ALPHA
    from .evaluation import evaluate_split, method_scores
    from .loaders import load_dataset
    from .splits import make_split, too_little_data

    cfg = _train_config(args, "train", progress=not args.quiet)
    check_output_folder(args.out)  # before the training, not after it
    dataset = _usable("train", args, load_dataset(args.data).labelled(), cfg.features, cfg.default_timeout)
    if not dataset.episodes:
        print(f"actprobe train: {args.data} has no episodes labelled success or failure", file=sys.stderr)
        return 1
    try:
        embedder = _train_embedder(dataset, args.embedder)
    except ValueError as exc:
        print(f"actprobe train: {exc}", file=sys.stderr)
        return 2
    if args.split == "all":
        split = make_split(dataset, "deploy", cfg.seed)
    else:
        split = make_split(dataset, args.split, cfg.seed)
    problem = too_little_data(split)
    if problem:
        print(f"actprobe train: {args.data}: {problem}", file=sys.stderr)
        return 2
    from .train import train_probe

    try:
        probe = train_probe(dataset, split.train, split.val, cfg, embedder)
    except ValueError as exc:  # data the checks above let through but training cannot use (NaN features, ...)
        print(f"actprobe train: {args.data}: {exc}", file=sys.stderr)
        return 2
    probe.name = args.name
    probe.version = args.version
    probe.info["training"]["split"] = split.summary()
    probe.info["training"]["left_out"] = _left_out_record(dataset)
    if split.test:
        scores = method_scores(probe, dataset, split.val, split.test, embedder)
        m = evaluate_split(scores, split.val, split.test)  # the 20-alpha sweep of eval and bench: the same hypervolume
        at_default = evaluate_split(scores, split.val, split.test, [DEFAULT_ALPHA])["sweep"][0]
        probe.info["test_metrics"] = finite_or_null({k: v for k, v in m.items() if k not in ("sweep", "roc_scores")}
                                                    | {"at_default_alpha": at_default})
    save_probe(probe, args.out, embedder if embedder is not None else _table_embedder(dataset))
    summary = {"model": str(args.out), "train": len(split.train), "val": len(split.val),
               "left_out": len(dataset.left_out),
               "members": probe.info["training"]["members"],
               f"tau@{DEFAULT_ALPHA:g}": probe.threshold(DEFAULT_ALPHA)}
    if "test_metrics" in probe.info:
        summary["test_q25_auc"] = probe.info["test_metrics"]["q25_auc"]
    print(json.dumps(finite_or_null(summary), indent=1, allow_nan=False))
    return 0


@_one_line_errors("calibrate")
def cmd_calibrate(args: argparse.Namespace) -> int:
    """Re-derive tau(alpha) from the successful episodes of a (deployment) dataset; with
    ``--per-task``, give each task of the data its own tau (k-shot calibration of a new task),
    keeping the global tau."""
    from .artifact import load_probe, save_probe
    from .loaders import load_dataset
    from .outputs import check_output_folder

    if args.out:
        check_output_folder(args.out)
    probe, embedder = load_probe(args.model)
    dataset = _usable("calibrate", args, load_dataset(args.data), probe.features, probe.default_timeout)
    successes = [e for e in dataset.episodes if e.outcome == "success"]
    if not successes:
        print(f"error: {args.data} has no successful episodes to calibrate on", file=sys.stderr)
        return 1
    if args.per_task:
        return _calibrate_per_task(args, probe, embedder, dataset, successes)
    if args.tasks or args.k is not None:
        print("error: --tasks and --k go with --per-task", file=sys.stderr)
        return 2
    from .evaluation import calibrate_probe

    calibrate_probe(probe, dataset, successes, embedder)
    probe.info["calibration"] = {"data": str(args.data), "successes": len(successes),
                                 "left_out": _left_out_record(dataset)}
    save_probe(probe, args.out or args.model, embedder)
    print(json.dumps({"model": str(args.out or args.model), "successes": len(successes), "tau": probe.tau}, indent=1))
    return 0


def _calibrate_per_task(args: argparse.Namespace, probe, embedder, dataset, successes) -> int:
    """``calibrate --per-task``: each task's tau from its (first --k) successes, by the global
    rule; tasks already in the artifact and not in the data keep theirs."""
    from .artifact import save_probe
    from .calibrate import DEFAULT_ALPHA, conformal_rank
    from .evaluation import calibrate_probe_per_task

    try:
        counts = calibrate_probe_per_task(probe, dataset, successes, embedder, args.tasks, args.k)
    except ValueError as exc:
        print(f"actprobe calibrate: {args.data}: {exc}", file=sys.stderr)
        return 1
    record = probe.info.setdefault("calibration_per_task", {})
    for task, n in counts.items():
        record[task] = {"data": str(args.data), "successes": n}
    save_probe(probe, args.out or args.model, embedder)
    alpha = DEFAULT_ALPHA
    summary = {task: {"successes": n, f"tau@{alpha:g}": probe.threshold(alpha, task),
                      # saturated: tau is the largest of the n scores; guarantee: alpha >= 1 / (n + 1)
                      "saturated": conformal_rank(n, alpha) == n, "guarantee": alpha * (n + 1) >= 1}
               for task, n in counts.items()}
    print(json.dumps({"model": str(args.out or args.model), f"global tau@{alpha:g}": probe.threshold(alpha),
                      "tasks": summary}, indent=1))
    return 0


def _eval_warnings(trained: object, protocol: str, seed: int) -> list[str]:
    """Why ``eval --split PROTOCOL --seed SEED`` may score a model on episodes it learnt from or
    was calibrated on: the split the model was trained on (``training.split`` in model.json, when
    it says) is another one, or ``--split all`` judges tau on the episodes it was fitted to. The
    model file cannot say whether it was this data, so these are warnings: a default ``train``
    (``--split deploy``) evaluated with ``--split seen`` had reported a "test" q25-AUC of 0.874
    on 74 episodes, every one of them its own training or validation data."""
    out = []
    if protocol == "all":
        out.append("--split all calibrates tau on the episodes it then scores: an optimistic figure")
    if isinstance(trained, dict) and "protocol" in trained and protocol != "all" and (
            trained.get("protocol") != protocol or trained.get("seed") != seed):
        out.append(f"the model was trained on the {trained.get('protocol')} split (seed {trained.get('seed')}); on the "
                   f"data it was trained on, the test episodes of --split {protocol} --seed {seed} include its training "
                   f"or validation episodes (train with --split {protocol} --seed {seed} for a clean test)")
    return out


@_one_line_errors("eval")
def cmd_eval(args: argparse.Namespace) -> int:
    """A trained model against STAC-Single and ACM-only on a split's test episodes."""
    from .artifact import load_probe
    from .baselines import BASELINES
    from .evaluation import evaluate_split, method_scores
    from .loaders import load_dataset
    from .plots import plot_f1_tdet, plot_roc
    from .outputs import check_output_folder, finite_or_null
    from .splits import make_split

    check_output_folder(args.out)
    probe, embedder = load_probe(args.model)
    dataset = _usable("eval", args, load_dataset(args.data).labelled(), probe.features, probe.default_timeout)
    for warning in _eval_warnings(probe.info.get("training", {}).get("split"), args.split, args.seed):
        print(f"actprobe eval: warning: {warning}", file=sys.stderr)
    if args.split == "all":
        val, test = dataset.episodes, dataset.episodes
    else:
        split = make_split(dataset, args.split, args.seed)
        val, test = split.val, split.test
    per_method = {"actprobe": method_scores(probe, dataset, val, test, embedder)}
    for name in BASELINES:  # on the features the model reads
        per_method[name] = method_scores(name, dataset, val, test, features=probe.features,
                                         default_timeout=probe.default_timeout)
    labels = [int(e.failed) for e in test]
    job = {"protocol": args.split, "seed": args.seed, "labels": labels, "left_out": _left_out_record(dataset),
           "methods": {name: evaluate_split(scores, val, test) for name, scores in per_method.items()}}
    print(f"{'method':<12} {'q25_auc':>8} {'q50_auc':>8} {'ep_auc':>7} {'hypervol':>8}   ({len(test)} test episodes, {sum(labels)} failures)")
    for name, m in job["methods"].items():
        print(f"{name:<12} {m['q25_auc']:>8.3f} {m['q50_auc']:>8.3f} {m['ep_auc']:>7.3f} {m['hypervolume']:>8.3f}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # NaN (an AUC of one-class data) as null: json.dumps writes a bare NaN, which no JSON reader takes
    (out / "eval.json").write_text(json.dumps(finite_or_null(job), indent=1, allow_nan=False) + "\n")
    plot_f1_tdet([job], out / "f1_tdet.png", Path(args.data).name)
    plot_roc([job], out / "roc.png", Path(args.data).name)
    print(f"wrote {out / 'eval.json'}, {out / 'f1_tdet.png'}, {out / 'roc.png'}")
    return 0


def cmd_score(args: argparse.Namespace) -> int:
    """Score recorded episodes offline: per-chunk p and per-episode p_max/alert, JSONL or CSV."""
    from .artifact import ArtifactError
    from .calibrate import DEFAULT_ALPHA
    from .default_model import default_model_dir
    from .embedders import EmbeddingError
    from .loaders import load_dataset
    from .outputs import check_output_file, replaced_on_success
    from .scoring import load, output_format, rows, write_rows

    alpha = DEFAULT_ALPHA if args.alpha is None else args.alpha
    try:
        if args.out:
            check_output_file(args.out, args.data)
        fmt = output_format(args.out)
        scorer = load(args.model or default_model_dir())
        scorer.tau(alpha)
        dataset = load_dataset(args.data)
    except (ArtifactError, EmbeddingError, FileNotFoundError, ValueError) as exc:  # DatasetError, LogError too
        print(f"actprobe score: {exc}", file=sys.stderr)
        return 2
    try:
        dataset = _usable("score", args, dataset, scorer.probe.features, scorer.probe.default_timeout)
    except _Unusable:
        return 2
    if not dataset.episodes:
        print(f"actprobe score: {args.data} has no episodes to score", file=sys.stderr)
        return 1
    episodes = alerts = own_tau = 0
    per_task = scorer.probe.tau_per_task

    def counted(scored):
        nonlocal episodes, alerts, own_tau
        for episode, s in scored:
            episodes += 1
            alerts += s.alert
            own_tau += episode.task in per_task
            yield episode, s

    try:
        if args.out:
            with replaced_on_success(args.out) as out:  # a run that fails leaves the file as it was
                write_rows(rows(counted(scorer.score_dataset(dataset, alpha, quiet=args.quiet))), out, fmt)
        else:
            write_rows(rows(counted(scorer.score_dataset(dataset, alpha, quiet=args.quiet))), sys.stdout, fmt)
    except (EmbeddingError, ValueError) as exc:
        print(f"actprobe score: {exc}", file=sys.stderr)
        return 2
    own = f"; {own_tau} judged by their task's own tau" if own_tau else ""
    print(f"scored {episodes} episodes, {alerts} alerted at alpha {alpha:g} (tau {scorer.tau(alpha):.4f}{own})"
          + (f": wrote {args.out}" if args.out else ""), file=sys.stderr)
    return 0


@_one_line_errors("bench")
def cmd_bench(args: argparse.Namespace) -> int:
    """``actprobe bench paper DATA`` / ``bench DATA_DIR`` (the command is registered by
    ``actprobe.bench.cli``, which also holds the speed benchmarks)."""
    p = argparse.ArgumentParser(prog=f"actprobe bench {args.target}")
    if args.target == "paper":
        p.add_argument("data", help=DATA_HELP)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--protocols", nargs="+", default=["seen", "unseen"], choices=["seen", "unseen", "unseen-cv"],
                   help="unseen-cv: leave-tasks-out folds inside each unseen split's training tasks, no test "
                        "task read (for choosing a recipe)")
    p.add_argument("--methods", nargs="+", default=None)
    p.add_argument("--json", dest="json_out", default=None, help="write the results here")
    p.add_argument("--plots", default=None, help="folder for f1_tdet.png and roc.png")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--embedder", default=None, help="table | minilm | PATH (default: the dataset's table, else minilm)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no per-job lines")
    p.add_argument("--kshot", type=int, nargs="*", default=None, metavar="K",
                   help="unseen protocol: k-shot rows for these k (k successes of each test task calibrate its "
                        "own tau and leave the test set); --kshot with no value: none (default 3 5 10)")
    _add_train_flags(p, without=("seed",))  # each job's seed is one of --seeds
    p.add_argument("--strict", action="store_true", help=STRICT_HELP)
    a = p.parse_args(args.rest)
    data = a.data if args.target == "paper" else args.target
    from .loaders import load_dataset

    cfg = _train_config(a, f"bench {args.target}")
    a.data = data
    checked = _usable(f"bench {args.target}", a, load_dataset(data).labelled(), cfg.features, cfg.default_timeout)  # (each job leaves them out too)
    name = "pi0_libero" if args.target == "paper" and Path(data).name == "pi0_libero" else Path(data).name
    from .bench import KSHOT, METHODS, format_table, run_benchmark
    from .outputs import write_json
    from .plots import plot_f1_tdet, plot_roc

    result = run_benchmark(data, a.seeds, a.protocols, a.methods or METHODS, cfg, name=name,
                           workers=a.workers, embedder=a.embedder, progress=not a.quiet,
                           kshot=KSHOT if a.kshot is None else a.kshot)
    result["left_out"] = _left_out_record(checked)
    print(format_table(result))
    if a.json_out:
        write_json(result, a.json_out)
        print(f"wrote {a.json_out}")
    tested = [j for j in result["jobs"] if "labels" in j]  # unseen-cv jobs keep fold means only
    if a.plots and tested:
        print("wrote", plot_f1_tdet(tested, Path(a.plots) / "f1_tdet.png", name),
              plot_roc(tested, Path(a.plots) / "roc.png", name))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a probe and write a model folder")
    p.add_argument("data", help=DATA_HELP)
    p.add_argument("--out", required=True, help="model folder to write")
    p.add_argument("--split", default="all", choices=["all", "seen", "unseen"],
                   help="all: every labelled episode, 85/15 train/val (a model to deploy); "
                        "seen/unseen: the benchmark protocol of --seed (test metrics are recorded)")
    p.add_argument("--embedder", default=None, help="table | minilm | PATH (default: the dataset's table, else minilm)")
    p.add_argument("--name", default="actprobe")
    p.add_argument("--version", default="1")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--strict", action="store_true", help=STRICT_HELP)
    p.set_defaults(func=cmd_train if _add_train_flags(p) else _needs_torch)

    p = sub.add_parser("calibrate", help="re-derive tau(alpha) from a dataset's successful episodes")
    p.add_argument("--model", required=True)
    p.add_argument("--data", required=True, help=DATA_HELP)
    p.add_argument("--out", default=None, help="write the recalibrated model here (default: in place)")
    p.add_argument("--per-task", action="store_true",
                   help="give each task (by its text) its own tau from its successes, beside the global tau, "
                        "which is kept; Probe.threshold(alpha, task) gives a task's own tau for its episodes, "
                        "the global one for every other task")
    p.add_argument("--tasks", nargs="+", default=None, metavar="TEXT",
                   help="with --per-task: only these task texts (each must have a success in the data)")
    p.add_argument("--k", type=int, default=None,
                   help="with --per-task: only each task's first K successes (k-shot; at alpha 0.15 every "
                        "K <= 12 makes tau the largest of the K scores, and below K = 6 a new success alerts "
                        "with probability up to 1/(K+1) > alpha)")
    p.add_argument("--strict", action="store_true", help=STRICT_HELP)
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("score", help="score recorded episodes offline: per-chunk p, per-episode p_max and alert (JSONL or CSV)")
    p.add_argument("data", help=DATA_HELP)
    p.add_argument("--model", default=None, help="model folder (default: the shipped default model)")
    p.add_argument("--out", default=None, help="FILE.jsonl or FILE.csv (by extension; default: JSONL on stdout)")
    p.add_argument("--alpha", type=float, default=None, help="operating point: the artifact's tau at this alpha (default 0.15)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--strict", action="store_true", help=STRICT_HELP)
    p.set_defaults(func=cmd_score)

    p = sub.add_parser("eval", help="evaluate a model against the baselines: table, JSON and PNG plots")
    p.add_argument("--model", required=True)
    p.add_argument("--data", required=True, help=DATA_HELP)
    p.add_argument("--split", default="all", choices=["all", "seen", "unseen"],
                   help="which episodes: all, or the test part of a protocol split (--seed)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="eval_out", help="folder for eval.json, f1_tdet.png, roc.png")
    p.add_argument("--strict", action="store_true", help=STRICT_HELP)
    p.set_defaults(func=cmd_eval)
