"""GRPO and its variants side by side, over seeds, at the same budget of completions, on two tasks.

    .venv/bin/python scripts/compare_variants.py --seeds 0 1 2 [--max_steps 300] [--reuse]

Tasks: `addition` (the default preset, 0/1 exact-match reward) and `sorting` (graded
char_credit reward). Every arm gets the same budget of completions (`--max_completions`, default
max_steps x 128, dropped ones included): the plain arms sample 16 prompts x 8 completions per step
for max_steps steps, and DAPO, whose dynamic sampling draws more per step, stops at the step that
reaches the budget. num_iterations is 2 for all (at mu = 1 GSPO's gradient is exactly GRPO's, so
an on-policy comparison could not tell them apart). Writes results.json, results.md and
variants.png (median curves of batch reward and held-out accuracy against completions sampled)
under --out.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from run_utils import median, save_results, train_run

ARMS: dict[str, list[str]] = {
    "grpo": [],
    "dr_grpo": ["--loss_type", "dr_grpo", "--scale_rewards", "none"],
    "dapo": ["--loss_type", "dapo", "--epsilon_high", "0.28", "--dynamic_sampling", "true", "--mask_truncated_completions", "true"],
    "gspo": ["--importance_sampling_level", "sequence"],
    "reg_grpo": ["--loss_type", "reg_grpo"],
    "corpo": ["--corpo_threshold", "{corpo}", "--scale_rewards", "none"],
}
TASKS: dict[str, dict[str, list[str] | str]] = {
    "addition": {"flags": [], "corpo": "0.5"},
    "sorting": {"flags": ["--config", "configs/sorting.yaml"], "corpo": "0.6"},
}


def sampled_completions(rows: list[dict], config: dict) -> int:
    """Completions sampled, dropped ones included (runs before that counter existed logged only kept ones)."""
    g, n = config["num_generations"], config["prompts_per_step"]
    return sum(int(r["dynamic_sampling/kept_groups"] + r["dynamic_sampling/dropped_groups"]) * g
               if "dynamic_sampling/kept_groups" in r else n * g for r in rows if "reward" in r)  # a round's first step's row


def curve(rows: list[dict], key: str, initial: float | None = None) -> dict[int, float]:
    """``key`` against completions sampled so far (the budget axis), optionally starting from ``initial`` at 0."""
    points = {r["completions_sampled"]: r[key] for r in rows if r.get(key) is not None}
    return {0: initial, **points} if initial is not None else points


def median_curve(runs: list[dict], key: str, grid: list[float]) -> list[float]:
    """The median over runs of each run's curve, interpolated onto ``grid`` (runs sample at different points)."""
    import numpy as np

    values = []
    for r in runs:
        xs = sorted(r[key], key=float)
        values.append(np.interp(grid, [float(x) for x in xs], [r[key][x] for x in xs], right=np.nan))
    return list(np.nanmedian(np.array(values), axis=0))


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from grpo_lm.outputs import moving_average

    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    for row, task in enumerate(TASKS):
        for arm in ARMS:
            mine = [r for r in results if r["task"] == task and r["arm"] == arm]
            if not mine:
                continue
            budget = max(max(float(x) for x in r["reward_curve"]) for r in mine)
            grid = [budget * i / 200 for i in range(1, 201)]
            line, = axes[row][0].plot(grid, moving_average(median_curve(mine, "reward_curve", grid)), label=arm)
            egrid = sorted({float(x) for r in mine for x in r["eval_curve"]})
            axes[row][1].plot(egrid, median_curve(mine, "eval_curve", egrid), marker="o", ms=3, color=line.get_color(), label=arm)
        axes[row][0].set_title(f"{task}: batch reward (median over seeds, smoothed)", fontsize=9)
        axes[row][1].set_title(f"{task}: held-out accuracy (median over seeds)", fontsize=9)
        for ax in axes[row]:
            ax.set_xlabel("completions sampled")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds; each runs every arm on every task")
    parser.add_argument("--max_steps", type=int, default=300,
                        help="generation rounds per run, the same for every arm (each 2 optimizer steps: num_iterations 2)")
    parser.add_argument("--max_completions", type=int, default=None,
                        help="completions every arm may sample (dropped ones included); default max_steps x 16 prompts x 8")
    parser.add_argument("--eval_steps", type=int, default=100, help="held-out evaluation interval, in generation rounds")
    parser.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS), help="which arms to run")
    parser.add_argument("--reuse", action="store_true", help="keep runs that already finished")
    parser.add_argument("--out", default="benchmarks/variants", help="where the table, the JSON and the plot go")
    args = parser.parse_args()
    out = Path(args.out)
    budget = args.max_completions or args.max_steps * 16 * 8
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for task, spec in TASKS.items():
        for seed in args.seeds:
            for arm in args.arms:  # arms alternate within a seed, so machine noise hits them alike
                flags = [*spec["flags"], *(f.format(corpo=spec["corpo"]) for f in ARMS[arm]), "--seed", str(seed),
                         "--max_steps", str(2 * args.max_steps), "--max_completions", str(budget),  # optimizer steps: 2 a round
                         "--eval_steps", str(2 * args.eval_steps), "--num_iterations", "2"]
                print(f"{task} {arm} seed {seed}", flush=True)
                summary, rows = train_run(flags, Path("runs") / "variants" / f"{task}-{arm}-seed-{seed}", reuse=args.reuse)
                results.append({
                    "task": task, "arm": arm, "seed": seed, "initial_accuracy": summary["initial_eval"]["accuracy"],
                    "final_accuracy": summary["final_eval"]["accuracy"], "final_reward_mean": summary["final_eval"]["reward_mean"],
                    "completions_sampled": sampled_completions(rows, summary["config"]), "train_seconds": summary["wall_seconds"],
                    "reward_curve": curve(rows, "reward"), "eval_curve": curve(rows, "eval/accuracy", summary["initial_eval"]["accuracy"]),
                })
    lines = ["| task | arm | initial acc | final acc (median) | min-max over seeds | final mean reward (median) "
             "| completions sampled (median) | train s (median) |", "|---|---|---|---|---|---|---|---|"]
    for task in TASKS:
        for arm in args.arms:
            mine = [r for r in results if r["task"] == task and r["arm"] == arm]
            finals = [r["final_accuracy"] for r in mine]
            lines.append(f"| {task} | {arm} | {mine[0]['initial_accuracy']:.3f} | {median(finals):.3f} | {min(finals):.3f}-{max(finals):.3f} "
                         f"| {median([r['final_reward_mean'] for r in mine]):.3f} | {median([r['completions_sampled'] for r in mine]):.0f} "
                         f"| {median([r['train_seconds'] for r in mine]):.0f} |")
    table = save_results(out, lines, {"seeds": args.seeds, "max_steps": args.max_steps, "max_completions": budget, "runs": results})
    plot(results, out / "variants.png")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
