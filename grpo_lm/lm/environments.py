"""Multi-turn environments in LM mode: a contract as small as gymnasium's, tool calls, and the built-in environments
(the episodes themselves run in :mod:`grpo_lm.lm.episodes`).

An *environment* is any object with

* ``reset(row) -> str``: the first observation, appended to the row's prompt (``""`` adds nothing);
* ``step(completion_text) -> (observation | None, reward | None, done)``: the model's turn goes in;
  the environment's reply (appended to the transcript, then the model speaks again), a reward
  (summed over the episode; None adds nothing) and whether the episode is over come out.

One instance is made per episode, ``Class()``; G episodes of one dataset row form a group, and the
episode reward (plus any ``reward_funcs``, which score the whole transcript) goes through the same
:func:`grpo_lm.advantages.group_advantages` as a single-turn completion. An episode also ends at
``max_turns`` model turns, when a turn runs out of ``max_completion_length`` tokens, or when the
transcript reaches ``max_transcript_length`` tokens.

The transcript is one token sequence after the prompt: the model's turns (each ending with EOS, as it
sampled them) and the environment's observations, tokenized as they are appended. The rollout's
``completion_mask`` is 1 on the model's tokens alone, so the loss, the KL and the entropy never see a
token the environment or a tool wrote, while its ``attention_mask`` covers both, so every model turn
is scored in the context it was sampled in.

*Tools* are plain Python functions with type hints and a docstring (TRL's ``tools`` contract: each is
described by ``transformers.utils.get_json_schema``, and one that cannot be is refused).
:class:`ToolEnvironment` runs them in a worker thread with ``tool_timeout`` seconds to answer. On text
prompts a model turn of the form ``<tool>name(arg, ...)</tool>`` (literal Python arguments) is a call,
and its result, or the error (an exception, a bad call, a timeout), is the observation ``[text]``.
Any other turn is the final answer.

*Conversational prompts* (message lists) make an episode a conversation through the chat template
(:mod:`grpo_lm.lm.chat`): the first render has the tools' schemas and ``reset()``'s text appended
to the last message, as TRL's; a model turn is recorded as an assistant message, its ``<tool_call>``
JSON blocks (the Qwen2.5/Qwen3/Hermes format, one or more a turn) as its ``tool_calls``; an
observation is appended as ``tool`` messages after a tool-call turn, else a ``user`` one (``step``
may also return messages), and the transcript gets exactly the tokens the template writes for them
and the next generation prompt (:func:`grpo_lm.lm.chat.turn_delta`), never a re-tokenized model turn.
Bad JSON, an unknown tool or a timeout is that call's ``tool`` message.

TRL's ``tools=`` and ``environment_factory=`` map onto :class:`FunctionTools` and
:class:`FactoryEnvironment`. Departures from TRL: a named environment is a gymnasium-like
``reset``/``step`` class that owns the episode's end and reward; the only chat tool-call format is
``<tool_call>`` JSON (TRL reads each template's own with ``parse_response``); a tool's error is
``error: Type: message``; factories make one object per episode (TRL pools them), and a dict of
factories is not implemented; a template that re-renders earlier turns is refused (TRL swaps in a
training template).

Built-in environments (``grpo-lm environments``) are listed in :data:`ENVIRONMENTS`; any other is
named as ``file.py:Class`` or ``module:Class``, like a reward function, and is executed as Python code.
"""

from __future__ import annotations

import ast
import contextlib
import inspect
import json
import re
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from grpo_lm.errors import ConfigError
from reward_fns.registry import load_plugin

Observation = str | list[dict[str, Any]] | None
"""What ``step`` returns to the model: text, or (conversational runs) chat messages; None ends the episode."""


class Environment(Protocol):
    """What an LM-mode environment implements (see the module docstring)."""

    def reset(self, row: dict[str, Any]) -> str: ...

    def step(self, completion_text: str) -> tuple[Observation, float | None, bool]: ...


