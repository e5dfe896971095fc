"""Graded (ordinal) rewards: partial credit for a partly right answer."""

from __future__ import annotations

from typing import Any

from reward_fns.correctness import normalize
from reward_fns.registry import register


@register("char_credit")
def char_credit(prompts: list[str], completions: list[str], completion_ids: Any = None, *, answer: list[str], **kwargs: Any) -> list[float | None]:
    """Fraction of the answer's characters that the completion has in the same position.

    The denominator is the longer of the two strings, so extra characters cost credit too; an
    exact answer scores 1.0 and an empty one 0.0.

    >>> char_credit(["sort:321="], ["123", "132", "1234", ""], answer=["123"] * 4)
    [1.0, 0.3333333333333333, 0.75, 0.0]
    """
    scores: list[float | None] = []
    for c, a in zip(completions, answer):
        c, a = normalize(c), normalize(str(a))
        denom = max(len(c), len(a))
        scores.append(sum(x == y for x, y in zip(c, a)) / denom if denom else 1.0)
    return scores
