"""Correctness rewards: did the completion give the reference answer?"""

from __future__ import annotations

import re
from typing import Any

from reward_fns.conversation import Completion, completion_text
from reward_fns.registry import RewardFunc, register

_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def normalize(text: str, *, strip: bool = True, lowercase: bool = False, collapse_whitespace: bool = False) -> str:
    """The comparison form of an answer (by default only surrounding whitespace is removed)."""
    if collapse_whitespace:
        text = " ".join(text.split())
    if strip:
        text = text.strip()
    if lowercase:
        text = text.lower()
    return text


@register("exact_match", factory=True)
def exact_match(*, strip: bool = True, lowercase: bool = False, collapse_whitespace: bool = False) -> RewardFunc:
    """1.0 where the completion equals ``answer`` after normalisation, else 0.0.

    >>> fn = exact_match()
    >>> fn(completions=[" 4", "5", "4 "], answer=["4", "4", "4"])
    [1.0, 0.0, 1.0]
    >>> exact_match(lowercase=True, collapse_whitespace=True)(completions=["New  York"], answer=["new york"])
    [1.0]
    """

    def exact_match_reward(completions: list[Completion], answer: list[Any], **kwargs: Any) -> list[float | None]:
        opts = {"strip": strip, "lowercase": lowercase, "collapse_whitespace": collapse_whitespace}
        return [1.0 if normalize(completion_text(c), **opts) == normalize(str(a), **opts) else 0.0 for c, a in zip(completions, answer)]

    return exact_match_reward


def first_number(text: str) -> float | None:
    """The first number written in ``text``, or None.

    >>> first_number("the answer is -3.5, not 2"), first_number("none")
    (-3.5, None)
    """
    m = _NUMBER.search(text.replace(",", ""))
    return float(m.group()) if m else None


@register("numeric_match", factory=True)
def numeric_match(*, tolerance: float = 0.0, relative: bool = False) -> RewardFunc:
    """1.0 where the first number in the completion is within ``tolerance`` of ``answer``.

    With ``relative=True`` the tolerance is a fraction of |answer|. A completion with no number
    scores 0.0; an answer that is not a number makes the function abstain (None).

    >>> numeric_match(tolerance=0.01)(completions=["132", "x=131.995", "13", "no idea"], answer=["132"] * 4)
    [1.0, 1.0, 0.0, 0.0]
    >>> numeric_match(tolerance=0.1, relative=True)(completions=["95", "89"], answer=["100", "100"])
    [1.0, 0.0]
    >>> numeric_match()(completions=["1"], answer=["n/a"])
    [None]
    """

    def numeric_match_reward(completions: list[Completion], answer: list[Any], **kwargs: Any) -> list[float | None]:
        out: list[float | None] = []
        for c, a in zip(completions, answer):
            target = first_number(str(a))
            if target is None:
                out.append(None)
                continue
            got = first_number(completion_text(c))
            limit = tolerance * abs(target) if relative else tolerance
            out.append(1.0 if got is not None and abs(got - target) <= limit + 1e-12 else 0.0)
        return out

    return numeric_match_reward