# ------------------------------------------------------------------------------ tools ----
TOOL_CALL = re.compile(r"^\s*<tool>\s*([A-Za-z_]\w*)\s*\((.*)\)\s*</tool>\s*$", re.DOTALL)
"""A turn that is a tool call: ``<tool>name(args)</tool>``, the arguments literal Python values."""
HERMES_CALL = re.compile(r"<tool_call>(.*?)(?:</tool_call>|$)", re.DOTALL)
"""One tool call in the Qwen2.5/Qwen3/Hermes chat format: ``<tool_call>{"name": ..., "arguments": {...}}</tool_call>``
(an unclosed one runs to the end of the turn, so that a call cut short is an error the model sees, not an answer)."""
TOOL_FORMATS = ("python", "hermes")
"""The tool-call syntaxes: ``<tool>name(args)</tool>`` for plain-text prompts, and the chat template's ``<tool_call>`` JSON."""


def describe_tool(fn: Callable[..., Any]) -> dict[str, Any]:
    """The JSON schema of a tool (what a chat template's ``tools=`` takes), or one line saying why it has none."""
    from transformers.utils import get_json_schema

    name = getattr(fn, "__name__", type(fn).__name__)
    if not callable(fn):
        raise ConfigError(f"tools: '{name}' is a {type(fn).__name__}, not a function; give plain Python functions")
    try:
        return get_json_schema(fn)
    except Exception as exc:  # noqa: BLE001 - transformers raises its own parsing errors; the message is what matters
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"tools: '{name}' cannot be described ({detail}); give every argument and the return a type hint, "
                          "and a docstring with an Args: line per argument") from None


@dataclass
class ToolCall:
    """One tool call read from a model turn: the tool's name and arguments, or why the call could not be read."""

    name: str
    arguments: str | dict[str, Any]
    """Literal Python positional arguments as text (``<tool>`` syntax), or the JSON object of keyword arguments."""
    error: str | None = None


def parse_tool_calls(text: str, tool_format: str) -> list[ToolCall] | None:
    """The tool calls of a model turn in ``tool_format`` (see :data:`TOOL_FORMATS`), or None where the turn calls none.

    >>> parse_tool_calls('<tool_call>\\n{"name": "add", "arguments": {"a": 1, "b": 2}}\\n</tool_call>', "hermes")
    [ToolCall(name='add', arguments={'a': 1, 'b': 2}, error=None)]
    >>> parse_tool_calls("<tool_call>{add</tool_call>", "hermes")[0].error
    "bad tool call '{add': not a JSON object with a name and arguments"
    >>> parse_tool_calls("<tool>add(1, 2)</tool>", "python"), parse_tool_calls("3", "python")
    ([ToolCall(name='add', arguments='1, 2', error=None)], None)
    """
    if tool_format == "python":
        call = TOOL_CALL.match(text)
        return None if call is None else [ToolCall(call.group(1), call.group(2))]
    bodies = HERMES_CALL.findall(text)
    if not bodies:
        return None
    calls = []
    for body in bodies:
        try:
            value = json.loads(body)
        except (ValueError, RecursionError):
            value = None
        # Some models write the arguments as a JSON string holding the object; both read the same.
        arguments = value.get("arguments", {}) if isinstance(value, dict) else None
        if isinstance(arguments, str):
            with contextlib.suppress(ValueError, RecursionError):
                arguments = json.loads(arguments)
        if not isinstance(value, dict) or not isinstance(value.get("name"), str) or not isinstance(arguments, dict):
            calls.append(ToolCall("", {}, f"bad tool call '{body.strip():.80}': not a JSON object with a name and arguments"))
        else:
            calls.append(ToolCall(value["name"], arguments))
    return calls


def assistant_message(text: str, calls: list[ToolCall] | None) -> dict[str, Any]:
    """The chat message of a model turn, as transformers' templates render it back: the text, and its well-formed calls as
    ``tool_calls`` (``{"type": "function", "function": {"name", "arguments"}}``) with their blocks taken out of the text."""
    good = [c for c in calls or [] if c.error is None]
    if not good:
        return {"role": "assistant", "content": text}
    # A call that could not be read stays in the text, as the model wrote it, so the template renders it back too.
    bad = [c for c in calls or [] if c.error is not None]
    content = text if bad else HERMES_CALL.sub("", text).strip()
    return {"role": "assistant", "content": content,
            "tool_calls": [{"type": "function", "function": {"name": c.name, "arguments": c.arguments}} for c in good]}


@dataclass
class ToolResult:
    """What one tool call gave: the observation text, and whether it was an error."""

    text: str
    error: bool


