"""Hand-derived values of TRL 1.20's objective variants (grpo_lm/loss_variants.py and their wiring in policy_loss): the new loss
types at ratio 1, on an all-equal group and past their clips, delta, the off-policy and entropy masks, the entropy bonus and its
adaptive coefficient, the reference mix, and the config rules around them."""

import math

import pytest
import torch

from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError
from grpo_lm.loss_variants import (
    adapted_entropy_coef,
    applied_entropy_coef,
    entropy_bonus,
    entropy_threshold,
    high_entropy_mask,
    mix_reference_,
    off_policy_mask,
    vespo_gamma_weights,
)
from grpo_lm.losses import policy_loss

# Two sequences, lengths 2 and 3 of T = 4 (as tests/test_losses.py).
MASK = torch.tensor([[1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 1.0, 0.0]])
ADV = torch.tensor([2.0, -1.0])
NEW = ["bnpo", "cispo", "sapo", "luspo", "vespo"]


def loss_and_grad(loss_type, logp, old, adv=ADV, mask=MASK, **kw):
    logp = logp.clone().requires_grad_(True)
    out = policy_loss(logp, old, adv, mask, loss_type=loss_type, **kw)
    grad, = torch.autograd.grad(out.loss, logp)
    return out, grad


def test_each_new_loss_type_at_ratio_one():
    logp = torch.full((2, 4), -1.5)
    tokens = 5  # 2 + 3
    expected = {
        "bnpo": -(2 * 2.0 + 3 * -1.0) / tokens,  # -A per token, token mean (dapo's)
        "luspo": -(2 * 2.0 + 3 * -1.0) / 2,  # -A per token, summed per sequence, mean over the 2 sequences
        "cispo": -(2 * 2.0 * -1.5 + 3 * -1.0 * -1.5) / tokens,  # -1 * A * logp, token mean
        "vespo": -(2 * 2.0 * -1.5 + 3 * -1.0 * -1.5) / tokens,  # phi(1) = 1: -A * logp, token mean
        "sapo": -(2.0 * 2 / 1.0 + -1.0 * 2 / 1.05) / 2,  # -(4 / tau) sigmoid(0) A = -2 A / tau, per-sequence mean
    }
    for loss_type in NEW:
        out, grad = loss_and_grad(loss_type, logp, logp.detach())
        assert out.loss.item() == pytest.approx(expected[loss_type]), loss_type
        assert out.approx_kl == pytest.approx(0.0) and out.clip_region == 0.0
        # At ratio 1 every one of them has the plain policy gradient -A d(logp) per token, under its own normaliser.
        per_token = {"bnpo": 1 / tokens, "cispo": 1 / tokens, "vespo": 1 / tokens, "luspo": 1 / 2}.get(loss_type)
        if per_token is not None:
            assert torch.allclose(grad, -ADV[:, None] * MASK * per_token), loss_type
        else:  # sapo: the gate's slope at r = 1 is 1 (4 * sigmoid'(0)), per-sequence token means
            assert torch.allclose(grad, -ADV[:, None] * MASK / MASK.sum(1, keepdim=True) / 2, atol=1e-7)
    assert policy_loss(logp, logp, ADV, MASK, loss_type="bnpo").loss.item() == policy_loss(logp, logp, ADV, MASK, loss_type="dapo").loss.item()


@pytest.mark.parametrize("loss_type", NEW)
def test_an_all_equal_group_has_zero_loss_and_gradient(loss_type):
    logp, old = torch.full((2, 4), -1.0), torch.full((2, 4), -1.2)  # off-policy ratio e^0.2, A = 0
    out, grad = loss_and_grad(loss_type, logp, old, adv=torch.zeros(2))
    assert out.loss.item() == 0.0 and grad.abs().sum() == 0


def test_cispo_caps_the_ratio_but_keeps_every_gradient():
    logp, old = torch.log(torch.tensor([[9.0, 0.5]])), torch.zeros(1, 2)  # ratios 9 and 0.5
    out, grad = loss_and_grad("cispo", logp, old, adv=torch.tensor([1.0]), mask=torch.ones(1, 2), epsilon_high=5.0)
    assert grad[0].tolist() == pytest.approx([-5.0 / 2, -0.5 / 2])  # -min(r, 5) A / tokens: no token loses its gradient
    assert out.loss.item() == pytest.approx(-(5.0 * math.log(9.0) + 0.5 * math.log(0.5)) / 2)
    assert out.extra["cispo_clip_ratio"] == (1.0, 2.0)


