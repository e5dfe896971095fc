"""The literature's variants: GSPO, Reg-GRPO, DAPO dynamic sampling and truncation masking, other baselines."""

import json

import pytest
import torch
from support import OLD_DEFAULTS

from grpo_lm.advantages import EMABaseline, baseline_advantages, group_advantages, informative_groups
from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError
from grpo_lm.lm.trainer import GRPOTrainer
from grpo_lm.losses import policy_loss, reg_grpo_per_sequence
from reward_fns.registry import REWARD_FUNCS, register

MASK = torch.tensor([[1.0, 1.0, 1.0, 0.0], [1.0, 1.0, 0.0, 0.0]])

if "test_half_constant" not in REWARD_FUNCS:

    @register("test_half_constant")
    def half_constant(prompts, completions, **kwargs):
        """Constant 1 for prompts with an even number (no signal), the completion length otherwise."""
        return [1.0 if int(p[1:-1]) % 2 == 0 else float(len(c)) for p, c in zip(prompts, completions)]


@pytest.mark.parametrize("loss_type", ["grpo", "dapo", "dr_grpo"])
def test_gspo_equals_token_level_when_every_token_ratio_is_equal(loss_type):
    old = torch.zeros(2, 4)
    logp = torch.tensor([[0.1] * 4, [-0.15] * 4], requires_grad=True)  # ratio e^0.1 and e^-0.15 on every token
    adv = torch.tensor([1.0, -2.0])
    kw = {"loss_type": loss_type, "max_completion_length": 4, "epsilon": 0.2}
    token = policy_loss(logp, old, adv, MASK, **kw)
    seq = policy_loss(logp, old, adv, MASK, importance_sampling_level="sequence", **kw)
    assert seq.loss.item() == pytest.approx(token.loss.item())
    g_token, = torch.autograd.grad(token.loss, logp)
    g_seq, = torch.autograd.grad(seq.loss, logp)
    assert torch.allclose(g_token * MASK, g_seq * MASK, atol=1e-6)


def test_gspo_clips_whole_sequences():
    # token log-ratios 0.5 and -0.3 (mean 0.1): token level clips the first token, sequence level clips nothing
    logp = torch.tensor([[0.5, -0.3]], requires_grad=True)
    adv, mask = torch.tensor([1.0]), torch.ones(1, 2)
    token = policy_loss(logp, torch.zeros(1, 2), adv, mask)
    seq = policy_loss(logp, torch.zeros(1, 2), adv, mask, importance_sampling_level="sequence")
    assert token.clip_high == 0.5 and seq.clip_high == 0.0
    # mean log-ratio 0.3 > log(1.2): the whole sequence is clipped and gets no gradient
    logp2 = torch.tensor([[0.4, 0.2]], requires_grad=True)
    out = policy_loss(logp2, torch.zeros(1, 2), adv, mask, importance_sampling_level="sequence")
    assert out.clip_high == 1.0
    assert torch.autograd.grad(out.loss, logp2)[0].abs().sum() == 0


def test_reg_grpo_is_zero_when_standardised_log_ratios_equal_the_advantages():
    # group of 4: sequence log-ratios 3, 1, -1, -3 -> mean 0, population std sqrt(5)
    rho = torch.tensor([3.0, 1.0, -1.0, -3.0])
    logp = torch.stack([rho / 2, rho / 2], dim=1)  # two tokens each, summing to rho
    adv = rho / (5 ** 0.5 + 1e-4)
    loss = policy_loss(logp, torch.zeros(4, 2), adv, torch.ones(4, 2), loss_type="reg_grpo", group_size=4)
    assert loss.loss.item() == pytest.approx(0.0, abs=1e-10)
    # the hand value elsewhere: advantages all 0 -> mean of the squared standardised log-ratios = 1 (up to eps)
    loss0 = policy_loss(logp, torch.zeros(4, 2), torch.zeros(4), torch.ones(4, 2), loss_type="reg_grpo", group_size=4)
    assert loss0.loss.item() == pytest.approx(1.0, rel=1e-3)
    assert loss0.clip_region == 0.0  # no clip in Reg-GRPO


