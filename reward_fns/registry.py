"""Name -> reward function registry, and loading user plug-ins named on the command line.

A ``reward_funcs`` entry is one of:

* a registered name, ``exact_match``;
* ``package.module:function``, imported like any module;
* ``path/to/file.py:function``, the file executed as a module.

A file or module named here **is executed as Python code** with your permissions, exactly like
any plug-in; name only code you trust. Keyword parameters (``reward_kwargs`` in the config) make
the entry a factory: ``fn(**params)`` is called once and must return the reward function.
Registered factories with no parameters given are called with their defaults.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

RewardFunc = Callable[..., list[Any]]
"""``fn(prompts, completions, completion_ids=None, **kwargs) -> list[float | None]``."""


class RewardSpecError(ValueError):
    """A reward_funcs entry that cannot be resolved; the message names it and the fix."""


@dataclass(frozen=True)
class Entry:
    fn: Callable[..., Any]
    factory: bool


REWARD_FUNCS: dict[str, Entry] = {}


def register(name: str, *, factory: bool = False) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator: make ``fn`` available as ``name`` (``factory=True``: it builds the reward function)."""

    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        if name in REWARD_FUNCS:
            raise ValueError(f"reward function '{name}' is already registered")
        REWARD_FUNCS[name] = Entry(fn, factory)
        return fn

    return wrap


def load_plugin(location: str, attr: str, spec: str, field: str = "reward_funcs", error: type[Exception] = RewardSpecError) -> Any:
    """``attr`` of the file ``location`` (a path ending in .py, executed as Python code) or of the importable module
    ``location``; what cannot be loaded is one ``error`` that names ``field`` and ``spec``. Reward and environment plug-ins
    both load here."""
    if location.endswith(".py"):
        path = Path(location)
        if not path.is_file():
            raise error(f"{field}: '{spec}': no such file '{path}'")
        module_name = f"grpo_lm_plugin_{abs(hash(str(path.resolve())))}"
        module_spec = importlib.util.spec_from_file_location(module_name, path)
        if module_spec is None or module_spec.loader is None:
            raise error(f"{field}: '{spec}': '{path}' cannot be loaded as a Python module")
        module = importlib.util.module_from_spec(module_spec)
        sys.modules[module_name] = module
        module_spec.loader.exec_module(module)
        if not hasattr(module, attr):
            raise error(f"{field}: '{spec}': '{path}' defines no '{attr}'")
        return getattr(module, attr)
    try:
        module = importlib.import_module(location)
    except ImportError as exc:
        raise error(f"{field}: '{spec}': cannot import module '{location}' ({exc})") from None
    if not hasattr(module, attr):
        raise error(f"{field}: '{spec}': module '{location}' has no '{attr}'")
    return getattr(module, attr)


def load_reward_func(spec: str, params: dict[str, Any] | None = None) -> tuple[str, RewardFunc]:
    """Resolve one ``reward_funcs`` entry to ``(name, reward function)``.

    The name is what metrics are logged under: the registered name, or the function's name for
    a plug-in.
    """
    if ":" in spec and spec not in REWARD_FUNCS:
        location, _, attr = spec.rpartition(":")
        if not location or not attr:
            raise RewardSpecError(f"reward_funcs: '{spec}': expected 'module:function' or 'file.py:function'")
        obj = load_plugin(location, attr, spec)
        name, factory = attr, params is not None
    elif spec in REWARD_FUNCS:
        entry = REWARD_FUNCS[spec]
        obj, name, factory = entry.fn, spec, entry.factory
        if params and not factory:
            raise RewardSpecError(f"reward_kwargs: '{spec}' is a plain reward function and takes no parameters")
    else:
        known = ", ".join(sorted(REWARD_FUNCS))
        raise RewardSpecError(f"reward_funcs: unknown reward function '{spec}'; known: {known} (or give module:function or file.py:function)")
    if factory:
        try:
            obj = obj(**(params or {}))
        except TypeError as exc:
            raise RewardSpecError(f"reward_kwargs: '{spec}': {exc}") from None
    if not callable(obj):
        raise RewardSpecError(f"reward_funcs: '{spec}' is a {type(obj).__name__}, not a callable reward function")
    return name, obj
