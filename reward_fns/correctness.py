"""Correctness rewards: did the completion give the reference answer?"""

from __future__ import annotations

from typing import Any

from reward_fns.registry import register


def normalize(text: str) -> str:
    """The comparison form of an answer: surrounding whitespace removed."""
    return text.strip()


@register("exact_match")
def exact_match(prompts: list[str], completions: list[str], completion_ids: Any = None, *, answer: list[str], **kwargs: Any) -> list[float | None]:
    """1.0 where the completion, stripped of surrounding whitespace, equals ``answer``, else 0.0.

    >>> exact_match(["2+2="], [" 4", "5"], answer=["4", "4"])
    [1.0, 0.0]
    """
    return [1.0 if normalize(c) == normalize(str(a)) else 0.0 for c, a in zip(completions, answer)]
