"""Asset mismatch: the asset the policy manipulates is derived from the true object, never better.

Kinds (``MISMATCHES``), each with a ``level`` in [0, 1] (0 = mildest):

- ``exact``: the true mesh itself.
- ``deform``: a smooth deformation of the true mesh in its canonical frame: per-axis taper, bend and a sum of
  three low-frequency sinusoidal displacement fields, amplitudes ``~ 0.15 * level`` of the unit box.
- ``decimate``: vertex-clustering remesh on a grid of ``round(40 - 34 * level)`` cells per unit edge
  (vertices in one cell merge, degenerate triangles are dropped): coarser, faceted geometry.
- ``completion``: a shape completed from the observed points of the object: the visible points in the
  object's frame, mirrored through the box centre along the local axis closest to the main viewing
  direction (real completion methods assume such a symmetry), and closed by their convex hull. The level
  adds noise to the points before the hull (``0.02 * level`` of the unit box).
- ``instance``: another YCB object of the same coarse category (e.g. another can), or, where the category
  has a single member, ``deform`` at the same level.

The target pose is defined by the true object's box: every asset is re-normalised to the canonical frame
(its own axis-aligned box centred at the origin with unit extents, in the true object's local axes), so the
asset placed at ``x*`` has exactly the true object's box.
"""

from __future__ import annotations

import numpy as np

from gizmo_gym.errors import TaskError
from gizmo_gym.tasks.meshes import MeshData, canonicalize, category_members, load_ycb, ycb_category, ycb_frame

__all__ = ["MISMATCHES", "make_asset", "seen_in_canonical", "deform_mesh", "cluster_decimate", "complete_from_points"]

#: Mismatch kinds accepted by ``make_asset``.
MISMATCHES: tuple[str, ...] = ("exact", "deform", "decimate", "completion", "instance")


def deform_mesh(canonical_vertices: np.ndarray, level: float, rng: np.random.Generator) -> np.ndarray:
    """Smoothly deformed copy of canonical vertices (not re-normalised)."""
    v = np.asarray(canonical_vertices, dtype=np.float64).copy()
    amp = 0.15 * float(level)
    if amp <= 0:
        return v
    ax = rng.integers(3)
    others = [k for k in range(3) if k != ax]
    # taper: the cross-section shrinks or grows along one axis
    taper = 1 + rng.uniform(-1, 1) * amp * 2 * v[:, ax]
    v[:, others[0]] *= taper
    v[:, others[1]] *= taper
    # bend: a parabola along a second axis
    bend_ax = others[rng.integers(2)]
    v[:, bend_ax] += rng.uniform(-1, 1) * amp * (v[:, ax] ** 2 - 0.25) * 2
    # low-frequency bumps
    for _ in range(3):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        disp = rng.normal(size=3)
        disp /= np.linalg.norm(disp)
        v += amp * 0.3 * np.sin(v @ d * rng.uniform(2, 5) * np.pi + rng.uniform(0, 6.3))[:, None] * disp
    return v


