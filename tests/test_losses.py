"""Hand-derived values of the clipped surrogate, its aggregations and the k3 KL."""

import math

import pytest
import torch

from grpo_lm.losses import aggregate, clipped_surrogate, k3_kl, policy_loss

# Two sequences, lengths 2 and 3 of T = 4.
MASK = torch.tensor([[1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 1.0, 0.0]])
ADV = torch.tensor([2.0, -1.0])


def test_loss_at_ratio_one_is_minus_advantage_averaged_per_loss_type():
    logp = torch.full((2, 4), -1.3)
    for loss_type, expected in (
        ("grpo", -(2.0 + -1.0) / 2),  # per-sequence token means are -A_i, then the mean over sequences
        ("dapo", -(2 * 2.0 + 3 * -1.0) / 5),  # every token counts once
        ("dr_grpo", -(2 * 2.0 + 3 * -1.0) / (2 * 4)),  # token sum over B * max_completion_length
    ):
        out = policy_loss(logp, logp.detach(), ADV, MASK, loss_type=loss_type, max_completion_length=4)
        assert out.loss.item() == pytest.approx(expected), loss_type
        assert out.approx_kl == pytest.approx(0.0)
        assert out.clip_region == 0.0


def test_gradient_at_ratio_one_points_up_for_positive_advantage():
    logp = torch.zeros(2, 4, requires_grad=True)
    policy_loss(logp, logp.detach(), ADV, MASK).loss.backward()
    # minimising must raise log-probs where A > 0 and lower them where A < 0
    assert (logp.grad[0, :2] < 0).all() and (logp.grad[1, :3] > 0).all()
    assert (logp.grad[0, 2:] == 0).all() and logp.grad[1, 3] == 0


def test_clipping_on_both_sides():
    old = torch.zeros(1, 4)
    logp = torch.log(torch.tensor([[1.5, 1.1, 0.5, 0.9]])).requires_grad_(True)
    # A > 0: ratio 1.5 is clipped to 1.2 (no gradient), 1.1 is not; ratio < 1 - eps is never clipped for A > 0
    loss, _, low, high = clipped_surrogate(logp, old, torch.tensor([1.0]), epsilon=0.2)
    assert loss.detach().tolist()[0] == pytest.approx([-1.2, -1.1, -0.5, -0.9])
    assert high.tolist() == [[True, False, False, False]] and not low.any()
    loss.sum().backward()
    assert logp.grad[0, 0] == 0 and logp.grad[0, 1] != 0
    # A < 0: ratio 0.5 is clipped to 0.8 (no gradient); ratio 1.5 is not clipped for A < 0
    logp.grad = None
    loss, _, low, high = clipped_surrogate(logp, old, torch.tensor([-1.0]), epsilon=0.2)
    assert loss.detach().tolist()[0] == pytest.approx([1.5, 1.1, 0.8, 0.9])
    assert low.tolist() == [[False, False, True, False]] and not high.any()
    loss.sum().backward()
    assert logp.grad[0, 2] == 0 and logp.grad[0, 0] != 0


def test_clip_higher_uses_epsilon_high_for_the_upper_bound():
    logp = torch.log(torch.tensor([[1.25, 1.35]]))
    loss, *_ = clipped_surrogate(logp, torch.zeros(1, 2), torch.tensor([1.0]), epsilon=0.2, epsilon_high=0.28)
    assert loss.tolist()[0] == pytest.approx([-1.25, -1.28])


def test_each_aggregation_on_a_hand_made_mask():
    per_token = torch.tensor([[1.0, 2.0, 100.0, 100.0], [3.0, 4.0, 5.0, 100.0]])
    assert aggregate(per_token, MASK, "grpo").item() == pytest.approx((1.5 + 4.0) / 2)
    assert aggregate(per_token, MASK, "dapo").item() == pytest.approx(15.0 / 5)
    assert aggregate(per_token, MASK, "dr_grpo", max_completion_length=4).item() == pytest.approx(15.0 / 8)
    with pytest.raises(ValueError, match="max_completion_length"):
        aggregate(per_token, MASK, "dr_grpo")
    with pytest.raises(ValueError, match="to aggregate tokens; got 'reg_grpo'"):
        aggregate(per_token, MASK, "reg_grpo")  # a per-sequence loss: no token aggregation


