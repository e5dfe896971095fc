"""Is there a GRPO setting that reaches CartPole's threshold in fewer env steps than the preset?

    .venv/bin/python scripts/sweep_cartpole_grpo.py --seeds 0 1 2 3 4 --jobs 2
    .venv/bin/python scripts/sweep_cartpole_grpo.py --config configs/classic/cartpole_reward_to_go.yaml \
        --learning_rates 1e-3 1.5e-3 3e-3 --iterations 10 20 --group_sizes 8 --seeds 100 101 102 103 104 105 106 107 108 109

A grid around a preset (default `configs/classic/cartpole.yaml`): learning rate x num_iterations
(epochs per batch) x num_generations (episodes per group, one environment each), every other
setting the preset's. Per setting it reports the median env steps at which the last-20 mean return
first reached 475 (a seed that never does counts as not reached, and sorts last), how many seeds
reached it, and the final last-20 means. Runs use one torch thread each, so ``--jobs 2`` fills two
cores. Writes sweep.json and sweep.md under --out. Tune on other seeds than the benchmark's
(bench_classic.py runs 0-9), or the benchmark measures the tuning's luck.
"""

from __future__ import annotations

import argparse
import itertools
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from run_utils import classic_run, median_steps_to_threshold


def run(config: Path, setting: tuple[float, int, int], seed: int, runs: Path) -> dict[str, Any]:
    lr, iterations, g = setting
    flags = ["--config", str(config), "--learning_rate", str(lr), "--num_iterations", str(iterations),
             "--num_generations", str(g), "--seed", str(seed), "--save_steps", "0"]
    return classic_run(flags, runs / config.stem / f"lr{lr}_it{iterations}_g{g}_seed{seed}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, default=Path("configs/classic/cartpole.yaml"), help="the preset the grid varies")
    parser.add_argument("--learning_rates", type=float, nargs="+", default=[7e-4, 1.5e-3, 3e-3])
    parser.add_argument("--iterations", type=int, nargs="+", default=[4, 10], help="num_iterations values")
    parser.add_argument("--group_sizes", type=int, nargs="+", default=[4, 8], help="num_generations values")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="seeds per setting")
    parser.add_argument("--jobs", type=int, default=2, help="runs at once (one torch thread each)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/cartpole"), help="folder for sweep.json and sweep.md")
    parser.add_argument("--runs", type=Path, default=Path("runs/sweep_cartpole_grpo"), help="run folders (a finished one is reused)")
    args = parser.parse_args()
    settings = list(itertools.product(args.learning_rates, args.iterations, args.group_sizes))
    jobs = [(s, seed) for s in settings for seed in args.seeds]
    with ThreadPoolExecutor(args.jobs) as pool:
        summaries = list(pool.map(lambda job: run(args.config, *job, args.runs), jobs))
    table: dict[tuple[float, int, int], list[dict[str, Any]]] = {}
    for (setting, _), summary in zip(jobs, summaries):
        table.setdefault(setting, []).append(summary)
    rows = []
    for (lr, iterations, g), runs in table.items():
        steps = [r["env_steps_to_threshold"] for r in runs]
        reached = [s for s in steps if s is not None]
        med = median_steps_to_threshold(steps)
        rows.append({"learning_rate": lr, "num_iterations": iterations, "num_generations": g, "median_env_steps_to_threshold": med,
                     "reached": len(reached), "seeds": len(runs), "final_return_mean": [round(r["final_return_mean"]) for r in runs]})
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "sweep.json").write_text(json.dumps({"config": str(args.config), "seeds": args.seeds, "settings": rows}, indent=2) + "\n")
    lines = [f"GRPO on CartPole-v1 around `{args.config}`, seeds {args.seeds}, 150k steps each.", "",
             "| learning_rate | num_iterations | num_generations | median env steps to 475 | reached | final last-20 means |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        med = r["median_env_steps_to_threshold"]
        lines.append(f"| {r['learning_rate']:g} | {r['num_iterations']} | {r['num_generations']} | "
                     f"{'not reached' if med is None else f'{med:,.0f}'} | {r['reached']}/{r['seeds']} | "
                     f"{', '.join(map(str, r['final_return_mean']))} |")
    (args.out / "sweep.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
