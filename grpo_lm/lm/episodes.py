"""Running episodes: a policy plays one environment per row for up to ``max_turns`` model turns, and the transcripts
become a :class:`~grpo_lm.lm.generation.Rollout` to train on (:func:`run_episodes`).

The transcript is one token sequence after the prompt: the model's turns (each ending with EOS, as it sampled them)
and the environment's observations, tokenized as they are appended. ``completion_mask`` is 1 on the model's tokens
alone, so the loss, the KL and the entropy never see a token the environment or a tool wrote, while the attention
covers both. Conversational prompts go through the chat template turn by turn (:class:`ChatEpisodes`,
:func:`grpo_lm.lm.chat.turn_delta`). What an environment is, its tools and the built-in ones: :mod:`grpo_lm.lm.environments`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from grpo_lm.errors import EnvironmentFailure
from grpo_lm.lm.chat import render_conversation, turn_delta, with_first_observation
from grpo_lm.lm.environments import Environment, FactoryEnvironment, Observation, ToolEnvironment, assistant_message, parse_tool_calls
from grpo_lm.lm.generation import Rollout, eos_token_ids, sample_encoded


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
    repetition_penalty: float = 1.0,
    min_p: float | None = None,
    generation_kwargs: Mapping[str, Any] | None = None,
) -> Episodes:
    """Play one episode per row (a group's G rows are G copies), all turns batched.

    Text prompts have the observations appended as text. With ``chat`` the prompts are conversations: the first render
    is the chat template's (the tools' schemas in it, ``reset()``'s text appended to the last message), and each
    observation appends exactly the tokens the template writes for the new messages and the next generation prompt
    (:func:`grpo_lm.lm.chat.turn_delta`), after the model's own sampled tokens, which are never re-tokenized.

    ``row_ids`` name the rows in an environment's error (default: their positions). Each turn
    samples at most ``max_completion_length`` tokens and never past ``max_transcript_length``
    transcript tokens in all; an observation that would pass it is cut there, and the episode ends. A turn ends at any of
    the model's EOS ids (:func:`grpo_lm.lm.generation.eos_token_ids`); the sampling options are :func:`sample_encoded`'s.
    """
    device = next(model.parameters()).device
    eos, pad = set(eos_token_ids(model, tokenizer)), tokenizer.pad_token_id
    b = len(rows)
    row_ids = list(row_ids) if row_ids is not None else list(range(b))

    def fail(exc: Exception, i: int, turn: int, where: str) -> EnvironmentFailure:
        return EnvironmentFailure(f"environment '{env_name}' raised {type(exc).__name__} in {where} on row {row_ids[i]!r} at turn {turn}: "
                                 f"{exc}; fix the environment (the run's checkpoints are intact)")

    def encode(text: str, special: bool = False) -> list[int]:
        return tokenizer(text, add_special_tokens=special)["input_ids"] if text else []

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
            prompts.append(encode(str(row["prompt"]) + (first or ""), special=True))  # a text prompt's BOS, as sample() adds it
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
                             temperature=temperature, top_p=top_p, top_k=top_k, fast=fast, min_new_tokens=min_new_tokens,
                             repetition_penalty=repetition_penalty, min_p=min_p, generation_kwargs=generation_kwargs)
        still = []
        for k, i in enumerate(active):
            n = min(int(out.completion_mask[k].sum()), room[i])
            new = out.completion_ids[k, :n].tolist()
            ended = bool(new) and new[-1] in eos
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
