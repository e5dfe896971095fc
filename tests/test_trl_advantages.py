"""grpo-lm's group statistics against TRL 1.20's own ``_generate_and_score_completions``: abstentions (every function
returning None) and ``multi_objective_aggregation``, on the completions TRL sampled.

A real ``trl.GRPOTrainer`` on the tests' tiny model samples one batch of 2 prompts x 4 completions and turns two
reward functions' values into advantages. The same values, through grpo-lm's :class:`RewardSet` and advantage
functions, must give TRL's advantages.
"""

from __future__ import annotations

import math

import pytest
import torch

from grpo_lm.advantages import group_advantages, normalize_then_sum_advantages
from grpo_lm.lm.scoring import RewardSet

trl = pytest.importorskip("trl")
pytestmark = pytest.mark.slow


def first(completions, **kwargs):
    """Abstains on every third completion; all of sample 4's functions abstain (see second)."""
    return [None if i % 3 == 1 or i == 4 else float(len(c) % 3) + 0.5 * i for i, c in enumerate(completions)]


def second(completions, **kwargs):
    """On a 100 times larger scale, abstaining on the first completion of each group."""
    return [None if i in (0, 4) else 100.0 * ((len(c) + i) % 4) for i, c in enumerate(completions)]


@pytest.mark.parametrize("aggregation", ["sum_then_normalize", "normalize_then_sum"])
def test_trls_advantages_from_the_same_rewards(tmp_path, tiny_model_dir, aggregation):
    from datasets import Dataset

    rows = [{"prompt": f"{i}+1=", "answer": str(i + 1)} for i in range(8)]
    args = trl.GRPOConfig(output_dir=str(tmp_path / "trl"), use_cpu=True, bf16=False, report_to="none", disable_tqdm=True,
                          per_device_train_batch_size=8, num_generations=4, max_completion_length=4, max_steps=1,
                          reward_weights=[1.0, 0.5], multi_objective_aggregation=aggregation, save_strategy="no")
    trainer = trl.GRPOTrainer(model=str(tiny_model_dir), reward_funcs=[first, second], args=args, train_dataset=Dataset.from_list(rows))
    inputs = [rows[k] for k in (0, 1) for _ in range(4)]  # as TRL's RepeatSampler hands them: each prompt G times
    out = trainer._generate_and_score_completions(inputs)
    completions = trainer.processing_class.batch_decode(out["completion_ids"], skip_special_tokens=True)

    total, per = RewardSet(["first", "second"], [first, second], [1.0, 0.5]).score(
        [r["prompt"] for r in inputs], completions, None, {}, {"step": 0, "epoch": 0.0})
    assert math.isnan(total[4]) and not total[[0, 1, 2, 3, 5, 6, 7]].isnan().any()
    if aggregation == "sum_then_normalize":
        ours = group_advantages(total, 4, unbiased_std=True)
    else:
        per_func = torch.tensor([[math.nan if v is None else v for v in per[n]] for n in ("first", "second")]).T
        ours = normalize_then_sum_advantages(per_func, torch.tensor([1.0, 0.5]), 4, unbiased_std=True)
    assert torch.allclose(ours, out["advantages"].float(), atol=1e-5), (ours, out["advantages"])
    assert ours[4] == 0 and ours.abs().sum() > 0
