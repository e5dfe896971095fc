"""The first run of every built-in task's preset, as a new user meets it: `grpo-lm train --task T` on an empty model cache.

    .venv/bin/python scripts/time_presets.py [--tasks addition,reversal] [--limit_s 300]

Each task runs in a fresh process with ``GRPO_LM_CACHE`` set to an empty directory, so the built-in
tiny model is built and warm-started first, exactly as on a fresh machine; nothing but ``--task``,
``--output_dir`` and ``--overwrite`` is passed. The wall time is the whole process, start-up to exit
(warm start, training, the held-out evaluations, saving and the plot); a run still going at ``--limit_s`` is stopped
there and recorded with its last progress line. Tasks not named keep their last row. Writes
``benchmarks/presets.json`` and ``benchmarks/presets.md``; the issue's bar is 5 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TASKS = ("addition", "reversal", "sorting", "addition_chat", "sums_chat", "tool_addition", "guess_number")


def first_run(task: str, work: Path, stop_after_s: float) -> dict:
    """One first run of ``task``'s preset on an empty cache: wall seconds, warm-start steps and the held-out figures.
    A run still going after ``stop_after_s`` is stopped there, and its row says where it had got to (its last progress line)."""
    cache = Path(tempfile.mkdtemp(prefix=f"cache-{task}-", dir=work))
    out = work / "runs" / task
    env = {**os.environ, "GRPO_LM_CACHE": str(cache), "HF_HUB_OFFLINE": "1"}
    start = time.perf_counter()
    with (work / f"{task}.log").open("w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "grpo_lm.cli", "train", "--task", task, "--output_dir", str(out), "--overwrite"],
                                cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            proc.wait(timeout=stop_after_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    wall = time.perf_counter() - start
    if wall >= stop_after_s:
        text = (work / f"{task}.log").read_text()
        last = [line.strip() for line in text.replace("\r", "\n").splitlines() if line.strip()]
        return {"task": task, "wall_seconds": None, "stopped_after_s": round(wall, 1), "stopped_at": last[-1][-160:] if last else "",
                "training_seconds": None, "warmstart_steps": None, "steps": None, "headline": None,
                "before": None, "after": None}
    if proc.returncode != 0:
        raise SystemExit(f"{task}: grpo-lm train failed; see {work / (task + '.log')}")
    summary = json.loads((out / "summary.json").read_text())
    warm = [json.loads(p.read_text()) for p in cache.glob("builtin-tiny/*/warmstart.json")]
    headline = summary["headline"]
    return {
        "task": task, "wall_seconds": round(wall, 1), "training_seconds": summary["wall_seconds"],
        "warmstart_steps": warm[0]["warmstart_steps"] if warm else None, "steps": summary["steps"], "headline": headline,
        "before": summary["initial_eval"].get(headline), "after": summary["final_eval"].get(headline),
    }


def fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def write(payload: dict, out: Path) -> str:
    """presets.json (``payload``) and presets.md (its table) under ``out``; returns the table."""
    (out / "presets.json").write_text(json.dumps(payload, indent=2) + "\n")
    lines = ["# First run of each built-in preset, warm start included", "",
             f"{payload['cores']} cores, `grpo-lm train --task T` on an empty model cache. Regenerate: "
             f"`{payload['command']}`. Wall time is the whole process; the bar is {payload['limit_s']:.0f} s.", "",
             "| task | date | first run, s | of it in train() (warm start excluded) | warm-start steps | RL steps | held-out | before -> after | "
             "within the bar |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in payload["runs"]:
        if r["wall_seconds"] is None:
            lines.append(f"| `{r['task']}` | {r['date']} | stopped at {r['stopped_after_s']:.0f} | - | - | - | - | - | **no**: `{r['stopped_at']}` |")
            continue
        ok = "yes" if r["wall_seconds"] <= payload["limit_s"] else "**no**"
        lines.append(f"| `{r['task']}` | {r['date']} | {r['wall_seconds']:.0f} | {r['training_seconds']:.0f} | {r['warmstart_steps']} | "
                     f"{r['steps']} | "
                     f"{r['headline']} | {fmt(r['before'])} -> {fmt(r['after'])} | {ok} |")
    (out / "presets.md").write_text("\n".join(lines) + "\n")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated built-in task names")
    parser.add_argument("--limit_s", type=float, default=300.0, help="the bar a first run is held to, in seconds")
    parser.add_argument("--work_dir", default="runs/time_presets", help="caches, runs and one log per task")
    parser.add_argument("--out", default="benchmarks", help="directory that gets presets.json and presets.md")
    args = parser.parse_args()
    work = (ROOT / args.work_dir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    existing = ROOT / args.out / "presets.json"
    # Tasks not named this time keep their last measured row (each row carries its own date).
    kept = {r["task"]: r for r in json.loads(existing.read_text())["runs"]} if existing.is_file() else {}
    rows = []
    for task in args.tasks.split(","):
        row = first_run(task, work, args.limit_s)
        rows.append({**row, "date": datetime.now().strftime("%Y-%m-%d")})
        kept.pop(task, None)
        print(f"{task}: stopped after {row['stopped_after_s']:.0f} s at: {row['stopped_at']}" if row["wall_seconds"] is None else
              f"{task}: {row['wall_seconds']:.0f} s (warm start {row['warmstart_steps']} steps), {row['headline']} "
              f"{row['before']} -> {row['after']}", flush=True)
    rows = sorted([*kept.values(), *rows], key=lambda r: TASKS.index(r["task"]) if r["task"] in TASKS else len(TASKS))
    payload = {"cores": os.cpu_count(), "limit_s": args.limit_s, "command": "python scripts/time_presets.py [--tasks T1,T2]", "runs": rows}
    print(write(payload, ROOT / args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
