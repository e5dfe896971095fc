"""The classic-control study's ablations (Oliveira et al., arXiv 2511.03527), rerun with `grpo-lm classic`.

    .venv/bin/python scripts/reproduce_classic_study.py                       # CartPole + Acrobot, 5 seeds
    .venv/bin/python scripts/reproduce_classic_study.py --envs HalfCheetah-v5 Humanoid-v5 --seeds 0 1 2   # needs .[mujoco]

Each ablation changes one thing from the default GRPO preset (G = 8, gamma = 0.99, group-mean
baseline, episodes grouped as they come, i.e. mixed start states):

* group_size: G in {8, 16, 32, 64}
* gamma:      gamma in {0.9, 0.95, 0.99, 1}
* baseline:   group mean, bias-corrected EMA, random Gaussian, none (the last three scale by the
              batch std, as the study's code does)
* grouping:   batch (mixed start states) vs start_state (the G episodes share one reset seed)
* ppo:        GRPO beside PPO with a critic (CleanRL's ppo.py defaults) and Hybrid GRPO (the preset plus a critic)

Runs that two ablations share (the default preset is in all of them) are run once. Each run is a
`grpo-lm classic` subprocess on one torch thread, `--jobs` at a time; a finished run is reused
(delete --runs to start over). Writes results.json (per-seed summaries and curves), results.md
(mean +- std of the final last-20 return and of steps to the threshold, with hits out of seeds)
and one plot per ablation under --out.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from run_utils import classic_run, save_results

ENV_BUDGET = {"CartPole-v1": 150_000, "Acrobot-v1": 200_000, "MountainCarContinuous-v0": 300_000,
              "HalfCheetah-v5": 1_000_000, "Humanoid-v5": 1_000_000}
# Continuous control gets running observation normalisation, as CleanRL's continuous PPO does.
ENV_FLAGS = {"MountainCarContinuous-v0": ["--normalize_observation", "true"],
             "HalfCheetah-v5": ["--normalize_observation", "true"], "Humanoid-v5": ["--normalize_observation", "true"]}
PPO_FLAGS = ["--algo", "ppo", "--learning_rate", "2.5e-4", "--num_envs", "8", "--num_steps", "128", "--num_minibatches", "4",
             "--num_iterations", "4", "--ent_coef", "0.01", "--gae_lambda", "0.95"]

# ablation -> {arm label: flags}; "G=8", "gamma=0.99", "group_mean", "batch" and "grpo" are the default preset.
ABLATIONS: dict[str, dict[str, list[str]]] = {
    "group_size": {f"G={g}": ["--num_generations", str(g)] for g in (8, 16, 32, 64)},
    "gamma": {f"gamma={g}": ["--gamma", str(g)] for g in (0.9, 0.95, 0.99, 1.0)},
    "baseline": {"group_mean": [], **{b: ["--baseline", b, "--scale_rewards", "batch"] for b in ("ema", "gaussian", "none")}},
    "grouping": {"batch": [], "start_state": ["--group_by", "start_state"]},
    "ppo": {"grpo": [], "ppo": PPO_FLAGS, "hybrid_grpo": ["--algo", "hybrid_grpo"]},
}
DEFAULT_FLAGS = {"--num_generations": "8", "--gamma": "0.99"}


def run_key(flags: list[str]) -> str:
    """A name for a configuration that ignores flags equal to the defaults, so shared runs are run once."""
    pairs = [(k, v) for k, v in zip(flags[::2], flags[1::2]) if DEFAULT_FLAGS.get(k) != v]
    return "default" if not pairs else "_".join(f"{k.lstrip('-')}={v}" for k, v in pairs)


def run_one(env_id: str, flags: list[str], seed: int, run_dir: Path) -> dict[str, Any]:
    budget = ["--total_timesteps", str(ENV_BUDGET.get(env_id, 200_000))]
    return classic_run(["--env_id", env_id, "--seed", str(seed), *budget, *ENV_FLAGS.get(env_id, []), *flags], run_dir)


def mean_std(values: list[float]) -> str:
    if not values:
        return "-"
    sd = statistics.pstdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.1f} ± {sd:.1f}"


def table(results: dict[str, dict[str, list[dict]]], envs: list[str]) -> list[str]:
    lines = ["| env | ablation | arm | final return (last 20), mean ± std | steps to threshold, mean ± std (hits) | sps |",
             "|---|---|---|---|---|---|"]
    for env_id in envs:
        for ablation, arms in ABLATIONS.items():
            for arm, flags in arms.items():
                runs = results[env_id].get(run_key(flags), [])
                if not runs:
                    continue
                hits = [r["env_steps_to_threshold"] for r in runs if r["env_steps_to_threshold"] is not None]
                finals = [r["final_return_mean"] for r in runs]
                sps = statistics.mean(r["sps"] for r in runs)
                steps = f"{mean_std(hits)} ({len(hits)}/{len(runs)})" if hits else f"- (0/{len(runs)})"
                lines.append(f"| {env_id} | {ablation} | {arm} | {mean_std(finals)} | {steps} | {sps:,.0f} |")
    return lines


def plot(results: dict[str, dict[str, list[dict]]], envs: list[str], out: Path) -> None:
    """One figure per ablation: mean (over seeds) of the last-20 return against env steps, one panel per env."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.ticker import FuncFormatter

    for ablation, arms in ABLATIONS.items():
        fig, axes = plt.subplots(1, len(envs), figsize=(5.2 * len(envs), 3.8), squeeze=False)
        for ax, env_id in zip(axes[0], envs):
            for arm, flags in arms.items():
                runs = results[env_id].get(run_key(flags), [])
                if not runs:
                    continue
                grid = np.linspace(0, ENV_BUDGET.get(env_id, 200_000), 60)
                curves = np.array([np.interp(grid, *zip(*r["curve"]), left=np.nan) for r in runs if r["curve"]])
                with warnings.catch_warnings():  # grid points before any run's first episode are all-NaN
                    warnings.simplefilter("ignore", RuntimeWarning)
                    mean, sd = np.nanmean(curves, axis=0), np.nanstd(curves, axis=0)
                (line,) = ax.plot(grid, mean, lw=1.6, label=f"{arm} ({len(runs)} seeds)")
                ax.fill_between(grid, mean - sd, mean + sd, color=line.get_color(), alpha=0.15)
            threshold = next((r["return_threshold"] for runs in results[env_id].values() for r in runs), None)
            if threshold is not None:
                ax.axhline(threshold, ls="--", lw=1, color="grey")
            ax.set_title(env_id)
            ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:.0f}k"))
            ax.set_xlabel("environment steps")
            ax.set_ylabel("mean return, last 20 episodes")
            ax.legend(fontsize=7, loc="lower right")
            ax.grid(alpha=0.3)
        fig.suptitle(f"classic-control study, ablation: {ablation} (mean ± std over seeds)", fontsize=10)
        fig.tight_layout()
        fig.savefig(out / f"{ablation}.png", dpi=110)
        plt.close(fig)