def test_sapo_gate_fades_far_from_ratio_one_on_both_sides():
    logp = torch.log(torch.tensor([[1.0, 10.0, 0.25]]))
    out, grad = loss_and_grad("sapo", logp, torch.zeros(1, 3), adv=torch.tensor([1.0]), mask=torch.ones(1, 3))
    s = torch.sigmoid(torch.tensor([0.0, 9.0, -0.75]))
    # d/dlogp of -(4 / tau) sigmoid(tau (r - 1)) A = -4 s (1 - s) r A (tau = 1), over the 3 tokens of the one sequence
    assert grad[0].tolist() == pytest.approx((-4 * s * (1 - s) * torch.tensor([1.0, 10.0, 0.25]) / 3).tolist())
    assert abs(grad[0, 1]) < abs(grad[0, 0]) / 50  # r = 10: the gate has closed (the hard clip's would be exactly 0)
    neg = loss_and_grad("sapo", logp, torch.zeros(1, 3), adv=torch.tensor([-1.0]), mask=torch.ones(1, 3))[0]
    assert neg.loss.item() == pytest.approx((4 / 1.05) * torch.sigmoid(1.05 * (torch.tensor([1.0, 10.0, 0.25]) - 1)).mean().item())


def test_vespo_gamma_weight_by_hand():
    kw = dict(k_pos=2.0, lambda_pos=3.0, k_neg=3.0, lambda_neg=2.0)
    log_ratio = torch.tensor([[0.5, 0.5, 7.0]])  # the masked token is left out: log w = 1, w = e
    for adv, k, lam in ((1.0, 2.0, 3.0), (-1.0, 3.0, 2.0)):
        phi = vespo_gamma_weights(log_ratio, torch.tensor([adv]), torch.tensor([[1.0, 1.0, 0.0]]), **kw)
        assert phi.item() == pytest.approx(math.exp(lam + k - lam * math.e))
    far = vespo_gamma_weights(torch.tensor([[30.0]]), torch.tensor([1.0]), torch.ones(1, 1), **kw)
    assert far.item() == 0.0  # log w clamped to 20: exp(3 + 40 - 3 e^20) underflows to 0, no gradient at all
    out, grad = loss_and_grad("vespo", torch.tensor([[0.5, 0.5]]), torch.zeros(1, 2), adv=torch.tensor([1.0]), mask=torch.ones(1, 2))
    assert grad[0].tolist() == pytest.approx([-math.exp(3 + 2 - 3 * math.e) / 2] * 2)  # -phi A / tokens, phi detached
    assert out.extra["vespo/phi_seq_mean"][0] == pytest.approx(math.exp(3 + 2 - 3 * math.e))


def test_delta_caps_the_unclipped_ratio_of_a_negative_advantage():
    logp, old, adv, mask = torch.log(torch.tensor([[3.0]])), torch.zeros(1, 1), torch.tensor([-1.0]), torch.ones(1, 1)
    plain, g_plain = loss_and_grad("dapo", logp, old, adv=adv, mask=mask)
    capped, g_capped = loss_and_grad("dapo", logp, old, adv=adv, mask=mask, delta=2.0)
    assert plain.loss.item() == pytest.approx(3.0) and g_plain.item() == pytest.approx(3.0)  # -min(3 A, 1.2 A) = 3, d/dlogp = -A r
    assert capped.loss.item() == pytest.approx(2.0) and g_capped.item() == 0.0  # -min(2 A, 1.2 A) = 2, flat past delta
    # Inside [1 - eps, delta] nothing changes, and a positive advantage is clipped at 1 + eps_high as before.
    for r, a in ((1.1, -1.0), (3.0, 1.0), (0.5, 1.0)):
        args = (torch.log(torch.tensor([[r]])), old)
        assert loss_and_grad("grpo", *args, adv=torch.tensor([a]), mask=mask, delta=2.0)[0].loss.item() == \
            pytest.approx(loss_and_grad("grpo", *args, adv=torch.tensor([a]), mask=mask)[0].loss.item())


