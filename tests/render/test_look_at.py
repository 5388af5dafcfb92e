"""The one look-at: ``gizmo_gym.render.look_at_pose`` and the capture trajectories' ``look_at`` built on it."""

import numpy as np
import pytest

from gizmo_gym.errors import RenderError
from gizmo_gym.render import look_at_pose
from gizmo_gym.tasks.capture import look_at


def test_axes_are_opencv_right_down_forward():
    m = look_at_pose([0.0, -2.0, 0.5], [0.0, 0.0, 0.5])  # looking along world +y, world z up
    np.testing.assert_allclose(m[:3, :3], [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)
    np.testing.assert_array_equal(m[:3, 3], [0.0, -2.0, 0.5])
    np.testing.assert_array_equal(m[3], [0, 0, 0, 1])


def test_capture_look_at_is_the_render_one_away_from_the_pole():
    rng = np.random.default_rng(3)
    for _ in range(200):
        eye, target, up = rng.normal(size=3) * 2.0, rng.normal(size=3) * 0.3, rng.normal(size=3)
        np.testing.assert_array_equal(look_at(eye, target), look_at_pose(eye, target))
        np.testing.assert_array_equal(look_at(eye, target, up), look_at_pose(eye, target, up))


def test_straight_down_uses_world_x_as_up_in_capture_and_raises_in_render():
    eye, target = [0.1, 0.2, 2.0], [0.1, 0.2, 0.0]
    with pytest.raises(RenderError, match="parallel"):
        look_at_pose(eye, target)
    m = look_at(eye, target)
    # forward -z; right = forward x (+x) = -y; down = forward x right = -x
    np.testing.assert_allclose(m[:3, :3], [[0, -1, 0], [-1, 0, 0], [0, 0, -1]], atol=1e-12)
    # nearly straight down (|z x up| ~ 5e-8 < 1e-6): still the fallback, not the up vector's last digits
    np.testing.assert_allclose(look_at(eye, [0.1, 0.2 + 1e-7, 0.0])[:3, :3], m[:3, :3], atol=1e-6)


def test_eye_on_target_raises():
    with pytest.raises(RenderError, match="coincide"):
        look_at([1.0, 1.0, 1.0], [1.0, 1.0, 1.0])
