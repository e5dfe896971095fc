"""Steps per second of the default preset on 1 process and on 2 data-parallel processes (torchrun, CPU, gloo).

    .venv/bin/python scripts/bench_data_parallel.py --steps 30 --repeats 2

Four arms, run in turn (A B C D A B C D ...) so that machine noise hits them alike, each a fresh
`grpo-lm train --config configs/addition.yaml` of ``--steps`` steps with evaluation and
checkpoints off:

* ``1 process``: the preset as it is, torch on all the machine's cores;
* ``1 process, 1 thread``: the same on one core, the unit the 2-process run has per process;
* ``1 process, 2 accumulation steps``: the update the 2-process run makes (the same shards, the
  same sampling seeds), on one process;
* ``2 processes``: `torchrun --nproc_per_node 2`, one torch thread each (torchrun's default).

A step's time is the trainer's ``step_time`` (generation, scoring, update and the processes'
exchanges; start-up excluded); steps/s is 1 / the median step time of a run, and each arm reports
the median over its runs. Writes benchmarks/data_parallel.json and .md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from datetime import date
from pathlib import Path

from grpo_lm.outputs import read_jsonl

ARMS = {  # name: (launcher, extra flags, torch threads per process; None = torch's default, all cores)
    "1 process": ([sys.executable], [], None),
    "1 process, 1 thread": ([sys.executable], [], 1),
    "1 process, 2 accumulation steps": ([sys.executable], ["--gradient_accumulation_steps", "2"], None),
    "2 processes": ([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"], [], 1),
}


def run_arm(name: str, steps: int, out: Path) -> float:
    """One fresh run of arm ``name``; its steps/s."""
    launcher, extra, threads = ARMS[name]
    cmd = [*launcher, "-m", "grpo_lm.cli", "train", "--config", "configs/addition.yaml", "--max_steps", str(steps),
           "--eval_strategy", "no", "--save_steps", "0", "--num_eval_prompts", "16", "--log_completions_steps", "0",
           "--device", "cpu", "--output_dir", str(out), "--overwrite", *extra]
    env = {**os.environ, "PYTHONPATH": "."}
    env.pop("OMP_NUM_THREADS", None)
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    times = [row["step_time"] for row in read_jsonl(out / "metrics.jsonl")]
    return 1.0 / statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=30, help="training steps per run")
    parser.add_argument("--repeats", type=int, default=2, help="runs per arm, interleaved")
    parser.add_argument("--out", type=Path, default=Path("benchmarks"), help="folder for data_parallel.json and .md")
    args = parser.parse_args()
    results: dict[str, list[float]] = {name: [] for name in ARMS}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.repeats):
            for i, name in enumerate(ARMS):
                sps = run_arm(name, args.steps, Path(tmp) / f"{rep}-{i}")
                results[name].append(sps)
                print(f"repeat {rep + 1}/{args.repeats}  {name:32s} {sps:.2f} steps/s", flush=True)
    base = statistics.median(results["1 process"])
    payload = {
        "date": date.today().isoformat(), "machine": f"{os.cpu_count()} CPU cores, {platform.processor() or platform.machine()}",
        "preset": "configs/addition.yaml (16 prompts x 8 completions per step)", "steps_per_run": args.steps,
        "arms": {name: {"steps_per_s": statistics.median(v), "runs": v, "speedup": statistics.median(v) / base} for name, v in results.items()},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "data_parallel.json").write_text(json.dumps(payload, indent=2) + "\n")
    lines = [f"Default preset, {args.steps} steps per run, median of {args.repeats} runs; {payload['machine']}, {payload['date']}.", "",
             "| arm | steps/s | runs | vs 1 process |", "|---|---|---|---|"]
    lines += [f"| {name} | {a['steps_per_s']:.2f} | {', '.join(f'{x:.2f}' for x in a['runs'])} | {a['speedup']:.2f}x |"
              for name, a in payload["arms"].items()]
    (args.out / "data_parallel.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