def test_off_policy_mask_drops_only_negative_far_sequences():
    old = torch.zeros(3, 2)
    logp = torch.tensor([[-1.0, -1.0], [-1.0, -1.0], [-0.1, -0.1]])  # mean KL(old || new) = old - logp: 1, 1, 0.1
    adv = torch.tensor([-1.0, 1.0, -1.0])
    assert off_policy_mask(adv, logp, old, torch.ones(3, 2), 0.5).flatten().tolist() == [0.0, 1.0, 1.0]
    out, grad = loss_and_grad("dapo", logp, old, adv=adv, mask=torch.ones(3, 2), off_policy_threshold=0.5)
    assert grad[0].abs().sum() == 0 and grad[1:].abs().sum() > 0
    on_policy = loss_and_grad("dapo", logp, logp.detach(), adv=adv, mask=torch.ones(3, 2), off_policy_threshold=0.0)[1]
    assert (on_policy != 0).all()  # mu = 1: the KL is 0 and every sequence is kept


def test_high_entropy_mask_keeps_the_top_quantile_of_completion_tokens():
    entropy = torch.tensor([[0.1, 0.9, 0.5, 7.0], [0.3, 0.7, 0.2, 9.0]])  # the last column is padding
    mask = torch.tensor([[1.0, 1.0, 1.0, 0.0], [1.0, 1.0, 1.0, 0.0]])
    threshold = entropy_threshold(entropy[mask.bool()], 1 - 0.5)  # median of 0.1 0.2 0.3 0.5 0.7 0.9 = 0.4
    assert threshold == pytest.approx(0.4)
    keep = high_entropy_mask(entropy, mask, threshold)
    assert keep.tolist() == [[False, True, True, False], [False, True, False, False]]
    assert high_entropy_mask(entropy, mask, entropy_threshold(entropy[mask.bool()], 0.0)).tolist() == mask.bool().tolist()  # rho 1
    assert entropy_threshold(torch.zeros(0), 0.5) is None and not high_entropy_mask(entropy, mask, None).any()
    logp = torch.full((2, 4), -1.0)
    _, grad = loss_and_grad("grpo", logp, logp, adv=torch.ones(2), mask=mask, entropy_mask=keep)
    assert ((grad != 0) == keep).all()  # policy gradient only on the kept tokens, with the per-sequence mean unchanged
    assert grad[0, 1].item() == pytest.approx(-1 / 3 / 2)


def test_entropy_bonus_raises_entropy_and_has_the_softmax_entropy_gradient():
    logits = torch.tensor([[2.0, 0.0, -1.0]], requires_grad=True)
    logp_all = torch.log_softmax(logits, -1)
    entropy = -(logp_all.exp() * logp_all).sum(-1, keepdim=True)  # [1, 1]
    loss = -0.1 * entropy_bonus(entropy, torch.ones(1, 1), 1)  # L = -coef * H
    grad, = torch.autograd.grad(loss, logits)
    p = logp_all.detach().exp()
    assert torch.allclose(grad, 0.1 * p * (logp_all.detach() + entropy.detach()))  # dH/dz = -p (log p + H)
    stepped = logits.detach() - grad  # one gradient step on the loss flattens the distribution
    h2 = -(torch.softmax(stepped, -1) * torch.log_softmax(stepped, -1)).sum()
    assert h2 > entropy.item()
    assert entropy_bonus(torch.tensor([[1.0, 3.0, 5.0]]), torch.tensor([[1, 1, 0]]), 4).item() == 1.0  # over the step's 4 tokens


def test_chunked_head_entropy_gradient_is_autograds():
    from grpo_lm.lm.logprobs import ChunkedHeadLogprobs

    torch.manual_seed(0)
    hidden, weight, ids = torch.randn(6, 5, requires_grad=True), torch.randn(11, 5, requires_grad=True), torch.randint(0, 11, (6,))
    g_logp, g_ent = torch.randn(6), torch.randn(6)
    logp, entropy = ChunkedHeadLogprobs.apply(hidden, weight, ids, 0.7, 4, True, True)
    ours = torch.autograd.grad((logp * g_logp).sum() + (entropy * g_ent).sum(), (hidden, weight))
    logp_all = torch.log_softmax(hidden @ weight.t() / 0.7, -1)
    ref_logp, ref_ent = logp_all.gather(-1, ids[:, None]).squeeze(-1), -(logp_all.exp() * logp_all).sum(-1)
    theirs = torch.autograd.grad((ref_logp * g_logp).sum() + (ref_ent * g_ent).sum(), (hidden, weight))
    assert torch.allclose(entropy, ref_ent, atol=1e-6) and all(torch.allclose(a, b, atol=1e-5) for a, b in zip(ours, theirs))


