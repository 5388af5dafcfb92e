"""Eq. 7 and its level boundaries."""

import math

import pytest

from gizmo_gym.rewards import MAX_REWARD, giou_level, quantized_reward, rotation_level


@pytest.mark.parametrize("g,level", [(-0.5, 0), (0.7499999, 0), (0.75, 1), (0.8499999, 1), (0.85, 2), (0.9249999, 2), (0.925, 3), (1.0, 3), (math.nan, 0)])
def test_giou_levels(g, level):
    assert giou_level(g) == level


@pytest.mark.parametrize("e,level", [(180, 0), (30.0001, 0), (30.0, 1), (10.0001, 1), (10.0, 2), (5.0001, 2), (5.0, 3), (0.0, 3), (math.nan, 0)])
def test_rotation_levels(e, level):
    assert rotation_level(e) == level


def test_reward_table():
    # (giou, rot, stopped) -> r, enumerating Eq. 7
    assert quantized_reward(0.80, 1.0, True) == 0.0  # giou only coarse: S = 0
    assert quantized_reward(0.95, 20.0, True) == 0.0  # rotation only coarse
    assert quantized_reward(0.90, 8.0, False) == 4 / 8
    assert quantized_reward(0.90, 8.0, True) == 5 / 8
    assert quantized_reward(0.95, 8.0, False) == 6 / 8
    assert quantized_reward(0.90, 4.0, True) == 7 / 8
    assert quantized_reward(0.95, 4.0, False) == 1.0
    assert quantized_reward(0.95, 4.0, True) == MAX_REWARD == 9 / 8
    assert quantized_reward(0.95, 4.0, True, valid=False) == 0.0
    assert quantized_reward(0.85, 10.0, False) == 0.5  # both exactly on the success boundary
