"""Turning completions into one scalar reward each, from several weighted reward functions.

The combination is TRL's: each function returns one value per completion, or ``None`` to
abstain; the reward of a completion is the weighted sum over the functions that did not abstain.
A completion on which every function abstains gets reward NaN here, which the trainer turns into
an advantage of exactly 0. ``async def`` reward functions are awaited concurrently. Every function gets TRL's keywords:
the prompts, completions, completion ids and dataset columns (as the dataset holds them), ``trainer_state`` (the trainer's
``transformers.TrainerState``) and ``log_metric`` / ``log_extra`` (:class:`RewardLog`).

A reward model is one more function here (:class:`grpo_lm.lm.reward_models.RewardModel`), its scores its values, under the
same time limit.

**Time limit** (``reward_timeout``, ours: TRL has none). Each call runs in a daemon thread, and the caller waits at most
``timeout`` seconds for it; coroutine functions run together on one event loop in such a thread, each with the same limit.
A call past it stops the run with :class:`RewardFunctionError` naming the function, where it was (the step) and the batch's
first prompt. Python cannot kill a thread, so the late call is left running; being a daemon, it holds neither the caller
nor the interpreter's exit, and the event loop's executor (``asyncio.to_thread``) runs daemon threads too (a
``ThreadPoolExecutor``'s workers are joined at exit). C code that holds the GIL for ever (a regex that backtracks without
end) stops the waiting thread too; for it, :data:`GIL_GRACE_S` seconds past the limit, ``faulthandler`` ends the process
(exit 1, each thread's stack on stderr), since no Python code can run any more. Not covered: a process the function
started, and a thread pool of the user's own. Every function runs outside the main thread, where ``signal.signal`` is refused.

A reward function that raises, returns the wrong number of values, or returns something that is
not a finite number stops the run with :class:`RewardFunctionError`, naming the function and the
sample: never a silent 0. The error's ``frames`` are the last frames of the user's own code in the traceback.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import faulthandler
import inspect
import json
import math
import numbers
import os
import sys
import sysconfig
import threading
import traceback
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from transformers import TrainerState

import reward_fns
from grpo_lm.errors import ConfigError, RewardFunctionError
from reward_fns import RewardFunc, RewardSpecError, load_reward_func

COMPLETION_COLUMNS = frozenset({"step", "prompt", "completion", "turns", "answer", "reward", "advantage", "correct"})
"""The logged completions table's own columns (:meth:`grpo_lm.lm.run_log.RunLog.completion_rows`, with ``rewards/<name>``),
which ``log_extra`` may not take."""


GIL_GRACE_S = 4.0
"""Seconds past ``reward_timeout`` after which a reward call that holds the GIL ends the process (faulthandler's watchdog)."""

@dataclass
class RewardLog:
    """What the reward functions scoring one batch gave TRL's ``log_metric`` and ``log_extra`` keywords."""

    metrics: dict[str, list[float]] = field(default_factory=dict)
    """Each metric's values, one per call; the step's metrics row holds their mean (over the processes too, as TRL's)."""
    extra: dict[str, list[Any]] = field(default_factory=dict)
    """Each extra column of the logged completions table, one value per completion."""

    def log_metric(self, name: str, value: float) -> None:
        """TRL's ``log_metric(name, value)``: one number for this batch."""
        try:
            number = float(value)
        except (TypeError, ValueError):
            number = math.nan
        if not isinstance(name, str) or not math.isfinite(number):
            raise ValueError(f"log_metric({name!r}, {value!r}): give a name and a finite number")
        self.metrics.setdefault(name, []).append(number)

    def log_extra(self, column: str, values: Sequence[Any]) -> None:
        """TRL's ``log_extra(column, values)``: one value per completion (a second call for the column extends it)."""
        if not isinstance(column, str) or column in COMPLETION_COLUMNS or column.startswith("rewards/"):
            raise ValueError(f"log_extra: {column!r} is not a name the completions table can take (its own columns: "
                             f"{', '.join(sorted(COMPLETION_COLUMNS))} and rewards/<name>)")
        if not isinstance(values, Sequence) or isinstance(values, (str, bytes)):
            raise ValueError(f"log_extra({column!r}, ...): give a list of one value per completion, got a {type(values).__name__}")
        try:  # completions.jsonl holds them
            json.dumps(list(values))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"log_extra({column!r}, ...): the values must be JSON data (text, numbers, lists, dicts, None): {exc}") from None
        self.extra.setdefault(column, []).extend(values)

    def means(self) -> dict[str, float]:
        """Each metric's mean over its calls."""
        return {name: sum(values) / len(values) for name, values in self.metrics.items()}


def add_metrics(row: dict[str, Any], metrics: Mapping[str, float]) -> None:
    """Add the metrics reward functions logged to a metrics ``row``; a name the row has already is refused, never overwritten."""
    taken = sorted(set(metrics) & set(row))
    if taken:
        raise RewardFunctionError(f"log_metric: {', '.join(repr(t) for t in taken)} is one of the run's own metrics; log it under "
                                  "another name")
    row.update(metrics)


