"""Multi-turn environments over seeds: tool_addition with and without its tool, and guess_number, before and after RL.

    GRPO_LM_CACHE=... OMP_NUM_THREADS=1 .venv/bin/python scripts/environments_study.py --seeds 0 1 2 [--max_steps 40]
        [--guess_steps 200] [--reuse]

Arms (configs/tool_addition.yaml at --max_steps, configs/guess_number.yaml at --guess_steps):
- ``tool``: tool_addition with its ``add`` tool;
- ``no_tool``: the same task, data and warm-started model, in :class:`NoToolAddition`, whose tool list is empty, so a
  tool call observes ``[error: no tool 'add'; ...]`` and only a direct answer can be right;
- ``guess``: guess_number.
Each run's held-out greedy episodes before and after (accuracy, tool calls, turns) and its sampled tool-call rate per
step are written to results.json, results.md and environments.png under --out; the table is printed.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from grpo_lm.lm.environments import ToolEnvironment  # noqa: E402


class NoToolAddition(ToolEnvironment):
    """tool_addition without the tool: every tool call is an error, and the reward is the direct answer's."""

    tools = ()


ARMS = {
    "tool": ["--config", "configs/tool_addition.yaml"],
    "no_tool": ["--config", "configs/tool_addition.yaml", "--environment", f"{Path(__file__).resolve()}:NoToolAddition"],
    "guess": ["--config", "configs/guess_number.yaml"],
}


def run_arm(arm: str, seed: int, args: argparse.Namespace) -> dict:
    from run_utils import train_run

    run_dir = Path(args.runs) / f"{arm}-seed{seed}"
    steps = args.guess_steps if arm == "guess" else args.max_steps
    flags = [*ARMS[arm], "--seed", str(seed), "--max_steps", str(steps), "--eval_steps", str(steps // 2),
             "--num_eval_prompts", str(args.num_eval_prompts)]
    summary, rows = train_run(flags, run_dir, reuse=args.reuse)
    before, after = summary["initial_eval"], summary["final_eval"]
    return {"arm": arm, "seed": seed, "before": before, "after": after, "wall_seconds": summary["wall_seconds"],
            "sampled_tool_calls": [r["tool_calls/mean"] for r in rows], "sampled_turns": [r["turns/mean"] for r in rows],
            "run_dir": str(run_dir)}


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for k, arm in enumerate(("tool", "no_tool")):
        runs = [r for r in results if r["arm"] == arm]
        for r in runs:
            axes[0].plot([2 * k, 2 * k + 1], [r["before"]["accuracy"], r["after"]["accuracy"]], "o-", color=f"C{k}", alpha=0.7)
            axes[1].plot(range(1, len(r["sampled_tool_calls"]) + 1), r["sampled_tool_calls"], color=f"C{k}", alpha=0.7,
                         label=arm if r is runs[0] else None)
    axes[0].set_xticks([0, 1, 2, 3], ["tool\nbefore", "tool\nafter", "no tool\nbefore", "no tool\nafter"])
    axes[0].set_ylabel("held-out accuracy (greedy)")
    axes[0].set_title("tool_addition")
    axes[1].set_xlabel("step")
    axes[1].set_ylabel("sampled tool calls per episode")
    axes[1].legend()
    axes[1].set_title("tool use during RL")
    for r in (r for r in results if r["arm"] == "guess"):
        axes[2].plot([0, 1], [r["before"]["turns/mean"], r["after"]["turns/mean"]], "o-", color="C2", alpha=0.7)
    axes[2].set_xticks([0, 1], ["before", "after"])
    axes[2].set_ylabel("held-out turns per episode (greedy)")
    axes[2].set_title("guess_number")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    from run_utils import save_results

    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--max_steps", type=int, default=40, help="steps of the two tool_addition arms")
    p.add_argument("--guess_steps", type=int, default=200, help="steps of guess_number, which needs more to move")
    p.add_argument("--num_eval_prompts", type=int, default=200)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--runs", default="runs/environments_study")
    p.add_argument("--out", default="benchmarks/environments")
    p.add_argument("--reuse", action="store_true")
    args = p.parse_args()
    # The first run of each task builds and caches its warm-started model; the other seeds wait for it.
    first = [("guess", args.seeds[0]), ("tool", args.seeds[0])]
    rest = [(a, s) for s in args.seeds for a in ("tool", "no_tool", "guess") if (a, s) not in first]
    with ThreadPoolExecutor(args.workers) as pool:
        results = list(pool.map(lambda job: run_arm(*job, args), first))
        results += list(pool.map(lambda job: run_arm(*job, args), rest))
    results.sort(key=lambda r: (r["arm"], r["seed"]))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["| arm | seed | accuracy before → after | tool calls before → after | turns before → after | sampled tool calls, step 1 → last | s |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        b, a = r["before"], r["after"]
        lines.append(f"| {r['arm']} | {r['seed']} | {b['accuracy']:.3f} → {a['accuracy']:.3f} | {b['tool_calls/mean']:.2f} → "
                     f"{a['tool_calls/mean']:.2f} | {b['turns/mean']:.2f} → {a['turns/mean']:.2f} | {r['sampled_tool_calls'][0]:.2f} → "
                     f"{r['sampled_tool_calls'][-1]:.2f} | {r['wall_seconds']:.0f} |")
    payload = {"max_steps": args.max_steps, "guess_steps": args.guess_steps, "num_eval_prompts": args.num_eval_prompts, "results": results}
    print(save_results(out, lines, payload))
    plot(results, out / "environments.png")


if __name__ == "__main__":
    main()
