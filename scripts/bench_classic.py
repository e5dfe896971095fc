"""Our GRPO and PPO against Stable-Baselines3's PPO on CartPole-v1, side by side in one run.

    .venv/bin/pip install -e '.[bench]'
    .venv/bin/python scripts/bench_classic.py

Per seed (default 0-9) the four arms run one after another (then the next seed), one process at a
time and one torch thread each, so machine noise hits them alike:

* ours GRPO: `grpo-lm classic --config configs/classic/cartpole_reward_to_go.yaml` (no critic;
  per-step returns against a per-time-step group baseline), the headline `ours_grpo`;
* ours GRPO, episode returns: `grpo-lm classic --config configs/classic/cartpole.yaml` (the
  overview's GRPO and the command's defaults: one return per episode), `ours_grpo_episode`;
* ours PPO:  `grpo-lm classic --config configs/classic/cartpole_ppo.yaml` (rl-zoo settings);
* SB3 PPO:   `stable_baselines3.PPO("MlpPolicy")` with rl-baselines3-zoo's CartPole-v1 settings
  (8 envs, n_steps 32, batch 256, 20 epochs, gamma 0.98, GAE lambda 0.8, lr and clip range
  annealed linearly from 1e-3 and 0.2, no entropy bonus), 100k steps.

For each it reports the env steps at which the mean of the last 20 episode returns first reached
475, and env steps per second (steps over the training wall time, start-up excluded), with the
medians and the ratios ours / SB3. Writes benchmarks/classic.json, benchmarks/classic.md and the
learning curves of every seed, benchmarks/classic.png.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

from run_utils import classic_run, median_steps_to_threshold

THRESHOLD = 475.0
WINDOW = 20


def sb3_ppo(seed: int, total_timesteps: int) -> dict[str, Any]:
    """SB3 PPO with the rl-zoo CartPole-v1 hyperparameters; the env step at which the last-20 mean first reached 475."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(1)

    def linear(start: float):  # rl-zoo's lin_<start>: SB3 passes the remaining fraction, 1 -> 0
        return lambda remaining: remaining * start

    class Threshold(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.recent: deque[float] = deque(maxlen=WINDOW)
            self.hit: int | None = None
            self.curve: list[tuple[int, float]] = []  # (env step, last-20 mean) at every finished episode

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    self.recent.append(float(info["episode"]["r"]))
                    self.curve.append((int(self.num_timesteps), sum(self.recent) / len(self.recent)))
                    if self.hit is None and len(self.recent) == WINDOW and sum(self.recent) / WINDOW >= THRESHOLD:
                        self.hit = int(self.num_timesteps)
            return True

    env = make_vec_env("CartPole-v1", n_envs=8, seed=seed)
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=256, n_epochs=20, gamma=0.98, gae_lambda=0.8, ent_coef=0.0,
                learning_rate=linear(1e-3), clip_range=linear(0.2), seed=seed, device="cpu", verbose=0)
    callback = Threshold()
    start = time.perf_counter()
    model.learn(total_timesteps=total_timesteps, callback=callback)
    wall = time.perf_counter() - start
    stride = max(1, len(callback.curve) // 100)  # about 100 points, as classic_run keeps of ours
    return {"seed": seed, "env_steps_to_threshold": callback.hit, "final_return_mean": statistics.mean(callback.recent),
            "sps": model.num_timesteps / wall, "wall_seconds": wall, "env_steps": int(model.num_timesteps),
            "curve": callback.curve[::stride]}


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians over the seeds; a seed that never reached the threshold sorts after every one that did."""
    hits = [r["env_steps_to_threshold"] for r in runs if r["env_steps_to_threshold"] is not None]
    return {"median_env_steps_to_threshold": median_steps_to_threshold([r["env_steps_to_threshold"] for r in runs]),
            "reached": f"{len(hits)}/{len(runs)}",
            "sps": statistics.median(r["sps"] for r in runs), "sps_min": min(r["sps"] for r in runs),
            "sps_max": max(r["sps"] for r in runs),
            "runs": [{k: r[k] for k in ("seed", "env_steps_to_threshold", "final_return_mean", "sps", "wall_seconds")} for r in runs]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=list(range(10)))
    parser.add_argument("--sb3_timesteps", type=int, default=100_000, help="SB3's budget (rl-zoo: 1e5)")
    parser.add_argument("--extra_flags", nargs=argparse.REMAINDER, default=[],
                        help="appended to both `grpo-lm classic` commands (the smoke test shortens the runs this way)")
    parser.add_argument("--runs", type=Path, default=Path("runs/bench_classic"))
    parser.add_argument("--out", type=Path, default=Path("benchmarks"))
    args = parser.parse_args()
    arms: dict[str, list[dict[str, Any]]] = {"ours_grpo": [], "ours_grpo_episode": [], "ours_ppo": [], "sb3_ppo": []}
    configs = {"ours_grpo": "configs/classic/cartpole_reward_to_go.yaml", "ours_grpo_episode": "configs/classic/cartpole.yaml",
               "ours_ppo": "configs/classic/cartpole_ppo.yaml"}
    for seed in args.seeds:
        for arm in arms:
            if arm == "sb3_ppo":
                result = sb3_ppo(seed, args.sb3_timesteps)
            else:  # a fresh run each time: a reused one would carry another run's timing
                run_dir = args.runs / arm / f"seed{seed}"
                (run_dir / "summary.json").unlink(missing_ok=True)
                result = classic_run(["--config", configs[arm], "--seed", str(seed), *args.extra_flags], run_dir)
            arms[arm].append(result)
            print(f"seed {seed} {arm}: threshold at {result['env_steps_to_threshold']}, {result['sps']:,.0f} steps/s", flush=True)
    results = {arm: summarise(runs) for arm, runs in arms.items()}

    def ratio(key: str, a: str, b: str = "sb3_ppo") -> float | None:
        x, y = results[a][key], results[b][key]
        return x / y if x and y else None

    results |= {"ratio_steps_to_threshold_grpo_over_sb3": ratio("median_env_steps_to_threshold", "ours_grpo"),
                "ratio_steps_to_threshold_grpo_episode_over_sb3": ratio("median_env_steps_to_threshold", "ours_grpo_episode"),
                "ratio_steps_to_threshold_ppo_over_sb3": ratio("median_env_steps_to_threshold", "ours_ppo"),
                "ratio_sps_grpo_over_sb3": ratio("sps", "ours_grpo"), "ratio_sps_grpo_episode_over_sb3": ratio("sps", "ours_grpo_episode"),
                "ratio_sps_ppo_over_sb3": ratio("sps", "ours_ppo"),
                "seeds": args.seeds, "date": time.strftime("%Y-%m-%d")}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "classic.json").write_text(json.dumps(results, indent=2) + "\n")
    lines = ["| arm | median env steps to 475 (reached) | env steps/s, median (min-max) | steps ratio vs SB3 | steps/s ratio vs SB3 |",
             "|---|---|---|---|---|"]
    for arm, label in (("ours_grpo", "ours, GRPO reward-to-go preset"), ("ours_grpo_episode", "ours, GRPO episode-return preset"),
                       ("ours_ppo", "ours, PPO (rl-zoo settings)"), ("sb3_ppo", "SB3 PPO (rl-zoo settings)")):
        r = results[arm]
        steps = f"{r['median_env_steps_to_threshold']:,.0f}" if r["median_env_steps_to_threshold"] else "-"
        rs = ratio("median_env_steps_to_threshold", arm) if arm != "sb3_ppo" else 1.0
        rp = ratio("sps", arm) if arm != "sb3_ppo" else 1.0
        lines.append(f"| {label} | {steps} ({r['reached']}) | {r['sps']:,.0f} ({r['sps_min']:,.0f}-{r['sps_max']:,.0f}) "
                     f"| {f'{rs:.2f}' if rs else '-'} | {f'{rp:.2f}' if rp else '-'} |")
    lines += ["", "A seed that never reached 475 counts as slower than every one that did; the median is taken over all seeds.", "",
              "![last-20 mean return against env steps, every seed of every arm](classic.png)"]
    table = "\n".join(lines)
    (args.out / "classic.md").write_text(table + "\n")
    plot_curves(arms, args.out / "classic.png")
    print(table)
    return 0


def plot_curves(arms: dict[str, list[dict[str, Any]]], path: Path) -> None:
    """The mean of the last 20 returns against env steps: one thin line per seed, one colour per arm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for (arm, runs), colour in zip(arms.items(), ("tab:green", "tab:olive", "tab:blue", "tab:red")):
        for i, run in enumerate(runs):
            steps, means = zip(*run["curve"]) if run["curve"] else ((), ())
            ax.plot(steps, means, lw=0.9, alpha=0.55, color=colour, label=arm if i == 0 else None)
    ax.axhline(THRESHOLD, ls="--", lw=1, color="black", label=f"threshold {THRESHOLD:g}")
    ax.set_xlim(0, 100_000)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"mean return of the last {WINDOW} episodes")
    ax.set_title("CartPole-v1, every seed of every arm")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
