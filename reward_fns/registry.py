"""Name -> reward function registry used by the CLI and YAML ``reward_funcs`` option."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

RewardFunc = Callable[..., list[Any]]
"""``fn(prompts, completions, completion_ids=None, **kwargs) -> list[float | None]``."""

REWARD_FUNCS: dict[str, RewardFunc] = {}


def register(name: str) -> Callable[[RewardFunc], RewardFunc]:
    """Decorator that makes a reward function available under ``name``."""

    def wrap(fn: RewardFunc) -> RewardFunc:
        if name in REWARD_FUNCS:
            raise ValueError(f"reward function '{name}' is already registered")
        REWARD_FUNCS[name] = fn
        return fn

    return wrap


def get_reward_func(name: str) -> RewardFunc:
    """Look up a registered reward function; the error lists every valid name."""
    try:
        return REWARD_FUNCS[name]
    except KeyError:
        known = ", ".join(sorted(REWARD_FUNCS))
        raise KeyError(f"reward_funcs: unknown reward function '{name}'; known: {known}") from None
