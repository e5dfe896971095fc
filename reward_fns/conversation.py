"""The text of a completion in either of TRL's formats: plain text, or a conversation's messages.

With conversational data TRL passes each completion as ``[{"role": "assistant", "content": text}]``
(one message: the assistant's reply); with plain-text data, as the text itself.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

Completion = str | list[dict[str, Any]]
"""A plain-text completion, or a conversational one: ``[{"role": "assistant", "content": text}]``."""


def completion_text(completion: Completion) -> str:
    """The text of ``completion``: the string itself, or the ``content`` of its last message.

    >>> completion_text("4"), completion_text([{"role": "assistant", "content": "4"}])
    ('4', '4')
    >>> completion_text([{"role": "assistant"}])
    Traceback (most recent call last):
    ...
    TypeError: completion: expected a str or a non-empty list of {"role": ..., "content": str} messages, got list [{'role': 'assistant'}]
    """
    if isinstance(completion, str):
        return completion
    if isinstance(completion, Sequence) and completion and isinstance(completion[-1], Mapping) and isinstance(completion[-1].get("content"), str):
        return completion[-1]["content"]
    raise TypeError(f'completion: expected a str or a non-empty list of {{"role": ..., "content": str}} messages, '
                    f"got {type(completion).__name__} {completion!r:.60}")
