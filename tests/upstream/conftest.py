"""Fixtures: a small rendered box world (floor, a table, boxes on both) with ground-truth instance ids."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from gizmo_gym.pose import PoseState
from upstream.capture import PosedCapture

# (category, centre, size) of the objects; the table top is a support surface at z = 0.40.
OBJECTS = [
    ("box", (0.00, 0.00, 0.45), (0.12, 0.08, 0.10)),
    ("can", (0.20, 0.10, 0.47), (0.07, 0.07, 0.14)),
    ("box", (-0.60, 0.50, 0.08), (0.20, 0.15, 0.16)),
]
TABLE_TOP = ((0.05, 0.05, 0.38), (0.70, 0.50, 0.04))


def _look_at(eye, target):
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0, 0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    t = np.eye(4)
    t[:3, :3] = np.stack([r, d, f], 1)  # OpenCV camera: x right, y down, z forward
    t[:3, 3] = eye
    return t


def box_world(n_frames=12, width=160, height=120, with_table=True):
    from gizmo_gym.render import Camera, MeshInstance, render_rgbd

    meshes, gt = [], []
    for k, (cat, c, s) in enumerate(OBJECTS):
        m = trimesh.creation.box(extents=s)
        meshes.append(MeshInstance(np.asarray(m.vertices) + c, np.asarray(m.faces)))
        gt.append((cat, PoseState(center=c, rotation=np.eye(3), size=s), k))
    static = []
    if with_table:
        m = trimesh.creation.box(extents=TABLE_TOP[1])
        static.append(MeshInstance(np.asarray(m.vertices) + TABLE_TOP[0], np.asarray(m.faces)))
    floor = trimesh.creation.box(extents=(4.0, 4.0, 0.02))
    static.append(MeshInstance(np.asarray(floor.vertices) + [0, 0, -0.01], np.asarray(floor.faces)))
    kmat = Camera.intrinsics_from_fov(70, width, height)
    depths, poses, ids = [], [], []
    for i in range(n_frames):
        a = 2 * np.pi * i / n_frames
        eye = np.array([1.3 * np.cos(a), 1.3 * np.sin(a), 1.1])
        c2w = _look_at(eye, (-0.1, 0.1, 0.3))
        _, d, lab = render_rgbd(meshes + static, Camera(kmat, c2w, width, height))
        lab = np.where(lab >= len(meshes), -1, lab)
        depths.append(d)
        poses.append(c2w)
        ids.append(lab)
    cap = PosedCapture(depths=np.stack(depths), intrinsics=kmat, poses=np.stack(poses), name="box-world")
    return cap, gt, np.stack(ids)


@pytest.fixture(scope="session")
def world():
    return box_world()
