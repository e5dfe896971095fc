"""Held-out evaluation: greedy completions, exact-match accuracy and mean reward."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from grpo_lm.lm.generation import sample
from grpo_lm.lm.scoring import RewardSet
from grpo_lm.lm.tasks import is_correct


@torch.no_grad()
def evaluate(
    model: PreTrainedModel,
    tokenizer: PreTrainedTokenizerBase,
    rows: Sequence[dict],
    *,
    max_completion_length: int,
    rewards: RewardSet | None = None,
    batch_size: int = 256,
) -> dict[str, float]:
    """Greedy-decode every row's prompt; return ``accuracy`` and, given rewards, ``reward_mean``.

    ``rows`` are dataset rows with at least ``prompt`` and ``answer``; other columns reach the
    reward functions as keywords, as in training.
    """
    correct = 0
    reward_sum = 0.0
    for start in range(0, len(rows), batch_size):
        chunk = list(rows[start:start + batch_size])
        rollout = sample(model, tokenizer, [r["prompt"] for r in chunk], max_completion_length=max_completion_length, greedy=True)
        correct += sum(is_correct(c, r["answer"]) for c, r in zip(rollout.texts, chunk))
        if rewards is not None:
            columns = {k: [r[k] for r in chunk] for k in chunk[0]}
            total, _ = rewards.score(columns.pop("prompt"), rollout.texts, rollout.completion_id_lists(), columns, {"step": -1})
            reward_sum += float(total.sum())
    out = {"accuracy": correct / len(rows)}
    if rewards is not None:
        out["reward_mean"] = reward_sum / len(rows)
    return out