@dataclass
class RewardSet:
    """Named reward functions with their weights."""

    names: list[str]
    funcs: list[RewardFunc]
    weights: list[float]
    timeout: float = 0.0
    """Seconds each call may run (``reward_timeout``); 0 waits forever."""

    @classmethod
    def from_specs(
        cls, specs: Sequence[str | RewardFunc], weights: Sequence[float] | None = None, params: Mapping[str, dict[str, Any]] | None = None,
        timeout: float = 0.0,
    ) -> RewardSet:
        """Resolve ``reward_funcs`` entries with their factory params: names, ``module:fn`` and ``file.py:fn`` specs, or
        (from the Python API) callables, each named by its ``__name__``, as TRL logs them; each call may run ``timeout`` seconds."""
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
        return cls(names, funcs, w, timeout)

    def _call_all(self, kwargs: dict[str, Any], where: str) -> list[Any]:
        """Call every function, each under the time limit; coroutine functions run concurrently. Exceptions are returned, not
        raised; a call past the limit raises RewardFunctionError naming it."""
        results: list[Any] = [None] * len(self.funcs)
        pending: list[tuple[int, Callable[[], Awaitable[Any]]]] = []
        for i, fn in enumerate(self.funcs):
            if inspect.iscoroutinefunction(fn):
                pending.append((i, lambda fn=fn: fn(**kwargs)))
                continue
            ended, results[i] = _call_in_thread(lambda fn=fn: fn(**kwargs), self.timeout)
            if not ended:
                raise self._late(i, kwargs, where)
        if pending:
            awaited = _await_in_thread(pending, self.timeout)
            for i, _ in pending:
                if i not in awaited:
                    raise self._late(i, kwargs, where)
                results[i] = awaited[i]
        return results

    def _late(self, i: int, kwargs: dict[str, Any], where: str) -> RewardFunctionError:
        n, first = len(kwargs["completions"]), kwargs["prompts"][0]
        return RewardFunctionError(f"reward_timeout: reward function '{self.names[i]}' did not return within {self.timeout:g} s{where} "
                                   f"({n} completions, the first for prompt {first!r}); make it return sooner, or raise "
                                   "reward_timeout (0 waits forever)")

    def _offending_sample(self, fn: RewardFunc, kwargs: dict[str, Any]) -> int | None:
        """Re-run a failing function one sample at a time to find the first sample it fails on (None: none, or one ran late)."""
        n = len(kwargs["completions"])
        for i in range(n):
            one = {k: (v[i:i + 1] if isinstance(v, list) and len(v) == n else v) for k, v in kwargs.items()}
            if inspect.iscoroutinefunction(fn):
                awaited = _await_in_thread([(0, lambda one=one: fn(**one))], self.timeout)
                ended, value = 0 in awaited, awaited.get(0)
            else:
                ended, value = _call_in_thread(lambda one=one: fn(**one), self.timeout)
            if not ended:
                return None
            if isinstance(value, BaseException):
                return i
        return None

    def score(
        self,
        prompts: list[Any],
        completions: list[Any],
        completion_ids: list[list[int]] | None,
        columns: Mapping[str, list[Any]],
        trainer_state: TrainerState,
        log: RewardLog | None = None,
        where: str = "",
    ) -> tuple[torch.Tensor, dict[str, list[float | None]]]:
        """Return the combined reward [B] (NaN where all abstain) and each function's values.

        Every function gets ``trainer_state`` (the trainer's own, live, as TRL passes it) and ``log``'s ``log_metric`` and
        ``log_extra`` (a throwaway log if None); ``where`` (`` at step 3``) says in a timeout's message where the call was.
        """
        n = len(completions)
        log = log if log is not None else RewardLog()
        kwargs = {"prompts": prompts, "completions": completions, "completion_ids": completion_ids, **columns,
                  "trainer_state": trainer_state, "log_extra": log.log_extra, "log_metric": log.log_metric}
        # Python floats (doubles), then one tensor: indexing a tensor per sample took 1.36 ms per 128 completions, this 0.14.
        total = [0.0] * n
        counted = [False] * n
        per_func: dict[str, list[float | None]] = {}
        for name, fn, weight, values in zip(self.names, self.funcs, self.weights, self._call_all(kwargs, where)):
            if isinstance(values, BaseException):
                i = self._offending_sample(fn, kwargs)
                at = f" on sample {i} (prompt {prompts[i]!r}, completion {completions[i]!r})" if i is not None else ""
                raise RewardFunctionError(f"reward function '{name}' raised {type(values).__name__}: {values}{at}",
                                          user_frames(values)) from values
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
        for column, values in log.extra.items():
            if len(values) != n:
                raise RewardFunctionError(f"log_extra: column '{column}' got {len(values)} values for {n} completions; give one per completion")
        return torch.tensor([t if c else math.nan for t, c in zip(total, counted)], dtype=torch.float64).float(), per_func


