"""Synthetic scene layout: procedural furniture from primitives and YCB objects placed on supports.

Two families (paper Sec. 2.3.3's data mixture, rebuilt from what is available offline):

- ``room``: a floor and two walls (procedurally textured), a main piece of furniture (table, open shelf
  or cabinet) and sometimes a side piece, with YCB objects standing upright (random yaw; now and then on a
  side) on the support surfaces, including near-duplicates (the same object twice, or two members of one
  category) placed side by side.
- ``clutter``: one textured plane with objects in arbitrary orientations packed densely on it; lighting
  is randomised per scene and the task's asset is retextured (appearance mismatch).

Support and interpenetration: every object rests with its lowest vertex on a support surface; on one
surface, the axis-aligned xy footprints of the posed objects (which contain the objects' footprints) do not
overlap, and on a shelf an object's height fits below the next board; so no two objects interpenetrate.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from gizmo_gym.errors import TaskError
from gizmo_gym.pose import PoseState
from gizmo_gym.tasks.initializers import random_rotation
from gizmo_gym.tasks.meshes import (
    COLOR_NAMES,
    MeshData,
    box_mesh,
    canonicalize,
    ycb_frame,
    grid_plane,
    load_ycb,
    procedural_colors,
    ycb_category,
    ycb_names,
)

__all__ = ["PlacedObject", "SceneLayout", "build_layout", "FAMILIES", "default_object_pool"]

FAMILIES = ("room", "clutter")


@dataclass
class PlacedObject:
    """A YCB object in the scene: its name, true box pose (canonical frame -> world) and scene colours."""

    name: str
    pose: PoseState
    colors: np.ndarray  # (V, 3) uint8, per canonical vertex
    color_name: str
    support: str
    canonical: MeshData

    def world_vertices(self) -> np.ndarray:
        return self.pose.center + (self.canonical.vertices * self.pose.size) @ self.pose.rotation.T


@dataclass
class SceneLayout:
    """Everything needed to render a scene and to make tasks from it."""

    family: str
    objects: list[PlacedObject]
    static: list[tuple[MeshData, np.ndarray]]  # furniture / floor / walls: (mesh, vertex colours)
    focus: np.ndarray  # point the capture orbits
    radius: float
    elevation_deg: tuple[float, float]
    arc_deg: float
    light_dir: np.ndarray | None = None
    ambient: float = 0.35
    supports: list[str] = field(default_factory=list)


@functools.lru_cache(maxsize=1)
def default_object_pool() -> tuple[str, ...]:
    """YCB objects large enough to see at 320x240 (box diagonal >= 6 cm) and at most 40 cm, without
    the chain (a tangle without a meaningful box)."""
    out = []
    for n in ycb_names():
        d = float(np.linalg.norm(load_ycb(n).extents))
        if 0.06 <= d <= 0.40 and n != "059_chain":
            out.append(n)
    return tuple(out)




# --------------------------------------------------------------------------------------------------
# textures of static geometry


def _texture(mesh: MeshData, rng: np.random.Generator, kind: str) -> np.ndarray:
    """Vertex colours for floor / wall / furniture / clutter planes."""
    v = mesh.vertices
    if kind == "wood":
        base = np.array([150, 105, 65]) * rng.uniform(0.7, 1.2)
        grain = 0.12 * np.sin(v[:, 0] * rng.uniform(20, 60) + 3 * np.sin(v[:, 1] * 7))
        col = base[None] * (1 + grain[:, None])
    elif kind == "paint":
        base = rng.uniform(120, 240, 3)
        col = np.repeat(base[None], len(v), 0) * (1 + 0.03 * rng.normal(size=(len(v), 1)))
    elif kind == "tiles":
        a, b = rng.uniform(60, 230, 3), rng.uniform(60, 230, 3)
        k = rng.uniform(3, 6)
        t = (np.floor(v[:, 0] * k) + np.floor(v[:, 1] * k)) % 2
        col = np.where(t[:, None] > 0, a[None], b[None])
    elif kind == "noise":
        col = np.repeat(rng.uniform(60, 220, 3)[None], len(v), 0)
        for _ in range(5):
            d = rng.normal(size=3)
            col = col + rng.uniform(10, 40) * np.sin(v @ d * rng.uniform(5, 40) + rng.uniform(0, 6.3))[:, None] * rng.normal(size=3)[None]
    else:
        raise TaskError(f"texture: unknown kind {kind!r}")
    return np.clip(col, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------------
# furniture


@dataclass
class _Support:
    name: str
    center_xy: np.ndarray
    half_xy: np.ndarray  # usable half extents
    z: float
    clearance: float  # free height above the surface


def _table(rng, center_xy, yaw_free=True):
    w, d, h = rng.uniform(0.8, 1.4), rng.uniform(0.6, 0.9), rng.uniform(0.70, 0.78)
    top_t, leg = 0.03, 0.05
    cx, cy = center_xy
    parts = [box_mesh([cx, cy, h - top_t / 2], [w, d, top_t])]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(box_mesh([cx + sx * (w / 2 - leg), cy + sy * (d / 2 - leg), (h - top_t) / 2], [leg, leg, h - top_t]))
    sup = [_Support("table", np.array([cx, cy]), np.array([w / 2 - 0.04, d / 2 - 0.04]), h, 1.0)]
    return parts, sup, "wood", np.array([w, d, h])


def _cabinet(rng, center_xy):
    w, d, h = rng.uniform(0.6, 1.0), rng.uniform(0.4, 0.55), rng.uniform(0.75, 0.95)
    cx, cy = center_xy
    parts = [box_mesh([cx, cy, h / 2], [w, d, h])]
    # a plinth and door gaps drawn as thin slabs, for visible structure
    parts.append(box_mesh([cx, cy - d / 2 - 0.005, h * 0.45], [0.01, 0.01, h * 0.8]))
    sup = [_Support("cabinet", np.array([cx, cy]), np.array([w / 2 - 0.03, d / 2 - 0.03]), h, 1.0)]
    return parts, sup, "paint", np.array([w, d, h])


def _shelf(rng, center_xy):
    w, d = rng.uniform(0.8, 1.2), rng.uniform(0.32, 0.42)
    n_boards = 3
    gap = rng.uniform(0.32, 0.40)
    t = 0.02
    cx, cy = center_xy
    h = n_boards * gap + 0.1
    parts = [
        box_mesh([cx - w / 2 + t / 2, cy, h / 2], [t, d, h]),
        box_mesh([cx + w / 2 - t / 2, cy, h / 2], [t, d, h]),
        box_mesh([cx, cy + d / 2 - t / 2, h / 2], [w, t, h]),  # back panel
    ]
    sup = []
    for i in range(n_boards):
        z = 0.1 + i * gap
        parts.append(box_mesh([cx, cy, z - t / 2], [w - 2 * t, d - t, t]))
        clearance = gap - t - 0.01 if i < n_boards - 1 else 0.5
        sup.append(_Support(f"shelf board {i + 1}", np.array([cx, cy - t / 2]), np.array([w / 2 - t - 0.02, d / 2 - t - 0.02]), z, clearance))
    parts.append(box_mesh([cx, cy, h - t / 2], [w, d, t]))
    return parts, sup, "wood", np.array([w, d, h])


# --------------------------------------------------------------------------------------------------
# placement


def _rest_rotation(rng: np.random.Generator, family: str) -> np.ndarray:
    yaw = rng.uniform(0, 2 * np.pi)
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    if family == "clutter":
        return random_rotation(rng)
    if rng.random() < 0.2:  # lying on a side
        side = [np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]]), np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0.0]])][rng.integers(2)]
        return rz @ side
    return rz


def _pose_on_support(canon: MeshData, ext: np.ndarray, rot: np.ndarray, xy: np.ndarray, z: float) -> tuple[PoseState, np.ndarray]:
    """Pose whose lowest vertex touches height z, footprint centred at xy; returns pose and footprint AABB."""
    local = (canon.vertices * ext) @ rot.T
    lo, hi = local.min(0), local.max(0)
    mid = 0.5 * (lo + hi)
    center = np.array([xy[0] - mid[0], xy[1] - mid[1], z - lo[2] + 5e-4])
    fp = np.array([center[0] + lo[0], center[1] + lo[1], center[0] + hi[0], center[1] + hi[1]])
    return PoseState(center=center, rotation=rot, size=ext), fp


def _overlaps(fp: np.ndarray, others: list[np.ndarray], margin: float) -> bool:
    for o in others:
        if fp[0] < o[2] + margin and o[0] < fp[2] + margin and fp[1] < o[3] + margin and o[1] < fp[3] + margin:
            return True
    return False


@functools.lru_cache(maxsize=256)
def _canonical(name: str) -> tuple[MeshData, np.ndarray]:
    m = load_ycb(name)
    cv, _, ext = canonicalize(m.vertices, ycb_frame(name))  # the object's tight box, not the scan's axes
    cv.setflags(write=False)
    return MeshData(cv, m.faces), ext


def _place_objects(rng, family, supports: list[_Support], pool: list[str], n_objects: int, dup_prob: float,
                   margin: float) -> list[PlacedObject]:
    placed: list[PlacedObject] = []
    footprints: dict[str, list[np.ndarray]] = {s.name: [] for s in supports}
    queue: list[tuple[str, int | None, str | None]] = []  # (name, colour index to copy, neighbour-of)
    names = list(pool)
    by_cat: dict[str, list[str]] = {}
    for n in names:
        by_cat.setdefault(ycb_category(n), []).append(n)
    cats = sorted(by_cat)
    while len(queue) < n_objects:
        members = by_cat[cats[rng.integers(len(cats))]]  # category first, so multi-instance sets do not dominate
        name = members[rng.integers(len(members))]
        queue.append((name, None, None))
        if rng.random() < dup_prob and len(queue) < n_objects:
            same_cat = [n for n in names if ycb_category(n) == ycb_category(name) and n != name]
            twin = same_cat[rng.integers(len(same_cat))] if same_cat and rng.random() < 0.5 else name
            queue.append((twin, -1, name))  # -1: copy the previous object's colour
    prev_color = None
    for name, color_from, near in queue:
        canon, ext = _canonical(name)
        for _attempt in range(25):
            rot = _rest_rotation(rng, family)
            height = float(np.ptp(((canon.vertices * ext) @ rot.T)[:, 2]))
            ok_sup = [s for s in supports if s.clearance > height + 0.01]
            if not ok_sup:
                continue
            if near is not None and placed and placed[-1].name == near:
                sup = next((s for s in supports if s.name == placed[-1].support), ok_sup[0])
                if sup not in ok_sup:
                    sup = ok_sup[rng.integers(len(ok_sup))]
                # side by side with the twin: a few centimetres apart in a random direction
                anchor = placed[-1].pose.center[:2]
                ang = rng.uniform(0, 2 * np.pi)
                dist = float(np.linalg.norm(placed[-1].pose.size[:2])) * 0.5 + float(np.linalg.norm(ext[:2])) * 0.5 + rng.uniform(0.01, 0.06)
                xy = anchor + dist * np.array([np.cos(ang), np.sin(ang)])
            else:
                sup = ok_sup[rng.integers(len(ok_sup))]
                xy = sup.center_xy + rng.uniform(-1, 1, 2) * sup.half_xy
            pose, fp = _pose_on_support(canon, ext, rot, xy, sup.z)
            inside = (fp[0] >= sup.center_xy[0] - sup.half_xy[0] and fp[2] <= sup.center_xy[0] + sup.half_xy[0]
                      and fp[1] >= sup.center_xy[1] - sup.half_xy[1] and fp[3] <= sup.center_xy[1] + sup.half_xy[1])
            if not inside or _overlaps(fp, footprints[sup.name], margin):
                continue
            if color_from == -1 and prev_color is not None:
                colors, cname = prev_color
                if len(colors) != len(canon.vertices):  # other instance: same palette colour, own pattern
                    colors, cname = procedural_colors(canon.vertices, rng, base=COLOR_NAMES.index(cname))
            else:
                colors, cname = procedural_colors(canon.vertices, rng)
            footprints[sup.name].append(fp)
            placed.append(PlacedObject(name, pose, colors, cname, sup.name, canon))
            prev_color = (colors, cname)
            break
    if not placed:
        raise TaskError("scene: could not place any object; enlarge the supports or shrink the pool")
    return placed


def build_layout(family: str, rng: np.random.Generator, pool: list[str], n_objects: int, *, dup_prob: float = 0.5,
                 margin: float = 0.01) -> SceneLayout:
    """Lay out one scene of ``family`` with about ``n_objects`` objects drawn from ``pool``."""
    if family not in FAMILIES:
        raise TaskError(f"family: expected one of {list(FAMILIES)}, got {family!r}")
    if not pool:
        raise TaskError("object_names: empty object pool")
    static: list[tuple[MeshData, np.ndarray]] = []
    if family == "room":
        kind = ["table", "table", "shelf", "cabinet"][rng.integers(4)]
        if kind == "table":
            parts, sups, tex, dims = _table(rng, (0.0, 0.0))
            wall_y, arc, elev = 2.0, 300.0, (30.0, 55.0)
        elif kind == "shelf":
            parts, sups, tex, dims = _shelf(rng, (0.0, 0.0))
            wall_y, arc, elev = dims[1] / 2 + 0.001, 110.0, (5.0, 35.0)
        else:
            parts, sups, tex, dims = _cabinet(rng, (0.0, 0.0))
            wall_y, arc, elev = dims[1] / 2 + 0.001, 120.0, (30.0, 55.0)
        fcol = _texture(MeshData(np.concatenate([p.vertices for p in parts]), np.zeros((0, 3), np.int32)), rng, tex)
        off = 0
        for p in parts:
            static.append((p, fcol[off : off + len(p.vertices)]))
            off += len(p.vertices)
        # a side cabinet next to a table, sometimes
        if kind == "table" and rng.random() < 0.5:
            side_parts, side_sups, side_tex, side_dims = _cabinet(rng, (dims[0] / 2 + 0.5, 0.6))
            for p in side_parts:
                static.append((p, _texture(p, rng, side_tex)))
            sups += side_sups
        floor = grid_plane((0.0, 0.0), (6.0, 6.0), 30, z=0.0)
        static.append((floor, _texture(floor, rng, ["tiles", "wood", "noise"][rng.integers(3)])))
        wall = grid_plane((0.0, 0.0), (6.0, 3.0), 20)
        wv = np.stack([wall.vertices[:, 0], np.full(len(wall.vertices), wall_y), wall.vertices[:, 1] + 1.5], axis=1)
        wall = MeshData(wv, wall.faces)
        static.append((wall, _texture(wall, rng, "paint")))
        wall2 = MeshData(np.stack([np.full(len(wv), -3.0), wv[:, 0], wv[:, 2]], axis=1), wall.faces)
        static.append((wall2, _texture(wall2, rng, "paint")))
        objects = _place_objects(rng, family, sups, pool, n_objects, dup_prob, margin)
        focus_z = float(np.mean([o.pose.center[2] for o in objects]))
        focus = np.array([0.0, 0.0, focus_z])
        radius = float(np.clip(0.45 + 0.4 * max(dims[0], dims[1]), 0.7, 1.05))
        light, ambient = None, 0.4
        support_names = [s.name for s in sups]
    else:
        side = rng.uniform(0.5, 0.8)
        plane = grid_plane((0.0, 0.0), (side * 2.5, side * 2.5), 40, z=0.0)
        static.append((plane, _texture(plane, rng, ["tiles", "noise"][rng.integers(2)])))
        sups = [_Support("plane", np.array([0.0, 0.0]), np.array([side / 2, side / 2]), 0.0, 2.0)]
        objects = _place_objects(rng, family, sups, pool, n_objects, dup_prob, margin * 0.3)
        focus = np.array([0.0, 0.0, 0.05])
        radius = float(rng.uniform(0.6, 0.9))
        arc, elev = 300.0, (15.0, 60.0)
        light = np.array([rng.normal(), rng.normal(), rng.uniform(0.3, 1.5)])
        ambient = float(rng.uniform(0.15, 0.5))
        support_names = ["plane"]
    return SceneLayout(family, objects, static, focus, radius, elev, arc, light, ambient, support_names)
