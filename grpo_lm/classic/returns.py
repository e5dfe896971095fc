"""Returns and advantages over environment steps: the Monte Carlo return, GAE, and Hybrid GRPO's mix.

The group-relative part is not here: it is :func:`grpo_lm.advantages.group_advantages`, the same
function LM mode calls, applied to one discounted return per episode.

* :func:`discounted_return` is the overview's R(tau) = sum_{t=0}^{H-1} gamma^t r_t, one number per
  episode; with gamma = 1 it is the plain sum.
* :func:`reward_to_go` is G_t = sum_{k>=t} gamma^(k-t) r_k for every step of every episode, laid
  out [E, T] with a mask of the steps that exist, so that the G episodes of a group can be compared
  at the same time step t.
* :func:`gae` is generalised advantage estimation (Schulman et al. 2016), with SB3's handling of
  time limits: a step that was *truncated* bootstraps from V(final observation), one that
  *terminated* does not, and neither leaks into the next episode.
* :func:`hybrid_advantages` is our reading of Hybrid GRPO (Sane, arXiv 2502.01652). The paper's
  A_t = (1/N) sum_i f(r(s_t, a_t^(i))) + gamma V(s_{t+1}) - V(s_t) samples N actions *in the same
  state*, which a gymnasium environment cannot do without cloning its state. Here the group signal
  is per episode: f(A_i) = tanh of the episode's group-standardised return (the bounded transform
  public implementations use), and the critic's term is the GAE(lambda) advantage of each step,
  standardised over the update so the two terms have the same scale.
"""

from __future__ import annotations

import torch


def discounted_return(rewards: torch.Tensor, gamma: float) -> float:
    """sum_t gamma^t r_t of one episode's rewards [T].

    >>> discounted_return(torch.tensor([1.0, 1.0, 1.0]), 1.0)
    3.0
    >>> discounted_return(torch.tensor([1.0, 1.0, 1.0]), 0.5)   # 1 + 0.5 + 0.25
    1.75
    """
    t = torch.arange(rewards.numel(), dtype=torch.float64)
    return float((rewards.double() * torch.pow(torch.tensor(gamma, dtype=torch.float64), t)).sum())


def reward_to_go(rewards: torch.Tensor, lengths: torch.Tensor, gamma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Discounted return from each step on, for episodes stored one after another.

    Args:
        rewards: [S] the steps' rewards, episode after episode (S = lengths.sum()).
        lengths: [E] steps per episode.

    Returns:
        ([E, T] returns G_t, 0 past an episode's end; [E, T] bool, True where step t exists),
        with T the longest episode. ``returns[mask]`` gives back the [S] steps in storage order.

    >>> g, m = reward_to_go(torch.tensor([1.0, 1.0, 1.0, 2.0]), torch.tensor([3, 1]), 0.5)
    >>> g.tolist(), m.tolist()
    ([[1.75, 1.5, 1.0], [2.0, 0.0, 0.0]], [[True, True, True], [True, False, False]])
    """
    mask = torch.arange(int(lengths.max()))[None, :] < lengths[:, None]  # [E, T]
    padded = torch.zeros(mask.shape, dtype=torch.float64)
    padded[mask] = rewards.double()
    returns = torch.zeros_like(padded)
    running = torch.zeros(mask.shape[0], dtype=torch.float64)  # [E]
    for t in reversed(range(mask.shape[1])):
        running = padded[:, t] + gamma * running  # zero past the end, so nothing leaks backwards
        returns[:, t] = running
    return returns.float(), mask


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    episode_end: torch.Tensor,
    *,
    gamma: float,
    gae_lambda: float,
) -> torch.Tensor:
    """GAE(lambda) advantages over a [T, E] rollout (T steps of E environments).

    Args:
        rewards: [T, E] reward of each step.
        values: [T, E] V(s_t).
        next_values: [T, E] V(s_{t+1}) of the step's own episode: the next state's value inside an
            episode, V(final observation) at a truncation, and anything at a termination (unused).
        terminated: [T, E] 1 where s_{t+1} is terminal (its value is 0).
        episode_end: [T, E] 1 where the episode ended at this step (terminated or truncated), so
            the recursion does not run into the next episode. The last row of a rollout that
            stops mid-episode is 0 there, and ``next_values`` bootstraps it.

    Returns:
        [T, E] advantages; ``advantages + values`` are the critic's targets.

    >>> r = torch.ones(3, 1); v = torch.zeros(3, 1); z = torch.zeros(3, 1)
    >>> gae(r, v, z, torch.tensor([[0.], [0.], [1.]]), torch.tensor([[0.], [0.], [1.]]), gamma=1.0, gae_lambda=1.0).flatten().tolist()
    [3.0, 2.0, 1.0]
    """
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[0])  # [E]
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + gamma * next_values[t] * (1.0 - terminated[t]) - values[t]
        running = delta + gamma * gae_lambda * (1.0 - episode_end[t]) * running
        advantages[t] = running
    return advantages


def hybrid_advantages(group_advantage: torch.Tensor, critic_advantage: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """tanh(group-standardised episode return) + batch-standardised GAE, per step [S].

    Args:
        group_advantage: [S] the episode's ``group_advantages`` value, repeated over its steps.
        critic_advantage: [S] the step's GAE advantage.

    >>> [round(a, 4) for a in hybrid_advantages(torch.zeros(2), torch.tensor([1.0, -1.0])).tolist()]   # equal returns: only the critic speaks
    [1.0, -1.0]
    """
    c = critic_advantage - critic_advantage.mean()
    return torch.tanh(group_advantage) + c / (c.pow(2).mean().sqrt() + eps)
