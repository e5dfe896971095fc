"""Multi-turn episodes in LM mode: an environment contract as small as gymnasium's, tool calls, and the episode rollout.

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
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from grpo_lm.errors import ConfigError, EnvironmentFailure
from grpo_lm.lm.chat import render_conversation, turn_delta, with_first_observation
from grpo_lm.lm.generation import Rollout, sample_encoded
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


# --------------------------------------------------------------------------- episodes ----
@dataclass
class ChatEpisodes:
    """How a conversational run renders its episodes through the chat template (see :func:`grpo_lm.lm.chat.check_chat_tools`)."""

    model_name: str
    """Named in the one-line error of a template that re-renders earlier turns."""
    tools: list[dict[str, Any]] | None
    """The environment's tools' schemas, rendered into every prompt (None: no tools)."""
    tool_format: str | None
    """The template's tool-call format (``"hermes"``), set on each :class:`ToolEnvironment`; None without tools."""
    chat_template_kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass
class Episodes:
    """B episodes, run: the rollout to train on, and what each episode did."""

    rollout: Rollout
    """Prompt and transcript; ``texts`` are each episode's last model turn (its answer), ``completion_mask`` the model's tokens."""
    rewards: list[float | None]
    """The summed step rewards (None where the environment gave none)."""
    turns: list[list[dict[str, Any]]]
    """Each transcript as ``{"role": "model" | "environment", "text": ...}`` entries, in order; an environment turn that
    answers tool calls has ``"tool": True``, and a chat model turn that made calls has its ``tool_calls``."""
    tool_calls: list[int] = field(default_factory=list)
    tool_errors: list[int] = field(default_factory=list)
    messages: list[list[dict[str, Any]]] | None = None
    """A conversational run's messages after the prompt (the assistant's turns, tool and user observations): what rewards
    get as ``completions``, as TRL gives them; None for text prompts."""
    environments: list[Any] = field(default_factory=list)
    """The episodes' environment objects (an ``environment_factory``'s own objects), what rewards get as ``environments``."""

    @property
    def transcripts(self) -> list[str]:
        """Each whole transcript as one text (model turns and observations, as the model read them)."""
        return ["".join(t["text"] for t in turns) for turns in self.turns]

    def counts(self) -> torch.Tensor:
        """[B, 3] model turns, tool calls and tool errors of each episode."""
        return torch.tensor([[sum(t["role"] == "model" for t in ts), c, e]
                             for ts, c, e in zip(self.turns, self.tool_calls, self.tool_errors)], dtype=torch.float32)


def _observation_messages(obs: Observation, tool_turn: bool) -> list[dict[str, Any]]:
    """A chat run's observation as messages: text becomes one ``tool`` message after a tool-call turn, else a ``user`` one."""
    if isinstance(obs, str):
        return [{"role": "tool", "content": obs} if tool_turn else {"role": "user", "content": obs}]
    if not isinstance(obs, list) or not all(isinstance(m, dict) and isinstance(m.get("role"), str) and isinstance(m.get("content"), str)
                                            for m in obs):
        raise TypeError(f"step returned the observation {obs!r:.80}; return text, a list of {{'role', 'content'}} messages, or None")
    return obs


