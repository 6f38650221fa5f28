"""The simulated fleet's report: what ``sim run`` prints at the end and writes with ``--json``.

- ``summarize(rows, tasks)``: outcomes per task and how the alerts matched the failures (alerted
  failures, false alerts on successes, how early the first alert came);
- ``format_summary``: that summary as the text printed after a run;
- ``fleet_document``: the ``--json`` document (the episodes' public rows, the summary, the log
  files, the sidecar and the configuration).

Rows are the ``done`` events of ``fleet.run_fleet``; ``steps`` counts env steps, and
``first_alert_step`` the chunk (decision step k) whose score first reached tau.
"""

from __future__ import annotations

import os
from pathlib import Path


def _frac(a: int, b: int) -> str:
    return f"{a}/{b}" + (f" ({100 * a / b:.0f} %)" if b else "")


def summarize(rows: list[dict], tasks: list[str]) -> dict:
    """Outcomes per task and how the alerts matched the failures."""
    per_task = {}
    for t in tasks:
        rs = [r for r in rows if r["task"] == t]
        if not rs:
            continue
        per_task[t] = {"episodes": len(rs), "success": sum(r["outcome"] == "success" for r in rs),
                       "failure": sum(r["outcome"] == "failure" for r in rs),
                       "stopped": sum(bool(r["stopped_on_alert"]) for r in rs),
                       "alerted": sum(r["first_alert_step"] is not None for r in rs)}
    fails = [r for r in rows if r["outcome"] == "failure"]
    succ = [r for r in rows if r["outcome"] == "success"]
    alerted_fails = [r for r in fails if r["first_alert_step"] is not None]
    fracs = [r["first_alert_step"] / max(r["chunks"], 1) for r in alerted_fails]
    return {
        "episodes": len(rows),
        "outcomes": {o: sum(r["outcome"] == o for r in rows) for o in ("success", "failure", "unknown")},
        "per_task": per_task,
        "alerted": sum(r["first_alert_step"] is not None for r in rows),
        "stopped_on_alert": sum(bool(r["stopped_on_alert"]) for r in rows),
        "failures": len(fails),
        "alerted_failures": len(alerted_fails),
        "successes": len(succ),
        "false_alerts": sum(r["first_alert_step"] is not None for r in succ),
        "mean_first_alert_fraction": (sum(fracs) / len(fracs)) if fracs else None,
        "mean_first_alert_step": (sum(r["first_alert_step"] for r in alerted_fails) / len(alerted_fails)) if alerted_fails else None,
        "env_steps": sum(r["steps"] for r in rows),
        "errors": sum(r.get("errors", 0) for r in rows),
    }


def format_summary(s: dict, log_files: list[str], log_dir: str | None, wall: float, robots: int,
                   connect: str | None = None) -> str:
    """The summary as text; the log line names the files, else the folder, else the sidecar."""
    out = [f"\n{s['episodes']} episodes on {robots} robots in {wall:.0f} s "
           f"({s['env_steps']} env steps; {s['outcomes']['success']} success, {s['outcomes']['failure']} failure, "
           f"{s['outcomes']['unknown']} unknown ({s['stopped_on_alert']} stopped on alert))"]
    out.append(f"{'task':>8} {'episodes':>8} {'success':>8} {'failure':>8} {'stopped':>8} {'alerted':>8}")
    for t, d in s["per_task"].items():
        out.append(f"{t:>8} {d['episodes']:>8} {d['success']:>8} {d['failure']:>8} {d['stopped']:>8} {d['alerted']:>8}")
    mf = s["mean_first_alert_fraction"]
    out.append(f"alerts: {s['alerted']} episodes alerted; failures alerted {_frac(s['alerted_failures'], s['failures'])}, "
               f"false alerts on successes {_frac(s['false_alerts'], s['successes'])}")
    if mf is not None:
        out.append(f"first alert on failures: chunk {s['mean_first_alert_step']:.1f} on average, "
                   f"{100 * mf:.0f} % of the way through the episode")
    if s["stopped_on_alert"]:
        out.append(f"stopped on alert: {s['stopped_on_alert']} episodes (ended as 'unknown': their true outcome is not known)")
    if s["errors"]:
        out.append(f"scoring errors: {s['errors']} chunks were not scored")
    if log_files:
        out.append("MCAP log: " + ", ".join(log_files))
    elif log_dir:  # a connected sidecar's folder as the user named it: nothing is there (yet)
        out.append(f"MCAP log: no file in {log_dir}")
    elif connect:
        out.append(f"MCAP log: written by the sidecar at {connect} (in its --log-dir, if it has one)")
    return "\n".join(out)


def public_row(d: dict) -> dict:
    """The fields of a finished episode's row that the JSON reports (not its errors or index)."""
    # steps: env steps executed; first_alert_step: the chunk (decision step k) whose score first
    # reached tau, and first_alert_env_step = k * stride, the env step at which it was produced
    keys = ("robot", "episode", "task", "outcome", "steps", "first_alert_step", "first_alert_env_step",
            "stopped_on_alert", "p_max", "chunks", "stride", "seed", "seconds")
    return {k: d[k] for k in keys if k in d}


def mcap_files(log_dir: str | os.PathLike | None) -> list[str]:
    """The MCAP files under ``log_dir`` (none if it is not given or not there)."""
    if not log_dir or not Path(log_dir).exists():
        return []
    return [str(p) for p in sorted(Path(log_dir).rglob("*.mcap"))]


def fleet_document(rows: list[dict], summary: dict, *, wall: float, interrupted: bool, log_dir: str | os.PathLike | None,
                   log_files: list[str], sidecar: str, config: dict) -> dict:
    """The ``sim run --json`` document."""
    return {"episodes": [public_row(d) for d in rows], "summary": {**summary, "wall_seconds": round(wall, 1)},
            "interrupted": interrupted,
            "log_dir": str(log_dir) if log_dir else None, "log_files": log_files,
            "sidecar": sidecar, "config": config}
