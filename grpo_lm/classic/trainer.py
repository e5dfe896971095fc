"""Classic-control training: GRPO over whole episodes, PPO with a critic, and Hybrid GRPO.

Every algorithm here ends in the same two calls as LM mode:

* the advantage of GRPO (and the group term of Hybrid GRPO) is
  :func:`grpo_lm.advantages.group_advantages` applied to one discounted Monte Carlo return per
  episode; an episode's advantage is then repeated over each of its steps, exactly as a
  completion's is repeated over its tokens;
* the policy loss is :func:`grpo_lm.losses.policy_loss`, PPO's clipped surrogate, with each
  environment step in the role of a token and the step mean of a minibatch (``loss_type="dapo"``,
  which is CleanRL's ``.mean()``) as the aggregation.

What differs per algorithm is only where the advantage comes from:

* ``grpo``: G full episodes per group from G environments (:class:`EpisodeCollector`), no critic;
* ``ppo``: fixed ``num_steps`` rollouts, a learned critic and GAE(lambda), advantages standardised
  per minibatch, a clipped value loss: CleanRL's ``ppo.py``;
* ``hybrid_grpo``: GRPO's episodes and group signal plus PPO's critic (see
  :func:`grpo_lm.classic.returns.hybrid_advantages`).

Reliability is LM mode's: checkpoints every ``save_steps`` updates that resume exactly, a checkpoint on SIGINT and
SIGTERM, and non-finite updates skipped (``max_nonfinite_steps`` in a row stop the run).

Departure from the classic-control study's code (Oliveira et al., arXiv 2511.03527), on purpose: its episode mode
weights each step by the discounted reward-to-go minus the baseline; here, by default and as in LM mode, the whole
episode's discounted return is the one number normalised within the group. ``return_type="reward_to_go"`` (opt-in)
takes the reward-to-go, with a baseline per time step (step t against step t of the group's episodes still running;
the study's mix of the two was slower on CartPole here).
"""

from __future__ import annotations

import json
import math
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import torch

from grpo_lm.advantages import EMABaseline
from grpo_lm.checkpoints import (
    StopSignals,
    check_run_dir,
    last_checkpoint_note,
    prepare_run_dir,
    resume_checkpoint,
    set_rng_state,
    write_checkpoint,
)
from grpo_lm.classic.config import ClassicConfig
from grpo_lm.classic.policy import Critic, policy_for
from grpo_lm.classic.returns import gae, hybrid_advantages
from grpo_lm.classic.rollout import EpisodeCollector, StepCollector
from grpo_lm.classic.run_log import RETURN_WINDOW, ReturnTracker, plot_learning_curve
from grpo_lm.classic.signals import episode_critic_targets, group_signal
from grpo_lm.errors import ConfigError, NonFiniteLossError, TrainingInterrupted
from grpo_lm.launch import require_single_process
from grpo_lm.losses import policy_loss
from grpo_lm.outputs import JsonlWriter, read_jsonl, write_json
from grpo_lm.trackers import TRACKER_DIRS, Tracker, check_tracker, start_tracker

RUN_FILES = ("metrics.jsonl", "summary.json", "learning_curve.png", "config.json")
# Options that shape the networks, the environments or the batches: a checkpoint only fits a run
# that has the same ones, so --resume with another value is refused rather than half-loaded.
RESUME_FIELDS = ("env_id", "algo", "hidden_sizes", "num_generations", "num_groups", "group_by", "num_envs", "normalize_observation")


