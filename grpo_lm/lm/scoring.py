"""Turning completions into one scalar reward each, from several weighted reward functions.

The combination is TRL's: each function returns one value per completion, or ``None`` to
abstain; the reward of a completion is the weighted sum over the functions that did not abstain.
A completion on which every function abstains gets reward NaN here, which the trainer turns into
an advantage of exactly 0. ``async def`` reward functions are awaited concurrently.

A reward model is one more function here (:class:`grpo_lm.lm.reward_models.RewardModel`), its scores its values.

A reward function that raises, returns the wrong number of values, or returns something that is
not a finite number stops the run with :class:`RewardFunctionError`, naming the function and the
sample: never a silent 0.
"""

from __future__ import annotations

import asyncio
import inspect
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import torch

from grpo_lm.errors import ConfigError, RewardFunctionError
from reward_fns import RewardFunc, RewardSpecError, load_reward_func


@dataclass
class RewardSet:
    """Named reward functions with their weights."""

    names: list[str]
    funcs: list[RewardFunc]
    weights: list[float]

    @classmethod
    def from_specs(
        cls, specs: Sequence[str | RewardFunc], weights: Sequence[float] | None = None, params: Mapping[str, dict[str, Any]] | None = None
    ) -> RewardSet:
        """Resolve ``reward_funcs`` entries with their factory params: names, ``module:fn`` and ``file.py:fn`` specs, or
        (from the Python API) callables, each named by its ``__name__``, as TRL logs them."""
        params = dict(params or {})
        for spec, p in params.items():
            if not isinstance(p, dict):
                raise ConfigError(f"reward_kwargs: parameters of '{spec}' must be a mapping of name to value, got {p!r}")
        unknown = set(params) - {s for s in specs if isinstance(s, str)}
        if unknown:
            raise ConfigError(f"reward_kwargs: parameters given for {', '.join(sorted(unknown))}, which is not in reward_funcs")
        names, funcs = [], []
        for i, spec in enumerate(specs):
            if not isinstance(spec, str):
                names.append(_callable_name(spec, i))
                funcs.append(spec)
                continue
            try:
                name, fn = load_reward_func(spec, params.get(spec))
            except RewardSpecError as exc:
                raise ConfigError(str(exc)) from None
            names.append(name)
            funcs.append(fn)
        if len(set(names)) != len(names):
            raise ConfigError(f"reward_funcs: two functions share a name ({', '.join(names)}); metrics are logged by name")
        w = list(weights) if weights is not None else [1.0] * len(funcs)
        if len(w) != len(funcs):
            raise ConfigError(f"reward_weights: {len(w)} weights for {len(funcs)} reward functions")
        return cls(names, funcs, w)

    def _call_all(self, kwargs: dict[str, Any]) -> list[Any]:
        """Call every function; coroutine functions run concurrently. Exceptions are returned, not raised."""
        results: list[Any] = [None] * len(self.funcs)
        pending: list[tuple[int, Any]] = []
        for i, fn in enumerate(self.funcs):
            try:
                if inspect.iscoroutinefunction(fn):
                    pending.append((i, fn(**kwargs)))
                else:
                    results[i] = fn(**kwargs)
            except Exception as exc:  # noqa: BLE001 - user code; reported with its name below
                results[i] = exc
        if pending:
            async def gather() -> list[Any]:
                return await asyncio.gather(*(c for _, c in pending), return_exceptions=True)

            for (i, _), value in zip(pending, asyncio.run(gather())):
                results[i] = value
        return results

    def _offending_sample(self, fn: RewardFunc, kwargs: dict[str, Any]) -> int | None:
        """Re-run a failing function one sample at a time to find the first sample it fails on."""
        n = len(kwargs["completions"])
        for i in range(n):
            one = {k: (v[i:i + 1] if isinstance(v, list) and len(v) == n else v) for k, v in kwargs.items()}
            try:
                out = fn(**one)
                if inspect.isawaitable(out):
                    asyncio.run(_await(out))
            except Exception:  # noqa: BLE001
                return i
        return None

    def score(
        self,
        prompts: list[str],
        completions: list[str],
        completion_ids: list[list[int]] | None,
        columns: Mapping[str, list[Any]],
        trainer_state: Mapping[str, Any],
    ) -> tuple[torch.Tensor, dict[str, list[float | None]]]:
        """Return the combined reward [B] (NaN where all abstain) and each function's values."""
        n = len(completions)
        kwargs = {"prompts": prompts, "completions": completions, "completion_ids": completion_ids,
                  "trainer_state": MappingProxyType(dict(trainer_state)), **columns}
        # Python floats (doubles), then one tensor: indexing a tensor per sample took 1.36 ms per 128 completions, this 0.14.
        total = [0.0] * n
        counted = [False] * n
        per_func: dict[str, list[float | None]] = {}
        for name, fn, weight, values in zip(self.names, self.funcs, self.weights, self._call_all(kwargs)):
            if isinstance(values, Exception):
                i = self._offending_sample(fn, kwargs)
                where = f" on sample {i} (prompt {prompts[i]!r}, completion {completions[i]!r})" if i is not None else ""
                raise RewardFunctionError(f"reward function '{name}' raised {type(values).__name__}: {values}{where}")
            if not isinstance(values, Sequence) or isinstance(values, (str, bytes)) or len(values) != n:
                got = f"{len(values)} values" if isinstance(values, Sequence) else f"a {type(values).__name__}"
                raise RewardFunctionError(f"reward function '{name}' returned {got} for {n} completions; return one float or None per completion")
            clean: list[float | None] = []
            for i, v in enumerate(values):
                if v is None:
                    clean.append(None)
                    continue
                if not isinstance(v, numbers.Real) or not math.isfinite(float(v)):
                    raise RewardFunctionError(
                        f"reward function '{name}' returned {v!r} for sample {i} (prompt {prompts[i]!r}); rewards must be finite numbers or None"
                    )
                total[i] += weight * float(v)
                counted[i] = True
                clean.append(float(v))
            per_func[name] = clean
        return torch.tensor([t if c else math.nan for t, c in zip(total, counted)], dtype=torch.float64).float(), per_func


def _callable_name(fn: Any, i: int) -> str:
    """The metrics name of reward_funcs entry ``i``, a callable; anything else is refused with what it is."""
    from transformers import PreTrainedModel

    if isinstance(fn, PreTrainedModel):  # an nn.Module is callable, but not with a reward function's keywords
        raise ConfigError(f"reward_funcs: entry {i} is a {type(fn).__name__}; a reward model loads through "
                          "grpo_lm.lm.reward_models.reward_set, which wraps it as a reward function")
    if not callable(fn):
        raise ConfigError(f"reward_funcs: entry {i} is a {type(fn).__name__} ({fn!r:.40}), neither a callable nor a reward name "
                          "or spec (see `grpo-lm rewards`)")
    return getattr(fn, "__name__", type(fn).__name__)


async def _await(awaitable: Any) -> Any:
    return await awaitable