def test_reg_grpo_gradient_is_finite_on_policy_and_follows_the_advantage():
    logp = torch.zeros(4, 3, requires_grad=True)  # on-policy: every rho is 0, so the group std is 0
    adv = torch.tensor([1.0, -1.0, 1.0, -1.0])
    out = policy_loss(logp, logp.detach(), adv, torch.ones(4, 3), loss_type="reg_grpo", group_size=4)
    grad, = torch.autograd.grad(out.loss, logp)
    assert torch.isfinite(grad).all()
    assert (grad[0] < 0).all() and (grad[1] > 0).all()  # descending raises log-probs where A > 0
    with pytest.raises(ValueError, match="whole groups"):
        reg_grpo_per_sequence(torch.zeros(3, 1), torch.zeros(3, 1), torch.zeros(3), torch.ones(3, 1), 2)


def test_informative_groups_and_baselines_by_hand():
    assert informative_groups(torch.tensor([0.0, 0.0, 0.0, 1.0]), 2).tolist() == [False, True]
    r = torch.tensor([1.0, 0.0, 0.0, 0.0])
    assert baseline_advantages(r, 2, baseline="none").tolist() == [1.0, 0.0, 0.0, 0.0]
    assert baseline_advantages(r, 2, baseline="ema", ema_value=0.5).tolist() == [0.5, -0.5, -0.5, -0.5]
    batch_std = r.std(unbiased=False).item()
    assert baseline_advantages(r, 2, baseline="ema", ema_value=0.5, scale="batch").tolist() == pytest.approx(
        [0.5 / (batch_std + 1e-4), -0.5 / (batch_std + 1e-4), -0.5 / (batch_std + 1e-4), -0.5 / (batch_std + 1e-4)])
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    a1 = baseline_advantages(r, 2, baseline="gaussian", generator=g1)
    assert torch.equal(a1, baseline_advantages(r, 2, baseline="gaussian", generator=g2))  # reproducible
    assert a1[2] == a1[3] == 0.0  # std 0 group: the draw is its mean
    assert a1[0] - a1[1] == pytest.approx(1.0)  # one draw per group: differences within a group are kept
    with pytest.raises(ValueError, match="scale='batch' or 'none'"):
        group_advantages(r, 2, baseline="ema", ema_value=0.0)


def test_ema_baseline_is_bias_corrected():
    ema = EMABaseline(0.9)
    for _ in range(3):
        ema.update(2.0)
    assert ema.value == pytest.approx(2.0)  # a constant stream is its own average from the first step
    state = ema.state_dict()
    other = EMABaseline()
    other.load_state_dict(state)
    assert other.value == ema.value


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"loss_type": "reg_grpo", "importance_sampling_level": "sequence"}, "reg_grpo has no clip"),
        ({"loss_type": "reg_grpo", "micro_batch_size": 3}, "multiple of num_generations"),
        ({"baseline": "ema"}, "set scale_rewards to batch or none"),
        ({"baseline": "gaussian", "scale_rewards": "none", "corpo_threshold": 0.5}, "CoRPO defines its own baseline"),
        ({"baseline_ema_decay": 1.0}, "baseline_ema_decay: must be in"),
    ],
)
def test_variant_cross_field_rules(overrides, message):
    with pytest.raises(ConfigError, match=message):
        GRPOConfig(**overrides)


