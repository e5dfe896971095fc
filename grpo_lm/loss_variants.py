"""TRL 1.20's objective options beside the clipped surrogate of :mod:`grpo_lm.losses`: the per-token losses of CISPO, SAPO
and VESPO, the off-policy and high-entropy masks, the entropy bonus and its adaptive coefficient, and TR-DPO's reference
mix. Pure functions of plain tensors (shapes [B, T] per token, [B] or [B, 1] per sequence), so either trainer can call them.

* CISPO (MiniMax-M1, arXiv 2506.13585): ``-sg(min(r_t, epsilon_max)) * A * logp_t``; the ratio is capped and detached, so
  every token keeps a gradient A * min(r, epsilon_max) * grad(logp) (TRL's ``epsilon_high``, default 5.0 there).
* SAPO (arXiv 2511.20347): the hard clip becomes a gate, ``-(4 / tau) * sigmoid(tau * (r - 1)) * A``, with tau
  ``sapo_temperature_pos`` where A > 0 and ``sapo_temperature_neg`` elsewhere; at r = 1 its gradient is the plain -A grad(r).
* VESPO (arXiv 2602.10693): ``-phi(w) * A * logp_t`` with w the sequence ratio exp(sum_t log r_t) and the detached gamma
  weight phi(w) = exp(lambda) w^k exp(-lambda w) (phi(1) = 1), k and lambda by the sign of A.
* The off-policy sequence mask (DeepSeek-V3.2, arXiv 2512.02556): a sequence with A < 0 whose mean token KL(old || new),
  mean_t(old_logp - logp), passes the threshold gets no policy gradient.
* The high-entropy mask (Beyond the 80/20 Rule, arXiv 2506.01939): only tokens whose entropy is at or above the
  (1 - rho) quantile of the batch's completion-token entropies get policy gradient.
* The entropy bonus ``-coef * mean_t H_t`` and Skywork-OR1's adaptive coefficient (arXiv 2505.22312) as TRL runs it.
* TR-DPO's reference update (arXiv 2404.09656): ref <- alpha * policy + (1 - alpha) * ref.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch


def cispo_per_token(logp: torch.Tensor, ratio: torch.Tensor, advantages: torch.Tensor, epsilon_max: float) -> torch.Tensor:
    """CISPO's per-token loss [B, T]: the ratio [B, T] capped at ``epsilon_max`` and detached, times -A * logp.

    >>> cispo_per_token(torch.tensor([[-1.0, -2.0]]), torch.tensor([[1.0, 9.0]]), torch.tensor([1.0]), 5.0).tolist()
    [[1.0, 10.0]]
    """
    return -torch.clamp(ratio, max=epsilon_max).detach() * advantages.unsqueeze(-1) * logp


def sapo_per_token(ratio: torch.Tensor, advantages: torch.Tensor, temperature_pos: float, temperature_neg: float) -> torch.Tensor:
    """SAPO's per-token loss [B, T]: -(4 / tau) sigmoid(tau (r - 1)) A, tau by the sign of A (A = 0 takes ``temperature_neg``).

    >>> sapo_per_token(torch.ones(2, 1), torch.tensor([1.0, -1.0]), 1.0, 2.0).tolist()  # at r = 1: -2 A / tau
    [[-2.0], [1.0]]
    """
    adv = advantages.unsqueeze(-1)  # [B, 1]
    tau = torch.where(adv > 0, temperature_pos, temperature_neg)
    return -torch.sigmoid(tau * (ratio - 1.0)) * 4.0 / tau * adv


def vespo_gamma_weights(log_ratio: torch.Tensor, advantages: torch.Tensor, mask: torch.Tensor, *, k_pos: float, lambda_pos: float,
                        k_neg: float, lambda_neg: float) -> torch.Tensor:
    """VESPO's detached weight phi(w) [B, 1] of each sequence's ratio w = exp(sum_t log r_t), in log space.

    As TRL 1.20: token log-ratios clamped to [-20, 20], log w to [log 1e-8, 20], lambda to >= 1e-4, and a non-finite phi
    becomes 0. k and lambda are ``*_pos`` where A >= 0 and ``*_neg`` where A < 0.

    >>> vespo_gamma_weights(torch.zeros(1, 2), torch.tensor([1.0]), torch.ones(1, 2), k_pos=2.0, lambda_pos=3.0, k_neg=3.0,
    ...                     lambda_neg=2.0).tolist()  # w = 1: phi = e^lambda * 1 * e^-lambda
    [[1.0]]
    """
    with torch.no_grad():
        seq = (torch.clamp(log_ratio, -20.0, 20.0) * mask).sum(dim=-1, keepdim=True)  # [B, 1]
        log_w = torch.clamp(seq, math.log(1e-8), 20.0)
        nonneg = advantages.unsqueeze(-1) >= 0
        k = torch.where(nonneg, k_pos, k_neg)
        lam = torch.where(nonneg, lambda_pos, lambda_neg).clamp(min=1e-4)
        phi = torch.exp(lam + k * log_w - lam * torch.exp(log_w))
        return phi.nan_to_num(nan=0.0, posinf=0.0, neginf=0.0)


def vespo_per_token(logp: torch.Tensor, phi: torch.Tensor, advantages: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """VESPO's per-token loss [B, T]: -phi [B, 1] * A * logp, zero off ``mask``.

    >>> vespo_per_token(torch.tensor([[-1.0, -3.0]]), torch.tensor([[0.5]]), torch.tensor([2.0]), torch.tensor([[1.0, 0.0]])).tolist()
    [[1.0, 0.0]]
    """
    return -phi * advantages.unsqueeze(-1) * logp * mask.to(logp.dtype)


def off_policy_mask(advantages: torch.Tensor, logp: torch.Tensor, old_logp: torch.Tensor, mask: torch.Tensor,
                    threshold: float) -> torch.Tensor:
    """DeepSeek-V3.2's off-policy sequence mask [B, 1]: 1 keeps a sequence, 0 drops it (A < 0 and mean KL > threshold).

    The KL is the sampled estimate mean_t(old_logp - logp) over the completion tokens (NaN tokens count 0, as TRL), with
    logp detached. On-policy (old = logp) it is 0, so every sequence is kept for a threshold >= 0.

    >>> off_policy_mask(torch.tensor([-1.0, -1.0, 1.0]), torch.tensor([[-2.0], [-1.0], [-9.0]]), torch.tensor([[-1.0], [-1.0], [-1.0]]),
    ...                 torch.ones(3, 1), 0.5).flatten().tolist()
    [0.0, 1.0, 1.0]
    """
    m = mask.to(logp.dtype)
    kl = torch.nan_to_num(old_logp - logp.detach(), nan=0.0)
    mean_kl = (kl * m).sum(dim=1, keepdim=True) / m.sum(dim=1, keepdim=True).clamp(min=1.0)  # [B, 1]
    return ((advantages.unsqueeze(-1) >= 0) | (mean_kl <= threshold)).to(logp.dtype)


def entropy_threshold(entropies: torch.Tensor, quantile: float) -> float | None:
    """The ``quantile`` quantile (linear interpolation, torch's and TRL's) of a 1-D tensor of token entropies; None if empty.

    >>> entropy_threshold(torch.tensor([0.0, 1.0, 2.0, 3.0, 4.0]), 0.8)
    3.200000047683716
    """
    if entropies.numel() == 0:
        return None
    return float(torch.quantile(entropies.float(), quantile))


def high_entropy_mask(entropy: torch.Tensor, mask: torch.Tensor, threshold: float | None) -> torch.Tensor:
    """Completion tokens [B, T] (bool) whose entropy is >= ``threshold``; none when there were no tokens (threshold None).

    >>> high_entropy_mask(torch.tensor([[0.5, 2.0, 3.0]]), torch.tensor([[1.0, 1.0, 0.0]]), 1.0).tolist()
    [[False, True, False]]
    """
    if threshold is None:
        return torch.zeros_like(mask, dtype=torch.bool)
    return (entropy * mask.to(entropy.dtype) >= threshold) & mask.bool()


def entropy_bonus(entropy: torch.Tensor, mask: torch.Tensor, num_tokens: float) -> torch.Tensor:
    """The mean entropy this micro-batch adds to the step's: sum of entropy [B, T] over ``mask`` / the step's ``num_tokens``.

    The loss subtracts ``coef`` times it (TRL's ``L = L_policy - coef * H``), whatever the loss type's normaliser.

    >>> entropy_bonus(torch.tensor([[1.0, 3.0, 5.0]]), torch.tensor([[1.0, 1.0, 0.0]]), 4).item()
    1.0
    """
    return (entropy * mask.to(entropy.dtype)).sum() / max(float(num_tokens), 1.0)


def applied_entropy_coef(coef: float, last_entropy: float, target: float, adaptive: bool) -> float:
    """The entropy coefficient an update uses: ``coef``; adaptive, only once the last update's entropy is at or below ``target``.

    Skywork-OR1's control as TRL 1.20 runs it: before any measurement (``last_entropy`` inf) no bonus is applied.

    >>> applied_entropy_coef(0.1, math.inf, 0.2, True), applied_entropy_coef(0.1, 0.15, 0.2, True), applied_entropy_coef(0.1, 9.0, 0.2, False)
    (0.0, 0.1, 0.1)
    """
    return coef if not adaptive or last_entropy <= target else 0.0


def adapted_entropy_coef(coef: float, entropy: float, *, target: float, delta: float, coef_min: float, coef_max: float) -> float:
    """The next update's coefficient: ``coef + delta`` (at most ``coef_max``) where the step's mean entropy is at or below
    ``target``, else ``coef - delta`` (at least ``coef_min``).

    >>> adapted_entropy_coef(0.0, 0.1, target=0.2, delta=0.005, coef_min=0.0, coef_max=1.0)
    0.005
    >>> adapted_entropy_coef(0.0, 0.3, target=0.2, delta=0.005, coef_min=0.0, coef_max=1.0)
    0.0
    """
    if entropy <= target:
        return min(coef + delta, coef_max)
    return max(coef - delta, coef_min)


@torch.no_grad()
def mix_reference_(reference: Iterable[torch.Tensor], policy: Iterable[torch.Tensor], alpha: float) -> None:
    """TR-DPO's soft update, in place: each reference tensor becomes alpha * policy + (1 - alpha) * itself.

    >>> ref, pol = [torch.tensor([1.0, 2.0])], [torch.tensor([3.0, 4.0])]
    >>> mix_reference_(ref, pol, 0.25); ref[0].tolist()
    [1.5, 2.5]
    """
    for r, p in zip(reference, policy, strict=True):
        r.mul_(1.0 - alpha).add_(p.to(r.dtype), alpha=alpha)
