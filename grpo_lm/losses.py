"""The policy loss both trainers share: PPO's clipped surrogate with no value term.

Per token t of sample i (a completion token in LM mode, an environment step in classic mode):

    ratio_t = exp(logp_t - old_logp_t)
    l_t     = -min(ratio_t * A_i, clip(ratio_t, 1 - epsilon, 1 + epsilon_high) * A_i)
    l_t    += beta * KL_t                              (optional, KL to a frozen reference)

With ``bias_correction_kl`` (TRL's ``use_bias_correction_kl``, DeepSeek-V3.2, arXiv 2512.02556) the KL term is
``ratio_t * KL_t`` with the token ratio exp(logp_t - old_logp_t) not detached, as TRL 1.20's ``_compute_loss`` does: on-policy
its value is KL_t, but its gradient gains KL_t * grad(logp_t), which makes it the unbiased gradient of the reverse KL.

``epsilon_high`` defaults to ``epsilon`` (the symmetric PPO clip of the overview); setting it
higher is DAPO's clip-higher (arXiv 2503.14476, 0.2 / 0.28). KL_t is the k3 estimator of
DeepSeekMath (arXiv 2402.03300), ``exp(ref - logp) - (ref - logp) - 1``, which is >= 0 and is 0
where the policy and the reference agree.

How token losses become one number is ``loss_type``:

* ``grpo``    mean over sequences of each sequence's token mean (DeepSeekMath / the overview);
* ``dapo``    sum over every token / total token count (DAPO's token-level loss);
* ``dr_grpo`` sum over every token / (number of sequences * max_completion_length) (Dr. GRPO,
              arXiv 2503.20783), which removes the length bias of the per-sequence mean;
* ``bnpo``    the clipped surrogate, token mean as ``dapo``. Departure: TRL divides by the local (per-process,
              per-accumulation-step) token count; here by the step's, so micro-batches sum to the full batch and bnpo is dapo;
* ``luspo``   the clipped surrogate, sum over each sequence's tokens, mean over sequences (LUSPO, arXiv 2602.05261;
              meant for ``importance_sampling_level="sequence"``, as in TRL);
* ``cispo``, ``sapo``, ``vespo``: other per-token losses (:mod:`grpo_lm.loss_variants`), aggregated as TRL does: cispo and
              vespo as ``dapo``, sapo as ``grpo``.

``delta`` (INTELLECT-2's two-sided clip, arXiv 2505.07291) caps the unclipped ratio at delta in the clipped-surrogate family
(grpo, dapo, dr_grpo, bnpo, luspo), so a token with A < 0 and a huge ratio no longer has an unbounded loss.
``off_policy_threshold`` and ``entropy_mask`` multiply the policy term (not the KL) by DeepSeek-V3.2's off-policy sequence
mask and by the high-entropy token mask, as TRL does, for every loss type but reg_grpo.

Variants, each opt-in and each a small function here:

* ``importance_sampling_level="sequence"`` is GSPO (arXiv 2507.18071): every token of sequence i
  uses the sequence ratio s_i = exp(mean_t(logp_t - old_logp_t)) in place of its own, so the clip
  acts on whole sequences. With equal token ratios it is exactly the token-level loss.
* ``loss_type="reg_grpo"`` is Reg-GRPO (Park et al., arXiv 2506.07464): no clip, no min. The
  sequence log-ratio rho_i = sum_t(logp_t - old_logp_t) is standardised within its group and
  regressed onto the advantage with a squared error, averaged over sequences (+ beta * KL).
  Departure: the group std of rho gets +1e-12 under the square root so the gradient is finite
  when every rho is equal (on-policy, rho = 0); there the loss is a centred policy gradient
  scaled by 1/eps, which gradient clipping and Adam bring back to size.

The normalisers can be given for the whole generated batch while the loss is computed on one
micro-batch. Summing the micro-batch losses then gives exactly the full-batch loss, which is what
makes gradient accumulation (and, later, data parallelism) change nothing in the maths.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch

from grpo_lm.loss_variants import cispo_per_token, off_policy_mask, sapo_per_token, vespo_gamma_weights, vespo_per_token

LossType = Literal["grpo", "dapo", "dr_grpo", "reg_grpo", "bnpo", "cispo", "sapo", "luspo", "vespo"]
LOSS_TYPES: tuple[str, ...] = ("grpo", "dapo", "dr_grpo", "reg_grpo", "bnpo", "cispo", "sapo", "luspo", "vespo")
AGGREGATION: dict[str, str] = {"grpo": "grpo", "sapo": "grpo", "dapo": "dapo", "bnpo": "dapo", "cispo": "dapo", "vespo": "dapo",
                               "dr_grpo": "dr_grpo", "luspo": "luspo"}
"""Each token-level loss type -> how its per-token losses are reduced (see the module docstring)."""
CLIPPED_SURROGATE: tuple[str, ...] = ("grpo", "dapo", "dr_grpo", "bnpo", "luspo")
"""The loss types whose per-token loss is the clipped surrogate (those ``delta`` and the clip statistics apply to)."""
SamplingLevel = Literal["token", "sequence"]


def k3_kl(logp: torch.Tensor, ref_logp: torch.Tensor) -> torch.Tensor:
    """Per-token k3 estimate of KL(pi || pi_ref); same shape as the inputs, 0 where they agree.

    >>> k3_kl(torch.tensor([-1.0, -2.0]), torch.tensor([-1.0, -2.0])).tolist()
    [0.0, 0.0]
    """
    delta = ref_logp - logp
    return torch.exp(delta) - delta - 1.0


def sequence_log_ratio(logp: torch.Tensor, old_logp: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """GSPO's log s_i: the mean over the sequence's tokens of logp - old_logp, shape [B].

    >>> sequence_log_ratio(torch.tensor([[0.2, 0.4, 9.0]]), torch.zeros(1, 3), torch.tensor([[1.0, 1.0, 0.0]])).tolist()
    [0.30000001192092896]
    """
    m = mask.to(logp.dtype)
    return ((logp - old_logp) * m).sum(dim=1) / m.sum(dim=1).clamp(min=1.0)


def importance_ratio(logp: torch.Tensor, old_logp: torch.Tensor, level: SamplingLevel, mask: torch.Tensor | None) -> torch.Tensor:
    """The ratio [B, T] of ``level``: per token exp(logp - old_logp), or GSPO's sequence ratio repeated along T (needs ``mask``)."""
    if level == "sequence":
        if mask is None:
            raise ValueError("importance_sampling_level='sequence' needs the completion mask")
        return torch.exp(sequence_log_ratio(logp, old_logp, mask)).unsqueeze(-1).expand_as(logp)  # [B, T], equal along T
    if level == "token":
        return torch.exp(logp - old_logp)  # [B, T]
    raise ValueError(f"importance_sampling_level must be token or sequence; got {level!r}")


