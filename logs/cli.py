"""``actprobe logs ls`` and ``actprobe logs recover``: look at and repair the sidecar's MCAP logs.

The reader is imported when a command runs, not at registration, so ``actprobe --help`` stays
fast and works on a thin-client install without the ``mcap`` package.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .files import recovered_path
from .schema import EPISODE_OUTCOMES as OUTCOME_COLUMNS


def register(subparsers: argparse._SubParsersAction) -> None:
    logs = subparsers.add_parser("logs", help="inspect and repair MCAP logs", description="actprobe logs ls and actprobe logs recover: look at and repair the "
                                                                                            "sidecar's MCAP logs.")
    sub = logs.add_subparsers(dest="logs_command", metavar="COMMAND", required=True)

    ls = sub.add_parser("ls", help="episodes, outcomes and alerts per log file",
                        description="Episodes, outcomes and alerts per log file, and of all the files listed read as "
                                    "one log (rotated files, replicas' folders): an episode a file left open that a "
                                    "later file goes on with is CONTINUED there, not OPEN, and counted once in the total.")
    ls.add_argument("paths", nargs="+", metavar="PATH", help=".mcap files or folders (searched recursively)")
    ls.add_argument("--json", action="store_true", help="one JSON object per file, as a list")
    ls.set_defaults(func=cmd_ls)

    rec = sub.add_parser(
        "recover", help="rewrite a truncated or damaged log into a valid MCAP file",
        description="Rewrite every readable message of a truncated (killed sidecar) or damaged log into a "
                    "finished MCAP file. Damage in the middle of the file is skipped and reported: the regions "
                    "(offsets), the bytes skipped and the messages lost when the file says how many. Exit status: "
                    "0 written (a cut tail is no damage), 3 written with damaged regions skipped, 1 nothing written. "
                    "The episodes left open are closed as aborted (reason log_ended); for those that started before "
                    "the log rotated, the earlier files of SRC's process (same folder and prefix) are read. "
                    "SRC a folder: every unfinished .mcap file under it (recursively) that has no recovered copy "
                    "yet, each beside itself; files a running sidecar is writing are left alone, and so are "
                    "finished ones (`logs ls` tells a damaged finished file: recover it by name).")
    rec.add_argument("src", metavar="SRC", type=Path, help="an .mcap file, or a folder of them")
    rec.add_argument("-o", "--output", type=Path, default=None, help="default: SRC with .recovered.mcap (a file SRC only)")
    rec.add_argument("--force", action="store_true", help="overwrite the output if it exists")
    rec.set_defaults(func=cmd_recover)


def cmd_ls(args: argparse.Namespace) -> int:
    from .errors import LogError
    from .files import log_files
    from .summary import across_files, summarize

    try:
        files = log_files(args.paths)
    except FileNotFoundError as exc:
        print(f"actprobe logs ls: {exc}", file=sys.stderr)
        return 1
    summaries, status = [], 0
    for path in files:
        try:
            summaries.append(summarize(path))
        except LogError as exc:
            print(f"actprobe logs ls: {exc}", file=sys.stderr)
            status = 1
    listed = {str(s.path) for s in summaries}  # a file whose recovered copy is listed is read as that copy, as the loader does
    totals = across_files([s for s in summaries if str(recovered_path(s.path)) not in listed])
    if args.json:
        print(json.dumps([s.to_json() for s in summaries], indent=2))
    else:
        print(_table(summaries, totals))
        for s in summaries:
            if s.damaged:
                print(f"actprobe logs ls: {s.path}: damaged: {s.damaged}; what follows is not counted "
                      f"(`actprobe logs recover {s.path}` salvages it)", file=sys.stderr)
    return status


def _table(summaries: list, totals) -> str:
    header = ["FILE", "SIZE", "STATE", "ROBOTS", "EPISODES", *(c.upper() for c in OUTCOME_COLUMNS), "OPEN", "CONTINUED",
              "ALERTS"]
    rows = [
        [
            str(s.path),
            _size(s.bytes),
            s.state,
            str(s.robots),
            str(s.episodes),
            *(str(s.outcomes.get(c, 0)) for c in OUTCOME_COLUMNS),
            str(s.open),
            str(s.continued),
            str(s.alerts),
        ]
        for s in summaries
    ]
    if len(summaries) > 1:  # the files as one log: an episode across files counted once
        rows.append(
            [
                f"total ({totals.files} files as one log" + (f"; {len(summaries) - totals.files} read as their "
                                                               f"recovered copies" if totals.files < len(summaries) else "") + ")",
                _size(totals.bytes),
                "",
                str(totals.robots),
                str(totals.episodes),
                *(str(totals.outcomes.get(c, 0)) for c in OUTCOME_COLUMNS),
                str(totals.open),
                "",
                str(totals.alerts),
            ]
        )
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(row: list[str]) -> str:  # text columns left-aligned, numbers right-aligned
        return "  ".join(c.ljust(w) if i < 3 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))

    return "\n".join(line(r) for r in [header, *rows])


def _size(n: int) -> str:
    if n < 1024:
        return f"{n} B"
    size = float(n)
    for unit in ("KiB", "MiB", "GiB"):
        size /= 1024
        if size < 1024 or unit == "GiB":
            break
    return f"{size:.1f} {unit}"


def cmd_recover(args: argparse.Namespace) -> int:
    from .errors import LogError
    from .recover import recover

    src: Path = args.src
    if src.is_dir():
        if args.output is not None:
            print("actprobe logs recover: -o names one output file; a folder's files are each recovered beside "
                  "themselves", file=sys.stderr)
            return 1
        return _recover_folder(src, args.force)
    dst: Path = args.output or recovered_path(src)
    if not src.is_file():
        print(f"actprobe logs recover: {src}: no such file", file=sys.stderr)
        return 1
    if dst.exists() and not args.force:
        print(f"actprobe logs recover: {dst} exists (use --force to overwrite)", file=sys.stderr)
        return 1
    try:
        result = recover(src, dst)
    except (LogError, OSError) as exc:  # not an MCAP file, SRC given as its own output, OUTPUT not writable
        print(f"actprobe logs recover: {exc}", file=sys.stderr)
        return 1
    return _report(src, result)


def _recover_folder(folder: Path, force: bool) -> int:
    """``recover`` of every unfinished log file under ``folder`` that no running sidecar writes
    and that has no recovered copy (``force``: recovered again); the worst exit status."""
    from .errors import LogError
    from .files import RECOVERED_SUFFIX, being_written, log_files
    from .recover import recover
    from .schema import MCAP_MAGIC

    status, done = 0, 0
    for path in log_files([folder]):
        if not path.is_file() or path.name.endswith(RECOVERED_SUFFIX) or (recovered_path(path).exists() and not force):
            continue  # (a folder or a dangling link named *.mcap is no log)
        try:
            if being_written(path):
                print(f"{path}: being written by a running sidecar: left alone")
                continue
            if _ends_with(path, MCAP_MAGIC):
                continue  # finished
            result = recover(path, recovered_path(path))
        except (LogError, OSError) as exc:
            print(f"actprobe logs recover: {exc}", file=sys.stderr)
            status = max(status, 1)
            continue
        done += 1
        status = max(status, _report(path, result))
    print(f"{folder}: {done} unfinished file(s) recovered")
    return status


def _ends_with(path: Path, tail: bytes) -> bool:
    with path.open("rb") as f:
        f.seek(0, 2)
        if f.tell() < len(tail):
            return False
        f.seek(-len(tail), 2)
        return f.read() == tail


def _report(src: Path, result) -> int:
    """What ``recover`` did with ``src``, printed; the exit status (3: damaged regions skipped)."""
    state = (f"truncated ({result.error})" if result.truncated
             else "finished, but damaged" if result.damaged else "already finished")
    topics = ", ".join(f"{topic} {n}" for topic, n in sorted(result.per_topic.items()))
    print(f"{src}: {state}")
    if result.damaged:
        print(_damage_line(result))
    print(f"wrote {result.dst}: {result.messages} records" + (f" ({topics})" if topics else ""))
    if result.closed:
        print(f"closed {result.closed} episode(s) left open as aborted (reason log_ended)"
              + (f", {result.closed_after_damage} of them last seen before a damaged region"
                 if result.closed_after_damage else "")
              + (f", {result.carried} of them started in an earlier file of the log "
                 f"({len(result.earlier)} earlier file(s) read)" if result.carried else ""))
    if result.damaged:
        print(f"actprobe logs recover: {src} is damaged: {len(result.damaged)} region(s), {result.bytes_skipped} "
              f"bytes skipped, {_lost(result)}", file=sys.stderr)
        return 3
    return 0


def _lost(result) -> str:
    lost = "messages lost: not known" if result.messages_lost is None else f"{result.messages_lost} message(s) lost"
    return lost + (f" ({result.no_channel} on channels whose record was lost)" if result.no_channel else "")


def _damage_line(result, most: int = 8) -> str:
    regions = ", ".join(f"{d.start}-{d.end} ({d.reason})" for d in result.damaged[:most])
    more = f", and {len(result.damaged) - most} more" if len(result.damaged) > most else ""
    return (f"damaged: skipped {len(result.damaged)} region(s), {result.bytes_skipped} bytes, at offsets {regions}"
            f"{more}; {_lost(result)}")