def test_adaptive_entropy_controller_steps_and_clamps():
    assert applied_entropy_coef(0.3, math.inf, 0.2, True) == 0.0  # nothing measured yet: no bonus (TRL)
    assert applied_entropy_coef(0.3, 0.2, 0.2, True) == 0.3 and applied_entropy_coef(0.3, 0.21, 0.2, True) == 0.0
    assert applied_entropy_coef(0.3, 5.0, 0.2, False) == 0.3  # static: always
    coef, seen = 0.0, []
    for entropy in (0.1, 0.1, 0.1, 0.5, 0.5, 0.5, 0.5):
        coef = adapted_entropy_coef(coef, entropy, target=0.2, delta=0.01, coef_min=0.0, coef_max=0.025)
        seen.append(round(coef, 6))
    assert seen == [0.01, 0.02, 0.025, 0.015, 0.005, 0.0, 0.0]


def test_reference_mix_is_alpha_policy_plus_one_minus_alpha_reference():
    ref, pol = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    before = [p.detach().clone() for p in ref.parameters()]
    mix_reference_(ref.parameters(), pol.parameters(), 0.6)
    for r, b, p in zip(ref.parameters(), before, pol.parameters()):
        assert torch.allclose(r, 0.6 * p + 0.4 * b)
    mix_reference_(ref.parameters(), pol.parameters(), 1.0)
    assert all(torch.equal(r, p) for r, p in zip(ref.parameters(), pol.parameters()))
    with pytest.raises(ValueError):
        mix_reference_([torch.zeros(1)], [torch.zeros(1), torch.zeros(1)], 0.5)


@pytest.mark.parametrize("loss_type", NEW)
def test_micro_batches_sum_to_the_full_batch_loss(loss_type):
    torch.manual_seed(0)
    logp, old = torch.randn(6, 5) * 0.1 - 1, torch.randn(6, 5) * 0.1 - 1
    adv, mask = torch.randn(6), (torch.rand(6, 5) > 0.3).float()
    mask[:, 0] = 1
    keep = torch.rand(6, 5) > 0.5
    kw = {"loss_type": loss_type, "num_sequences": 6, "num_tokens": int(mask.sum()), "delta": 3.0 if loss_type in ("bnpo", "luspo") else None,
          "off_policy_threshold": 0.01}
    full = policy_loss(logp, old, adv, mask, entropy_mask=keep, **kw).loss
    parts = sum(policy_loss(logp[s], old[s], adv[s], mask[s], entropy_mask=keep[s], **kw).loss for s in (slice(0, 2), slice(2, 6)))
    assert parts.item() == pytest.approx(full.item(), rel=1e-6)


@pytest.mark.parametrize("overrides, message", [
    ({"delta": 1.1}, "delta: must be > 1 + epsilon_high (1.2), got 1.1"),
    ({"delta": 2.0, "loss_type": "sapo"}, "delta: two-sided clipping applies to the clipped surrogate"),
    ({"top_entropy_quantile": 0.0}, "top_entropy_quantile: must be in (0, 1]"),
    ({"top_entropy_quantile": 0.2, "loss_type": "reg_grpo"}, "loss_type: reg_grpo is a per-sequence regression"),
    ({"off_policy_mask_threshold": -0.1}, "off_policy_mask_threshold: must be >= 0"),
    ({"sapo_temperature_pos": 0.0}, "sapo_temperature_pos: must be > 0"),
    ({"vespo_lambda_neg": -1.0}, "vespo_lambda_neg: must be > 0"),
    ({"entropy_coef_min": 0.5, "entropy_coef_max": 0.1}, "entropy_coef_min: 0.5 is above entropy_coef_max"),
    ({"use_adaptive_entropy": True, "entropy_coef": 2.0}, "entropy_coef: the adaptive coefficient starts in"),
    ({"sync_ref_model": True}, "sync_ref_model: beta is 0"),
    ({"sync_ref_model": True, "beta": 0.1, "use_peft": True}, "sync_ref_model: under use_peft"),
    ({"sync_ref_model": True, "beta": 0.1, "fsdp": "full_shard"}, "sync_ref_model: not implemented under fsdp"),
    ({"ref_model_mixup_alpha": 1.5}, "ref_model_mixup_alpha: must be in [0, 1]"),
    ({"ref_model_sync_steps": 0}, "ref_model_sync_steps: must be >= 1"),
])
def test_objective_options_are_checked(overrides, message):
    with pytest.raises(ConfigError, match="^" + __import__("re").escape(message)):
        GRPOConfig(**overrides)