@pytest.mark.parametrize("loss_type", ["grpo", "dapo", "dr_grpo"])
def test_micro_batches_sum_to_the_full_batch_loss(loss_type):
    torch.manual_seed(0)
    logp, old = torch.randn(6, 5) * 0.1 - 1, torch.randn(6, 5) * 0.1 - 1
    adv = torch.randn(6)
    mask = (torch.rand(6, 5) > 0.3).float()
    mask[:, 0] = 1
    kw = {"loss_type": loss_type, "max_completion_length": 5, "num_sequences": 6, "num_tokens": int(mask.sum())}
    full = policy_loss(logp, old, adv, mask, **kw).loss
    parts = sum(policy_loss(logp[s], old[s], adv[s], mask[s], **kw).loss for s in (slice(0, 2), slice(2, 6)))
    assert parts.item() == pytest.approx(full.item(), rel=1e-6)


def test_k3_kl_is_zero_at_the_reference_and_matches_hand_value():
    logp = torch.tensor([-0.5, -2.0])
    assert k3_kl(logp, logp).tolist() == [0.0, 0.0]
    # ref - logp = 1: e - 1 - 1
    assert k3_kl(torch.tensor([-2.0]), torch.tensor([-1.0])).item() == pytest.approx(math.e - 2)
    assert (k3_kl(torch.randn(100), torch.randn(100)) >= 0).all()


def test_beta_adds_the_kl_and_requires_a_reference():
    logp = torch.full((2, 4), -1.0)
    ref = torch.full((2, 4), -2.0)  # ref - logp = -1: KL = e^-1 + 1 - 1 = e^-1 per token
    base = policy_loss(logp, logp, ADV, MASK, loss_type="dapo").loss.item()
    out = policy_loss(logp, logp, ADV, MASK, loss_type="dapo", beta=0.1, ref_logp=ref)
    assert out.kl == pytest.approx(math.exp(-1))
    assert out.loss.item() == pytest.approx(base + 0.1 * math.exp(-1))
    with pytest.raises(ValueError, match="ref_logp"):
        policy_loss(logp, logp, ADV, MASK, beta=0.1)


def test_bias_corrected_kl_is_k3_times_the_token_ratio_with_its_gradient():
    """TRL's use_bias_correction_kl by hand: with advantage 0 the loss is beta x the token mean of k3 x exp(logp - old), and
    the ratio is not detached, so d/dlogp = beta / n x exp(logp - old) x (1 - exp(ref - logp) + k3)."""
    lp, old, ref, beta = [-1.0, -2.0], [-1.2, -1.5], [-0.5, -2.5], 0.1
    logp = torch.tensor([lp], requires_grad=True)
    out = policy_loss(logp, torch.tensor([old]), torch.zeros(1), torch.ones(1, 2), loss_type="dapo", beta=beta,
                      ref_logp=torch.tensor([ref]), bias_correction_kl=True)
    k3 = [math.exp(r - lo) - (r - lo) - 1 for lo, r in zip(lp, ref)]
    ratio = [math.exp(lo - o) for lo, o in zip(lp, old)]
    assert out.loss.item() == pytest.approx(beta * (k3[0] * ratio[0] + k3[1] * ratio[1]) / 2, rel=1e-6)
    assert out.kl == pytest.approx((k3[0] * ratio[0] + k3[1] * ratio[1]) / 2, rel=1e-6)  # logged as TRL logs it
    out.loss.backward()
    expected = [beta / 2 * q * (1 - math.exp(r - lo) + k) for lo, r, q, k in zip(lp, ref, ratio, k3)]
    assert logp.grad[0].tolist() == pytest.approx(expected, rel=1e-5)


def test_bias_corrected_kl_on_policy_keeps_the_value_and_changes_the_gradient():
    """On-policy (old = logp.detached) the ratio is 1, so the loss is the plain k3's, but its gradient gains k3 x grad logp."""
    ref = torch.tensor([[-0.5, -2.5, 0.0]])
    grads, losses = [], []
    for corrected in (False, True):
        logp = torch.tensor([[-1.0, -2.0, -3.0]], requires_grad=True)
        out = policy_loss(logp, logp.detach(), torch.zeros(1), torch.tensor([[1.0, 1.0, 0.0]]), loss_type="grpo", beta=0.5,
                          ref_logp=ref, bias_correction_kl=corrected)
        out.loss.backward()
        losses.append(out.loss.item())
        grads.append(logp.grad[0])
    assert losses[0] == pytest.approx(losses[1])
    k3 = k3_kl(torch.tensor([-1.0, -2.0]), ref[0, :2])
    assert torch.allclose(grads[1][:2] - grads[0][:2], 0.5 / 2 * k3) and grads[1][2] == grads[0][2] == 0
