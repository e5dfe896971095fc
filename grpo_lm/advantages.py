"""Group-relative advantages: the one estimator both trainers share.

This module implements the advantage of Group Relative Policy Optimization as written in the
project's overview (and in DeepSeekMath, arXiv 2402.03300, "outcome supervision"):

    A_i = (R_i - mean_G(R)) / (std_G(R) + eps)

where the mean and std are taken over the G samples of the group that R_i belongs to. A "sample"
is whatever the caller groups: G completions of one prompt in LM mode, G episodes in
classic-control mode. Nothing here knows about models, tokens or environments; the functions take
a flat 1-D tensor of N*G returns whose groups are contiguous and give back a tensor of the same
shape.

Choices and departures, each on purpose:

* **Population std (1/G) by default**, as in the overview's formula. TRL uses the sample std
  (``torch.std``, 1/(G-1)); pass ``unbiased_std=True`` to get that. With G=2 and rewards {0, 1}
  the population std is 0.5 and the sample std is 0.707, so the choice changes the scale.
* **eps = 1e-4** outside the square root, as TRL does, so a group of equal rewards gives exactly
  0/(0+eps) = 0 rather than NaN.
* ``scale="batch"`` divides by the std of the whole batch (TRL's ``scale_rewards="batch"``), and
  ``scale="none"`` only centres, which is Dr. GRPO (arXiv 2503.20783).
* ``corpo_threshold=R_min`` is CoRPO (Garg et al., arXiv 2511.04439): the baseline becomes
  b = max(group mean, R_min) and A = R - b, unscaled. Below the threshold a failed answer can never
  get a positive advantage; once the group mean passes R_min it is ordinary group-relative
  centring. This is the one case where a group of equal rewards does *not* get 0: a group that
  fails uniformly below R_min gets R - R_min < 0 everywhere, which is the point.
* ``baseline`` swaps the group mean for the other baselines of the classic-control study
  (Oliveira et al., arXiv 2511.03527): ``ema`` (an exponential moving average of past batch mean
  rewards, bias-corrected; the caller keeps it with :class:`EMABaseline`), ``gaussian`` (one draw
  per group from N(group mean, group std)) and ``none`` (A = R). These subtract something that is
  not the group's own mean, so a group of equal rewards need not get 0 and its std may be 0: they
  take ``scale="batch"`` or ``"none"``.
* ``mask`` leaves some members out of their group's statistics (they get 0). Classic mode's
  ``return_type="reward_to_go"`` forms one group per time step from the G episodes of a group, of
  which only those still running at that step are members.
* **A NaN reward is an abstention** (LM mode: every reward function returned None). As in TRL 1.20
  (nanmean / nanstd), it is left out of its group's mean and std and of the batch std, and its
  advantage is 0, whatever the baseline: a completion no function could judge neither pushes the
  policy nor shifts the baseline of the others.
* ``normalize_then_sum_advantages`` is TRL's ``multi_objective_aggregation="normalize_then_sum"``
  (GDPO): each reward function is standardised within its group first, then the weighted sum is
  standardised over the batch, so a function on a larger scale does not drown the others.
"""

from __future__ import annotations

import math
from typing import Literal

import torch

Scale = Literal["group", "batch", "none"]
SCALES: tuple[str, ...] = ("group", "batch", "none")
Baseline = Literal["group_mean", "ema", "gaussian", "none"]
BASELINES: tuple[str, ...] = ("group_mean", "ema", "gaussian", "none")


def _check_groups(rewards: torch.Tensor, group_size: int) -> int:
    """Validate the flat layout and return the number of groups N."""
    if rewards.dim() != 1:
        raise ValueError(f"rewards must be a 1-D tensor of N*G values, got shape {tuple(rewards.shape)}")
    if group_size < 2:
        raise ValueError(f"group_size must be >= 2 for a group baseline to exist, got {group_size}")
    if rewards.numel() % group_size != 0:
        raise ValueError(
            f"rewards has {rewards.numel()} values, which is not a multiple of group_size={group_size}; "
            "groups must be contiguous and complete"
        )
    return rewards.numel() // group_size


