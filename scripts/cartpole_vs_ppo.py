"""The classic-control preset over seeds: GRPO on CartPole-v1 beside PPO with the rl-zoo settings.

    .venv/bin/python scripts/cartpole_vs_ppo.py --seeds 0 1 2 3 4 [--jobs 1]

Runs `grpo-lm classic --config configs/classic/cartpole.yaml` (GRPO, no critic) and
`--config configs/classic/cartpole_ppo.yaml` (PPO with Stable-Baselines3 rl-zoo's CartPole
hyperparameters) for each seed, and reports per seed the env steps at which the mean of the last
20 episode returns first reached 475, the final last-20 mean, and steps per second. The anchor
to beat (SB3 PPO, rl-zoo settings, one core of this machine): about 37k-42k env steps at about
4,600 steps/s. `--jobs 1` (the default) keeps the steps/s figures those of one core with nothing
beside it. Writes results.json, results.md and curves.png under --out.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

from run_utils import classic_run, median, save_results

ARMS = {"grpo": "configs/classic/cartpole.yaml", "ppo (rl-zoo)": "configs/classic/cartpole_ppo.yaml"}


def plot(results: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for (arm, runs), color in zip(results.items(), ("tab:blue", "tab:orange")):
        for i, r in enumerate(runs):
            steps, returns = zip(*r["curve"])
            ax.plot(steps, returns, color=color, lw=1, alpha=0.7, label=arm if i == 0 else None)
    ax.axhline(475, ls="--", color="grey", lw=1, label="threshold 475")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean return, last 20 episodes")
    ax.set_title("CartPole-v1: GRPO preset vs PPO (rl-zoo), one line per seed", fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--runs", type=Path, default=Path("runs/cartpole_vs_ppo"))
    parser.add_argument("--out", type=Path, default=Path("benchmarks/cartpole"))
    args = parser.parse_args()
    results: dict[str, list[dict]] = {}
    start = time.time()
    for arm, config in ARMS.items():
        for seed in args.seeds:
            r = classic_run(["--config", config, "--seed", str(seed)], args.runs / arm.split()[0] / f"seed{seed}")
            results.setdefault(arm, []).append(r)
            print(f"[{time.time() - start:4.0f}s] {arm} seed {seed}: threshold at {r['env_steps_to_threshold']}, "
                  f"final {r['final_return_mean']:.1f}, {r['sps']:,.0f} steps/s", flush=True)
    lines = ["| arm | seed | env steps to 475 | final return (last 20) | steps/s | wall s |", "|---|---|---|---|---|---|"]
    for arm, runs in results.items():
        for r in runs:
            lines.append(f"| {arm} | {r['seed']} | {r['env_steps_to_threshold'] or 'not reached'} | {r['final_return_mean']:.1f} "
                         f"| {r['sps']:,.0f} | {r['wall_seconds']:.1f} |")
        hits = [r["env_steps_to_threshold"] for r in runs if r["env_steps_to_threshold"] is not None]
        lines.append(f"| **{arm}** | median | **{median(hits):,.0f}** ({len(hits)}/{len(runs)} reached) | "
                     f"{median([r['final_return_mean'] for r in runs]):.1f} | {statistics.mean(r['sps'] for r in runs):,.0f} | |")
    args.out.mkdir(parents=True, exist_ok=True)
    print(save_results(args.out, lines, {"seeds": args.seeds, "configs": ARMS, "results": results}))
    plot(results, args.out / "curves.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
