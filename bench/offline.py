"""``actprobe bench offline``: scoring a large MCAP log (``--episodes`` x ``--steps`` chunks written
by the sidecar's own ``McapLog``): load the episodes, compute the features and run
``Probe.score`` (chunks/s). Reference, same run: reading the same log's chunk records only.

With π0+LIBERO data (``--protocol DATA``; by default ``../shared/data/actprobe-ref/pi0_libero``
relative to the working directory, i.e. beside a repository checkout, skipped with a note when
absent; ``--no-protocol`` skips it) also the wall time of the detection protocol (2 protocols x
3 seeds, ActProbe and STAC-Single, ``--workers`` processes), against the sum of its jobs' own
times (what one core would take).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import BenchmarkError, add_common_args, figure, model_label, model_to_serve, positive_int

PROTOCOL_DATA = Path("..") / "shared" / "data" / "actprobe-ref" / "pi0_libero"


def default_protocol_data() -> Path:
    """The π0+LIBERO reference data beside the repository, seen from the working directory (the
    package's own location says nothing about it: from a wheel it is site-packages)."""
    return (Path.cwd() / PROTOCOL_DATA).resolve()


def write_log(folder: str | Path, episodes: int, steps: int, horizon: int = 16, dim: int = 7, seed: int = 0) -> int:
    """A sidecar-style MCAP log of synthetic episodes (chunk, features, score and episode records);
    returns the number of chunks written."""
    from ..logs.writer import McapLog
    from .synthetic import TASKS, random_walk_episode

    rng = np.random.default_rng(seed)
    bank = [random_walk_episode(rng, steps, horizon, dim, fail=bool(i % 2)) for i in range(16)]
    tasks = list(TASKS.values())
    n = 0
    with McapLog(folder, max_bytes=1 << 40, max_seconds=1e9, flush_seconds=1e9) as log:
        for e in range(episodes):
            robot, name = f"robot-{e % 50}", f"ep-{e}"
            chunks = bank[e % len(bank)]
            t = time.time_ns()
            log.episode_start(robot, name, tasks[e % len(tasks)], False, None, 8, {}, t)
            for k, c in enumerate(chunks):
                log.chunk(robot, name, k, c, 8, t + k, False)
                log.features(robot, name, k, 0.0, 0.0, k / 100)
                log.score(robot, name, k, 0.5, 0.5, False, 0.5, t + k, "ok")
                n += 1
            log.episode_end(robot, name, "failure" if e % 2 else "success", len(chunks), 0.5, False, None, "end", {},
                            tasks[e % len(tasks)])
    return n


def score_log(model: str, folder: str | Path) -> tuple[int, dict]:
    """Score every episode of a log folder offline: (chunks, seconds per stage)."""
    from ..models.artifact import load_probe
    from ..models.dataset import episodes_features
    from ..models.loaders import load_mcap_dataset

    probe, embedder = load_probe(model)
    t0 = time.perf_counter()
    ds = load_mcap_dataset(folder)
    t1 = time.perf_counter()
    feats = episodes_features(ds.episodes, probe.features, probe.default_timeout)
    t2 = time.perf_counter()
    cache: dict = {}
    for e in ds.episodes:
        if e.task not in cache:
            cache[e.task] = embedder.embed(e.task)
    emb = np.stack([cache[e.task] for e in ds.episodes])
    scores = probe.score(feats, emb)
    t3 = time.perf_counter()
    n = sum(len(s) for s in scores)
    return n, {"load": t1 - t0, "features": t2 - t1, "score": t3 - t2, "total": t3 - t0}


def check_every_chunk_counted(written: int, read: int, scored: int) -> None:
    """The figures mean nothing unless the reader saw and the probe scored every chunk written
    (a real check: it must hold under ``python -O`` too)."""
    if not written == read == scored:
        raise BenchmarkError(f"the offline benchmark lost chunks: {written} written, {read} read back, "
                             f"{scored} scored")


def run(argv: list[str]) -> list[dict]:
    ap = argparse.ArgumentParser(prog="actprobe bench offline")
    ap.add_argument("--episodes", type=positive_int, default=2000)
    ap.add_argument("--steps", type=positive_int, default=100)
    ap.add_argument("--repeat", type=positive_int, default=3, help="runs of each measurement (the median is reported)")
    ap.add_argument("--protocol", help=f"π0+LIBERO data folder (default: {PROTOCOL_DATA} from the working "
                                       "directory, skipped when absent)")
    ap.add_argument("--no-protocol", action="store_true", help="skip the π0+LIBERO protocol wall time")
    ap.add_argument("--workers", type=positive_int, default=2)
    add_common_args(ap)
    a = ap.parse_args(argv)
    protocol = None
    if not a.no_protocol:
        protocol = Path(a.protocol) if a.protocol else default_protocol_data()
        if not protocol.is_dir():
            if a.protocol:  # asked for: an error, not a silently missing figure
                ap.error(f"--protocol {a.protocol}: no such data folder")
            print(f"no π0+LIBERO data at {protocol}: the protocol wall time is skipped (--protocol DATA)",
                  file=sys.stderr)
            protocol = None
    from ..logs.reader import iter_records
    from ..logs.schema import TOPIC_CHUNK
    from ..models.progress import progress_bar

    tmp: list = []
    model = model_to_serve(a, tmp)
    figs = []
    bar = progress_bar(total=1 + a.repeat + (protocol is not None), desc="bench offline", unit="stage", quiet=a.quiet)
    try:
        with tempfile.TemporaryDirectory() as d:
            t = time.perf_counter()
            n = write_log(d, a.episodes, a.steps, a.horizon, a.dim)
            write_s = time.perf_counter() - t
            bar.update(1)
            files = sorted(Path(d).glob("*.mcap"))
            size = sum(f.stat().st_size for f in files)
            reads, totals, stages = [], [], []
            for _ in range(a.repeat):  # alternate reference and measurement
                t = time.perf_counter()
                m = sum(1 for f in files for _ in iter_records(f, topics=(TOPIC_CHUNK,)))
                reads.append(time.perf_counter() - t)
                scored, st = score_log(model, d)
                totals.append(st["total"])
                stages.append(st)
                check_every_chunk_counted(n, m, scored)
                bar.update(1)
        med = stages[int(np.argsort(totals)[len(totals) // 2])]
        params = {"episodes": a.episodes, "model": model_label(a), "steps": a.steps, "chunks": n, "H": a.horizon, "D": a.dim,
                  "log_bytes": size, "log_write_s": write_s, "seconds_by_stage": med,
                  "reference": "reading the same log's chunk records only (actprobe.logs.reader)"}
        figs.append(figure("offline_scoring", n / float(np.median(totals)), "chunks/s", n / float(np.median(reads)), params))
        if protocol is not None:
            figs.append(_protocol_wall(str(protocol), a.workers))
            bar.update(1)
    finally:
        bar.close()
        for t in tmp:
            t.cleanup()
    return figs


def _protocol_wall(data: str, workers: int) -> dict:
    from ..models.bench import run_benchmark
    from ..models.config import TrainConfig

    t = time.perf_counter()
    res = run_benchmark(data, (0, 1, 2), ("seen", "unseen"), ("actprobe", "stac_single"), TrainConfig(),
                        name="pi0_libero", workers=workers, progress=False)
    wall = time.perf_counter() - t
    serial = sum(j["seconds"] for j in res["jobs"])
    q25 = {p: {m: r["q25_auc"]["mean"] for m, r in ms.items()} for p, ms in res["results"].items()}
    return figure("pi0_libero_protocol_wall", wall, "s", serial,
                  {"jobs": len(res["jobs"]), "workers": workers, "methods": ["actprobe", "stac_single"],
                   "q25_auc": q25, "reference": "sum of the jobs' own times (one core, serial)",
                   "target": "a few minutes on 2 cores"})
