"""MLP policies and critic for classic control: a Categorical head for Discrete actions, a Gaussian for Box.

The networks are CleanRL's ``ppo.py`` / ``ppo_continuous_action.py`` ones (tanh MLP, orthogonal
init with gain sqrt(2), a policy head scaled by 0.01 so the first policy is near uniform, a
state-independent log-std for the Gaussian). They only map observations to distributions and
values; the trainer owns everything else.

The distributions are written out rather than taken from ``torch.distributions``: a rollout calls
them once per environment step, and the plain tensor maths is several times faster at these sizes.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn


def mlp(sizes: list[int], out_gain: float) -> nn.Sequential:
    """tanh MLP over ``sizes`` (input, hidden..., output) with orthogonal init."""
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        last = i == len(sizes) - 2
        linear = nn.Linear(n_in, n_out)
        nn.init.orthogonal_(linear.weight, out_gain if last else math.sqrt(2))
        nn.init.zeros_(linear.bias)
        layers.append(linear)
        if not last:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class Policy(nn.Module):
    """pi(a | s) for a Discrete (``n_actions``) or Box (``action_dim``) action space."""

    def __init__(self, obs_dim: int, hidden_sizes: list[int], *, n_actions: int | None = None, action_dim: int | None = None,
                 init_log_std: float = 0.0):
        """``init_log_std`` is the Gaussian's starting log std (Box only; a Categorical has none)."""
        super().__init__()
        if (n_actions is None) == (action_dim is None):
            raise ValueError("give exactly one of n_actions (Discrete) or action_dim (Box)")
        self.discrete = n_actions is not None
        out = n_actions if n_actions is not None else action_dim
        self.net = mlp([obs_dim, *hidden_sizes, int(out)], out_gain=0.01)
        if not self.discrete:
            self.log_std = nn.Parameter(torch.full((int(out),), float(init_log_std)))

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw actions for ``obs`` [B, obs_dim]: (actions [B] long or [B, action_dim], log-probs [B])."""
        out = self.net(obs)
        if self.discrete:
            log_probs = torch.log_softmax(out, dim=-1)  # [B, n_actions]
            actions = torch.multinomial(log_probs.exp(), 1, generator=generator).squeeze(-1)  # [B]
            return actions, log_probs.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        noise = torch.randn(out.shape, generator=generator, dtype=out.dtype)
        actions = out + self.log_std.exp() * noise  # [B, action_dim]
        return actions, self._gaussian_log_prob(out, actions)

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Log-probs [B] of the taken ``actions`` and the policy entropy [B], with gradients."""
        out = self.net(obs)
        if self.discrete:
            log_probs = torch.log_softmax(out, dim=-1)
            entropy = -(log_probs.exp() * log_probs).sum(-1)
            return log_probs.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1), entropy
        entropy = (0.5 + 0.5 * math.log(2 * math.pi) + self.log_std).sum().expand(out.shape[0])
        return self._gaussian_log_prob(out, actions), entropy

    def _gaussian_log_prob(self, mean: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        # Independent Normal(mean, exp(log_std)) per action dimension, summed: [B].
        z = (actions - mean) / self.log_std.exp()
        return (-0.5 * z.pow(2) - self.log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


class Critic(nn.Module):
    """V(s): the learned baseline of PPO and Hybrid GRPO (plain GRPO has none)."""

    def __init__(self, obs_dim: int, hidden_sizes: list[int]):
        super().__init__()
        self.net = mlp([obs_dim, *hidden_sizes, 1], out_gain=1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)  # [B]


def policy_for(observation_space: object, action_space: object, hidden_sizes: list[int], init_log_std: float = 0.0) -> Policy:
    """Build the policy matching gymnasium spaces (Box observations; Discrete or Box actions, the latter starting at ``init_log_std``)."""
    import gymnasium as gym

    obs_dim = int(np.prod(observation_space.shape))  # type: ignore[attr-defined]
    if isinstance(action_space, gym.spaces.Discrete):
        return Policy(obs_dim, hidden_sizes, n_actions=int(action_space.n))
    return Policy(obs_dim, hidden_sizes, action_dim=int(np.prod(action_space.shape)), init_log_std=init_log_std)  # type: ignore[attr-defined]
