"""The canonical frame is the object's tight box, so the yellow box and GIoU describe the object."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from gizmo_gym.tasks.meshes import aligned_frame, canonicalize, load_ycb, ycb_frame


def test_canonicalize_round_trip_with_a_frame():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(500, 3)) * [0.3, 0.1, 0.05]
    r = Rotation.random(random_state=1).as_matrix()
    canon, c, ext = canonicalize(v, r)
    assert np.allclose(canon.min(0), -0.5) and np.allclose(canon.max(0), 0.5)
    assert np.allclose(c + (canon * ext) @ r.T, v)


def test_a_box_scanned_at_a_yaw_gets_its_own_faces_as_axes():
    box = trimesh.creation.box(extents=(0.2, 0.1, 0.05))
    yaw = Rotation.from_euler("z", 25, degrees=True).as_matrix()
    v = np.asarray(box.vertices) @ yaw.T + [0.3, -0.1, 0.02]
    r = aligned_frame(v)
    _, _, ext = canonicalize(v, r)
    assert np.allclose(sorted(ext), [0.05, 0.1, 0.2], atol=1e-6)
    assert np.allclose(r[:, 2], [0, 0, 1], atol=1e-6)  # up stays up (nearest relabelling)


def test_a_round_object_keeps_its_model_axes():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    assert np.allclose(aligned_frame(np.asarray(sphere.vertices)), np.eye(3))


@pytest.mark.parametrize("name", ["009_gelatin_box", "008_pudding_box", "004_sugar_box", "003_cracker_box"])
def test_ycb_boxes_are_tight(name):
    v = np.asarray(load_ycb(name).vertices)
    _, obb_ext = trimesh.bounds.oriented_bounds(v)
    _, _, ext = canonicalize(v, ycb_frame(name))
    assert np.prod(ext) <= 1.03 * np.prod(obb_ext)
    model_axes = v.max(0) - v.min(0)
    if name in ("009_gelatin_box", "008_pudding_box"):  # scanned at a yaw: the model-axis box is ~30-45% larger
        assert np.prod(model_axes) > 1.3 * np.prod(ext)