class _DaemonExecutor(concurrent.futures.ThreadPoolExecutor):
    """A reward coroutine's event-loop executor (``asyncio.to_thread``, ``run_in_executor(None, ...)``): each call in a daemon
    thread of its own, which interpreter exit does not wait for, where it joins a ThreadPoolExecutor's workers."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> concurrent.futures.Future[Any]:
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()

        def run() -> None:
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(fn(*args, **kwargs))
                except BaseException as exc:  # noqa: BLE001 - handed to the awaiting coroutine
                    future.set_exception(exc)

        threading.Thread(target=run, name="reward executor", daemon=True).start()
        return future


def _call_in_thread(call: Callable[[], Any], timeout: float) -> tuple[bool, Any]:
    """Whether ``call()``, run in a daemon thread, ended within ``timeout`` seconds (0: no limit), and then its value or exception.

    A call past the limit is left running (Python cannot stop a thread). The thread gets the caller's CUDA device and grad
    mode, which are per thread.
    """
    out: list[Any] = []
    ended = threading.Event()
    device = torch.cuda.current_device() if torch.cuda.is_initialized() else None
    grad = torch.is_grad_enabled()

    def run() -> None:
        try:
            if device is not None:
                torch.cuda.set_device(device)
            torch.set_grad_enabled(grad)
            out.append(call())
        except BaseException as exc:  # noqa: BLE001 - user code (SystemExit too): returned, and reported with its name
            out.append(exc)
        finally:
            ended.set()

    if timeout:
        # The backstop for a call that never lets this thread run again (C code holding the GIL, as a regex that backtracks
        # for ever): faulthandler's watchdog is a C thread, which ends the process without the GIL. Armed before the start,
        # since the new thread may take the GIL before start() returns.
        _arm_backstop(timeout + GIL_GRACE_S)
    threading.Thread(target=run, name="reward function", daemon=True).start()
    try:
        return (True, out[0]) if ended.wait(timeout or None) else (False, None)
    finally:
        if timeout:
            faulthandler.cancel_dump_traceback_later()


def _arm_backstop(seconds: float) -> None:
    """faulthandler's exit after ``seconds``, its stacks on stderr's file descriptor (the process's own where sys.stderr has
    none, as under a capturing test runner); without a descriptor to write to, no backstop."""
    for stream in (sys.stderr, sys.__stderr__):
        try:
            faulthandler.dump_traceback_later(seconds, exit=True, file=stream)
            return
        except (AttributeError, ValueError, OSError):  # io.UnsupportedOperation is an OSError and a ValueError
            continue


def _await_in_thread(calls: list[tuple[int, Callable[[], Awaitable[Any]]]], timeout: float) -> dict[int, Any]:
    """Await each call's coroutine, concurrently, on a new event loop in a daemon thread; the value or exception of each that
    ended within ``timeout`` seconds (0: no limit), by its index.

    The late ones are cancelled and given a second to end; the loop is closed without waiting for them or its executor. A
    coroutine that blocks the loop itself (``time.sleep``) is caught by the wait on the thread, at the same limit.
    """
    results: dict[int, Any] = {}

    async def one(i: int, make: Callable[[], Awaitable[Any]]) -> None:
        try:
            results[i] = await make()
        except Exception as exc:  # noqa: BLE001 - user code: returned; a cancelled one (BaseException) stays out, as late
            results[i] = exc

    async def every() -> None:
        asyncio.get_running_loop().set_default_executor(_DaemonExecutor())
        tasks = [asyncio.ensure_future(one(i, make)) for i, make in calls]
        _, late = await asyncio.wait(tasks, timeout=timeout or None)
        for task in late:
            task.cancel()
        if late:
            await asyncio.wait(late, timeout=1.0)

    def run() -> None:
        loop = asyncio.new_event_loop()
        try:
            loop.run_until_complete(every())
        finally:
            loop.close()

    ended, failure = _call_in_thread(run, timeout)
    if ended and failure is not None:
        raise failure
    return dict(results)


_OURS = tuple(str(p) + os.sep for p in (Path(__file__).resolve().parents[1], Path(reward_fns.__file__).resolve().parent))
_LIBRARIES = tuple({os.path.realpath(sysconfig.get_paths()[k]) + os.sep for k in ("purelib", "platlib")})
_STDLIB = tuple({os.path.realpath(sysconfig.get_paths()[k]) + os.sep for k in ("stdlib", "platstdlib")})


def user_frames(exc: BaseException, limit: int = 3) -> list[str]:
    """The last ``limit`` frames of ``exc``'s traceback in the user's own code, as Python prints them (file, line, function,
    code; without 3.11's carets): not grpo-lm's, not the standard library's (threading, asyncio), and not an installed package's unless no other
    is left (a reward plug-in installed as a package)."""
    def kind(filename: str) -> str:
        path = os.path.realpath(filename)
        if filename.startswith("<") or path.startswith(_OURS):  # ours, or code without a file
            return "skipped"
        if path.startswith(_LIBRARIES):
            return "library"
        return "stdlib" if path.startswith(_STDLIB) else "user"

    frames = [(f, kind(f.filename)) for f in traceback.extract_tb(exc.__traceback__)]
    theirs = [f for f, k in frames if k == "user"] or [f for f, k in frames if k == "library"]
    return [f'  File "{f.filename}", line {f.lineno}, in {f.name}\n    {(f.line or "").strip()}\n' for f in theirs[-limit:]]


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

