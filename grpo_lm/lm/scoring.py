"""Turning completions into one scalar reward each, from several weighted reward functions.

The combination is TRL's: each function returns one value per completion or ``None`` to abstain;
the reward of a completion is the weighted sum over the functions that did not abstain (a NaN-sum).
A completion on which every function abstains gets reward NaN, which the trainer maps to an
advantage of 0 for it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from grpo_lm.errors import ConfigError
from reward_fns import RewardFunc, get_reward_func


@dataclass
class RewardSet:
    """Named reward functions with their weights."""

    names: list[str]
    funcs: list[RewardFunc]
    weights: list[float] = field(default_factory=list)

    @classmethod
    def from_names(cls, names: Sequence[str], weights: Sequence[float] | None = None) -> RewardSet:
        try:
            funcs = [get_reward_func(n) for n in names]
        except KeyError as exc:
            raise ConfigError(exc.args[0]) from None
        w = list(weights) if weights is not None else [1.0] * len(funcs)
        if len(w) != len(funcs):
            raise ConfigError(f"reward_weights: {len(w)} weights for {len(funcs)} reward functions")
        return cls(list(names), funcs, w)

    def score(
        self,
        prompts: list[str],
        completions: list[str],
        completion_ids: list[list[int]] | None,
        columns: Mapping[str, list[Any]],
        trainer_state: Mapping[str, Any],
    ) -> tuple[torch.Tensor, dict[str, list[float | None]]]:
        """Return the combined reward [B] (NaN where all abstain) and each function's raw values."""
        per_func: dict[str, list[float | None]] = {}
        total = torch.zeros(len(completions), dtype=torch.float64)
        counted = torch.zeros(len(completions), dtype=torch.bool)
        for name, fn, weight in zip(self.names, self.funcs, self.weights):
            # Keywords, as TRL calls them: `def reward_len(completions, **kwargs)` must work unchanged.
            values = fn(prompts=prompts, completions=completions, completion_ids=completion_ids, trainer_state=trainer_state, **columns)
            if len(values) != len(completions):
                raise ValueError(f"reward function '{name}' returned {len(values)} values for {len(completions)} completions")
            for i, v in enumerate(values):
                if v is None:
                    continue
                if not math.isfinite(float(v)):
                    raise ValueError(f"reward function '{name}' returned {v} for sample {i}; rewards must be finite or None")
                total[i] += weight * float(v)
                counted[i] = True
            per_func[name] = list(values)
        total[~counted] = float("nan")
        return total.float(), per_func