class ClassicTrainer:
    """Train ``cfg.algo`` on ``cfg.env_id``; :meth:`train` writes metrics, summary and plot to ``output_dir``."""

    def __init__(self, cfg: ClassicConfig, log: Any = print):
        self.cfg, self.log = cfg, log
        # Everything that can be refused is refused before the output directory is touched, so an
        # error never leaves a half-made run, nor deletes the run that --overwrite would replace.
        check_tracker(cfg.report_to)
        # One process: its environments are vectorised in it, and N launched copies would be N runs in one directory.
        require_single_process("grpo-lm classic")
        self.output_dir = self._check_output_dir()
        torch.set_num_threads(cfg.torch_threads)
        torch.manual_seed(cfg.seed)
        self.generator = torch.Generator().manual_seed(cfg.seed)  # actions, minibatch order, gaussian baseline
        if cfg.algo == "ppo":
            self.collector: EpisodeCollector | StepCollector = StepCollector(
                cfg.env_id, num_envs=cfg.num_envs, seed=cfg.seed, normalize_observation=cfg.normalize_observation)
        else:
            self.collector = EpisodeCollector(cfg.env_id, group_size=cfg.num_generations, num_groups=cfg.num_groups,
                                              group_by=cfg.group_by, seed=cfg.seed, normalize_observation=cfg.normalize_observation)
        self._check_action_options()
        self.policy = policy_for(self.collector.observation_space, self.collector.action_space, cfg.hidden_sizes,
                                 init_log_std=cfg.init_log_std if cfg.init_log_std is not None else 0.0)
        obs_dim = int(math.prod(self.collector.observation_space.shape))  # type: ignore[attr-defined]
        self.critic = Critic(obs_dim, cfg.hidden_sizes) if cfg.algo != "grpo" else None
        self.params = list(self.policy.parameters()) + (list(self.critic.parameters()) if self.critic else [])
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.learning_rate, eps=1e-5)
        self.ema = EMABaseline(cfg.baseline_ema_decay)
        self.threshold = cfg.return_threshold if cfg.return_threshold is not None else self._env_threshold()
        self.tracker = ReturnTracker(self.threshold)
        self.env_steps = 0
        self.update = 0
        self.nonfinite_streak = 0  # updates in a row with a skipped optimizer step
        self.wall_seconds = 0.0  # training time before this process, on resume
        # The newest checkpoint that reads (its trainer_state.pt holds the networks too), before the directory is touched.
        self.resume_from, self.resume_state = resume_checkpoint(self.output_dir, log=log) if cfg.resume else (None, None)
        self._prepare_output_dir()
        self.metrics = JsonlWriter(self.output_dir / "metrics.jsonl")
        self.run_tracker = Tracker()  # report_to's, started by train()

    def _env_threshold(self) -> float | None:
        import gymnasium as gym

        return gym.spec(self.cfg.env_id).reward_threshold

    def _check_action_options(self) -> None:
        """Refuse an option the environment's action space has no use for (known only once the env is made)."""
        import gymnasium as gym

        if self.cfg.init_log_std is not None and isinstance(self.collector.action_space, gym.spaces.Discrete):
            raise ConfigError(f"init_log_std: '{self.cfg.env_id}' has a {self.collector.action_space} action space, and init_log_std "
                              "only sets the Gaussian policy of Box action spaces; drop it")

    def _check_output_dir(self) -> Path:
        """The output directory, refused (untouched) if it holds a run and neither --resume nor --overwrite is given."""
        cfg = self.cfg
        if cfg.output_dir is None:
            cfg.output_dir = str(Path("runs") / f"classic-{cfg.env_id}-{cfg.algo}-{datetime.now():%Y%m%d-%H%M%S}")
        out = Path(cfg.output_dir)
        check_run_dir(out, markers=RUN_FILES, resume=cfg.resume, overwrite=cfg.overwrite)
        return out

    def _prepare_output_dir(self) -> None:
        prepare_run_dir(self.output_dir, own=(*RUN_FILES, "final_policy.pt", *TRACKER_DIRS), overwrite=self.cfg.overwrite)

    def _checkpoint(self) -> Path:
        """Save everything the next update depends on, so a resumed run goes on as this one would have."""
        cfg = self.cfg
        state = {"update": self.update, "env_steps": self.env_steps, "wall_seconds": self.wall_seconds,
                 "run": {name: getattr(cfg, name) for name in RESUME_FIELDS},
                 "policy": self.policy.state_dict(), "critic": self.critic.state_dict() if self.critic else None,
                 "optimizer": self.optimizer.state_dict(), "generator": self.generator.get_state(),
                 "collector": self.collector.state_dict(), "tracker": self.tracker.state_dict(), "ema": self.ema.state_dict(),
                 "nonfinite_streak": self.nonfinite_streak}
        return write_checkpoint(self.output_dir, self.update, state, keep=cfg.save_total_limit)

    def _restore(self) -> None:
        """Load the checkpoint resumed from into this trainer (the metrics rows logged after it are dropped by train)."""
        assert self.resume_from is not None and self.resume_state is not None
        cfg = self.cfg
        state = self.resume_state
        if "run" not in state:
            raise ConfigError(f"resume: '{self.resume_from}' is not a classic-control checkpoint; resume it with the command that wrote it")
        for name, saved in state["run"].items():
            if getattr(cfg, name) != saved:
                raise ConfigError(f"{name}: {self.resume_from} was saved by a run with {name} {saved!r}, not {getattr(cfg, name)!r}; "
                                  "resume with the options the run started with, or use --overwrite to start again")
        self.policy.load_state_dict(state["policy"])
        if self.critic is not None:
            self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        mismatched = self.collector.load_state_dict(state["collector"])
        self.tracker.load_state_dict(state["tracker"])
        self.ema.load_state_dict(state["ema"])
        self.update, self.env_steps, self.wall_seconds = state["update"], state["env_steps"], state["wall_seconds"]
        self.nonfinite_streak = state["nonfinite_streak"]
        set_rng_state(state["rng"])
        if mismatched:
            self.log(f"resume: environments {mismatched} of {cfg.env_id} did not replay to their saved state (their dynamics use "
                     "randomness other than their seeded RNG), so they go on from the replayed one and the run will differ "
                     "from an uninterrupted one")

    # ----------------------------------------------------------------- optimisation, shared

    def optimize(self, obs: torch.Tensor, actions: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor,
                 value_targets: torch.Tensor | None = None, old_values: torch.Tensor | None = None, norm_adv: bool = False) -> dict[str, float]:
        """``num_iterations`` epochs of minibatch updates on S steps (all tensors' first dim is S).

        An optimizer step whose loss or gradient norm is NaN or inf is skipped, as LM mode does: one
        bad minibatch must not write NaN into every parameter (nor into Adam's moments).
        ``nonfinite_skipped`` counts the skipped steps, and ``nonfinite_streak`` the updates in a row
        that had one.
        """
        cfg = self.cfg
        n = obs.shape[0]
        mb_size = math.ceil(n / cfg.num_minibatches)
        totals: dict[str, float] = {}
        count = skipped = 0
        for _ in range(cfg.num_iterations):
            for idx in torch.randperm(n, generator=self.generator).split(mb_size):
                logp, entropy = self.policy.evaluate(obs[idx], actions[idx])
                adv = advantages[idx]
                if norm_adv and adv.numel() > 1:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                # Each step is a "sequence" of one token: [M, 1]; dapo = mean over the minibatch's steps.
                out = policy_loss(logp[:, None], old_logp[idx][:, None], adv, torch.ones(len(idx), 1),
                                  loss_type="dapo", epsilon=cfg.epsilon)
                loss = out.loss - cfg.ent_coef * entropy.mean()
                value_loss = 0.0
                if self.critic is not None and value_targets is not None and old_values is not None:
                    v = self.critic(obs[idx])
                    err = (v - value_targets[idx]) ** 2
                    if cfg.clip_vloss:
                        v_clipped = old_values[idx] + torch.clamp(v - old_values[idx], -cfg.epsilon, cfg.epsilon)
                        err = torch.max(err, (v_clipped - value_targets[idx]) ** 2)
                    v_loss = 0.5 * err.mean()
                    loss = loss + cfg.vf_coef * v_loss
                    value_loss = float(v_loss.detach())
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                max_norm = cfg.max_grad_norm if cfg.max_grad_norm > 0 else float("inf")
                grad_norm = float(torch.nn.utils.clip_grad_norm_(self.params, max_norm))
                if bool(torch.isfinite(loss.detach())) and math.isfinite(grad_norm):
                    self.optimizer.step()
                else:
                    skipped += 1
                    self.optimizer.zero_grad(set_to_none=True)
                for key, value in (("policy_loss", float(out.loss.detach())), ("value_loss", value_loss), ("entropy", float(entropy.mean().detach())),
                                   ("approx_kl", out.approx_kl), ("clip_fraction", out.clip_region), ("grad_norm", grad_norm)):
                    totals[key] = totals.get(key, 0.0) + value
                count += 1
        stats = {k: v / count for k, v in totals.items()}
        if self.critic is None:
            stats.pop("value_loss")
        self.nonfinite_streak = self.nonfinite_streak + 1 if skipped else 0
        return {**stats, "nonfinite_skipped": skipped}

    # ----------------------------------------------------------------- one update per algorithm

    def update_episodes(self) -> tuple[dict[str, float], int]:
        """GRPO or Hybrid GRPO: collect the groups' episodes, score them, optimise. Returns (stats, env steps)."""
        assert isinstance(self.collector, EpisodeCollector)
        batch = self.collector.collect(self.policy, self.generator)
        step_adv, stats = group_signal(batch, self.cfg, self.ema, self.generator)
        if self.cfg.algo == "hybrid_grpo":
            critic_adv, values = episode_critic_targets(batch, self.critic, self.cfg)
            stats |= self.optimize(batch.obs, batch.actions, batch.logp, hybrid_advantages(step_adv, critic_adv),
                                   value_targets=critic_adv + values, old_values=values)
        else:
            stats |= self.optimize(batch.obs, batch.actions, batch.logp, step_adv)
        for k in sorted(range(len(batch.end_steps)), key=lambda k: batch.end_steps[k]):
            self.tracker.add(self.env_steps + batch.end_steps[k], float(batch.episode_rewards(k).sum()), int(batch.lengths[k]))
        return stats, int(batch.lengths.sum())

    def update_ppo(self) -> tuple[dict[str, float], int]:
        """PPO: one rollout of num_envs x num_steps, GAE with the critic, optimise policy and critic."""
        assert isinstance(self.collector, StepCollector) and self.critic is not None
        cfg = self.cfg
        roll = self.collector.collect(self.policy, cfg.num_steps, self.generator)
        t, e = roll.rewards.shape
        with torch.no_grad():
            values = self.critic(roll.obs.view(t * e, -1)).view(t, e)
            next_values = self.critic(roll.next_obs.view(t * e, -1)).view(t, e)
        adv = gae(roll.rewards, values, next_values, roll.terminated, roll.episode_end, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda)
        flat_actions = roll.actions.reshape(t * e, *roll.actions.shape[2:])
        stats = self.optimize(roll.obs.view(t * e, -1), flat_actions, roll.logp.reshape(-1), adv.reshape(-1),
                              value_targets=(adv + values).reshape(-1), old_values=values.reshape(-1), norm_adv=cfg.norm_adv)
        for episode_return, length, at in roll.finished:
            self.tracker.add(self.env_steps + at, episode_return, length)
        return stats, t * e

    # ----------------------------------------------------------------- the loop

    def train(self) -> dict[str, Any]:
        from tqdm.auto import tqdm

        cfg = self.cfg
        if self.resume_from is not None:
            self._restore()
            if self.env_steps >= cfg.total_timesteps and (self.output_dir / "summary.json").is_file():  # else it stopped before them
                self.collector.close()
                self.log(f"Nothing to do: {self.resume_from} is the end of the run ({self.env_steps} env steps, total_timesteps "
                         f"{cfg.total_timesteps}); raise total_timesteps to train it further")
                return json.loads((self.output_dir / "summary.json").read_text())
            self.metrics.truncate_after(self.update, key="update")  # the rows after the checkpoint are produced again
            # anneal_lr's rate is computed from this run's total_timesteps at each update: a larger one decays from there.
            self.log(f"Resumed from {self.resume_from}: continuing from update {self.update} ({self.env_steps} env steps) "
                     f"to total_timesteps {cfg.total_timesteps}.")
        # The tracker first: one that cannot start stops the run before config.json marks the directory as holding one.
        self.run_tracker = start_tracker(cfg.report_to, self.output_dir, vars(cfg),
                                         resume_step=self.env_steps if self.resume_from is not None else None)
        write_json(self.output_dir / "config.json", vars(cfg))
        bar = tqdm(total=cfg.total_timesteps, initial=min(self.env_steps, cfg.total_timesteps), unit="step", disable=not cfg.progress,
                   dynamic_ncols=True)
        start = time.perf_counter() - self.wall_seconds
        try:
            with StopSignals(unit="update") as stop:
                while self.env_steps < cfg.total_timesteps:
                    if cfg.anneal_lr:
                        self.optimizer.param_groups[0]["lr"] = cfg.learning_rate * (1.0 - self.env_steps / cfg.total_timesteps)
                    t0 = time.perf_counter()
                    seen = len(self.tracker.history)
                    stats, steps = self.update_ppo() if cfg.algo == "ppo" else self.update_episodes()
                    self.update += 1
                    self.env_steps += steps
                    finished = self.tracker.history[seen:]
                    elapsed = time.perf_counter() - start
                    row = {
                        "update": self.update,
                        "env_steps": self.env_steps,
                        "episodic_return": sum(r for _, r, _ in finished) / len(finished) if finished else None,
                        "episode_length": sum(n for _, _, n in finished) / len(finished) if finished else None,
                        "episodes": len(finished),
                        "return_mean_20": self.tracker.recent_mean,
                        **stats,
                        "learning_rate": self.optimizer.param_groups[0]["lr"],
                        "sps": steps / (time.perf_counter() - t0),
                        "wall_seconds": elapsed,
                    }
                    self.metrics.write(row)
                    self.run_tracker.log(row, step=self.env_steps)
                    if self.nonfinite_streak >= cfg.max_nonfinite_steps:
                        # No checkpoint of this state: the last one written is the one to go back to.
                        where = last_checkpoint_note(self.output_dir)
                        raise NonFiniteLossError(
                            f"max_nonfinite_steps: {self.nonfinite_streak} updates in a row (through update {self.update}) had an optimizer step "
                            f"with a NaN or inf loss or gradient, each skipped, so the run stopped; {where}. Lower learning_rate, check the "
                            "environment's observations and rewards for NaN/inf, or raise max_nonfinite_steps")
                    bar.set_postfix(ret20=f"{self.tracker.recent_mean:.1f}", refresh=False)  # before update(), which draws it
                    if self.env_steps < cfg.total_timesteps:
                        bar.update(steps)
                    else:
                        # The last update finishes its episodes, so it may pass total_timesteps: the bar's total becomes
                        # the steps taken (past it, tqdm drops the total and shows "150025step"), and it is left to
                        # close() to draw, so the final state is drawn once.
                        bar.total = bar.n = self.env_steps
                    self.wall_seconds = time.perf_counter() - start
                    signum = stop.requested  # read once: a signal arriving during the save below waits for the next update
                    # The last update is saved too, so that --resume with a larger total_timesteps trains the run further.
                    if signum is not None or (cfg.save_steps and (self.update % cfg.save_steps == 0 or self.env_steps >= cfg.total_timesteps)):
                        checkpoint = self._checkpoint()
                        if signum is not None:
                            raise TrainingInterrupted(signum, self.update, checkpoint, unit="update")
        finally:
            bar.close()  # so an error message starts on a line of its own
            self.collector.close()
        return self._finish(time.perf_counter() - start)

    def _finish(self, wall_seconds: float) -> dict[str, Any]:
        cfg = self.cfg
        summary = {
            "env_id": cfg.env_id,
            "algo": cfg.algo,
            "seed": cfg.seed,
            "env_steps": self.env_steps,
            "episodes": len(self.tracker.history),
            "final_return_mean": self.tracker.recent_mean,
            "return_threshold": self.threshold,
            "env_steps_to_threshold": self.tracker.steps_to_threshold,
            "sps": self.env_steps / wall_seconds,
            "wall_seconds": wall_seconds,
        }
        write_json(self.output_dir / "summary.json", summary)
        torch.save({"policy": self.policy.state_dict(), **({"critic": self.critic.state_dict()} if self.critic else {})},
                   self.output_dir / "final_policy.pt")
        plot_learning_curve(read_jsonl(self.output_dir / "metrics.jsonl"), self.tracker.history, self.output_dir / "learning_curve.png",
                            threshold=self.threshold, title=f"{cfg.algo} on {cfg.env_id} (seed {cfg.seed})")
        hit = summary["env_steps_to_threshold"]
        self.run_tracker.finish()
        self.log(f"{cfg.algo} on {cfg.env_id}: last-{RETURN_WINDOW} mean return {summary['final_return_mean']:.1f}, "
                 f"threshold {self.threshold} {'reached at ' + str(hit) + ' env steps' if hit else 'not reached'}; "
                 f"{self.env_steps} steps in {wall_seconds:.0f} s ({summary['sps']:.0f} steps/s). Outputs in {self.output_dir}/")
        return summary
