"""Run the default preset over several seeds and tabulate held-out accuracy before and after GRPO.

    .venv/bin/python scripts/default_preset_seeds.py --seeds 0 1 2 [--task addition_chat] [--out runs/default-preset-seeds]

Each seed is one `grpo-lm train --seed S` run of the console script, as users launch it (the built-in model's warm start is seeded on its
own and shared, so seeds vary only the RL). Writes results.json and results.md under --out and
prints the table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds to run")
    parser.add_argument("--task", default="addition", help="built-in task (the default preset's is addition)")
    parser.add_argument("--out", default="runs/default-preset-seeds", help="directory for the runs and the table")
    args = parser.parse_args()
    out = Path(args.out)
    results = []
    for seed in args.seeds:
        run_dir = out / f"seed-{seed}"
        print(f"seed {seed} -> {run_dir}", flush=True)
        cmd = [str(Path(sys.executable).with_name("grpo-lm")), "train", "--task", args.task, "--seed", str(seed), "--output_dir", str(run_dir),
               "--overwrite"]
        subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL)
        s = json.loads((run_dir / "summary.json").read_text())
        results.append({"seed": seed, "initial": s["initial_eval"]["accuracy"], "final": s["final_eval"]["accuracy"],
                        "gain_pp": 100 * (s["final_eval"]["accuracy"] - s["initial_eval"]["accuracy"]),
                        "train_seconds": s["wall_seconds"], "num_eval_prompts": s["num_eval_prompts"]})
    gains = [r["gain_pp"] for r in results]
    lines = ["| seed | initial acc | final acc | gain (pp) | train s |", "|---|---|---|---|---|"]
    lines += [f"| {r['seed']} | {r['initial']:.3f} | {r['final']:.3f} | {r['gain_pp']:+.1f} | {r['train_seconds']:.0f} |" for r in results]
    lines.append(f"| median | | | {statistics.median(gains):+.1f} (min {min(gains):+.1f}) | |")
    table = "\n".join(lines)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "results.md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
