"""The first run of every built-in task's preset, as a new user meets it: `grpo-lm train --task T` on an empty model cache.

    .venv/bin/python scripts/time_presets.py [--tasks addition,reversal] [--limit_s 300]

Each task runs in a fresh process with ``GRPO_LM_CACHE`` set to an empty directory, so the built-in
tiny model is built and warm-started first, exactly as on a fresh machine; nothing but ``--task``,
``--output_dir`` and ``--overwrite`` is passed. The wall time is the whole process, start-up to exit
(warm start, training, the held-out evaluations, saving and the plot). Writes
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


def first_run(task: str, work: Path) -> dict:
    """One first run of ``task``'s preset on an empty cache: wall seconds, peak RSS, warm-start steps and the held-out figures."""
    cache = Path(tempfile.mkdtemp(prefix=f"cache-{task}-", dir=work))
    out = work / "runs" / task
    env = {**os.environ, "GRPO_LM_CACHE": str(cache), "HF_HUB_OFFLINE": "1"}
    start = time.perf_counter()
    with (work / f"{task}.log").open("w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "grpo_lm.cli", "train", "--task", task, "--output_dir", str(out), "--overwrite"],
                                cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{task}: grpo-lm train failed; see {work / (task + '.log')}")
    summary = json.loads((out / "summary.json").read_text())
    warm = [json.loads(p.read_text()) for p in cache.glob("builtin-tiny/*/warmstart.json")]
    headline = summary["headline"]
    return {
        "task": task, "wall_seconds": round(wall, 1), "training_seconds": summary["wall_seconds"], "peak_rss_mb": round(usage.ru_maxrss / 1024),
        "warmstart_steps": warm[0]["warmstart_steps"] if warm else None, "steps": summary["steps"], "headline": headline,
        "before": summary["initial_eval"].get(headline), "after": summary["final_eval"].get(headline),
    }


def fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated built-in task names")
    parser.add_argument("--limit_s", type=float, default=300.0, help="the bar a first run is held to, in seconds")
    parser.add_argument("--work_dir", default="runs/time_presets", help="caches, runs and one log per task")
    parser.add_argument("--out", default="benchmarks", help="directory that gets presets.json and presets.md")
    args = parser.parse_args()
    work = (ROOT / args.work_dir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for task in args.tasks.split(","):
        row = first_run(task, work)
        rows.append(row)
        print(f"{task}: {row['wall_seconds']:.0f} s (warm start {row['warmstart_steps']} steps), {row['headline']} "
              f"{row['before']} -> {row['after']}", flush=True)
    payload = {"date": datetime.now().strftime("%Y-%m-%d"), "cores": os.cpu_count(), "limit_s": args.limit_s,
               "command": "python scripts/time_presets.py" + (f" --tasks {args.tasks}" if args.tasks != ",".join(TASKS) else ""), "runs": rows}
    (ROOT / args.out / "presets.json").write_text(json.dumps(payload, indent=2) + "\n")
    lines = ["# First run of each built-in preset, warm start included", "",
             f"{payload['date']}, {payload['cores']} cores, `grpo-lm train --task T` on an empty model cache. Regenerate: "
             f"`{payload['command']}`. Wall time is the whole process; the bar is {args.limit_s:.0f} s.", "",
             "| task | first run, s | of it in train() (warm start excluded) | warm-start steps | RL steps | held-out | before -> after | peak RSS MB | within the bar |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ok = "yes" if r["wall_seconds"] <= args.limit_s else "**no**"
        lines.append(f"| `{r['task']}` | {r['wall_seconds']:.0f} | {r['training_seconds']:.0f} | {r['warmstart_steps']} | {r['steps']} | "
                     f"{r['headline']} | {fmt(r['before'])} -> {fmt(r['after'])} | {r['peak_rss_mb']:,} | {ok} |")
    (ROOT / args.out / "presets.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
