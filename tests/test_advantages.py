"""Hand-derived values of the shared advantage core."""

import pytest
import torch

from grpo_lm.advantages import group_advantages, group_stats

EPS = 1e-4


def test_two_right_two_wrong_group():
    # mean 0.5, population std 0.5 -> (1 - 0.5) / (0.5 + eps) = +-0.5 / 0.5001
    adv = group_advantages(torch.tensor([1.0, 0.0, 0.0, 1.0]), 4)
    expected = 0.5 / (0.5 + EPS)
    assert adv.tolist() == pytest.approx([expected, -expected, -expected, expected], abs=1e-7)


def test_all_equal_group_is_exactly_zero():
    for value in (0.0, 1.0, 0.1, -3.7):
        adv = group_advantages(torch.full((5,), value), 5)
        assert torch.equal(adv, torch.zeros(5)), value
    # also under batch scaling, where the batch std is not zero
    adv = group_advantages(torch.tensor([0.1, 0.1, 0.1, 0.0, 1.0, 2.0]), 3, scale="batch")
    assert torch.equal(adv[:3], torch.zeros(3))


def test_groups_are_independent_and_contiguous():
    adv = group_advantages(torch.tensor([1.0, 0.0, 10.0, 30.0]), 2)
    # each group of two is +-1 of its own std, whatever the other group's scale
    assert adv.tolist() == pytest.approx([0.5 / (0.5 + EPS), -0.5 / (0.5 + EPS), -10 / (10 + EPS), 10 / (10 + EPS)], rel=1e-6)


def test_batch_scale_divides_by_std_of_all_rewards():
    r = torch.tensor([0.0, 1.0, 0.0, 0.0])
    # group means 0.5 and 0; batch population std: mean 0.25, var = (0.0625*3 + 0.5625)/4 = 0.1875
    batch_std = 0.1875 ** 0.5
    adv = group_advantages(r, 2, scale="batch")
    assert adv.tolist() == pytest.approx([-0.5 / (batch_std + EPS), 0.5 / (batch_std + EPS), 0.0, 0.0], rel=1e-6)


def test_none_scale_only_centres():
    adv = group_advantages(torch.tensor([3.0, 1.0, 2.0, 2.0, 5.0, -1.0]), 3, scale="none")
    assert adv.tolist() == pytest.approx([1.0, -1.0, 0.0, 0.0, 3.0, -3.0])


def test_unbiased_std_option():
    r = torch.tensor([0.0, 1.0])
    pop = group_advantages(r, 2)
    sample = group_advantages(r, 2, unbiased_std=True)
    assert pop[1].item() == pytest.approx(0.5 / (0.5 + EPS))
    assert sample[1].item() == pytest.approx(0.5 / (2 ** -0.5 + EPS))


def test_group_stats_shapes():
    mean, std = group_stats(torch.arange(6.0), 3)
    assert mean.tolist() == [1.0, 1.0, 1.0, 4.0, 4.0, 4.0]
    assert std.tolist() == pytest.approx([(2 / 3) ** 0.5] * 6)


@pytest.mark.parametrize(
    "rewards, g, match",
    [
        (torch.zeros(5), 2, "not a multiple of group_size=2"),
        (torch.zeros(4), 1, "group_size must be >= 2"),
        (torch.zeros(2, 2), 2, "1-D"),
    ],
)
def test_bad_layout_raises(rewards, g, match):
    with pytest.raises(ValueError, match=match):
        group_advantages(rewards, g)


def test_unknown_scale_lists_valid_ones():
    with pytest.raises(ValueError, match="group, batch, none"):
        group_advantages(torch.zeros(4), 2, scale="std")  # type: ignore[arg-type]


# ---------------------------------------------------------------- masked groups (classic mode's per-step returns)


def test_a_mask_leaves_non_members_out_of_the_statistics_and_gives_them_zero():
    # group 1: members 1 and 3 (mean 2, population std 1); 9 and 0 are not members.
    # group 2: members 4, 4, 7 (mean 5, std sqrt(2)); the -50 is not one.
    r = torch.tensor([1.0, 3.0, 9.0, 0.0, 4.0, 4.0, -50.0, 7.0])
    mask = torch.tensor([True, True, False, False, True, True, False, True])
    adv = group_advantages(r, 4, mask=mask)
    s2 = 2 ** 0.5
    assert adv.tolist() == pytest.approx([-1 / (1 + EPS), 1 / (1 + EPS), 0.0, 0.0, -1 / (s2 + EPS), -1 / (s2 + EPS), 0.0, 2 / (s2 + EPS)], rel=1e-6)
    # the sample std divides by (members - 1): group 1 has std sqrt(2), group 2 sqrt(3)
    adv = group_advantages(r, 4, mask=mask, unbiased_std=True)
    assert adv[[0, 7]].tolist() == pytest.approx([-1 / (s2 + EPS), 2 / (3 ** 0.5 + EPS)], rel=1e-6)