def group_stats(rewards: torch.Tensor, group_size: int, *, unbiased_std: bool = False,
                mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-group mean and std, each broadcast back to the flat shape [N*G].

    ``mask`` ([N*G] bool) restricts each group's statistics to its members marked True; a group
    with fewer than two members has std 0 (and, with no member, mean 0).

    >>> m, s = group_stats(torch.tensor([1.0, 0.0, 0.0, 1.0]), 4)
    >>> m.tolist(), s.tolist()
    ([0.5, 0.5, 0.5, 0.5], [0.5, 0.5, 0.5, 0.5])
    >>> m, s = group_stats(torch.tensor([1.0, 3.0, 9.0, 0.0]), 4, mask=torch.tensor([True, True, False, False]))
    >>> m.tolist(), s.tolist()
    ([2.0, 2.0, 2.0, 2.0], [1.0, 1.0, 1.0, 1.0])
    """
    n_groups = _check_groups(rewards, group_size)
    grouped = rewards.float().view(n_groups, group_size)  # [N, G]
    if mask is None:
        mean = grouped.mean(dim=1, keepdim=True)  # [N, 1]
        std = grouped.std(dim=1, unbiased=unbiased_std, keepdim=True)  # [N, 1]
    else:
        if mask.shape != rewards.shape:
            raise ValueError(f"mask must have the shape of rewards, {tuple(rewards.shape)}; got {tuple(mask.shape)}")
        m = mask.view(n_groups, group_size).float()  # [N, G]
        count = m.sum(dim=1, keepdim=True)  # [N, 1] members of each group
        mean = (grouped * m).sum(dim=1, keepdim=True) / count.clamp(min=1)
        dof = (count - 1 if unbiased_std else count).clamp(min=1)
        std = (((grouped - mean) ** 2 * m).sum(dim=1, keepdim=True) / dof).sqrt()
    return mean.expand_as(grouped).reshape(-1), std.expand_as(grouped).reshape(-1)


def group_advantages(
    rewards: torch.Tensor,
    group_size: int,
    *,
    scale: Scale = "group",
    eps: float = 1e-4,
    unbiased_std: bool = False,
    corpo_threshold: float | None = None,
    baseline: Baseline = "group_mean",
    ema_value: float | None = None,
    generator: torch.Generator | None = None,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Group-relative advantages for N contiguous groups of ``group_size`` returns.

    Args:
        rewards: 1-D float tensor of N*G returns; samples ``[k*G, (k+1)*G)`` form group k. NaN marks an abstention.
        group_size: G, the number of samples per group (>= 2).
        scale: ``"group"`` divides by each group's std, ``"batch"`` by the std of all N*G rewards,
            ``"none"`` only subtracts the group mean (Dr. GRPO).
        eps: added to the std before dividing, so a zero-std group gives exactly 0.
        unbiased_std: use the sample std (1/(G-1)) instead of the population std (1/G).
        corpo_threshold: R_min of CoRPO; dispatches to :func:`corpo_advantages` (needs scale="none").
        baseline: what is subtracted; anything but ``group_mean`` dispatches to :func:`baseline_advantages`.
        ema_value: the EMA baseline's current value (``baseline="ema"``).
        generator: RNG for ``baseline="gaussian"``, for reproducible draws.
        mask: [N*G] bool; only the members marked True take part in their group's mean and std
            (and in the batch std), and the others get 0. Classic mode's per-step returns use it
            for the episodes of a group that are still running at a time step.

    Returns:
        A float32 tensor of shape [N*G]; every sample of a group of equal rewards gets 0.

    >>> group_advantages(torch.tensor([1.0, 0.0, 0.0, 1.0]), 4).tolist()
    [0.9998000264167786, -0.9998000264167786, -0.9998000264167786, 0.9998000264167786]
    >>> group_advantages(torch.tensor([3.0, 3.0, 1.0, 2.0]), 2, scale="none").tolist()
    [0.0, 0.0, -0.5, 0.5]
    >>> group_advantages(torch.tensor([3.0, float("nan"), 1.0, 2.0]), 2, scale="none").tolist()  # an abstention
    [0.0, 0.0, -0.5, 0.5]
    """
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {', '.join(SCALES)}; got {scale!r}")
    abstained = torch.isnan(rewards)
    if abstained.any():  # NaN = no opinion: out of the statistics, advantage 0 (the module docstring)
        mask = ~abstained if mask is None else mask & ~abstained
        rewards = rewards.nan_to_num(0.0)
    if corpo_threshold is not None:
        if scale != "none":
            raise ValueError("CoRPO's advantage R - max(mean, threshold) is unscaled: use scale='none' with corpo_threshold")
        return corpo_advantages(rewards, group_size, threshold=corpo_threshold, mask=mask)
    if baseline != "group_mean":
        return baseline_advantages(rewards, group_size, baseline=baseline, scale=scale, eps=eps, unbiased_std=unbiased_std,
                                   ema_value=ema_value, generator=generator, mask=mask)
    mean, group_std = group_stats(rewards, group_size, unbiased_std=unbiased_std, mask=mask)
    # Float rounding can leave (R - mean) at ~1e-9 for a group of equal rewards such as
    # [0.1, 0.1, 0.1]; such a group carries no signal, so it is pinned to exactly 0.
    all_equal = _all_equal(rewards, group_size, mean, mask)  # [N*G]
    centred = torch.where(all_equal, torch.zeros_like(mean), rewards.float() - mean)  # [N*G]
    if mask is not None:
        centred = torch.where(mask, centred, torch.zeros_like(centred))
    if scale == "none":
        return centred
    return centred / ((group_std if scale == "group" else _batch_std(rewards, unbiased_std, mask)) + eps)


def _all_equal(rewards: torch.Tensor, group_size: int, mean: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """[N*G] bool, True across a group whose (member) rewards are all equal. Under a mask the others are
    filled with the members' mean, which lies between the members' values and so changes neither the max nor the min."""
    grouped = rewards.float().view(-1, group_size)  # [N, G]
    if mask is not None:
        grouped = torch.where(mask.view_as(grouped), grouped, mean.view_as(grouped))
    return (grouped.amax(dim=1) == grouped.amin(dim=1)).repeat_interleave(group_size)


def _batch_std(rewards: torch.Tensor, unbiased_std: bool, mask: torch.Tensor | None) -> torch.Tensor:
    """The std of all N*G rewards (of the members, under a mask), broadcast to [N*G]."""
    if mask is None:
        return rewards.float().std(unbiased=unbiased_std).expand(rewards.shape)
    return group_stats(rewards, rewards.numel(), unbiased_std=unbiased_std, mask=mask)[1]


def corpo_advantages(rewards: torch.Tensor, group_size: int, *, threshold: float, mask: torch.Tensor | None = None) -> torch.Tensor:
    """CoRPO: A = R - max(group mean, threshold), for N contiguous groups of ``group_size``; with ``mask``
    ([N*G] bool), the mean is over the members and the others get 0.

    The overview's motivating group: four wrong answers graded -1, -0.8, -0.9, -0.7 (mean -0.85).
    Plain centring gives the -0.7 answer +0.15; with a correctness threshold of 0 nothing is
    positive.

    >>> [round(a, 2) for a in corpo_advantages(torch.tensor([-1.0, -0.8, -0.9, -0.7]), 4, threshold=0.0).tolist()]
    [-1.0, -0.8, -0.9, -0.7]
    >>> [round(a, 2) for a in corpo_advantages(torch.tensor([1.0, 0.0, 1.0, 1.0]), 4, threshold=0.5).tolist()]
    [0.25, -0.75, 0.25, 0.25]
    """
    mean, _ = group_stats(rewards, group_size, mask=mask)
    baseline = torch.clamp(mean, min=threshold)  # [N*G], max(mean, R_min)
    # A group of equal rewards at or above the threshold carries no signal: exactly 0, as in GRPO.
    all_equal = _all_equal(rewards, group_size, mean, mask)
    centred = torch.where(all_equal & (baseline == mean), torch.zeros_like(mean), rewards.float() - baseline)
    return centred if mask is None else torch.where(mask, centred, torch.zeros_like(centred))


def baseline_advantages(
    rewards: torch.Tensor,
    group_size: int,
    *,
    baseline: Baseline,
    scale: Scale = "none",
    eps: float = 1e-4,
    unbiased_std: bool = False,
    ema_value: float | None = None,
    generator: torch.Generator | None = None,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """(R - b) / (batch std + eps) or R - b, for the study's non-mean baselines b; with ``mask`` ([N*G] bool) the
    group and batch statistics are the members' and the others get 0.

    >>> baseline_advantages(torch.tensor([1.0, 0.0, 1.0, 1.0]), 2, baseline="ema", ema_value=0.25).tolist()
    [0.75, -0.25, 0.75, 0.75]
    >>> baseline_advantages(torch.tensor([1.0, 0.0]), 2, baseline="none").tolist()
    [1.0, 0.0]
    """
    if baseline not in BASELINES:
        raise ValueError(f"baseline must be one of {', '.join(BASELINES)}; got {baseline!r}")
    if scale == "group":
        raise ValueError(f"baseline={baseline!r} does not centre each group, so a group's std may be 0: use scale='batch' or 'none'")
    mean, std = group_stats(rewards, group_size, unbiased_std=unbiased_std, mask=mask)
    if baseline == "ema":
        if ema_value is None:
            raise ValueError("baseline='ema' needs ema_value (see EMABaseline)")
        b = torch.full_like(mean, float(ema_value))
    elif baseline == "gaussian":
        n_groups = rewards.numel() // group_size
        draws = torch.randn(n_groups, generator=generator).repeat_interleave(group_size)  # one draw per group
        b = mean + std * draws
    elif baseline == "none":
        b = torch.zeros_like(mean)
    else:
        b = mean
    centred = rewards.float() - b
    if mask is not None:
        centred = torch.where(mask, centred, torch.zeros_like(centred))
    if scale == "batch":
        return centred / (_batch_std(rewards, unbiased_std, mask) + eps)
    return centred


def normalize_then_sum_advantages(
    per_func: torch.Tensor, weights: torch.Tensor, group_size: int, *, eps: float = 1e-4, unbiased_std: bool = False,
) -> torch.Tensor:
    """TRL's ``normalize_then_sum`` (GDPO): standardise each function within its group, sum with the weights, then
    standardise the sum over the batch.

    Args:
        per_func: [N*G, K] each reward function's values, NaN where it abstained; groups contiguous.
        weights: [K] the reward weights.
        group_size: G.

    Returns:
        [N*G]: a function that abstains on a sample adds nothing to its sum; a sample on which all abstain gets 0
        and is left out of the batch statistics. A function whose group is all equal contributes exactly 0 there.

    >>> per_func = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.0, 0.0]])  # two groups of 2, two functions
    >>> [round(a, 3) for a in normalize_then_sum_advantages(per_func, torch.ones(2), 2).tolist()]
    [0.0, 0.0, 1.414, -1.414]
    >>> nan = float("nan")  # the second function abstains on group 0; nobody scores sample 2
    >>> per_func = torch.tensor([[1.0, nan], [0.0, nan], [nan, nan], [1.0, 2.0]])
    >>> [round(a, 3) for a in normalize_then_sum_advantages(per_func, torch.ones(2), 2).tolist()]
    [1.225, -1.225, 0.0, 0.0]
    """
    if per_func.dim() != 2 or weights.shape != (per_func.shape[1],):
        raise ValueError(f"per_func must be [B, K] and weights [K]; got {tuple(per_func.shape)} and {tuple(weights.shape)}")
    columns = [group_advantages(per_func[:, k], group_size, unbiased_std=unbiased_std, eps=eps) for k in range(per_func.shape[1])]
    scored = ~torch.isnan(per_func)  # [B, K]
    total = (torch.stack(columns, dim=1) * weights.float()).sum(dim=1)  # [B]; an abstention's column value is 0
    total = torch.where(scored.any(dim=1), total, torch.full_like(total, math.nan))
    return group_advantages(total, total.numel(), unbiased_std=unbiased_std, eps=eps)


class EMABaseline:
    """Bias-corrected exponential moving average of batch mean rewards (Adam-style correction).

    :meth:`baseline_for` is the baseline for the current batch; call :meth:`update` with the
    batch's mean reward after using it. Before the first update there is no history, and the
    baseline is the mean of the batch being scored.

    >>> ema = EMABaseline(decay=0.9)
    >>> ema.update(1.0); round(ema.value, 6)   # 0.1 / (1 - 0.9): exactly the first mean
    1.0
    >>> ema.update(0.0); round(ema.value, 6)   # (0.09 + 0) / (1 - 0.81)
    0.473684
    >>> EMABaseline().baseline_for(0.25)   # no history yet: the batch's own mean
    0.25
    """

    def __init__(self, decay: float = 0.9):
        self.decay = decay
        self.average = 0.0
        self.count = 0

    def update(self, batch_mean: float) -> None:
        self.average = self.decay * self.average + (1 - self.decay) * batch_mean
        self.count += 1

    @property
    def value(self) -> float:
        return self.average / (1 - self.decay**self.count) if self.count else float("nan")

    def baseline_for(self, batch_mean: float) -> float:
        """The baseline to subtract from a batch whose mean reward is ``batch_mean``."""
        return self.value if self.count else batch_mean

    def state_dict(self) -> dict[str, float]:
        return {"decay": self.decay, "average": self.average, "count": self.count}

    def load_state_dict(self, state: dict[str, float]) -> None:
        self.decay, self.average, self.count = state["decay"], state["average"], int(state["count"])


def informative_groups(rewards: torch.Tensor, group_size: int) -> torch.Tensor:
    """[N] bool, True for groups whose rewards are not all equal (DAPO's dynamic-sampling filter); abstentions (NaN)
    are left out, so a group needs two different scored rewards.

    >>> informative_groups(torch.tensor([1.0, 1.0, 0.0, 1.0, 0.5, 0.5, 1.0, float("nan")]), 2).tolist()
    [False, True, False, False]
    """
    grouped = rewards.float().view(_check_groups(rewards, group_size), group_size)
    return grouped.nan_to_num(-math.inf).amax(dim=1) > grouped.nan_to_num(math.inf).amin(dim=1)
