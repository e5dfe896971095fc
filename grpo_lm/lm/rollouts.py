"""The rollout of one GRPO generation round: the prompt stream, G completions (or episodes) per prompt, their rewards,
dynamic sampling, this process's shards and their merge, and the group advantages of the whole round.

:class:`Sampler` owns what a checkpoint must restore of it (``prompts_consumed``, ``completions_sampled``, the EMA
baseline) and is told the step (the optimizer steps taken before the round). It sees the policy only through
``policy_view``, which yields the model as generation needs it (whole, under FSDP2), so it knows nothing of optimisers or
of how the model is sharded.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Mapping
from typing import Any

import torch
from accelerate import Accelerator
from datasets import Dataset
from transformers import PreTrainedTokenizerBase, TrainerState

from grpo_lm.advantages import EMABaseline, group_advantages, informative_groups, normalize_then_sum_advantages
from grpo_lm.config import GRPOConfig
from grpo_lm.errors import RewardFunctionError
from grpo_lm.lm import distributed as dist
from grpo_lm.lm.chat import reward_completions
from grpo_lm.lm.environments import Environment
from grpo_lm.lm.episodes import ChatEpisodes, Episodes, run_episodes
from grpo_lm.lm.generation import Rollout, sample, select_rollouts
from grpo_lm.lm.scoring import RewardLog, RewardSet
from grpo_lm.lm.tasks import is_correct


class Sampler:
    """Samples and scores one generation round's batch for :class:`grpo_lm.lm.trainer.GRPOTrainer` (``generate_and_score``).

    Args:
        cfg: the run's config (group size, prompts per step, sampling and advantage options).
        tokenizer: the policy's tokenizer.
        accelerator: the run's processes: shards, gathers and the device.
        rewards: the loaded reward functions.
        train_rows: the train split, streamed in a seeded per-epoch order.
        policy_view: yields the policy as generation needs it.
        autocast: a fresh autocast context (bf16, or disabled) per call.
        env, env_name, chat: the episodes' environment class, its name and the chat rendering (None: single-turn).
        has_answers: whether the data has answers (else correctness is zeros).
        fast: whether sampling runs through fast_decoder (the trainer checks the forward and the sampling options).
        prompt_group_size: rows that share one prompt forward (G with share_prompt_forward, else 1).
        num_shards: processes x steps_per_generation (a round's shards).
        trainer_state: the trainer's ``TrainerState``, which reward functions get (None: a fresh one).
    """

    def __init__(self, cfg: GRPOConfig, tokenizer: PreTrainedTokenizerBase, accelerator: Accelerator, rewards: RewardSet,
                 train_rows: Dataset, policy_view: Callable[[], contextlib.AbstractContextManager[Any]],
                 autocast: Callable[[], contextlib.AbstractContextManager[Any]], *, env: Callable[[], Environment] | None,
                 env_name: str | None, chat: ChatEpisodes | None, has_answers: bool, fast: bool, prompt_group_size: int,
                 num_shards: int, trainer_state: TrainerState | None = None) -> None:
        self.cfg, self.tokenizer, self.accelerator, self.rewards = cfg, tokenizer, accelerator, rewards
        self.train_rows, self.policy_view, self.autocast = train_rows, policy_view, autocast
        self.env, self.env_name, self.chat, self.has_answers = env, env_name, chat, has_answers
        self.fast, self.prompt_group_size, self.num_shards = fast, prompt_group_size, num_shards
        self.trainer_state = trainer_state if trainer_state is not None else TrainerState()
        self.prompts_consumed = 0
        self.completions_sampled = 0
        self.ema = EMABaseline(cfg.baseline_ema_decay) if cfg.baseline == "ema" else None
        self._perm_cache: dict[int, list[int]] = {}

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps of the rollout: the stream's position, the completions sampled and the EMA baseline."""
        return {"prompts_consumed": self.prompts_consumed, "completions_sampled": self.completions_sampled,
                "ema": self.ema.state_dict() if self.ema is not None else None}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.prompts_consumed, self.completions_sampled = state["prompts_consumed"], state["completions_sampled"]
        if self.ema is not None:
            self.ema.load_state_dict(state["ema"])

    def next_prompts(self, n: int) -> list[dict[str, Any]]:
        """The next ``n`` rows of the seeded, per-epoch shuffled train stream; resume needs only the position."""
        size = len(self.train_rows)
        rows = []
        for pos in range(self.prompts_consumed, self.prompts_consumed + n):
            epoch, i = divmod(pos, size)
            if epoch not in self._perm_cache:
                g = torch.Generator().manual_seed(self.cfg.seed * 100_003 + epoch)
                self._perm_cache = {epoch: torch.randperm(size, generator=g).tolist()}
            rows.append(self.train_rows[self._perm_cache[epoch][i]])
        self.prompts_consumed += n
        return rows

    def sample_groups(self, rows: list[dict[str, Any]], step: int, seed: int | None = None,
                      held_out: int | None = None) -> tuple[Rollout, dict[str, Any]]:
        """Sample G completions per row (under ``seed``, if given) and score them (no advantages yet). ``held_out``: a held-out
        evaluation's completions per row instead of G, not counted in ``completions_sampled``."""
        cfg, g = self.cfg, held_out or self.cfg.num_generations
        prompts = [r["prompt"] for r in rows for _ in range(g)]  # groups are contiguous: [p0]*G + [p1]*G ...
        columns = {k: [r[k] for r in rows for _ in range(g)] for k in rows[0] if k != "prompt"}
        episodes = None
        with (self.policy_view() as policy, dist.seeded_sampling(seed, self.accelerator.device),
              self.autocast()):
            if self.env is not None:
                episodes = self.episodes(policy, [r for r in rows for _ in range(g)], greedy=False)
                rollout = episodes.rollout
            else:
                rollout = sample(policy, self.tokenizer, prompts, max_completion_length=cfg.max_completion_length,
                                 temperature=cfg.temperature, top_p=cfg.top_p, top_k=cfg.top_k, group_size=g if self.prompt_group_size > 1 else 1,
                                 fast=self.fast, chat_template_kwargs=cfg.chat_template_kwargs, min_new_tokens=cfg.min_completion_length,
                                 repetition_penalty=cfg.repetition_penalty, min_p=cfg.min_p, generation_kwargs=cfg.generation_kwargs)
        # Every sampled completion counts, also those dynamic sampling drops; the processes sample equal shares.
        if held_out is None:
            self.completions_sampled += len(prompts) * self.accelerator.num_processes
        log, where = RewardLog(), (f" at step {step + 1}" if held_out is None else " in the sampled held-out evaluation")
        if episodes is not None:
            total, per_func = self.episode_rewards(episodes, prompts, columns, log, where)
        else:
            total, per_func = self.rewards.score(prompts, reward_completions(prompts, rollout.texts, rollout.responses),
                                                 rollout.completion_id_lists(), columns, self.trainer_state, log, where)
        # Without answers there is no correctness; zeros keep the batch's shape and no accuracy is reported.
        correct = (torch.tensor([is_correct(c, a) for c, a in zip(rollout.texts, columns["answer"])], dtype=torch.float32)
                   if self.has_answers else torch.zeros(len(prompts)))
        batch = {"prompts": prompts, "columns": columns, "total": total, "per_func": per_func, "correct": correct,
                 "reward_metrics": log.metrics, "reward_extra": log.extra}
        if episodes is not None:
            batch.update(turns=episodes.turns, episode_stats=episodes.counts())
        return rollout, batch

    def episodes(self, policy: Any, rows: list[dict[str, Any]], greedy: bool) -> Episodes:
        """One episode per row in the configured environment (sampled, or greedy for evaluation)."""
        cfg = self.cfg
        assert self.env is not None and self.env_name is not None
        return run_episodes(policy, self.tokenizer, rows, self.env, self.env_name, max_turns=cfg.max_turns, chat=self.chat,
                            max_completion_length=cfg.max_completion_length, max_transcript_length=cfg.max_transcript_length,
                            greedy=greedy, temperature=cfg.temperature, top_p=cfg.top_p, top_k=cfg.top_k, fast=self.fast,
                            min_new_tokens=cfg.min_completion_length, repetition_penalty=cfg.repetition_penalty, min_p=cfg.min_p,
                            generation_kwargs=cfg.generation_kwargs, row_ids=[r.get("prompt") for r in rows])

    def episode_rewards(self, episodes: Episodes, prompts: list[Any], columns: dict[str, list[Any]], log: RewardLog,
                        where: str) -> tuple[torch.Tensor, dict[str, list[float | None]]]:
        """Each episode's reward [B]: the environment's summed rewards plus the weighted reward_funcs over the whole transcript
        (NaN where none has an opinion), and each source's values, the environment's as ``environment``; ``log`` and ``where``
        as :meth:`RewardSet.score`'s."""
        per_func: dict[str, list[float | None]] = {"environment": list(episodes.rewards)}
        total = torch.tensor([math.nan if r is None else r for r in episodes.rewards], dtype=torch.float32)
        if self.rewards.names:
            # TRL's arguments: a conversation's messages after the prompt as completions, and the environment objects.
            completions = episodes.messages if episodes.messages is not None else episodes.transcripts
            funcs, values = self.rewards.score(prompts, completions, episodes.rollout.completion_id_lists(),
                                               {**columns, "environments": episodes.environments}, self.trainer_state, log, where)
            per_func.update(values)
            total = torch.where(total.isnan(), funcs, torch.where(funcs.isnan(), total, total + funcs))
        return total, per_func

    def dynamic_sample(self, rollout: Rollout, batch: dict[str, Any], step: int) -> tuple[Rollout, dict[str, Any], dict[str, float]]:
        """DAPO dynamic sampling: drop all-equal groups, sample more prompts until N groups or the round cap."""
        cfg, g, n = self.cfg, self.cfg.num_generations, self.cfg.prompts_per_step
        parts: list[tuple[Rollout, dict[str, Any], list[int]]] = []
        kept = dropped = rounds = 0
        while True:
            keep = informative_groups(batch["total"], g).tolist()
            dropped += keep.count(False)
            groups = [k for k, ok in enumerate(keep) if ok][: n - kept]
            parts.append((rollout, batch, [k * g + j for k in groups for j in range(g)]))
            kept += len(groups)
            if kept >= n or rounds >= cfg.max_dynamic_sampling_rounds:
                break
            rounds += 1
            rollout, batch = self.sample_groups(self.next_prompts(n - kept), step)
        merged, merged_batch = self.merge_scored(parts)
        return merged, merged_batch, {"dynamic_sampling/dropped_groups": float(dropped), "dynamic_sampling/rounds": float(rounds),
                                      "dynamic_sampling/kept_groups": float(kept)}

    def sample_local_shards(self, step: int) -> tuple[Rollout, dict[str, Any], list[slice]]:
        """This process's shards of the round's prompts, sampled and scored, as one batch; and each shard's rows in it.

        A reward function's error is raised on every process, so none is left waiting for the others' rewards.
        """
        cfg = self.cfg
        shards = dist.local_shards(self.next_prompts(cfg.prompts_per_step), self.accelerator.num_processes,
                                   self.accelerator.process_index, cfg.gradient_accumulation_steps, cfg.parts_per_round)
        parts: list[tuple[Rollout, dict[str, Any]]] = []
        error: RewardFunctionError | None = None
        try:
            for k, rows in shards:
                seed = dist.shard_seed(cfg.seed, step, k) if self.num_shards > 1 else None
                parts.append(self.sample_groups(rows, step, seed))
        except RewardFunctionError as exc:
            error = exc
        if dist.any_process(self.accelerator, error is not None):
            raise error or RewardFunctionError("a reward function failed on another process; its message is above")
        if len(parts) == 1:
            rollout, batch = parts[0]
            return rollout, batch, [slice(0, len(rollout.texts))]
        sizes = [len(r.texts) for r, _ in parts]
        rollout, batch = self.merge_scored([(r, b, list(range(n))) for (r, b), n in zip(parts, sizes)])
        starts = [sum(sizes[:i]) for i in range(len(sizes))]
        return rollout, batch, [slice(a, a + n) for a, n in zip(starts, sizes)]

    def merge_scored(self, parts: list[tuple[Rollout, dict[str, Any], list[int]]]) -> tuple[Rollout, dict[str, Any]]:
        """Rows ``idx`` of each scored (rollout, batch) part, stacked into one: dynamic sampling's rounds, or a process's shards."""
        rollout = select_rollouts([(r, idx) for r, _, idx in parts], self.tokenizer.pad_token_id)
        first = parts[0][1]
        batch: dict[str, Any] = {
            "prompts": [b["prompts"][i] for _, b, idx in parts for i in idx],
            "columns": {k: [b["columns"][k][i] for _, b, idx in parts for i in idx] for k in first["columns"]},
            "per_func": {k: [b["per_func"][k][i] for _, b, idx in parts for i in idx] for k in first["per_func"]},
            "total": torch.cat([b["total"][idx] for _, b, idx in parts]),
            "correct": torch.cat([b["correct"][idx] for _, b, idx in parts]),
            # Every call's logged metrics count, a dropped group's too; an extra column is None where a part did not log it.
            "reward_metrics": {k: [v for _, b, _ in parts for v in b["reward_metrics"].get(k, [])]
                               for k in dict.fromkeys(k for _, b, _ in parts for k in b["reward_metrics"])},
            "reward_extra": {k: [b["reward_extra"][k][i] if k in b["reward_extra"] else None for _, b, idx in parts for i in idx]
                             for k in dict.fromkeys(k for _, b, _ in parts for k in b["reward_extra"])},
        }
        if "turns" in first:
            batch["turns"] = [b["turns"][i] for _, b, idx in parts for i in idx]
            batch["episode_stats"] = torch.cat([b["episode_stats"][idx] for _, b, idx in parts])
        return rollout, batch

    def generate_and_score(self, step: int) -> tuple[Rollout, dict[str, Any]]:
        """One round's batch: sample and score (dynamically, if asked), gather the rewards, then attach advantages.

        ``batch`` then holds this process's rows (``prompts``, ``columns``, ``reward_extra`` (what the reward functions gave
        ``log_extra``), the rollout) and the whole round's statistics, gathered in process order: ``rewards``, ``advantages``,
        ``correct``, ``per_func``, ``lengths``, ``clipped``, ``num_tokens`` (prompt and completion), and ``reward_metrics``
        (each ``log_metric`` name's mean over every call). ``local`` is this process's rows among those, and ``shards`` its
        shards' rows in its own batch.
        """
        cfg, g = self.cfg, self.cfg.num_generations
        rollout, batch, shards = self.sample_local_shards(step)
        batch["sampling_stats"] = {}
        if cfg.dynamic_sampling:
            rollout, batch, stats = self.dynamic_sample(rollout, batch, step)
            batch["sampling_stats"] = stats
            shards = [slice(0, len(rollout.texts))]
        acc = self.accelerator
        b_local = len(rollout.texts)
        offset = acc.process_index * b_local  # equal shares, gathered in process order
        batch.update(
            local=slice(offset, offset + b_local), shards=shards,
            total=dist.gather_tensor(acc, batch["total"]), correct=dist.gather_tensor(acc, batch["correct"]),
            per_func={k: dist.gather_list(acc, v) for k, v in batch["per_func"].items()},
            lengths=dist.gather_tensor(acc, rollout.lengths.float().cpu()), clipped=dist.gather_tensor(acc, rollout.clipped.cpu().float()).bool(),
            num_tokens=dist.sum_over_processes(acc, {"n": float(rollout.prompt_mask.sum() + rollout.attend_mask.sum())})["n"],
            reward_metrics=dist.mean_over_processes(acc, batch["reward_metrics"]),
        )
        if "episode_stats" in batch:
            batch["episode_stats"] = dist.gather_tensor(acc, batch["episode_stats"])
        rewards = batch["total"]  # [B], the whole round; NaN where every function abstained (left out of the statistics)
        if cfg.multi_objective_aggregation == "normalize_then_sum":
            names = list(batch["per_func"])
            per_func = torch.tensor([[math.nan if v is None else v for v in batch["per_func"][n]] for n in names]).T  # [B, K]
            weights = torch.tensor([self.rewards.weights[self.rewards.names.index(n)] if n in self.rewards.names else 1.0 for n in names])
            advantages = normalize_then_sum_advantages(per_func, weights, g, unbiased_std=cfg.unbiased_std)
        else:
            scored = rewards[~rewards.isnan()]
            batch_mean = float(scored.mean()) if len(scored) else 0.0
            ema_value = self.ema.baseline_for(batch_mean) if self.ema is not None else None
            advantages = group_advantages(rewards, g, scale=cfg.scale_rewards, unbiased_std=cfg.unbiased_std,
                                          corpo_threshold=cfg.corpo_threshold, baseline=cfg.baseline, ema_value=ema_value)
            if self.ema is not None:
                self.ema.update(batch_mean)
        batch.update(rewards=rewards, advantages=advantages)
        if cfg.mask_truncated_completions:
            # DAPO: a completion cut off at max_completion_length is not a judged answer; keep it out of the loss.
            rollout.completion_mask = rollout.completion_mask * (~rollout.clipped).unsqueeze(1).to(rollout.completion_mask.dtype)
        return rollout, batch
