"""Every option of ``grpo-lm classic``: GRPO, PPO or Hybrid GRPO on a gymnasium environment.

The defaults are the CartPole-v1 preset, tuned on this project's 2-core machine (see the README's
classic-control section for the measurements). Where a concept exists in LM mode the name is the
same (``num_generations``, ``scale_rewards``, ``baseline``, ``epsilon``, ``num_iterations``), so the
two modes read alike. Where it is PPO's, the name is CleanRL's (``num_envs``, ``num_steps``,
``gae_lambda``, ``ent_coef``, ``vf_coef``).
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from typing import Literal

from grpo_lm.advantages import BASELINES, SCALES
from grpo_lm.errors import ConfigError

ALGOS: tuple[str, ...] = ("grpo", "ppo", "hybrid_grpo")
RETURN_TYPES: tuple[str, ...] = ("episode", "reward_to_go")


@dataclass
class ClassicConfig:
    """Options of ``grpo-lm classic``; a ``# --- Title ---`` comment heads each --help section."""

    # --- environment and algorithm ---
    env_id: str = "CartPole-v1"
    """Any registered gymnasium environment id with a Box observation space and a Discrete or Box action space (MuJoCo ids need the `mujoco` extra)."""
    algo: Literal["grpo", "ppo", "hybrid_grpo"] = "grpo"
    """grpo = group-relative advantages from G full episodes, no critic; ppo = learned critic with GAE over fixed-length rollouts; hybrid_grpo = the group signal plus a critic (Sane 2025)."""
    seed: int = 0
    """Seed for initialisation, action sampling and the environments' reset seeds; the same seed gives the same run."""
    total_timesteps: int = 150_000
    """Environment steps to train for (the update that crosses it is finished)."""

    # --- returns and group advantages ---
    num_generations: int = 8
    """G: episodes per group, whose returns are normalised together (grpo, hybrid_grpo)."""
    num_groups: int = 1
    """Groups per update; each update runs num_groups * num_generations environments for one full episode each."""
    group_by: Literal["batch", "start_state"] = "batch"
    """batch = every episode starts from its own random state, as in the classic-control study; start_state = the G environments of a group are reset with one seed, so they share a start state, like G completions of one prompt."""
    gamma: float = 0.99
    """Discount of the Monte Carlo return sum_t gamma^t r_t (1 = the undiscounted return); PPO's and the critic's discount too."""
    return_type: Literal["episode", "reward_to_go"] = "episode"
    """grpo: episode = one discounted return per episode, normalised within the group and given to each of its steps (the overview's GRPO); reward_to_go = each step's discounted return from that step on, normalised against the same time step of the group's episodes still running then (a per-time-step group baseline)."""
    scale_rewards: Literal["group", "batch", "none"] = "group"
    """Divide centred returns by the std of each group (GRPO), of the whole update, or not at all."""
    unbiased_std: bool = False
    """Use the sample std (1/(G-1)) instead of the population std (1/G)."""
    baseline: Literal["group_mean", "ema", "gaussian", "none"] = "group_mean"
    """What is subtracted from each return: the group mean (GRPO), a bias-corrected EMA of past update means, a draw from N(group mean, group std), or nothing. All but group_mean need scale_rewards batch or none."""
    baseline_ema_decay: float = 0.9
    """Decay of the ema baseline (the study's 0.9)."""

    # --- PPO and the critic ---
    num_envs: int = 8
    """PPO: parallel environments of the rollout."""
    num_steps: int = 128
    """PPO: steps per environment per rollout; the batch is num_envs * num_steps."""
    gae_lambda: float = 0.95
    """PPO and hybrid_grpo: lambda of generalised advantage estimation."""
    vf_coef: float = 0.5
    """PPO and hybrid_grpo: weight of the critic's squared-error loss."""
    clip_vloss: bool = True
    """PPO and hybrid_grpo: clip the critic's change per update to +-epsilon, as CleanRL."""
    norm_adv: bool = True
    """PPO: standardise the advantages within each minibatch, as CleanRL."""

    # --- policy and optimisation ---
    hidden_sizes: list[int] = field(default_factory=lambda: [64, 64])
    """Widths of the tanh MLP hidden layers of the policy (and the critic)."""
    init_log_std: float | None = None
    """Initial log std of the Gaussian policy (Box action spaces only); default 0, i.e. std 1."""
    normalize_observation: bool = False
    """Keep a running mean/std of observations per environment and feed the policy standardised, clipped ones (CleanRL does this for continuous control)."""
    learning_rate: float = 7e-4
    """Adam learning rate."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over total_timesteps, as CleanRL."""
    num_iterations: int = 4
    """Epochs of optimisation over each update's batch of steps."""
    num_minibatches: int = 4
    """Minibatches each epoch is split into."""
    epsilon: float = 0.2
    """Clip of the probability ratio, [1 - epsilon, 1 + epsilon]."""
    ent_coef: float = 0.01
    """Weight of the entropy bonus."""
    max_grad_norm: float = 0.5
    """Clip the global gradient norm to this value; 0 turns clipping off."""
    max_nonfinite_steps: int = 3
    """Updates in a row with a NaN or inf loss or gradient before the run stops (its last checkpoint intact). Each optimizer step that has one is skipped, leaving the parameters unchanged, and counted in the nonfinite_skipped metric."""

    # --- run and outputs ---
    return_threshold: float | None = None
    """summary.json's env_steps_to_threshold is the first env step at which the mean of the last 20 episode returns reaches this; default the env's reward_threshold (475 for CartPole-v1)."""
    output_dir: str | None = None
    """Where metrics.jsonl, summary.json, learning_curve.png, final_policy.pt and the checkpoints go; default runs/classic-<env>-<algo>-<date>-<time>."""
    save_steps: int = 50
    """Save a checkpoint every N updates, for --resume; 0 saves none (the final policy is always written)."""
    save_total_limit: int = 2
    """Checkpoints kept; older ones are deleted (0 keeps all)."""
    resume: bool = False
    """Continue the run in output_dir from its last checkpoint."""
    overwrite: bool = False
    """Replace a run already in output_dir."""
    report_to: Literal["none", "tensorboard", "wandb", "trackio"] = "none"
    """Also send each metrics.jsonl row to this tracker, at its env_steps: tensorboard writes output_dir/tensorboard, wandb output_dir/wandb (offline unless WANDB_MODE is set), trackio its own store (TRACKIO_DIR)."""
    torch_threads: int = 1
    """CPU threads for torch; small MLPs run fastest on one, which also lets seeds run side by side."""
    progress: bool = True
    """Show a progress bar on stderr."""

    def __post_init__(self) -> None:
        for name in ("total_timesteps", "num_groups", "num_envs", "num_steps", "num_iterations", "num_minibatches", "torch_threads",
                     "max_nonfinite_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.num_generations < 2:
            raise ConfigError(f"num_generations: a group needs at least 2 episodes, got {self.num_generations}")
        if not 0 <= self.gamma <= 1:
            raise ConfigError(f"gamma: must be in [0, 1], got {self.gamma}")
        if not 0 <= self.gae_lambda <= 1:
            raise ConfigError(f"gae_lambda: must be in [0, 1], got {self.gae_lambda}")
        if self.learning_rate <= 0:
            raise ConfigError(f"learning_rate: must be > 0, got {self.learning_rate}")
        if self.epsilon <= 0:
            raise ConfigError(f"epsilon: must be > 0, got {self.epsilon}")
        for name in ("ent_coef", "vf_coef", "max_grad_norm", "save_steps", "save_total_limit"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if not self.hidden_sizes or min(self.hidden_sizes) < 1:
            raise ConfigError(f"hidden_sizes: give at least one positive width, e.g. 64,64; got {self.hidden_sizes}")
        if self.baseline != "group_mean" and self.scale_rewards == "group":
            raise ConfigError(f"baseline: '{self.baseline}' does not centre each group, so a group's std may be 0; set scale_rewards to batch or none")
        if not 0 < self.baseline_ema_decay < 1:
            raise ConfigError(f"baseline_ema_decay: must be in (0, 1), got {self.baseline_ema_decay}")
        if self.return_type == "reward_to_go" and self.algo != "grpo":
            raise ConfigError(f"return_type: reward_to_go is an advantage of algo grpo; {self.algo} takes return_type episode")
        if self.return_type == "reward_to_go" and self.baseline != "group_mean":
            raise ConfigError(f"return_type: reward_to_go compares each step with the group's same step; use baseline group_mean, not {self.baseline}")
        if self.algo == "hybrid_grpo" and self.baseline != "group_mean":
            raise ConfigError("baseline: hybrid_grpo's group signal is the group-standardised return; leave baseline at group_mean")
        if self.init_log_std is not None and not math.isfinite(self.init_log_std):
            raise ConfigError(f"init_log_std: must be a finite number, e.g. -0.5, got {self.init_log_std}")
        if self.resume and self.overwrite:
            raise ConfigError("resume and overwrite: choose one")
        check_env_id(self.env_id)
        assert self.algo in ALGOS and self.scale_rewards in SCALES and self.baseline in BASELINES and self.return_type in RETURN_TYPES

    @property
    def episodes_per_update(self) -> int:
        return self.num_groups * self.num_generations


def check_env_id(env_id: str) -> None:
    """Refuse an id gymnasium does not know, naming the closest registered ones."""
    import gymnasium as gym

    if env_id in gym.registry:
        return
    close = difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.5)
    hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else "; see gymnasium.pprint_registry() for the ids"
    raise ConfigError(f"env_id: gymnasium has no environment '{env_id}'{hint}")
