"""Asset mismatch: every kind is canonical, deterministic, and grows with its level."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gizmo_gym.errors import TaskError
from gizmo_gym.tasks.meshes import MeshData, canonicalize, load_ycb, sample_surface
from gizmo_gym.tasks.mismatch import MISMATCHES, cluster_decimate, make_asset


def _true(name="006_mustard_bottle"):
    m = load_ycb(name)
    return MeshData(canonicalize(m.vertices)[0], m.faces)


def _dist(a_v, a_f, b_v, b_f):
    rng = np.random.default_rng(0)
    pa, pb = sample_surface(a_v, a_f, 3000, rng), sample_surface(b_v, b_f, 3000, rng)
    return 0.5 * (cKDTree(pb).query(pa)[0].mean() + cKDTree(pa).query(pb)[0].mean())


def _observed_local(true):
    pts = sample_surface(true.vertices, true.faces, 2000, np.random.default_rng(1))
    return pts[pts[:, 1] < 0]  # the half facing a camera on -y


@pytest.mark.parametrize("kind", MISMATCHES)
def test_canonical_and_deterministic(kind):
    true = _true()
    kw = dict(observed_local=_observed_local(true), view_dir_local=np.array([0.0, 1.0, 0.0]))
    v1, f1, info = make_asset(kind, "006_mustard_bottle", true, 0.6, np.random.default_rng(3), **kw)
    v2, f2, _ = make_asset(kind, "006_mustard_bottle", true, 0.6, np.random.default_rng(3), **kw)
    assert v1.dtype == np.float32 and f1.dtype == np.int32
    assert np.allclose(v1.max(0) - v1.min(0), 1, atol=1e-5) and np.allclose(v1.max(0) + v1.min(0), 0, atol=1e-5)
    assert v1.tobytes() == v2.tobytes() and f1.tobytes() == f2.tobytes()
    assert info["kind"] == kind


def test_exact_is_exact_and_levels_order_the_distance():
    true = _true()
    v, f, _ = make_asset("exact", "006_mustard_bottle", true, 0.5, np.random.default_rng(0))
    assert np.allclose(v, true.vertices, atol=1e-6)
    for kind in ("deform", "decimate"):
        d = [_dist(*make_asset(kind, "006_mustard_bottle", true, lvl, np.random.default_rng(0))[:2], true.vertices, true.faces)
             for lvl in (0.1, 0.9)]
        assert d[0] < d[1], (kind, d)
    base = _dist(true.vertices, true.faces, true.vertices, true.faces)
    d_inst = _dist(*make_asset("instance", "006_mustard_bottle", true, 0.5, np.random.default_rng(0))[:2], true.vertices, true.faces)
    assert d_inst > 2 * base


def test_instance_swaps_within_category():
    true = _true("065-a_cups")
    _, _, info = make_asset("instance", "065-a_cups", true, 0.5, np.random.default_rng(0))
    assert info["instance"].startswith("065-") and info["instance"] != "065-a_cups"


def test_decimation_reduces_faces():
    true = _true()
    v, f = cluster_decimate(true.vertices, true.faces, 8)
    assert len(f) < len(true.faces) / 5 and f.max() < len(v)
    # vertex clustering, recomputed with a dict: each output vertex is the mean of the input vertices of
    # one cell of the 8-per-unit grid, each used cell gives one vertex, and every output triangle is an
    # input triangle whose corners fell into three different cells
    tv = np.asarray(true.vertices, dtype=np.float64)
    cell = np.floor((tv - tv.min(0)) / (tv.max(0) - tv.min(0)).max() * 8).astype(int)
    members = {}
    for i, c in enumerate(map(tuple, cell)):
        members.setdefault(c, []).append(i)
    means = {c: tv[m].mean(0) for c, m in members.items()}
    keys = list(means)
    d, j = cKDTree(np.array([means[c] for c in keys])).query(v)
    assert d.max() < 1e-12 and len(set(j)) == len(v)
    out_cells = [keys[k] for k in j]
    expected = {tuple(sorted(tri)) for tri in (tuple(map(tuple, cell[face])) for face in true.faces) if len(set(tri)) == 3}
    assert {tuple(sorted(out_cells[k] for k in tri)) for tri in f} == expected and len(f) == len(expected)


def test_errors():
    true = _true()
    with pytest.raises(TaskError, match="mismatch"):
        make_asset("blobby", "006_mustard_bottle", true, 0.5, np.random.default_rng(0))
    with pytest.raises(TaskError, match="mismatch_level"):
        make_asset("deform", "006_mustard_bottle", true, 1.5, np.random.default_rng(0))
    with pytest.raises(TaskError, match="observed_points"):
        make_asset("completion", "006_mustard_bottle", true, 0.5, np.random.default_rng(0))
