"""Where each classic-control algorithm's advantage comes from, before the shared policy loss.

* GRPO: one discounted return per episode (or, opt-in, the reward-to-go per time step), normalised within its group of G
  episodes by :func:`grpo_lm.advantages.group_advantages`, the function LM mode calls too (:func:`group_signal`);
* Hybrid GRPO's critic term: GAE(lambda) over whole episodes from the learned critic (:func:`episode_critic_targets`).
"""

from __future__ import annotations

import torch

from grpo_lm.advantages import EMABaseline, group_advantages, group_stats
from grpo_lm.classic.config import ClassicConfig
from grpo_lm.classic.policy import Critic
from grpo_lm.classic.returns import discounted_return, gae, reward_to_go
from grpo_lm.classic.rollout import EpisodeBatch


def group_signal(batch: EpisodeBatch, cfg: ClassicConfig, ema: EMABaseline, generator: torch.Generator
                 ) -> tuple[torch.Tensor, dict[str, float]]:
    """[S] advantages of the update's steps from the shared core (contiguous groups of G episodes); ``ema`` is updated
    with the batch's mean return, and ``generator`` draws the ``gaussian`` baseline."""
    g = cfg.num_generations
    returns = torch.tensor([discounted_return(batch.episode_rewards(k), cfg.gamma) for k in range(batch.lengths.numel())])  # [E]
    if cfg.return_type == "reward_to_go":
        to_go, exists = reward_to_go(batch.rewards, batch.lengths, cfg.gamma)  # [E, T] each
        # One group per (group of G episodes, time step t), whose members are the episodes
        # still running at t. Flattening time-major ([T, E] -> [T*E]) keeps each group's G
        # episodes contiguous, the layout group_advantages takes.
        adv = group_advantages(to_go.T.reshape(-1), g, scale=cfg.scale_rewards, unbiased_std=cfg.unbiased_std,
                               mask=exists.T.reshape(-1))
        step_adv = adv.view(exists.shape[1], exists.shape[0]).T[exists]  # [S], storage order
    else:
        ema_value = ema.baseline_for(float(returns.mean())) if cfg.baseline == "ema" else None
        adv = group_advantages(returns, g, scale=cfg.scale_rewards, unbiased_std=cfg.unbiased_std,
                               baseline=cfg.baseline, ema_value=ema_value, generator=generator)
        step_adv = adv[batch.episode_index]  # [S], constant over each episode
    ema.update(float(returns.mean()))
    _, std = group_stats(returns, g)
    stats = {"discounted_return": float(returns.mean()),
             "frac_reward_zero_std": float((std.view(-1, g)[:, 0] == 0).float().mean())}
    return step_adv, stats


def episode_critic_targets(batch: EpisodeBatch, critic: Critic | None, cfg: ClassicConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE advantages [S] and old values [S] over whole episodes (Hybrid GRPO's critic term)."""
    assert critic is not None
    with torch.no_grad():
        values = critic(batch.obs)  # [S]
        final_values = critic(batch.final_obs)  # [E]
    last = batch.starts + batch.lengths - 1  # [E] index of each episode's last step
    next_values = torch.roll(values, -1)  # inside an episode, V(s_{t+1}) is the next row
    next_values[last] = final_values
    episode_end = torch.zeros_like(values)
    episode_end[last] = 1.0
    terminated = torch.zeros_like(values)
    terminated[last] = batch.terminated.float()
    adv = gae(batch.rewards[:, None], values[:, None], next_values[:, None], terminated[:, None], episode_end[:, None],
              gamma=cfg.gamma, gae_lambda=cfg.gae_lambda)[:, 0]
    return adv, values