def run_episodes(
    model: PreTrainedModel,
    tokenizer: PreTrainedTokenizerBase,
    rows: Sequence[dict[str, Any]],
    make_env: Callable[[], Environment],
    env_name: str,
    *,
    max_turns: int,
    max_completion_length: int,
    max_transcript_length: int,
    chat: ChatEpisodes | None = None,
    row_ids: Sequence[int] | None = None,
    greedy: bool = False,
    temperature: float = 1.0,
    top_p: float = 1.0,
    top_k: int = 0,
    fast: bool = False,
    min_new_tokens: int = 1,
) -> Episodes:
    """Play one episode per row (a group's G rows are G copies), all turns batched.

    Text prompts have the observations appended as text. With ``chat`` the prompts are conversations: the first render
    is the chat template's (the tools' schemas in it, ``reset()``'s text appended to the last message), and each
    observation appends exactly the tokens the template writes for the new messages and the next generation prompt
    (:func:`grpo_lm.lm.chat.turn_delta`), after the model's own sampled tokens, which are never re-tokenized.

    ``row_ids`` name the rows in an environment's error (default: their positions). Each turn
    samples at most ``max_completion_length`` tokens and never past ``max_transcript_length``
    transcript tokens in all; an observation that would pass it is cut there, and the episode ends.
    """
    device = next(model.parameters()).device
    eos, pad = tokenizer.eos_token_id, tokenizer.pad_token_id
    b = len(rows)
    row_ids = list(row_ids) if row_ids is not None else list(range(b))

    def fail(exc: Exception, i: int, turn: int, where: str) -> EnvironmentFailure:
        return EnvironmentFailure(f"environment '{env_name}' raised {type(exc).__name__} in {where} on row {row_ids[i]!r} at turn {turn}: "
                                 f"{exc}; fix the environment (the run's checkpoints are intact)")

    def encode(text: str) -> list[int]:
        return tokenizer(text, add_special_tokens=False)["input_ids"] if text else []

    envs, prompts = [], []
    conversations: list[list[dict[str, Any]]] = []  # a chat run's messages so far, the prompt's included
    for i, row in enumerate(rows):
        try:
            env = make_env()
            if chat is not None and chat.tool_format is not None and isinstance(env, ToolEnvironment):
                env.tool_format = chat.tool_format
            first = env.reset(dict(row))
        except Exception as exc:  # noqa: BLE001 - user code; named with its row
            raise fail(exc, i, 0, "reset") from None
        envs.append(env)
        if chat is None:
            prompts.append(encode(str(row["prompt"]) + (first or "")))
            continue
        conversations.append(with_first_observation(row["prompt"], first or ""))
        prompts.append(encode(render_conversation(tokenizer, conversations[i], chat.tools, chat.chat_template_kwargs, add_generation_prompt=True)))
    prompt_lengths = [len(c) for c in conversations]
    ids: list[list[int]] = [[] for _ in range(b)]  # the transcripts after the prompts
    trained: list[list[int]] = [[] for _ in range(b)]  # 1 on the model's own tokens
    turns: list[list[dict[str, Any]]] = [[] for _ in range(b)]
    rewards: list[float | None] = [None] * b
    clipped = [False] * b
    answers = [""] * b
    active = list(range(b))
    for turn in range(1, max_turns + 1):
        room = {i: min(max_completion_length, max_transcript_length - len(ids[i])) for i in active}
        active = [i for i in active if room[i] > 0]
        if not active:
            break
        contexts = [prompts[i] + ids[i] for i in active]
        width = max(map(len, contexts))
        enc = {"input_ids": torch.tensor([[pad] * (width - len(c)) + c for c in contexts], device=device),
               "attention_mask": torch.tensor([[0] * (width - len(c)) + [1] * len(c) for c in contexts], device=device)}
        out = sample_encoded(model, tokenizer, enc, max_completion_length=max(room[i] for i in active), greedy=greedy,
                             temperature=temperature, top_p=top_p, top_k=top_k, fast=fast, min_new_tokens=min_new_tokens)
        still = []
        for k, i in enumerate(active):
            n = min(int(out.completion_mask[k].sum()), room[i])
            new = out.completion_ids[k, :n].tolist()
            ended = bool(new) and new[-1] == eos
            text = tokenizer.decode(new, skip_special_tokens=True)
            ids[i] += new
            trained[i] += [1] * len(new)
            model_turn: dict[str, Any] = {"role": "model", "text": text}
            turns[i].append(model_turn)
            answers[i] = text
            calls_before = getattr(envs[i], "tool_calls", 0)
            try:
                obs, reward, done = envs[i].step(text)
            except Exception as exc:  # noqa: BLE001 - user code; named with its row and turn
                raise fail(exc, i, turn, "step") from None
            if reward is not None:
                rewards[i] = (rewards[i] or 0.0) + float(reward)
            tool_turn = getattr(envs[i], "tool_calls", 0) > calls_before
            if chat is not None:
                calls = parse_tool_calls(text, chat.tool_format) if chat.tool_format is not None else None
                message = assistant_message(text, calls)
                conversations[i].append(message)
                if "tool_calls" in message:
                    model_turn["tool_calls"] = [c["function"] for c in message["tool_calls"]]
                tool_turn = tool_turn or calls is not None
            if not ended:  # the turn ran out of tokens: a cut-off turn is not the model's whole move, so the episode stops
                clipped[i] = True
                continue
            if done or obs is None or turn == max_turns:
                continue
            if chat is None:
                if not isinstance(obs, str):
                    raise fail(TypeError(f"step returned the observation {obs!r:.80} for a text prompt; return text or None"), i, turn, "step")
                obs_ids = encode(obs)[: max_transcript_length - len(ids[i])]
                obs_text = tokenizer.decode(obs_ids, skip_special_tokens=True)
            else:
                try:
                    replies = _observation_messages(obs, tool_turn)
                except TypeError as exc:
                    raise fail(exc, i, turn, "step") from None
                delta = turn_delta(tokenizer, conversations[i], replies, chat.tools, chat.chat_template_kwargs, chat.model_name)
                conversations[i] += replies
                obs_ids = encode(delta)[: max_transcript_length - len(ids[i])]
                # The template's text as the model reads it, its special tokens (the turns' markers) included.
                obs_text = tokenizer.decode(obs_ids, skip_special_tokens=False)
            ids[i] += obs_ids
            trained[i] += [0] * len(obs_ids)
            turns[i].append({"role": "environment", "text": obs_text, **({"tool": True} if tool_turn else {})})
            if len(ids[i]) < max_transcript_length:
                still.append(i)
            else:
                clipped[i] = True
        active = still
    for i, env in enumerate(envs):
        if isinstance(env, FactoryEnvironment):
            try:
                reward = env.episode_reward()
            except Exception as exc:  # noqa: BLE001 - user code; named with its row
                raise fail(exc, i, sum(t["role"] == "model" for t in turns[i]), "get_reward") from None
            if reward is not None:
                rewards[i] = (rewards[i] or 0.0) + float(reward)
    p_width = max(map(len, prompts))
    t_width = max(1, max(map(len, ids)))
    rollout = Rollout(
        prompt_ids=torch.tensor([[pad] * (p_width - len(p)) + p for p in prompts], device=device),
        prompt_mask=torch.tensor([[0] * (p_width - len(p)) + [1] * len(p) for p in prompts], device=device),
        completion_ids=torch.tensor([t + [pad] * (t_width - len(t)) for t in ids], device=device),
        completion_mask=torch.tensor([m + [0] * (t_width - len(m)) for m in trained], device=device),
        texts=answers,
        clipped=torch.tensor(clipped, device=device),
        attention_mask=torch.tensor([[1] * len(t) + [0] * (t_width - len(t)) for t in ids], device=device),
    )
    return Episodes(rollout, rewards, turns, [int(getattr(e, "tool_calls", 0)) for e in envs],
                    [int(getattr(e, "tool_errors", 0)) for e in envs],
                    messages=[c[n:] for c, n in zip(conversations, prompt_lengths)] if chat is not None else None,
                    environments=[e.env if isinstance(e, FactoryEnvironment) else e for e in envs])