def main() -> int:
    global ABLATIONS
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=["CartPole-v1", "Acrobot-v1"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--ablations", nargs="+", default=list(ABLATIONS), choices=list(ABLATIONS))
    parser.add_argument("--total_timesteps", type=int, default=None, help="override every env's budget (ENV_BUDGET)")
    parser.add_argument("--jobs", type=int, default=2, help="runs at once (each uses one core)")
    parser.add_argument("--runs", type=Path, default=Path("runs/classic_study"), help="where the individual runs go")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/classic_study"), help="where the table, JSON and plots go")
    args = parser.parse_args()
    if args.total_timesteps:
        ENV_BUDGET.update({env_id: args.total_timesteps for env_id in args.envs})
    ABLATIONS = {k: v for k, v in ABLATIONS.items() if k in args.ablations}
    jobs = []
    for env_id in args.envs:
        keys = {run_key(flags): flags for arms in ABLATIONS.values() for flags in arms.values()}
        jobs += [(env_id, key, flags, seed) for key, flags in keys.items() for seed in args.seeds]
    results: dict[str, dict[str, list[dict]]] = {env_id: {} for env_id in args.envs}
    start = time.time()

    def work(job: tuple[str, str, list[str], int]) -> tuple[str, str, dict[str, Any]]:
        env_id, key, flags, seed = job
        return env_id, key, run_one(env_id, flags, seed, args.runs / env_id / key / f"seed{seed}")

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        for done, (env_id, key, result) in enumerate(pool.map(work, jobs), 1):
            results[env_id].setdefault(key, []).append(result)
            hit = result["env_steps_to_threshold"]
            print(f"[{done}/{len(jobs)} {time.time() - start:5.0f}s] {env_id} {key} seed {result['seed']}: "
                  f"final {result['final_return_mean']:.1f}, threshold at {hit}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    lines = table(results, args.envs)
    print(save_results(args.out, lines, {"envs": args.envs, "seeds": args.seeds, "budget": {e: ENV_BUDGET.get(e, 200_000) for e in args.envs},
                                         "results": results}))
    plot(results, args.envs, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
