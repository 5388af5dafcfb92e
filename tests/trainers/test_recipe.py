"""Unit tests pinning the RL recipe on hand-made numbers (trainers.recipe)."""

import math

import pytest
import torch

from trainers.recipe import (
    RecipeError,
    clipped_token_objective,
    dapo_loss,
    filter_groups,
    group_advantages,
    reject_group,
    tis_weights,
)


def test_reject_group_same_level_and_incomplete():
    assert reject_group([0.0] * 8, [True] * 8) == "same_level"  # uniformly failed
    assert reject_group([1.125] * 8, [True] * 8) == "same_level"  # uniformly solved
    assert reject_group([0.5] * 8, [True] * 8) == "same_level"  # tied on a middle level
    assert reject_group([0.0] * 7 + [0.5], [True] * 8) is None
    # one rollout cut by the token budget rejects the group even when rewards differ
    assert reject_group([0.0] * 7 + [0.5], [True] * 7 + [False]) == "incomplete"
    # levels are 1/8 apart: a tiny float difference is the same level, one level apart is not
    assert reject_group([0.625, 0.625 + 1e-9], [True, True]) == "same_level"
    assert reject_group([0.625, 0.75], [True, True]) is None


def test_filter_groups_counts():
    rewards = [0, 0, 0, 0] + [0, 0.5, 0, 0] + [1, 1, 1, 1] + [0, 1, 0, 1]
    completed = [True] * 12 + [True, True, False, True]
    kept, counts = filter_groups(rewards, completed, group_size=4)
    assert kept == [1]
    assert counts == {"incomplete": 1, "same_level": 2}
    with pytest.raises(RecipeError):
        filter_groups([0.0] * 5, [True] * 5, group_size=4)
    with pytest.raises(RecipeError):
        reject_group([0.0], [True, True])


def test_group_advantages_have_no_std_normalisation():
    r = torch.tensor([0.0, 0.0, 0.0, 1.0, 0.5, 0.5, 0.5, 1.0])
    adv = group_advantages(r, 4)
    expected = torch.tensor([-0.25, -0.25, -0.25, 0.75, -0.125, -0.125, -0.125, 0.375])
    assert torch.allclose(adv, expected)
    # with std normalisation the two groups would get identical advantages; here the scale is kept
    assert not torch.allclose(adv[:4], adv[4:])
    assert torch.allclose(adv.view(2, 4).sum(1), torch.zeros(2), atol=1e-7)
    with pytest.raises(RecipeError):
        group_advantages(torch.zeros(6), 4)


def test_clip_higher_and_dual_clip_on_hand_made_ratios():
    ratio = torch.tensor([0.5, 0.9, 1.0, 1.25, 1.5, 5.0])
    eps_lo, eps_hi, delta = 0.2, 0.28, 3.0
    pos = clipped_token_objective(ratio, torch.tensor(1.0), eps_lo, eps_hi, delta)
    # A > 0: min(ρ, clip(ρ)) -> ρ below 1 - ε_low kept (pessimistic), capped at 1 + ε_high above
    assert torch.allclose(pos, torch.tensor([0.5, 0.9, 1.0, 1.25, 1.28, 1.28]))
    neg = clipped_token_objective(ratio, torch.tensor(-1.0), eps_lo, eps_hi, delta)
    # A < 0: -max(min(ρ, δ), clip(ρ)) -> floor at 1 - ε_low, ρ kept above 1 + ε_high, capped at δ (dual clip)
    assert torch.allclose(neg, torch.tensor([-0.8, -0.9, -1.0, -1.25, -1.5, -3.0]))
    no_dual = clipped_token_objective(ratio, torch.tensor(-1.0), eps_lo, eps_hi, None)
    assert no_dual[-1].item() == pytest.approx(-5.0)
    # clip-higher: the upper bound is wider than the lower one
    sym = clipped_token_objective(ratio, torch.tensor(1.0), eps_lo, eps_lo, delta)
    assert sym[4].item() == pytest.approx(1.2) and pos[4].item() == pytest.approx(1.28)
    with pytest.raises(RecipeError):
        clipped_token_objective(ratio, torch.tensor(1.0), 0.2, 0.28, 1.1)


def test_dapo_loss_is_a_token_mean_over_the_batch():
    # two sequences with 1 and 3 action tokens, ratio 1 everywhere: loss = -(sum of A over tokens) / 4
    logps = torch.zeros(2, 3)
    mask = torch.tensor([[1, 0, 0], [1, 1, 1]])
    adv = torch.tensor([1.0, -1.0])
    loss = dapo_loss(logps, logps, adv, mask)
    assert loss.item() == pytest.approx(-(1 - 3) / 4)  # token-level, not (1 + (-1)) / 2 per sequence
    # gradient reaches only masked-in tokens
    lp = torch.zeros(2, 3, requires_grad=True)
    dapo_loss(lp, torch.zeros(2, 3), adv, mask).backward()
    assert torch.all(lp.grad[mask == 0] == 0) and torch.all(lp.grad[mask == 1] != 0)
    # TIS weights multiply each token's term
    w = torch.tensor([[2.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
    assert dapo_loss(logps, logps, adv, mask, token_weights=w).item() == pytest.approx(-(2 - 2) / 4)
    with pytest.raises(RecipeError):
        dapo_loss(logps, logps, torch.zeros(3), mask)


def test_tis_weights_truncate_and_ignore_masked_positions():
    trainer = torch.tensor([[math.log(0.5), math.log(0.9), math.log(0.2), 0.0]])
    sampler = torch.tensor([[math.log(0.5), math.log(0.3), math.log(0.4), float("nan")]])
    mask = torch.tensor([[1, 1, 1, 1]])
    w = tis_weights(trainer, sampler, mask, clip_max=2.0)
    assert torch.allclose(w, torch.tensor([[1.0, 2.0, 0.5, 1.0]]))  # 0.9/0.3 = 3 -> truncated at 2
    w_masked = tis_weights(trainer, sampler, torch.tensor([[1, 0, 1, 1]]), clip_max=2.0)
    assert w_masked[0, 1].item() == 1.0
    w_big = tis_weights(trainer, sampler, mask, clip_max=10.0)
    assert w_big[0, 1].item() == pytest.approx(3.0)
    with pytest.raises(RecipeError):
        tis_weights(trainer, sampler, mask, clip_max=0.0)
