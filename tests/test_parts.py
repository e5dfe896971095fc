"""The trainer's parts on their own, without GRPOTrainer: the rollout (Sampler), the update (Updater) and the run's outputs
(RunLog), each built from small pieces, with hand-derived values at the edges."""

from __future__ import annotations

import contextlib
import functools
import json

import pytest
import torch
from accelerate import Accelerator
from datasets import Dataset
from support import quiet

from grpo_lm.config import GRPOConfig
from grpo_lm.lm.models import load_model_and_tokenizer
from grpo_lm.lm.rollouts import Sampler
from grpo_lm.lm.run_log import RunLog
from grpo_lm.lm.scoring import RewardSet
from grpo_lm.lm.update import Updater, build_optimizer


def length_reward(completions, **kwargs):
    """-|len - 2|: graded, so a group's rewards differ."""
    return [-abs(len(c) - 2) for c in completions]


def constant_reward(completions, **kwargs):
    """1 for every completion: every group's rewards are equal."""
    return [1.0] * len(completions)


def parts(model_dir, reward, *, seed=0, **options):
    """A Sampler and an Updater over the tiny model, 4 prompts x G=4 a step, as the trainer wires them."""
    cfg = GRPOConfig(num_generations=4, prompts_per_step=4, max_completion_length=4, learning_rate=1e-2, seed=seed, **options)
    cfg.resolve_max_steps(16)  # as the trainer does once the data is known: TRL's 3 epochs of 16 rows
    torch.manual_seed(seed)
    model, tokenizer = load_model_and_tokenizer(str(model_dir))
    acc = Accelerator(cpu=True)
    autocast = functools.partial(torch.autocast, "cpu", dtype=torch.bfloat16, enabled=False)
    rows = Dataset.from_list([{"prompt": f"q{i}:", "answer": "77"} for i in range(16)])
    sampler = Sampler(cfg, tokenizer, acc, RewardSet.from_specs([reward]), rows, lambda: contextlib.nullcontext(model), autocast,
                      env=None, env_name=None, chat=None, has_answers=True, fast=True, prompt_group_size=4, num_shards=1)
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer, scheduler = build_optimizer(cfg, model, fused=False)
    updater = Updater(cfg, acc, model, None, optimizer, scheduler, trainable, autocast, sharded=False, fast=True, prompt_group_size=4)
    return cfg, model, sampler, updater


def test_the_sampler_alone_scores_groups_and_centres_their_advantages(tiny_model_dir):
    cfg, _, sampler, _ = parts(tiny_model_dir, length_reward)
    rollout, batch = sampler.generate_and_score(step=0)
    assert len(rollout.texts) == 16 and batch["rewards"].shape == (16,)
    assert sampler.prompts_consumed == 4 and sampler.completions_sampled == 16
    assert torch.allclose(batch["advantages"].view(4, 4).sum(dim=1), torch.zeros(4), atol=1e-5)  # each group centred on its mean
    assert batch["rewards"].tolist() == [-abs(len(t) - 2) for t in rollout.texts]
    again = parts(tiny_model_dir, length_reward)[2].generate_and_score(step=0)[0]
    assert again.texts == rollout.texts  # the same seed samples the same completions


def test_a_group_of_equal_rewards_gets_zero_advantage_and_the_update_moves_nothing(tiny_model_dir):
    _, model, sampler, updater = parts(tiny_model_dir, constant_reward)
    rollout, batch = sampler.generate_and_score(step=0)
    assert torch.equal(batch["advantages"], torch.zeros(16))  # (R - mean) / (std + eps) with R - mean = 0
    before = {k: v.clone() for k, v in model.state_dict().items()}
    losses = updater.optimize(rollout, batch["advantages"])
    # Zero advantages and no KL: the loss and every gradient are 0, so AdamW's step m / (sqrt(v) + eps) is 0 too.
    assert losses["loss"] == 0.0 and losses["grad_norm"] == 0.0 and losses["nonfinite_skipped"] == 0
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_the_updater_alone_moves_the_policy_towards_higher_advantage(tiny_model_dir):
    _, model, sampler, updater = parts(tiny_model_dir, length_reward)
    rollout, batch = sampler.generate_and_score(step=0)
    adv = batch["advantages"]
    mask = rollout.completion_mask
    with torch.no_grad():
        before = updater.logprobs(model, rollout, slice(None))[0]
    losses = updater.optimize(rollout, adv)
    with torch.no_grad():
        after = updater.logprobs(model, rollout, slice(None))[0]
    moved = ((after - before) * mask).sum(dim=1) / mask.sum(dim=1)  # [16] mean change of each completion's token log-probs
    assert losses["grad_norm"] > 0 and updater.scheduler.last_epoch == 1
    assert float((moved * adv).sum()) > 0  # the completions with positive advantage gained probability, on balance


def test_the_run_log_alone_writes_one_row_per_logging_window(tmp_path):
    cfg = GRPOConfig(num_generations=2, prompts_per_step=2, logging_steps=2)
    log = RunLog(cfg, tmp_path, tokenizer=None, reward_names=["r"], has_answers=False, own_rewards=True, is_main=True, log=quiet)
    batch = {"rewards": torch.tensor([1.0, 1.0, 0.0, 2.0]), "advantages": torch.tensor([0.0, 0.0, -1.0, 1.0]),
             "per_func": {"r": [1.0, 1.0, 0.0, 2.0]}, "lengths": torch.tensor([1.0, 2.0, 3.0, 4.0]),
             "clipped": torch.tensor([False, False, False, True]), "sampling_stats": {}}
    for step, (peak, lr) in enumerate([(100.0, 1e-3), (300.0, 3e-3)], start=1):
        row = log.step_metrics(batch, {"loss": float(step), "learning_rate": lr}, step=step, completions_sampled=4 * step,
                               num_tokens=10 * step, epoch=step / 4, step_time=0.5, peak_mb=peak)
        log.add(row)
    assert row["frac_reward_zero_std"] == 0.5  # the first group's two rewards are equal
    assert row["reward_std"] == pytest.approx((2 / 3) ** 0.5)  # the batch's sample std, as TRL logs it: mean 1, squares 0+0+1+1 over 3
    assert row["completions/clipped_ratio"] == 0.25 and row["rewards/r/mean"] == 1.0
    log.write_metrics(step=2)
    [written] = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    # Means over the window, the counters and the last update's learning rate as they stand at its last step (as Trainer logs
    # them), and memory's peak.
    assert (written["loss"], written["learning_rate"], written["memory/peak_mb"]) == (1.5, 3e-3, 300.0)
    assert (written["step"], written["completions_sampled"], written["num_tokens"], written["epoch"]) == (2, 8, 20, 0.5)
    log.write_metrics(step=2)  # nothing new since: no second row
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 1