def test_a_group_with_one_member_or_equal_members_gets_exactly_zero():
    r = torch.tensor([5.0, 2.0, 0.1, 0.1, 0.1, 8.0])
    mask = torch.tensor([True, False, True, True, True, False])
    assert torch.equal(group_advantages(r, 2, mask=mask), torch.zeros(6))
    # no members at all: still 0, not NaN
    assert torch.equal(group_advantages(r, 2, mask=torch.zeros(6, dtype=torch.bool)), torch.zeros(6))


def test_a_full_mask_changes_nothing():
    r = torch.tensor([3.0, 1.0, 2.0, 2.0, 5.0, -1.0])
    for scale in ("group", "batch", "none"):
        expected = group_advantages(r, 3, scale=scale)
        assert group_advantages(r, 3, scale=scale, mask=torch.ones(6, dtype=torch.bool)).tolist() == pytest.approx(expected.tolist(), rel=1e-6)


def test_a_masked_batch_scale_takes_the_std_of_the_members_only():
    r = torch.tensor([0.0, 2.0, 100.0, 1.0, 3.0, -100.0])
    mask = torch.tensor([True, True, False, True, True, False])
    std = torch.tensor([0.0, 2.0, 1.0, 3.0]).std(unbiased=False).item()
    assert group_advantages(r, 3, scale="batch", mask=mask).tolist() == pytest.approx(
        [-1 / (std + EPS), 1 / (std + EPS), 0.0, -1 / (std + EPS), 1 / (std + EPS), 0.0], rel=1e-6)


def test_a_mask_of_the_wrong_shape_is_refused():
    with pytest.raises(ValueError, match="mask must have the shape"):
        group_advantages(torch.zeros(4), 2, mask=torch.ones(3, dtype=torch.bool))


NAN = float("nan")


def test_an_abstention_is_left_out_of_its_groups_statistics_and_gets_zero():
    # Group [1, 0, NaN, 1]: the members 1, 0, 1 have mean 2/3 and sample std sqrt(1/3); the abstention gets 0.
    adv = group_advantages(torch.tensor([1.0, 0.0, NAN, 1.0]), 4, unbiased_std=True)
    std = (1 / 3) ** 0.5
    assert torch.allclose(adv, torch.tensor([(1 / 3) / (std + 1e-4), -(2 / 3) / (std + 1e-4), 0.0, (1 / 3) / (std + 1e-4)]))
    # A group with one scored member, or none, carries no signal; the batch std is the members' too.
    assert group_advantages(torch.tensor([NAN, 1.0, NAN, NAN]), 2).tolist() == [0.0, 0.0, 0.0, 0.0]
    adv = group_advantages(torch.tensor([1.0, 0.0, NAN, 5.0]), 2, scale="batch")
    members = torch.tensor([1.0, 0.0, 5.0])
    assert torch.allclose(adv, torch.tensor([0.5, -0.5, 0.0, 0.0]) / (members.std(unbiased=False) + 1e-4))


def test_abstentions_with_corpo_and_the_study_baselines():
    assert group_advantages(torch.tensor([1.0, 0.0, NAN, 1.0]), 2, scale="none", corpo_threshold=0.5).tolist() == [0.5, -0.5, 0.0, 0.0]
    adv = group_advantages(torch.tensor([1.0, 0.0, NAN, 1.0]), 2, scale="none", baseline="ema", ema_value=0.25)
    assert adv.tolist() == [0.75, -0.25, 0.0, 0.75]


def test_informative_groups_need_two_different_scored_rewards():
    from grpo_lm.advantages import informative_groups

    assert informative_groups(torch.tensor([NAN, 1.0, NAN, NAN, 0.0, 1.0, NAN, 0.0]), 2).tolist() == [False, False, True, False]


def test_normalize_then_sum_standardises_each_function_before_the_sum():
    from grpo_lm.advantages import normalize_then_sum_advantages

    # One group of 4; function 0 on a scale of 1, function 1 on a scale of 100. Summed first, the second drowns the first:
    per_func = torch.tensor([[1.0, 0.0], [0.0, 100.0], [1.0, 100.0], [0.0, 0.0]])
    summed = group_advantages(per_func.sum(dim=1), 4)
    assert summed[0] < 0  # 1 + 0 is below the mean of [1, 100, 101, 0]
    adv = normalize_then_sum_advantages(per_func, torch.ones(2), 4)
    # Standardised, each function gives +-1 (up to eps): sums [0, 0, 2, -2], then over the batch, whose population std is sqrt(2).
    z0, z1 = 0.5 / (0.5 + 1e-4), 50 / (50 + 1e-4)
    sums = torch.tensor([z0 - z1, z1 - z0, z0 + z1, -z0 - z1])
    assert torch.allclose(adv, (sums - sums.mean()) / (sums.std(unbiased=False) + 1e-4), atol=1e-6)
    # Weights scale each standardised function; a zero weight removes it.
    assert torch.allclose(normalize_then_sum_advantages(per_func, torch.tensor([1.0, 0.0]), 4), group_advantages(per_func[:, 0], 4), atol=1e-3)