def call_tool(tools: dict[str, Callable[..., Any]], name: str, arguments: str | dict[str, Any], timeout: float) -> ToolResult:
    """Call ``name(arguments)`` (literal Python positional arguments as text, or a mapping of keyword arguments); every
    failure (unknown tool, arguments that are not literals, an exception, a timeout) is returned as text."""
    if name not in tools:
        return ToolResult(f"error: no tool '{name}'; tools: {', '.join(tools)}", True)
    kwargs: dict[str, Any] = {}
    if isinstance(arguments, str):
        try:
            args = ast.literal_eval(f"({arguments},)") if arguments.strip() else ()
        except (ValueError, SyntaxError, MemoryError, RecursionError):
            return ToolResult(f"error: bad arguments '{arguments}'", True)
    else:
        args, kwargs = (), dict(arguments)
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            out["value"] = tools[name](*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - a tool's failure is the model's observation, never the run's crash
            out["error"] = f"error: {type(exc).__name__}: {exc}"

    # A daemon thread: a tool that never returns is abandoned (Python cannot kill a thread), and the episode goes on.
    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(timeout)
    if worker.is_alive():
        return ToolResult(f"error: timeout after {timeout:g} s", True)
    if "error" in out:
        return ToolResult(out["error"], True)
    return ToolResult(str(out["value"]), False)


class ToolEnvironment:
    """An environment whose model may call ``tools`` before it answers; subclasses give the tools and :meth:`score`.

    A turn that calls tools (in ``tool_format``; see :data:`TOOL_FORMATS`) runs them: ``<tool>name(args)</tool>``
    observes ``[result]``, and a chat turn's ``<tool_call>`` JSON blocks (one or more) observe one ``tool`` message
    each. Any other turn is the final answer, scored by :meth:`score`, and ends the episode. ``tool_calls`` and
    ``tool_errors`` count what happened. The episode runner sets ``tool_format`` to the chat template's format on a
    conversational run.
    """

    tools: Sequence[Callable[..., Any]] = ()
    tool_timeout: float = 2.0
    tool_format: str = "python"

    def __init__(self) -> None:
        self._tools = {}
        self.schemas: list[dict[str, Any]] = []
        """The tools' JSON schemas, what a chat template's ``tools=`` renders."""
        for fn in self.tools:
            schema = describe_tool(fn)
            self._tools[schema["function"]["name"]] = fn
            self.schemas.append(schema)
        self.tool_calls = 0
        self.tool_errors = 0
        self.row: dict[str, Any] = {}

    def reset(self, row: dict[str, Any]) -> str:
        self.row = row
        return ""

    def step(self, completion_text: str) -> tuple[str | list[dict[str, Any]] | None, float | None, bool]:
        calls = parse_tool_calls(completion_text, self.tool_format)
        if calls is None:
            return None, self.score(completion_text), True
        results = []
        for call in calls:
            result = (ToolResult(f"error: {call.error}", True) if call.error is not None
                      else call_tool(self._tools, call.name, call.arguments, self.tool_timeout))
            self.tool_calls += 1
            self.tool_errors += result.error
            results.append(result)
        if self.tool_format == "python":
            return f"[{results[0].text}]", None, False
        return [{"role": "tool", "name": c.name, "content": r.text} for c, r in zip(calls, results)], None, False

    def score(self, answer: str) -> float | None:
        """The final answer's reward: 1 where it is the row's ``answer``, else 0."""
        return float(answer.strip() == str(self.row.get("answer", "")).strip())


class FunctionTools(ToolEnvironment):
    """TRL's ``tools=[fn, ...]``: the functions as tools, and the final answer scored by the reward functions alone."""

    def score(self, answer: str) -> float | None:
        return None


class FactoryEnvironment(FunctionTools):
    """TRL's ``environment_factory``: ``factory()`` makes the object, whose public methods (all but ``reset`` and
    ``get_reward``) are its tools, beside the trainer's ``tools=``; ``reset(**row)`` returns text for the prompt (or None);
    and an optional ``get_reward()`` is the episode's reward, read once when the episode is over (TRL calls it once per
    rollout), beside the reward functions' score of the final answer. The object itself is :attr:`env`, what reward
    functions get as ``environments``."""

    factory: Callable[[], Any]
    extra_tools: Sequence[Callable[..., Any]] = ()

    def __init__(self) -> None:
        self.env = type(self).factory()
        if not callable(getattr(self.env, "reset", None)):
            raise ConfigError(f"environment_factory: its {type(self.env).__name__} has no reset method; give it reset(**row) "
                              "returning the text to append to the prompt (or None), as TRL's environments have")
        # The class's functions, as TRL lists them: getmembers on the instance would evaluate its properties.
        methods = [getattr(self.env, name) for name, _ in inspect.getmembers(type(self.env), inspect.isfunction)
                   if name not in ("reset", "get_reward") and not name.startswith("_")]
        self.tools = (*self.extra_tools, *methods)
        super().__init__()

    def reset(self, row: dict[str, Any]) -> str:
        self.row = row
        return self.env.reset(**row) or ""

    def episode_reward(self) -> float | None:
        """``get_reward()``, where the object has one."""
        return self.env.get_reward() if callable(getattr(self.env, "get_reward", None)) else None


def function_tools(tools: Sequence[Callable[..., Any]]) -> type[FunctionTools]:
    """The environment class of the trainer's ``tools=``."""
    return type("FunctionTools", (FunctionTools,), {"tools": tuple(tools)})


def factory_environment(factory: Callable[[], Any], tools: Sequence[Callable[..., Any]]) -> type[FactoryEnvironment]:
    """The environment class of the trainer's ``environment_factory=`` (with its ``tools=``, if any)."""
    if not callable(factory):
        raise ConfigError(f"environment_factory: a {type(factory).__name__} is not callable; give a class or function that makes "
                          "the environment object")
    return type("FactoryEnvironment", (FactoryEnvironment,), {"factory": staticmethod(factory), "extra_tools": tuple(tools)})


def add(a: int, b: int) -> int:
    """Add two integers.

    Args:
        a: the first addend
        b: the second addend
    """
    return a + b


class ToolAddition(ToolEnvironment):
    """3-4 digit sums with an ``add`` calculator tool: ``<tool>add(1234,567)</tool>`` observes ``[1801]``; reward 1 for the right answer."""

    tools = (add,)


class GuessNumber:
    """Guess the row's secret ``answer`` in the prompt's range: each wrong guess observes ``higher;`` or ``lower;``, a turn that
    is not a number observes ``number?;``. Solved at turn t of ``max_turns`` (its class attribute, 6), the reward is
    1 - (t - 1) / max_turns, so fewer turns earn more; unsolved, 0."""

    max_turns = 6

    def __init__(self) -> None:
        self.turn = 0
        self.secret = 0

    def reset(self, row: dict[str, Any]) -> str:
        self.secret, self.turn = int(row["answer"]), 0
        return ""

    def step(self, completion_text: str) -> tuple[str | None, float | None, bool]:
        self.turn += 1
        text = completion_text.strip()
        if not re.fullmatch(r"-?[0-9]+", text):  # ASCII digits: int() reads others ('٣'), and refuses '--5'
            return "number?;", 0.0, False
        guess = int(text)
        if guess == self.secret:
            return None, 1.0 - (self.turn - 1) / self.max_turns, True
        return ("higher;" if guess < self.secret else "lower;"), 0.0, False


ENVIRONMENTS: dict[str, type] = {"tool_addition": ToolAddition, "guess_number": GuessNumber}
"""The built-in environments by name (``grpo-lm environments``)."""


def load_environment(spec: str) -> tuple[str, Callable[[], Environment]]:
    """The environment's name and class (called once per episode): a built-in name, ``file.py:Class`` or ``module:Class``."""
    if spec in ENVIRONMENTS:
        return spec, ENVIRONMENTS[spec]
    location, _, attr = spec.rpartition(":")
    if not location or not attr:
        raise ConfigError(f"environment: unknown environment '{spec}'; built-in: {', '.join(ENVIRONMENTS)} (or give file.py:Class or module:Class)")
    cls = load_plugin(location, attr, spec, field="environment", error=ConfigError)
    if not all(callable(getattr(cls, m, None)) for m in ("reset", "step")):
        raise ConfigError(f"environment: '{spec}' has no reset and step methods; see docs/environments.md for the contract")
    return spec, cls