def clipped_surrogate(
    logp: torch.Tensor,
    old_logp: torch.Tensor,
    advantages: torch.Tensor,
    *,
    epsilon: float,
    epsilon_high: float | None = None,
    level: SamplingLevel = "token",
    mask: torch.Tensor | None = None,
    delta: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-token clipped surrogate loss (to minimise) and where the clip was active.

    Args:
        logp: [B, T] log-probs of the taken tokens under the current policy (with grad).
        old_logp: [B, T] log-probs under the policy that sampled them (no grad).
        advantages: [B] one advantage per sequence, broadcast over its tokens.
        epsilon: lower clip, ratio >= 1 - epsilon.
        epsilon_high: upper clip, ratio <= 1 + epsilon_high; None means epsilon.
        level: ``token`` (GRPO) or ``sequence`` (GSPO, needs ``mask``).
        mask: [B, T] completion mask, used by the sequence level to average the log-ratios.
        delta: two-sided clipping (INTELLECT-2): the unclipped term's ratio is capped at delta; None leaves it.

    Returns:
        ``(loss, ratio, low_clipped, high_clipped)``, all [B, T]. ``low_clipped`` marks tokens where
        the ratio fell under 1 - epsilon with A < 0 (the clip removed the gradient), and
        ``high_clipped`` tokens over 1 + epsilon_high with A > 0.
    """
    eps_high = epsilon if epsilon_high is None else epsilon_high
    adv = advantages.unsqueeze(-1)  # [B, 1]
    ratio = importance_ratio(logp, old_logp, level, mask)
    clipped = torch.clamp(ratio, 1.0 - epsilon, 1.0 + eps_high) * adv
    unclipped = (ratio if delta is None else torch.clamp(ratio, max=delta)) * adv
    loss = -torch.min(unclipped, clipped)
    low_clipped = (ratio < 1.0 - epsilon) & (adv < 0)
    high_clipped = (ratio > 1.0 + eps_high) & (adv > 0)
    return loss, ratio.detach(), low_clipped, high_clipped


def aggregate(
    per_token: torch.Tensor,
    mask: torch.Tensor,
    loss_type: LossType,
    *,
    max_completion_length: int | None = None,
    num_sequences: int | None = None,
    num_tokens: int | float | None = None,
) -> torch.Tensor:
    """Reduce a [B, T] per-token loss over the tokens where ``mask`` is 1.

    Args:
        per_token: [B, T] loss per token.
        mask: [B, T] 1 for tokens that count, 0 for padding and anything after EOS.
        loss_type: a key of :data:`AGGREGATION` (see the module docstring).
        max_completion_length: the T of ``dr_grpo``'s constant; required for it.
        num_sequences: sequences in the whole batch this micro-batch belongs to (default: B).
        num_tokens: masked tokens in the whole batch (``dapo``; default: this micro-batch's).

    >>> loss = torch.tensor([[1.0, 3.0, 9.0], [2.0, 0.0, 0.0]])
    >>> mask = torch.tensor([[1.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    >>> aggregate(loss, mask, "grpo").item()   # ((1+3)/2 + 2/1) / 2
    2.0
    >>> aggregate(loss, mask, "dapo").item()   # (1+3+2) / 3
    2.0
    >>> aggregate(loss, mask, "dr_grpo", max_completion_length=3).item()  # 6 / (2*3)
    1.0
    >>> aggregate(loss, mask, "luspo").item()  # (4 + 2) / 2
    3.0
    """
    if loss_type not in AGGREGATION:
        raise ValueError(f"loss_type must be one of {', '.join(AGGREGATION)} to aggregate tokens; got {loss_type!r}")
    how = AGGREGATION[loss_type]
    mask = mask.to(per_token.dtype)
    n_seq = per_token.shape[0] if num_sequences is None else num_sequences
    masked = per_token * mask
    if how == "grpo":
        # clamp: a sequence with no tokens contributes 0 rather than 0/0.
        per_seq = masked.sum(dim=1) / mask.sum(dim=1).clamp(min=1.0)  # [B]
        return per_seq.sum() / n_seq
    if how == "luspo":
        return masked.sum() / n_seq
    if how == "dapo":
        n_tok = mask.sum().clamp(min=1.0) if num_tokens is None else max(float(num_tokens), 1.0)
        return masked.sum() / n_tok
    if max_completion_length is None:
        raise ValueError("loss_type='dr_grpo' needs max_completion_length")
    return masked.sum() / (n_seq * max_completion_length)


def reg_grpo_per_sequence(
    logp: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor, mask: torch.Tensor, group_size: int, eps: float = 1e-4
) -> torch.Tensor:
    """Reg-GRPO's squared error per sequence, [B]; the micro-batch must hold whole groups.

    >>> rho = torch.tensor([[1.0], [-1.0]])  # sequence log-ratios +1 and -1: standardised +-1/(1+eps)
    >>> reg_grpo_per_sequence(rho, torch.zeros(2, 1), torch.tensor([1.0, -1.0]) / (1 + 1e-4), torch.ones(2, 1), 2).tolist()
    [0.0, 0.0]
    """
    m = mask.to(logp.dtype)
    rho = ((logp - old_logp) * m).sum(dim=1)  # [B], log pi(y|x) - log pi_old(y|x)
    if rho.numel() % group_size:
        raise ValueError(f"reg_grpo needs whole groups: {rho.numel()} sequences is not a multiple of {group_size}")
    grouped = rho.view(-1, group_size)  # [N, G]
    centred = grouped - grouped.mean(dim=1, keepdim=True)
    std = (centred.pow(2).mean(dim=1, keepdim=True) + 1e-12).sqrt()  # population std, finite gradient at 0
    predicted = (centred / (std + eps)).view(-1)  # [B]
    return (predicted - advantages) ** 2


@dataclass
class PolicyLossOutput:
    """The loss to back-propagate and the statistics the trainers log (masked token means).

    The clip fractions are over ``clip_count`` units: masked tokens, or at the sequence level (GSPO, one ratio per sequence)
    the batch's sequences, as TRL counts them, so a trainer weights micro-batches by it. ``seq_clip_low`` / ``seq_clip_high``
    [B] are each sequence's own clipped fraction (NaN for a sequence with no tokens at the token level), from which TRL's
    ``clip_ratio/low_min`` and ``clip_ratio/high_max`` are the batch's least and greatest.
    ``extra`` holds a loss type's own statistics as (sum, count) pairs, so a trainer can add them over micro-batches and
    processes before dividing: ``cispo_clip_ratio`` (tokens whose ratio passed the cap with A > 0) and
    ``vespo/phi_seq_mean`` (the mean VESPO weight over sequences), TRL's names.
    """

    loss: torch.Tensor
    clip_low: float
    clip_high: float
    clip_region: float
    approx_kl: float
    kl: float | None
    extra: dict[str, tuple[float, float]] = field(default_factory=dict)
    clip_count: float = 0.0
    seq_clip_low: torch.Tensor = field(default_factory=lambda: torch.zeros(0))
    seq_clip_high: torch.Tensor = field(default_factory=lambda: torch.zeros(0))


def token_policy_losses(
    logp: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor, mask: torch.Tensor, loss_type: LossType, *,
    epsilon: float, epsilon_high: float | None, level: SamplingLevel, delta: float | None,
    sapo_temperatures: tuple[float, float], vespo_shape: tuple[float, float, float, float],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict[str, tuple[float, float]]]:
    """The per-token policy loss [B, T] of every loss type but reg_grpo, its ratio, clip flags and extra statistics."""
    if loss_type in CLIPPED_SURROGATE:
        return (*clipped_surrogate(logp, old_logp, advantages, epsilon=epsilon, epsilon_high=epsilon_high, level=level, mask=mask,
                                   delta=delta), {})
    ratio = importance_ratio(logp, old_logp, level, mask)
    m = mask.to(logp.dtype)
    no_clip = torch.zeros_like(mask, dtype=torch.bool)
    extra: dict[str, tuple[float, float]] = {}
    if loss_type == "cispo":
        cap = 5.0 if epsilon_high is None else epsilon_high  # TRL's default epsilon_high for cispo
        per_token = cispo_per_token(logp, ratio, advantages, cap)
        capped = ((ratio.detach() > cap) & (advantages.unsqueeze(-1) > 0)).to(m.dtype)
        extra["cispo_clip_ratio"] = (float((capped * m).sum()), float(m.sum()))
    elif loss_type == "sapo":
        per_token = sapo_per_token(ratio, advantages, *sapo_temperatures)
    elif loss_type == "vespo":
        k_pos, lambda_pos, k_neg, lambda_neg = vespo_shape
        phi = vespo_gamma_weights(logp - old_logp, advantages, m, k_pos=k_pos, lambda_pos=lambda_pos, k_neg=k_neg, lambda_neg=lambda_neg)
        per_token = vespo_per_token(logp, phi, advantages, m)
        extra["vespo/phi_seq_mean"] = (float(phi.sum()), float(phi.shape[0]))
    else:
        raise ValueError(f"loss_type must be one of {', '.join(LOSS_TYPES)}; got {loss_type!r}")
    return per_token, ratio.detach(), no_clip, no_clip, extra


def policy_loss(
    logp: torch.Tensor,
    old_logp: torch.Tensor,
    advantages: torch.Tensor,
    mask: torch.Tensor,
    *,
    loss_type: LossType = "grpo",
    epsilon: float = 0.2,
    epsilon_high: float | None = None,
    importance_sampling_level: SamplingLevel = "token",
    group_size: int | None = None,
    beta: float = 0.0,
    ref_logp: torch.Tensor | None = None,
    max_completion_length: int | None = None,
    num_sequences: int | None = None,
    num_tokens: int | float | None = None,
    bias_correction_kl: bool = False,
    delta: float | None = None,
    sapo_temperatures: tuple[float, float] = (1.0, 1.05),
    vespo_shape: tuple[float, float, float, float] = (2.0, 3.0, 3.0, 2.0),
    off_policy_threshold: float | None = None,
    entropy_mask: torch.Tensor | None = None,
) -> PolicyLossOutput:
    """The policy loss of ``loss_type`` (+ beta * k3 KL), with its logged statistics.

    Shapes: ``logp``, ``old_logp``, ``ref_logp``, ``mask`` and ``entropy_mask`` are [B, T]; ``advantages`` is [B].
    ``group_size`` is needed by ``reg_grpo`` only. ``approx_kl`` is the estimate of KL(old || new)
    used by CleanRL, the token mean of (ratio - 1) - log ratio. ``bias_correction_kl`` multiplies each
    token's k3 term by its ratio exp(logp - old_logp), with its gradient, whatever ``importance_sampling_level``
    is (TRL's ``use_bias_correction_kl``); the logged ``kl`` is then that corrected term's mean, as TRL logs it.
    ``sapo_temperatures`` is (positive, negative); ``vespo_shape`` (k_pos, lambda_pos, k_neg, lambda_neg); cispo's cap is
    ``epsilon_high`` (None: TRL's 5.0). ``off_policy_threshold`` and ``entropy_mask`` (1 = keeps its policy gradient) mask
    the policy term, not the KL, and do not apply to reg_grpo.
    """
    if beta != 0.0 and ref_logp is None:
        raise ValueError("beta != 0 needs ref_logp from the reference model")
    m = mask.to(logp.dtype)
    n = m.sum().clamp(min=1.0)
    n_seq = logp.shape[0] if num_sequences is None else num_sequences
    kl = k3_kl(logp, ref_logp) if beta != 0.0 and ref_logp is not None else None
    if kl is not None and bias_correction_kl:
        kl = kl * torch.exp(logp - old_logp)  # the token ratio, not detached (TRL 1.20)
    extra: dict[str, tuple[float, float]] = {}
    if loss_type == "reg_grpo":
        if group_size is None:
            raise ValueError("loss_type='reg_grpo' needs group_size")
        if delta is not None or off_policy_threshold is not None or entropy_mask is not None:
            raise ValueError("reg_grpo takes neither delta nor the off-policy and entropy masks")
        loss = reg_grpo_per_sequence(logp, old_logp, advantages, mask, group_size).sum() / n_seq
        if kl is not None:
            loss = loss + beta * aggregate(kl, mask, "grpo", num_sequences=n_seq)
        ratio = torch.exp(logp - old_logp).detach()
        low = high = torch.zeros_like(mask, dtype=torch.bool)
    else:
        per_token, ratio, low, high, extra = token_policy_losses(
            logp, old_logp, advantages, mask, loss_type, epsilon=epsilon, epsilon_high=epsilon_high,
            level=importance_sampling_level, delta=delta, sapo_temperatures=sapo_temperatures, vespo_shape=vespo_shape)
        if off_policy_threshold is not None:
            per_token = per_token * off_policy_mask(advantages, logp, old_logp, mask, off_policy_threshold)  # [B, 1] over T
        if entropy_mask is not None:
            per_token = per_token * entropy_mask.to(per_token.dtype)
        if kl is not None:
            per_token = per_token + beta * kl
        loss = aggregate(per_token, mask, loss_type, max_completion_length=max_completion_length,
                         num_sequences=num_sequences, num_tokens=num_tokens)
    with torch.no_grad():
        log_ratio = torch.log(ratio)
        approx_kl = float((((ratio - 1.0) - log_ratio) * m).sum() / n)
        if importance_sampling_level == "sequence":  # one ratio per sequence (equal along T): TRL counts every sequence once
            seq_low, seq_high = low[:, 0].to(m.dtype), high[:, 0].to(m.dtype)  # [B]
            count = float(low.shape[0])
            clip_low, clip_high = float(seq_low.sum()) / max(count, 1.0), float(seq_high.sum()) / max(count, 1.0)
        else:
            per_seq = m.sum(dim=1)  # [B]; 0 tokens give NaN fractions, which the batch's min and max leave out
            seq_low, seq_high = (low.to(m.dtype) * m).sum(dim=1) / per_seq, (high.to(m.dtype) * m).sum(dim=1) / per_seq
            count = float(m.sum())
            clip_low, clip_high = float((low.to(m.dtype) * m).sum() / n), float((high.to(m.dtype) * m).sum() / n)
        kl_value = float((kl.detach() * m).sum() / n) if kl is not None else None
    return PolicyLossOutput(
        loss=loss, clip_low=clip_low, clip_high=clip_high, clip_region=clip_low + clip_high,
        approx_kl=approx_kl, kl=kl_value, extra=extra, clip_count=count, seq_clip_low=seq_low, seq_clip_high=seq_high,
    )
