"""Conversational prompts, as TRL takes them: a ``prompt`` that is a list of ``{"role", "content"}`` messages.

Such a prompt is rendered to text with the tokenizer's chat template, with
``add_generation_prompt=True`` (the template writes the opening of the assistant's turn), plus the
config's ``chat_template_kwargs``, and the text is tokenized without special tokens, since the
template wrote them. These are the ids TRL 1.20 makes with ``apply_chat_template(tokenize=True)``.

Rewards of a conversational batch get ``prompts`` as the message lists and ``completions`` as
``[{"role": "assistant", "content": text}]`` per sample. Plain-text prompts are passed through
untouched, and their rewards get strings, as before. Training, ``eval`` and ``generate`` all render
through :func:`render_prompts`.
"""

from __future__ import annotations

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


def reward_completions(prompts: Sequence[Prompt], texts: Sequence[str]) -> list[Any]:
    """What rewards get as ``completions``: the texts for plain prompts; for conversations TRL's ``[{"role": "assistant", "content": text}]``.

    >>> reward_completions([[{"role": "user", "content": "2+2="}], "3+3="], ["4", "6"])
    [[{'role': 'assistant', 'content': '4'}], '6']
    """
    return [[{"role": "assistant", "content": text}] if is_conversational(p) else text for p, text in zip(prompts, texts)]
