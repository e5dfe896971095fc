"""Conversational prompts, as TRL takes them: a ``prompt`` that is a list of ``{"role", "content"}`` messages.

Such a prompt is rendered to text with the tokenizer's chat template, with
``add_generation_prompt=True`` (the template writes the opening of the assistant's turn), plus the
config's ``chat_template_kwargs``, and the text is tokenized without special tokens, since the
template wrote them. These are the ids TRL 1.20 makes with ``apply_chat_template(tokenize=True)``.
A plain-text prompt is tokenized with them (:func:`adds_special_tokens`), as TRL's
``processing_class(text=prompts)``: a Llama, Mistral or Gemma tokenizer puts its BOS first.

Rewards of a conversational batch get ``prompts`` as the message lists and ``completions`` as
``[{"role": "assistant", "content": text}]`` per sample, or, for a tokenizer with a
``response_template``, the message its ``parse_response`` makes (:func:`parsed_responses`), as TRL's.
Plain-text prompts are passed through untouched, and their rewards get strings, as before.
Training, ``eval`` and ``generate`` all render through :func:`render_prompts`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

from transformers import PreTrainedTokenizerBase

from grpo_lm.errors import ConfigError

Prompt = str | list[dict[str, str]]
"""A plain-text prompt, or a conversation: messages with ``role`` and ``content``."""


def is_conversational(prompt: Any) -> bool:
    """Whether ``prompt`` is a list of messages rather than text.

    >>> is_conversational([{"role": "user", "content": "2+2="}]), is_conversational("2+2=")
    (True, False)
    """
    return isinstance(prompt, Sequence) and not isinstance(prompt, str) and len(prompt) > 0 and isinstance(prompt[0], Mapping)


def check_prompt(prompt: Any, where: str) -> None:
    """Refuse a prompt that is neither text nor a list of ``{"role": str, "content": str}`` messages; ``where`` names the row.

    >>> check_prompt([{"role": "user"}], "train row 0")
    Traceback (most recent call last):
    ...
    grpo_lm.errors.ConfigError: prompt: train row 0, message 0 has no 'content'; each message is {"role": ..., "content": ...}
    """
    if isinstance(prompt, str):
        return
    if not isinstance(prompt, Sequence) or not prompt:
        raise ConfigError(f"prompt: {where} is {type(prompt).__name__} {prompt!r:.60}; a prompt is text or a non-empty list of messages")
    for i, message in enumerate(prompt):
        if not isinstance(message, Mapping):
            raise ConfigError(f"prompt: {where}, message {i} is a {type(message).__name__}; each message is {{\"role\": ..., \"content\": ...}}")
        for key in ("role", "content"):
            if message.get(key) is None:
                raise ConfigError(f"prompt: {where}, message {i} has no '{key}'; each message is {{\"role\": ..., \"content\": ...}}")
            if not isinstance(message[key], str):
                raise ConfigError(f"prompt: {where}, message {i}'s '{key}' is a {type(message[key]).__name__}; it must be text")


def check_chat_template(tokenizer: PreTrainedTokenizerBase, model_name: str) -> None:
    """Refuse conversational data for a tokenizer that has no chat template, naming the model and the fix."""
    if not getattr(tokenizer, "chat_template", None):
        raise ConfigError(f"model_name_or_path: the tokenizer of '{model_name}' has no chat template, so conversational prompts "
                          "cannot be rendered; use a chat model, set tokenizer.chat_template (or pass a processing_class that has one), "
                          "or give the prompts as plain text")


def end_of_turn_token_id(tokenizer: PreTrainedTokenizerBase) -> int | None:
    """The special token the chat template writes last after an assistant's turn, or None, found as TRL 1.20 finds it
    (``get_chat_template_end_of_turn_token_id``): render a user turn and a reply, tokenize what the template writes after
    the reply, and take its last token that is not whitespace, if it is one of the tokenizer's added tokens.

    A chat model learns to end its turn there, and its ``generation_config`` does not always list that token among the
    ones it stops at, so for conversational data TRL, and grpo-lm (:func:`grpo_lm.lm.preparation.prepare_model`), stop there too.
    """
    reply = "probe reply"
    text = tokenizer.apply_chat_template([{"role": "user", "content": "probe"}, {"role": "assistant", "content": reply}], tokenize=False)
    at = text.rfind(reply)  # type: ignore[union-attr]
    tail = text[at + len(reply):] if at >= 0 else ""  # type: ignore[index]
    ids = tokenizer(tail, add_special_tokens=False)["input_ids"]
    last = next((t for t in reversed(ids) if tokenizer.decode([t]).strip()), None)
    return last if last in tokenizer.get_added_vocab().values() else None


def _message_dicts(prompt: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    # Rows read back from Arrow carry every key of any message (None where a message lacks it); templates test for keys.
    return [{k: v for k, v in m.items() if v is not None} for m in prompt]


def render_prompts(tokenizer: PreTrainedTokenizerBase, prompts: Sequence[Prompt], chat_template_kwargs: Mapping[str, Any] | None = None) -> list[str]:
    """The text the model sees for each prompt: plain text as it is, a conversation through the chat template."""
    out: list[str] = []
    for i, prompt in enumerate(prompts):
        if not is_conversational(prompt):
            out.append(prompt)  # type: ignore[arg-type]
            continue
        if i and prompt is prompts[i - 1]:  # a group repeats one row's prompt G times: render it once
            out.append(out[-1])
            continue
        out.append(tokenizer.apply_chat_template(_message_dicts(prompt), tokenize=False, add_generation_prompt=True,  # type: ignore[arg-type]
                                                 **dict(chat_template_kwargs or {})))
    return out


def adds_special_tokens(prompts: Sequence[Prompt]) -> bool:
    """Whether the prompts are tokenized with the tokenizer's special tokens, as TRL 1.20 decides for a batch from its first
    prompt: text yes (``processing_class(text=prompts)``, a BOS for Llama, Mistral, Gemma), a conversation no (its chat
    template writes them). A dataset never mixes the two (:func:`grpo_lm.lm.tasks.prepare_splits` refuses it).

    >>> adds_special_tokens(["2+2="]), adds_special_tokens([[{"role": "user", "content": "2+2="}]])
    (True, False)
    """
    return not (prompts and is_conversational(prompts[0]))


def reward_completions(prompts: Sequence[Prompt], texts: Sequence[str], responses: Sequence[dict[str, Any]] | None = None) -> list[Any]:
    """What rewards get as ``completions``: the texts for plain prompts; for conversations TRL's ``[{"role": "assistant", "content": text}]``,
    or ``[response]`` where ``responses`` (:func:`parsed_responses`) are given.

    >>> reward_completions([[{"role": "user", "content": "2+2="}], "3+3="], ["4", "6"])
    [[{'role': 'assistant', 'content': '4'}], '6']
    """
    messages = responses if responses is not None else [{"role": "assistant", "content": text} for text in texts]
    return [[m] if is_conversational(p) else text for p, text, m in zip(prompts, texts, messages)]


def has_response_parser(tokenizer: PreTrainedTokenizerBase) -> bool:
    """Whether TRL 1.20 parses this tokenizer's chat completions with ``parse_response``: it has a ``response_template``
    (transformers 5.13's; a hub tokenizer may ship one, or a script sets it). TRL also tests the legacy ``response_schema``,
    which transformers 5.13+ drops on loading, and whose parse without a template falls back to the decoded text anyway."""
    return getattr(tokenizer, "response_template", None) is not None


def parsed_responses(tokenizer: PreTrainedTokenizerBase, prompt_ids: Sequence[list[int]],
                     completion_ids: Sequence[list[int]]) -> list[dict[str, Any]]:
    """Each completion as the assistant message ``tokenizer.parse_response`` reads from its ids after its prompt's (TRL 1.20's
    completions for a tokenizer with a ``response_template``): reasoning and tool calls split out of ``content``.

    As TRL: a trailing EOS is cut from ``content``, which is "" where the parser left none; a parse that fails, returns
    nothing, or gives a tool call without a string name (``ValueError`` / ``TypeError``) falls back to
    ``{"role": "assistant", "content": <the decoded text>}``, and a call without arguments gets ``{}``.
    """
    out = []
    for prefix, ids in zip(prompt_ids, completion_ids):
        try:
            message = tokenizer.parse_response(list(ids), prefix=list(prefix))
            if message is None:
                raise ValueError("nothing parsed")
            content = message.get("content")
            message["content"] = (content.removesuffix(tokenizer.eos_token) if isinstance(content, str) and tokenizer.eos_token
                                  else content) or ""
            calls = message.get("tool_calls")
            if calls is not None and not isinstance(calls, list):
                raise ValueError("tool_calls is not a list")
            for call in calls or []:
                function = call.get("function", call) if isinstance(call, dict) else None
                if not isinstance(function, dict) or not isinstance(function.get("name"), str):
                    raise ValueError("a tool call without a name")
                if function.get("arguments") is None:
                    function["arguments"] = {}
        except (ValueError, TypeError):
            message = {"role": "assistant", "content": tokenizer.decode(list(ids), skip_special_tokens=True)}
        out.append(message)
    return out


# ------------------------------------------------------------------------- chat episodes ----
def render_conversation(tokenizer: PreTrainedTokenizerBase, messages: Sequence[Mapping[str, Any]], tools: list[dict[str, Any]] | None,
                        chat_template_kwargs: Mapping[str, Any] | None, add_generation_prompt: bool) -> str:
    """A conversation's text through the chat template, with the tools' schemas (None renders none: some templates write
    tool boilerplate for an empty list, as TRL notes)."""
    return tokenizer.apply_chat_template(_message_dicts(messages), tools=tools or None, tokenize=False,  # type: ignore[return-value]
                                         add_generation_prompt=add_generation_prompt, **dict(chat_template_kwargs or {}))


def with_first_observation(prompt: Sequence[Mapping[str, Any]], text: str) -> list[dict[str, Any]]:
    """The prompt's messages with ``reset()``'s text appended to the last one, as TRL does (the row is left untouched)."""
    messages = _message_dicts(prompt)
    if text:
        messages[-1] = {**messages[-1], "content": messages[-1]["content"] + text}
    return messages


def turn_delta(tokenizer: PreTrainedTokenizerBase, messages: Sequence[Mapping[str, Any]], new: Sequence[Mapping[str, Any]],
               tools: list[dict[str, Any]] | None, chat_template_kwargs: Mapping[str, Any] | None, model_name: str) -> str:
    """The text the chat template writes after the assistant's last turn (``messages[-1]``, which the model ended with EOS)
    for the ``new`` messages and the next generation prompt.

    The conversation is rendered before and after; the earlier render must be a prefix of the later one, or the template
    re-renders earlier turns (one that drops past reasoning does), and the transcript's tokens would not be what the
    template shows the model: that is refused in one line. The earlier render is cut after its EOS, since the model
    stopped there and the template may write whitespace after it (Qwen writes ``<|im_end|>\\n``).
    """
    before = render_conversation(tokenizer, messages, tools, chat_template_kwargs, add_generation_prompt=False)
    after = render_conversation(tokenizer, [*messages, *new], tools, chat_template_kwargs, add_generation_prompt=True)
    template = f"model_name_or_path: the chat template of '{model_name}'"
    if not after.startswith(before):
        raise ConfigError(f"{template} renders the earlier turns of a conversation differently once a message follows, so a multi-turn "
                          "transcript cannot be extended token for token; use a prefix-preserving template (set tokenizer.chat_template)")
    end = before.rstrip()
    eos = tokenizer.eos_token or ""
    if not eos or not end.endswith(eos):
        raise ConfigError(f"{template} does not end the assistant's turn with the EOS token {eos!r}, where the model stops; "
                          "set eos_token to the template's end-of-turn token")
    return after[len(end):]


def check_chat_tools(tokenizer: PreTrainedTokenizerBase, model_name: str, tools: list[dict[str, Any]] | None,
                     chat_template_kwargs: Mapping[str, Any] | None) -> str | None:
    """The tool-call format of a conversational environment run (None without tools), after a probe of the template.

    Refused in one line, before anything is written: a template that renders no tools (their schemas are not in the
    prompt, so the model is never told of them), one whose tool-call format is not ``<tool_call>`` JSON (the one
    implemented: Qwen2.5, Qwen3, Hermes), one that drops the tool calls or results of a probe conversation, or one that is
    not prefix-preserving (:func:`turn_delta`).
    """
    probe = [{"role": "user", "content": "probe"}]
    fix = "use a chat model whose template takes tools= (Qwen2.5, Qwen3, Hermes), set tokenizer.chat_template to one that does, "
    if not tools:
        turn_delta(tokenizer, [*probe, {"role": "assistant", "content": "probe_answer"}], [{"role": "user", "content": "probe_reply"}],
                   None, chat_template_kwargs, model_name)
        return None
    with_tools = render_conversation(tokenizer, probe, tools, chat_template_kwargs, add_generation_prompt=True)
    without = render_conversation(tokenizer, probe, None, chat_template_kwargs, add_generation_prompt=True)
    names = [t["function"]["name"] for t in tools]
    if with_tools == without or any(with_tools.count(n) <= without.count(n) for n in names):
        raise ConfigError(f"model_name_or_path: the chat template of '{model_name}' renders no tools (their schemas are not in the "
                          f"prompt), so the model would never see {', '.join(names)}; {fix}or give the prompts as plain text")
    template = tokenizer.chat_template if isinstance(tokenizer.chat_template, str) else json.dumps(tokenizer.chat_template)
    if "<tool_call>" not in template:
        raise ConfigError(f"model_name_or_path: the chat template of '{model_name}' calls tools in a format other than <tool_call> "
                          f"JSON, the only chat tool-call format implemented; {fix}or give the prompts as plain text")
    call = {"role": "assistant", "content": "", "tool_calls": [{"type": "function", "function": {"name": names[0], "arguments": {}}}]}
    before = render_conversation(tokenizer, [*probe, call], tools, chat_template_kwargs, add_generation_prompt=False)
    delta = turn_delta(tokenizer, [*probe, call], [{"role": "tool", "name": names[0], "content": "probe_result"}], tools,
                       chat_template_kwargs, model_name)
    if before.count(names[0]) <= with_tools.count(names[0]) or "probe_result" not in delta:
        raise ConfigError(f"model_name_or_path: the chat template of '{model_name}' drops an assistant's tool_calls or the tool "
                          f"messages that answer them; {fix}or give the prompts as plain text")
    return "hermes"
