"""The four initializers: seeded, in their documented error regimes, any6d from observed points only."""

import numpy as np
import pytest

from gizmo_gym.errors import TaskError
from gizmo_gym.metrics import log_scale_error, rotation_error_deg, translation_error_rel
from gizmo_gym.pose import AXIS_PERMUTATIONS, PoseState, apply_permute_axis
from gizmo_gym.tasks.initializers import INITIALIZERS, InitializerConfig, make_initial_pose, random_rotation
from gizmo_gym.tasks.meshes import box_mesh, sample_surface

TARGET = PoseState(center=[0.3, -0.2, 0.8], rotation=random_rotation(np.random.default_rng(4)), size=[0.08, 0.15, 0.25])


def _observed(n=800):
    # visible half of the target box surface (points with local z > 0 face side), as a depth sensor sees it
    m = box_mesh([0, 0, 0], [1, 1, 1])
    v = sample_surface(m.vertices, m.faces, n, np.random.default_rng(0))
    v = v[v[:, 0] > -0.2]
    return TARGET.center + (v * TARGET.size) @ TARGET.rotation.T


def _errors(name, n=200, **kw):
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        x0 = make_initial_pose(name, TARGET, rng, observed_points=_observed(), **kw)
        out.append((rotation_error_deg(x0.rotation, TARGET.rotation), translation_error_rel(x0.center, TARGET.center, TARGET.size),
                    log_scale_error(x0.size, TARGET.size)))
    return np.array(out)


def test_names():
    assert INITIALIZERS == ("random", "boxer", "any6d", "sam3d")
    with pytest.raises(TaskError, match="initializer"):
        make_initial_pose("icp", TARGET, np.random.default_rng(0))


@pytest.mark.parametrize("name", INITIALIZERS)
def test_seeded(name):
    a = make_initial_pose(name, TARGET, np.random.default_rng(7), observed_points=_observed())
    b = make_initial_pose(name, TARGET, np.random.default_rng(7), observed_points=_observed())
    assert a.allclose(b, atol=0)
    c = make_initial_pose(name, TARGET, np.random.default_rng(8), observed_points=_observed())
    if name == "any6d":  # a function of the observed points only
        assert c.allclose(a, atol=0)
    else:
        assert not c.allclose(a, atol=1e-6)


def test_error_regimes():
    rnd, box, sam = _errors("random"), _errors("boxer"), _errors("sam3d")
    assert np.median(rnd[:, 0]) > 60 and np.median(sam[:, 0]) < 10
    assert np.median(box[:, 0]) > 45  # mostly a wrong axis labelling
    assert np.median(box[:, 1]) < 0.1 and np.median(box[:, 2]) < 0.15
    assert np.median(sam[:, 1]) < 0.1 and np.median(sam[:, 2]) < 0.1
    assert np.median(rnd[:, 1]) > np.median(sam[:, 1])


def test_boxer_is_one_permutation_from_the_target_without_noise():
    cfg = InitializerConfig(boxer_rot_deg=0.0, boxer_trans_rel=0.0, boxer_log_scale=0.0)
    rng = np.random.default_rng(1)
    for _ in range(20):
        x0 = make_initial_pose("boxer", TARGET, rng, config=cfg)
        fixed = [apply_permute_axis(x0, ex, ez) for ex, ez in AXIS_PERMUTATIONS]
        assert min(rotation_error_deg(f.rotation, TARGET.rotation) for f in fixed) < 1e-5
        assert np.allclose(x0.size, TARGET.size) and np.allclose(x0.center, TARGET.center)


def test_any6d_uses_only_the_points():
    pts = _observed()
    a = make_initial_pose("any6d", TARGET, np.random.default_rng(0), observed_points=pts)
    other = PoseState(center=[5, 5, 5], rotation=np.eye(3), size=[1, 1, 1])
    b = make_initial_pose("any6d", other, np.random.default_rng(0), observed_points=pts)
    assert a.allclose(b, atol=0)
    assert np.allclose(a.center, pts.mean(0))
    # sizes come from the PCA extents: in decreasing order
    assert a.size[0] >= a.size[1] >= a.size[2] * 0.999
    # independently: principal axes from the SVD of the centred points (signs free), the size the
    # 2nd-to-98th percentile range along each
    centred = pts - pts.mean(0)
    axes = np.linalg.svd(centred, full_matrices=False)[2].T
    np.testing.assert_allclose(np.abs(a.rotation.T @ axes), np.eye(3), atol=1e-6)
    assert np.linalg.det(a.rotation) == pytest.approx(1.0)
    proj = centred @ axes
    np.testing.assert_allclose(a.size, np.percentile(proj, 98, axis=0) - np.percentile(proj, 2, axis=0), rtol=1e-9)
    with pytest.raises(TaskError, match="observed_points"):
        make_initial_pose("any6d", TARGET, np.random.default_rng(0), observed_points=pts[:3])