def run(tiny_model_dir, sevens_jsonl, out, **overrides):
    options = {**OLD_DEFAULTS, **dict(model_name_or_path=str(tiny_model_dir), dataset_name=str(sevens_jsonl), output_dir=str(out),
                                      num_generations=4, prompts_per_step=4, max_completion_length=4, max_steps=3, num_eval_prompts=4,
                                      eval_strategy="no", save_steps=0, learning_rate=1e-3, reward_funcs=["test_half_constant"])}
    cfg = GRPOConfig(**{**options, **overrides})
    trainer = GRPOTrainer(args=cfg, log=lambda *_: None)
    trainer.train()
    return trainer, [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_dynamic_sampling_never_trains_on_a_zero_std_group(tiny_model_dir, sevens_jsonl, tmp_path):
    # prompts are q0: .. q63:; even ones get a constant reward, so about half the groups carry no signal
    _, rows = run(tiny_model_dir, sevens_jsonl, tmp_path / "ds", reward_funcs=["test_half_constant"], dynamic_sampling=True,
                  max_dynamic_sampling_rounds=5)
    assert all(r["frac_reward_zero_std"] == 0.0 for r in rows)
    assert sum(r["dynamic_sampling/dropped_groups"] for r in rows) > 0
    assert all(r["completions_sampled"] % 4 == 0 for r in rows)
    _, plain = run(tiny_model_dir, sevens_jsonl, tmp_path / "plain", reward_funcs=["test_half_constant"])
    assert any(r["frac_reward_zero_std"] > 0 for r in plain)


def test_max_completions_stops_every_arm_at_the_same_budget(tiny_model_dir, sevens_jsonl, tmp_path):
    # 16 completions per plain step: a budget of 32 stops after step 2 (of 10), with a final eval.
    _, plain = run(tiny_model_dir, sevens_jsonl, tmp_path / "plain", max_steps=10, max_completions=32)
    assert [r["completions_sampled"] for r in plain] == [16, 32] and "eval/accuracy" in plain[-1]
    # Dynamic sampling draws more per step; it stops at the first step that reaches the budget.
    _, ds = run(tiny_model_dir, sevens_jsonl, tmp_path / "ds", max_steps=10, max_completions=32, dynamic_sampling=True,
                max_dynamic_sampling_rounds=5)
    assert ds[-1]["completions_sampled"] >= 32 and all(r["completions_sampled"] < 32 for r in ds[:-1])
    assert len(ds) < len(plain) or ds[-1]["completions_sampled"] > 32


def test_mask_truncated_completions_leaves_them_out_of_the_loss(tiny_model_dir, sevens_jsonl, tmp_path):
    trainer, _ = run(tiny_model_dir, sevens_jsonl, tmp_path / "m", mask_truncated_completions=True,
                     max_steps=1)
    rollout, _ = trainer.generate_and_score()
    assert rollout.clipped.any()  # an untrained model rarely stops within 4 tokens
    assert (rollout.completion_mask[rollout.clipped] == 0).all()
    assert (rollout.completion_mask[~rollout.clipped].sum(dim=1) > 0).all()


@pytest.mark.parametrize(
    "overrides",
    [
        {"importance_sampling_level": "sequence"},
        {"loss_type": "reg_grpo", "beta": 0.04, "num_iterations": 2, "micro_batch_size": 8},
        {"baseline": "ema", "scale_rewards": "batch"},
        {"baseline": "gaussian", "scale_rewards": "none"},
        {"baseline": "none", "scale_rewards": "batch"},
        {"loss_type": "dapo", "epsilon_high": 0.28, "dynamic_sampling": True, "mask_truncated_completions": True},
        {"loss_type": "bnpo", "delta": 1.5},
        {"loss_type": "cispo", "num_iterations": 2},
        {"loss_type": "sapo", "micro_batch_size": 8},
        {"loss_type": "luspo", "importance_sampling_level": "sequence", "off_policy_mask_threshold": 0.0, "num_iterations": 2},
        {"loss_type": "vespo", "top_entropy_quantile": 0.2, "micro_batch_size": 8},
        {"entropy_coef": 0.01, "top_entropy_quantile": 0.5, "logprob_chunk_size": 2},
    ],
)
def test_each_variant_trains_end_to_end(tiny_model_dir, sevens_jsonl, tmp_path, overrides):
    _, rows = run(tiny_model_dir, sevens_jsonl, tmp_path / "v", **overrides)
    assert len(rows) == 3 and all(r["loss"] == r["loss"] for r in rows)  # finite, not NaN
