"""Held-out evaluation: greedy completions (or episodes), exact-match accuracy and mean reward; and with
``num_generations_eval``, sampled groups scored as TRL's evaluation logs them (:func:`evaluate_sampled`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch
from transformers import PreTrainedModel, PreTrainedTokenizerBase, TrainerState

from grpo_lm.lm import distributed as dist
from grpo_lm.lm.chat import reward_completions
from grpo_lm.lm.generation import sample
from grpo_lm.lm.run_log import group_metrics
from grpo_lm.lm.scoring import RewardLog, RewardSet, add_metrics
from grpo_lm.lm.tasks import is_correct

if TYPE_CHECKING:  # for the type alone: the built-in model's warm start imports this module, which stays below the sampler
    from grpo_lm.lm.rollouts import Sampler


@torch.no_grad()
def evaluate(
    model: PreTrainedModel,
    tokenizer: PreTrainedTokenizerBase,
    rows: Sequence[dict],
    *,
    max_completion_length: int,
    rewards: RewardSet | None = None,
    batch_size: int = 256,
    chat_template_kwargs: Mapping[str, Any] | None = None,
    min_new_tokens: int = 1,
    repetition_penalty: float = 1.0,
    generation_kwargs: Mapping[str, Any] | None = None,
    trainer_state: TrainerState | None = None,
) -> dict[str, float]:
    """Greedy-decode every row's prompt; return ``accuracy`` (where the rows have an ``answer``) and, given rewards, ``reward_mean``
    (the weighted sum's mean) and each function's mean over the samples it scored, ``rewards/<name>/mean`` (None if it abstained on all).

    ``rows`` are dataset rows with at least ``prompt``; other columns reach the reward functions
    as keywords, as in training, and conversational prompts are rendered as in training. ``repetition_penalty`` and
    ``generation_kwargs`` apply as in training, but for the sampling warpers, which greedy decoding leaves out. The reward
    functions get ``trainer_state`` (the trainer's; None: a fresh one), and what they give ``log_metric`` is returned as
    scores too, each name's mean (``log_extra``'s columns are not kept: evaluation logs no completions).
    """
    correct = 0
    reward_sum = 0.0
    per_func: dict[str, list[float]] = {name: [] for name in (rewards.names if rewards is not None else [])}
    answered = bool(rows) and "answer" in rows[0]
    state, log = trainer_state if trainer_state is not None else TrainerState(), RewardLog()
    for start in range(0, len(rows), batch_size):
        chunk = list(rows[start:start + batch_size])
        prompts = [r["prompt"] for r in chunk]
        rollout = sample(model, tokenizer, prompts, max_completion_length=max_completion_length, greedy=True,
                         chat_template_kwargs=dict(chat_template_kwargs or {}), min_new_tokens=min_new_tokens,
                         repetition_penalty=repetition_penalty, generation_kwargs=generation_kwargs)
        if answered:
            correct += sum(is_correct(c, r["answer"]) for c, r in zip(rollout.texts, chunk))
        if rewards is not None:
            columns = {k: [r[k] for r in chunk] for k in chunk[0] if k != "prompt"}
            total, values = rewards.score(prompts, reward_completions(prompts, rollout.texts, rollout.responses),
                                          rollout.completion_id_lists(), columns, state, log, " in the held-out evaluation")
            reward_sum += float(total.nansum())
            for name, scored in values.items():
                per_func[name] += [v for v in scored if v is not None]
    out = {"accuracy": correct / len(rows)} if answered else {}
    if rewards is not None:
        out["reward_mean"] = reward_sum / len(rows)
        out.update({f"rewards/{name}/mean": sum(v) / len(v) if v else None for name, v in per_func.items()})
        add_metrics(out, log.means())
    return out


def evaluate_episodes(sampler: Sampler, policy: Any, rows: Sequence[dict], batch_size: int = 256) -> dict[str, float]:
    """Held-out greedy episodes in ``sampler``'s environment: accuracy (the last turn against the answer), the mean episode
    reward, the turn and tool counts, and what the reward functions gave ``log_metric`` (as :func:`evaluate`)."""
    correct, reward, counts = 0.0, 0.0, torch.zeros(3)
    scored: dict[str, list[float]] = {name: [] for name in sampler.rewards.names}
    log = RewardLog()
    for start in range(0, len(rows), batch_size):
        chunk = rows[start:start + batch_size]
        episodes = sampler.episodes(policy, chunk, greedy=True)
        prompts = [r["prompt"] for r in chunk]
        columns = {k: [r[k] for r in chunk] for k in chunk[0] if k != "prompt"}
        total, values = sampler.episode_rewards(episodes, prompts, columns, log, " in the held-out evaluation")
        reward += float(total.nansum())
        for name in scored:
            scored[name] += [v for v in values[name] if v is not None]
        counts += episodes.counts().sum(dim=0)
        if sampler.has_answers:
            correct += sum(is_correct(t, r["answer"]) for t, r in zip(episodes.rollout.texts, chunk))
    n = len(rows)
    out = {"accuracy": correct / n} if sampler.has_answers else {}
    means = (counts / n).tolist()
    out.update({"reward_mean": reward / n, "turns/mean": means[0], "tool_calls/mean": means[1], "tool_errors/mean": means[2]})
    out.update({f"rewards/{name}/mean": sum(v) / len(v) if v else None for name, v in scored.items()})
    add_metrics(out, log.means())
    return out


def evaluate_sampled(sampler: Sampler, rows: Sequence[dict], num_generations: int, step: int) -> dict[str, Any]:
    """``num_generations`` completions (or episodes) per held-out row, sampled as in training (its temperature, top_p, ...), and
    their statistics as TRL's sampled evaluation logs them (``eval_reward``, ``eval_reward_std``, ``eval_rewards/<f>/mean``, ...),
    named ``sampled/reward``, ``sampled/reward_std``, ``sampled/rewards/<f>/mean`` ... here, beside the greedy scores.

    Each chunk (as many completions as a training round) samples under its own seed, from the run's seed, ``step`` and the chunk,
    so the evaluation is the same wherever it runs and leaves the training's RNG stream as it was."""
    cfg = sampler.cfg
    per_chunk = max(1, cfg.batch_size // num_generations)
    parts = [sampler.sample_groups(list(rows[start:start + per_chunk]), -1, dist.shard_seed(cfg.seed, step, sampler.num_shards + i),
                                   held_out=num_generations) for i, start in enumerate(range(0, len(rows), per_chunk))]
    batch: dict[str, Any] = {
        "rewards": torch.cat([b["total"] for _, b in parts]), "correct": torch.cat([b["correct"] for _, b in parts]),
        "per_func": {k: [v for _, b in parts for v in b["per_func"][k]] for k in parts[0][1]["per_func"]},
        "lengths": torch.cat([r.lengths.float().cpu() for r, _ in parts]), "clipped": torch.cat([r.clipped.cpu() for r, _ in parts]),
    }
    if "episode_stats" in parts[0][1]:
        batch["episode_stats"] = torch.cat([b["episode_stats"] for _, b in parts])
    scores = group_metrics(batch, cfg, has_answers=sampler.has_answers, group_size=num_generations)
    return {f"sampled/{k}": v for k, v in scores.items()}
