"""Shaping rewards that look at form, not correctness: format, length, repetition."""

from __future__ import annotations

import re
from typing import Any

from reward_fns.conversation import Completion, completion_text
from reward_fns.registry import RewardFunc, register


@register("format_regex", factory=True)
def format_regex(*, pattern: str = r"<answer>.*?</answer>", full_match: bool = False, reward: float = 1.0) -> RewardFunc:
    """``reward`` where the completion matches ``pattern`` (anywhere, or whole with full_match), else 0.

    >>> fn = format_regex()
    >>> fn(completions=["so <answer>4</answer>", "4", "<answer>4"])
    [1.0, 0.0, 0.0]
    >>> format_regex(pattern=r"\\d+", full_match=True)(completions=["42", "42!"])
    [1.0, 0.0]
    """
    compiled = re.compile(pattern, re.DOTALL)

    def format_regex_reward(completions: list[Completion], **kwargs: Any) -> list[float | None]:
        match = compiled.fullmatch if full_match else compiled.search
        return [reward if match(completion_text(c)) else 0.0 for c in completions]

    return format_regex_reward


def _lengths(completions: list[Completion], completion_ids: list[list[int]] | None) -> list[int]:
    # Token counts when the trainer passes ids (what max_completion_length limits), else characters.
    return [len(ids) for ids in completion_ids] if completion_ids is not None else [len(completion_text(c)) for c in completions]


@register("overlong_penalty", factory=True)
def overlong_penalty(*, max_length: int = 8, cache_length: int = 2) -> RewardFunc:
    """DAPO's soft overlong punishment (arXiv 2503.14476), on completion length L in tokens.

    0 while L <= max_length - cache_length, then falling linearly to -1 at max_length, and -1
    beyond it: ((max_length - cache_length) - L) / cache_length.

    >>> fn = overlong_penalty(max_length=10, cache_length=4)
    >>> fn(completions=["x"] * 5, completion_ids=[[0] * n for n in (3, 6, 8, 10, 12)])
    [0.0, 0.0, -0.5, -1.0, -1.0]
    """
    if not 0 < cache_length <= max_length:
        raise ValueError(f"overlong_penalty needs 0 < cache_length <= max_length, got {cache_length} and {max_length}")
    soft_start = max_length - cache_length

    def overlong_penalty_reward(completions: list[Completion], completion_ids: list[list[int]] | None = None, **kwargs: Any) -> list[float | None]:
        out: list[float | None] = []
        for n in _lengths(completions, completion_ids):
            out.append(0.0 if n <= soft_start else max(-1.0, (soft_start - n) / cache_length))
        return out

    return overlong_penalty_reward


@register("length_penalty", factory=True)
def length_penalty(*, target: int = 4, scale: float = 4.0) -> RewardFunc:
    """-|L - target| / scale: pulls completion length (tokens, else characters) toward ``target``.

    >>> length_penalty(target=4, scale=2)(completions=["ab", "abcd", "abcdefgh"])
    [-1.0, 0.0, -2.0]
    """

    def length_penalty_reward(completions: list[Completion], completion_ids: list[list[int]] | None = None, **kwargs: Any) -> list[float | None]:
        return [-abs(n - target) / scale for n in _lengths(completions, completion_ids)]

    return length_penalty_reward


@register("repetition_penalty", factory=True)
def repetition_penalty(*, ngram: int = 3, penalty: float = 1.0) -> RewardFunc:
    """-penalty x the fraction of the completion's character n-grams that repeat an earlier one.

    A completion shorter than ``ngram`` has nothing to repeat and scores 0.

    >>> repetition_penalty(ngram=2)(completions=["abcd", "abab", "aaaa", "a"])
    [0.0, -0.3333333333333333, -0.6666666666666666, 0.0]
    """

    def repetition_penalty_reward(completions: list[Completion], **kwargs: Any) -> list[float | None]:
        out: list[float | None] = []
        for c in map(completion_text, completions):
            grams = [c[i:i + ngram] for i in range(len(c) - ngram + 1)]
            repeated = len(grams) - len(set(grams))
            out.append(-penalty * repeated / len(grams) if repeated else 0.0)
        return out

    return repetition_penalty_reward