def test_cispo_takes_trls_cap_and_delta_takes_epsilon_high():
    assert GRPOConfig(loss_type="cispo").epsilon_high == 5.0 and GRPOConfig(loss_type="cispo", epsilon_high=3.0).epsilon_high == 3.0
    assert GRPOConfig().epsilon_high is None
    assert GRPOConfig(delta=1.5, epsilon_high=0.28).delta == 1.5
    with pytest.raises(ConfigError, match=r"delta: must be > 1 \+ epsilon_high \(1.28\)"):
        GRPOConfig(delta=1.25, epsilon_high=0.28)


def test_adaptive_entropy_coefficient_is_logged_and_comes_back_on_resume(tiny_model_dir, sevens_jsonl, tmp_path):
    from test_variants import run

    # A target far above the tiny model's entropy: every update measures entropy <= target, so the coefficient climbs by 0.01.
    kw = dict(use_adaptive_entropy=True, entropy_target=100.0, entropy_coef_delta=0.01, save_steps=2)
    _, whole = run(tiny_model_dir, sevens_jsonl, tmp_path / "whole", **kw)
    assert [r["entropy_coef"] for r in whole] == pytest.approx([0.01, 0.02, 0.03])
    assert whole[0]["loss"] == whole[0]["policy_loss"]  # update 1: nothing measured yet, so no bonus (TRL)
    assert whole[1]["loss"] < whole[1]["policy_loss"]  # then the bonus applies: L = L_policy - coef * H
    run(tiny_model_dir, sevens_jsonl, tmp_path / "split", **{**kw, "max_steps": 2})
    state = torch.load(tmp_path / "split" / "checkpoint-2" / "trainer_state.pt", weights_only=True)
    assert state["entropy_coef"] == pytest.approx(0.02) and state["last_entropy"] < 100
    trainer, resumed = run(tiny_model_dir, sevens_jsonl, tmp_path / "split", **kw, resume=True)
    assert trainer.updater.entropy_coef == pytest.approx(0.03)
    assert resumed[-1]["loss"] < resumed[-1]["policy_loss"]  # the measured entropy came back too: the bonus applies at once
    assert resumed[-1]["loss"] == pytest.approx(whole[-1]["loss"], rel=1e-5)


def test_sync_ref_model_mixes_the_policy_into_the_reference_and_keeps_it_in_checkpoints(tiny_model_dir, sevens_jsonl, tmp_path):
    from test_variants import run

    # alpha 1 every update: the reference each step starts from is the policy itself, so the KL to it is 0 at every step.
    kw = dict(beta=0.04, sync_ref_model=True, ref_model_mixup_alpha=1.0, ref_model_sync_steps=1, save_steps=2)
    _, plain = run(tiny_model_dir, sevens_jsonl, tmp_path / "plain", beta=0.04)
    assert plain[-1]["kl"] > 1e-6
    trainer, synced = run(tiny_model_dir, sevens_jsonl, tmp_path / "sync", **kw)
    assert all(r["kl"] == pytest.approx(0.0, abs=1e-7) for r in synced)
    assert all(torch.equal(r, p) for r, p in zip(trainer.updater.ref_model.parameters(), trainer.model.parameters()))
    run(tiny_model_dir, sevens_jsonl, tmp_path / "split", **{**kw, "max_steps": 2})
    _, resumed = run(tiny_model_dir, sevens_jsonl, tmp_path / "split", **kw, resume=True)
    assert resumed[-1]["kl"] == pytest.approx(0.0, abs=1e-7)  # the synced reference came back (the starting model would give KL > 0)