def cluster_decimate(vertices: np.ndarray, faces: np.ndarray, cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering on a ``cells``-per-unit grid: one mean vertex per occupied cell."""
    v = np.asarray(vertices, dtype=np.float64)
    key = np.floor((v - v.min(0)) / (v.max(0) - v.min(0)).max() * cells).astype(np.int64)
    flat = (key[:, 0] * (cells + 2) + key[:, 1]) * (cells + 2) + key[:, 2]
    uniq, inv = np.unique(flat, return_inverse=True)
    nv = np.zeros((len(uniq), 3))
    cnt = np.bincount(inv, minlength=len(uniq)).astype(np.float64)
    for k in range(3):
        nv[:, k] = np.bincount(inv, weights=v[:, k], minlength=len(uniq)) / cnt
    f = inv[np.asarray(faces)]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)[1]  # drop duplicate triangles
    f = f[np.sort(first)]
    if len(f) == 0:
        raise TaskError("asset_faces: decimation left no triangles")
    used = np.unique(f)
    remap = -np.ones(len(nv), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return nv[used], remap[f].astype(np.int32)


def complete_from_points(local_points: np.ndarray, view_dir_local: np.ndarray, level: float,
                         rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Convex hull of observed points plus their mirror image through the box centre (see module doc)."""
    from scipy.spatial import ConvexHull, QhullError

    pts = np.asarray(local_points, dtype=np.float64)
    if len(pts) < 8:
        raise TaskError(f"observed_points: completion needs at least 8 observed points, got {len(pts)}")
    ax = int(np.argmax(np.abs(view_dir_local)))
    mirrored = pts.copy()
    mirrored[:, ax] = -mirrored[:, ax]
    allp = np.concatenate([pts, mirrored]) + rng.normal(0, 0.02 * level, (2 * len(pts), 3))
    try:
        hull = ConvexHull(allp)
    except QhullError as e:
        raise TaskError(f"observed_points: degenerate for completion ({e})") from None
    used = np.unique(hull.simplices)
    remap = -np.ones(len(allp), dtype=np.int64)
    remap[used] = np.arange(len(used))
    faces = remap[hull.simplices]
    verts = allp[used]
    # orient outward
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = ((tri.mean(1) - verts.mean(0)) * n).sum(1) < 0
    faces[flip] = faces[flip][:, ::-1]
    return verts, faces.astype(np.int32)


def seen_in_canonical(observed: np.ndarray, target, cam_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What a camera saw of an object, in the object's canonical frame (the inputs of ``completion``).

    Args:
        observed: (N, 3) world points of the object seen by the camera.
        target: the object's pose (a ``PoseState``: world = centre + R (size * local)).
        cam_to_world: (4, 4) pose of the camera.

    Returns:
        ``(observed_local, view_dir_local)``: the points in the unit-box frame, and the direction from the camera
        to the object's centre in that frame (not normalised).
    """
    observed_local = ((observed - target.center) @ target.rotation) / target.size
    view_dir_local = target.rotation.T @ (target.center - cam_to_world[:3, 3])
    return observed_local, view_dir_local


def make_asset(kind: str, object_name: str, true_canonical: MeshData, level: float, rng: np.random.Generator, *,
               observed_local: np.ndarray | None = None, view_dir_local: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Build the mismatched asset of a true object.

    Args:
        kind: one of ``MISMATCHES``.
        object_name: the true object's YCB name (for ``instance``).
        true_canonical: the true mesh in its canonical frame (unit box).
        level: mismatch strength in [0, 1].
        rng: random generator.
        observed_local: (N, 3) observed points of the object in its canonical frame (``completion``).
        view_dir_local: main viewing direction in the canonical frame (``completion``).

    Returns:
        ``(vertices float32 canonical, faces int32, info)``; ``info`` records what was done (e.g. the other
        instance's name).
    """
    if not 0 <= level <= 1:
        raise TaskError(f"mismatch_level: expected a value in [0, 1], got {level}")
    info: dict = {"kind": kind, "level": float(level)}
    v, f = true_canonical.vertices, true_canonical.faces
    if kind == "exact":
        nv, nf = v, f
    elif kind == "deform":
        nv, nf = deform_mesh(v, level, rng), f
    elif kind == "decimate":
        cells = int(round(40 - 34 * level))
        nv, nf = cluster_decimate(v, f, cells)
        info["cells"] = cells
    elif kind == "completion":
        if observed_local is None or view_dir_local is None:
            raise TaskError("observed_points: the completion mismatch needs the object's observed points")
        nv, nf = complete_from_points(observed_local, view_dir_local, level, rng)
    elif kind == "instance":
        others = [n for n in category_members(ycb_category(object_name)) if n != object_name]
        if others:
            other = others[rng.integers(len(others))]
            m = load_ycb(other)
            nv, nf = m.vertices @ ycb_frame(other), m.faces  # along the other object's own tight axes
            info["instance"] = other
        else:
            nv, nf = deform_mesh(v, level, rng), f
            info["instance"] = None
            info["fallback"] = "deform"
    else:
        raise TaskError(f"mismatch: unknown kind {kind!r}; expected one of {list(MISMATCHES)}")
    cv, _, _ = canonicalize(nv)
    return cv.astype(np.float32), np.asarray(nf, dtype=np.int32), info
