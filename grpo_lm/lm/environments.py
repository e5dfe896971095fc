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
:class:`ToolEnvironment` runs them: a model turn of the form ``<tool>name(arg, ...)</tool>`` (literal
Python arguments) calls ``name`` in a worker thread with ``tool_timeout`` seconds to answer; the
result, or the error (an exception, a bad call, a timeout), comes back as the observation
``[text]``. Any other turn is the final answer.

Built-in environments (``grpo-lm environments``) are listed in :data:`ENVIRONMENTS`; any other is
named as ``file.py:Class`` or ``module:Class``, like a reward function, and is executed as Python code.
"""

from __future__ import annotations

import ast
import re
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from grpo_lm.errors import ConfigError, EnvironmentFailure
from grpo_lm.lm.generation import Rollout, sample_encoded
from reward_fns.registry import load_plugin


class Environment(Protocol):
    """What an LM-mode environment implements (see the module docstring)."""

    def reset(self, row: dict[str, Any]) -> str: ...

    def step(self, completion_text: str) -> tuple[str | None, float | None, bool]: ...


# ------------------------------------------------------------------------------ tools ----
TOOL_CALL = re.compile(r"^\s*<tool>\s*([A-Za-z_]\w*)\s*\((.*)\)\s*</tool>\s*$", re.DOTALL)
"""A turn that is a tool call: ``<tool>name(args)</tool>``, the arguments literal Python values."""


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
class ToolResult:
    """What one tool call gave: the observation text, and whether it was an error."""

    text: str
    error: bool


def call_tool(tools: dict[str, Callable[..., Any]], name: str, arguments: str, timeout: float) -> ToolResult:
    """Call ``name(arguments)``; every failure (unknown tool, arguments that are not literals, an exception, a timeout) is returned as text."""
    if name not in tools:
        return ToolResult(f"error: no tool '{name}'; tools: {', '.join(tools)}", True)
    try:
        args = ast.literal_eval(f"({arguments},)") if arguments.strip() else ()
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        return ToolResult(f"error: bad arguments '{arguments}'", True)
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            out["value"] = tools[name](*args)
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

    A turn ``<tool>name(args)</tool>`` runs the tool and observes ``[result]``; any other turn is the final answer,
    scored by :meth:`score`, and ends the episode. ``tool_calls`` and ``tool_errors`` count what happened.
    """

    tools: Sequence[Callable[..., Any]] = ()
    tool_timeout: float = 2.0

    def __init__(self) -> None:
        self._tools = {}
        for fn in self.tools:
            schema = describe_tool(fn)
            self._tools[schema["function"]["name"]] = fn
        self.tool_calls = 0
        self.tool_errors = 0
        self.row: dict[str, Any] = {}

    def reset(self, row: dict[str, Any]) -> str:
        self.row = row
        return ""

    def step(self, completion_text: str) -> tuple[str | None, float | None, bool]:
        call = TOOL_CALL.match(completion_text)
        if call is None:
            return None, self.score(completion_text), True
        self.tool_calls += 1
        result = call_tool(self._tools, call.group(1), call.group(2), self.tool_timeout)
        self.tool_errors += result.error
        return f"[{result.text}]", None, False

    def score(self, answer: str) -> float:
        """The final answer's reward: 1 where it is the row's ``answer``, else 0."""
        return float(answer.strip() == str(self.row.get("answer", "")).strip())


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
class Episodes:
    """B episodes, run: the rollout to train on, and what each episode did."""

    rollout: Rollout
    """Prompt and transcript; ``texts`` are each episode's last model turn (its answer), ``completion_mask`` the model's tokens."""
    rewards: list[float | None]
    """The summed step rewards (None where the environment gave none)."""
    turns: list[list[dict[str, str]]]
    """Each transcript as ``{"role": "model" | "environment", "text": ...}`` entries, in order."""
    tool_calls: list[int] = field(default_factory=list)
    tool_errors: list[int] = field(default_factory=list)

    @property
    def transcripts(self) -> list[str]:
        """Each whole transcript as one text (model turns and observations, as the model read them)."""
        return ["".join(t["text"] for t in turns) for turns in self.turns]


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
    row_ids: Sequence[int] | None = None,
    greedy: bool = False,
    temperature: float = 1.0,
    top_p: float = 1.0,
    top_k: int = 0,
    fast: bool = False,
    min_new_tokens: int = 1,
) -> Episodes:
    """Play one episode per row (a group's G rows are G copies), all turns batched; text prompts only.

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
    for i, row in enumerate(rows):
        try:
            env = make_env()
            first = env.reset(dict(row))
        except Exception as exc:  # noqa: BLE001 - user code; named with its row
            raise fail(exc, i, 0, "reset") from None
        envs.append(env)
        prompts.append(encode(str(row["prompt"]) + (first or "")))
    ids: list[list[int]] = [[] for _ in range(b)]  # the transcripts after the prompts
    trained: list[list[int]] = [[] for _ in range(b)]  # 1 on the model's own tokens
    turns: list[list[dict[str, str]]] = [[] for _ in range(b)]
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
            turns[i].append({"role": "model", "text": text})
            answers[i] = text
            try:
                obs, reward, done = envs[i].step(text)
            except Exception as exc:  # noqa: BLE001 - user code; named with its row and turn
                raise fail(exc, i, turn, "step") from None
            if reward is not None:
                rewards[i] = (rewards[i] or 0.0) + float(reward)
            if not ended:  # the turn ran out of tokens: a cut-off turn is not the model's whole move, so the episode stops
                clipped[i] = True
                continue
            if done or obs is None or turn == max_turns:
                continue
            obs_ids = encode(obs)[: max_transcript_length - len(ids[i])]
            ids[i] += obs_ids
            trained[i] += [0] * len(obs_ids)
            turns[i].append({"role": "environment", "text": tokenizer.decode(obs_ids, skip_special_tokens=True)})
            if len(ids[i]) < max_transcript_length:
                still.append(i)
            else:
                clipped[i] = True
        active = still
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
                    [int(getattr(e, "tool_errors", 0)) for e in envs])

