"""Graded (ordinal) rewards: partial credit for a partly right answer.

These are the rewards under which plain GRPO can reinforce a wrong answer: in a group of four
failures graded 0.1, 0.2, 0.2 and 0.5, the 0.5 failure is above the group mean and gets a positive
advantage. ``corpo_threshold`` in the config (CoRPO) is the remedy.
"""

from __future__ import annotations

from typing import Any

from reward_fns.conversation import Completion, completion_text
from reward_fns.correctness import first_number, normalize
from reward_fns.registry import RewardFunc, register


@register("char_credit")
def char_credit(completions: list[Completion], answer: list[Any], **kwargs: Any) -> list[float | None]:
    """Fraction of the answer's characters that the completion has in the same position.

    The denominator is the longer of the two strings, so extra characters cost credit too; an
    exact answer scores 1.0 and an empty one 0.0.

    >>> char_credit(completions=["123", "132", "1234", "", "321"], answer=["123"] * 5)
    [1.0, 0.3333333333333333, 0.75, 0.0, 0.3333333333333333]
    """
    scores: list[float | None] = []
    for c, a in zip(completions, answer):
        c, a = normalize(completion_text(c)), normalize(str(a))
        denom = max(len(c), len(a))
        scores.append(sum(x == y for x, y in zip(c, a)) / denom if denom else 1.0)
    return scores


@register("grading_table", factory=True)
def grading_table(*, table: dict[str, float] | None = None, default: float = 0.0) -> RewardFunc:
    """Score a numeric answer by how far it is off, from a user-supplied table.

    ``table`` maps a largest absolute error (as a string key, YAML-friendly) to the score for
    errors up to it; the smallest bound that covers the error wins, and an error past every bound
    (or no number at all) scores ``default``. The default table gives 1 for exact, 0.5 for off by
    one, 0.25 for off by up to ten.

    >>> fn = grading_table()
    >>> fn(completions=["132", "131", "125", "100", "?"], answer=["132"] * 5)
    [1.0, 0.5, 0.25, 0.0, 0.0]
    >>> grading_table(table={"0": 1.0, "2": 0.4}, default=-1.0)(completions=["7", "9", "20"], answer=["7", "7", "7"])
    [1.0, 0.4, -1.0]
    """
    bounds = sorted((float(k), float(v)) for k, v in (table or {"0": 1.0, "1": 0.5, "10": 0.25}).items())

    def grading_table_reward(completions: list[Completion], answer: list[Any], **kwargs: Any) -> list[float | None]:
        out: list[float | None] = []
        for c, a in zip(completions, answer):
            target, got = first_number(str(a)), first_number(completion_text(c))
            if target is None:
                out.append(None)
                continue
            error = abs(got - target) if got is not None else float("inf")
            out.append(next((score for bound, score in bounds if error <= bound + 1e-12), default))
        return out

    return grading_table_reward
