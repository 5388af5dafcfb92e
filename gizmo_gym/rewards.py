"""The quantized final-state reward of the paper (Eq. 7).

Two axes are scored, each on four levels (0 bad, 1 coarse, 2 success, 3 excellent):

==========  ==================  ====================  ======================  ==============
level       0 bad               1 coarse              2 success               3 excellent
==========  ==================  ====================  ======================  ==============
GIoU ``g``  g < 0.75            0.75 <= g < 0.85      0.85 <= g < 0.925       g >= 0.925
rot. ``e``  e > 30°             10° < e <= 30°        5° < e <= 10°           e <= 5°
==========  ==================  ====================  ======================  ==============

A boundary value belongs to the better level (g = 0.85 is success; e = 10° is success). NaN inputs are
level 0. ``S = [l_g >= 2][l_R >= 2]`` and ``r = S/8 (4 + 2[l_g = 3] + 2[l_R = 3] + [stopped])``, so
``r ∈ {0, 4/8, 5/8, 6/8, 7/8, 1, 9/8}``; an episode that emitted an invalid action scores 0, whether the
env ended it there (``invalid_action="terminate"``) or let it go on (``"reject"``).
"""

from __future__ import annotations

import math

__all__ = ["GIOU_LEVELS", "ROTATION_LEVELS_DEG", "MAX_REWARD", "giou_level", "rotation_level", "quantized_reward"]

GIOU_LEVELS = (0.75, 0.85, 0.925)  #: lower bounds of coarse, success, excellent (inclusive)
ROTATION_LEVELS_DEG = (30.0, 10.0, 5.0)  #: upper bounds of coarse, success, excellent (inclusive)
MAX_REWARD = 9.0 / 8.0


def giou_level(giou: float) -> int:
    """0..3 from generalised 3D IoU; a value on a boundary gets the higher level."""
    g = float(giou)
    if math.isnan(g):
        return 0
    return sum(g >= t for t in GIOU_LEVELS)


def rotation_level(rotation_error_deg: float) -> int:
    """0..3 from the geodesic rotation error in degrees; a value on a boundary gets the higher level."""
    e = float(rotation_error_deg)
    if math.isnan(e):
        return 0
    return sum(e <= t for t in ROTATION_LEVELS_DEG)


def quantized_reward(giou: float, rotation_error_deg: float, stopped: bool, valid: bool = True) -> float:
    """Eq. 7 of the paper. ``valid=False`` (the episode emitted an invalid action on any turn) gives 0.

    Example:
        >>> quantized_reward(0.95, 3.0, stopped=True)
        1.125
        >>> quantized_reward(0.90, 3.0, stopped=False)  # GIoU success, rotation excellent
        0.75
        >>> quantized_reward(0.95, 3.0, stopped=True, valid=False)
        0.0
    """
    if not valid:
        return 0.0
    lg, lr = giou_level(giou), rotation_level(rotation_error_deg)
    if lg < 2 or lr < 2:
        return 0.0
    return (4 + 2 * (lg == 3) + 2 * (lr == 3) + (1 if stopped else 0)) / 8.0
