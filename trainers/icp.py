"""The scaled-ICP baseline: the classical geometric refinement a pose researcher would run without a
learned model.

:func:`register_asset` is scaled ICP with a per-axis (anisotropic) scale that registers the asset's surface
samples to the target's partial point cloud (main-view depth inside the target mask, back-projected),
starting from the initial pose and, by default, from its 23 axis re-labellings (multi-hypothesis, scored
render-free by the fit residual plus free-space violations against the depth image: an Any6D-style
analogue). Pure numpy/scipy. :class:`ICPPolicy` registers on its first turn, then emits the ``update_pose``
actions (:func:`update_towards`: ``solve_update_pose`` + ``format_action``) that move the asset to the
registered pose, and ``stop``. It never reads the target.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from gizmo_gym.actions import PRECISION, Stop, UpdatePose, format_action
from gizmo_gym.errors import GizmoError
from gizmo_gym.pose import (
    AXIS_PERMUTATIONS,
    ROTATE_BOUND_DEG,
    SCALE_DELTA_MAX,
    SCALE_DELTA_MIN,
    SIZE_MAX_M,
    SIZE_MIN_M,
    TRANSLATE_BOUND,
    PoseState,
    orthonormalize,
    permutation_matrix,
    solve_update_pose,
)
from trainers.policies import Policy, PolicyError, PolicyInput

__all__ = ["ICPConfig", "Registration", "ICPPolicy", "register_asset", "relabelled_starts", "update_towards"]



@dataclass
class ICPConfig:
    """Knobs of the scaled-ICP baseline.

    Attributes:
        hypotheses: ``"relabel"``: start from ``x0`` and its 23 axis re-labellings (same world box, other
            local axes) and keep the best-scoring result; ``"single"``: start from ``x0`` only.
        model_points: surface samples of the asset used for registration.
        max_observed: the observed cloud is subsampled (deterministically) to at most this many points.
        coarse_iters: ICP iterations per hypothesis before ranking.
        refine_iters: further iterations for the ``keep`` best hypotheses.
        keep: hypotheses refined after the coarse ranking.
        start_margin: a re-labelled start wins only when its score is below ``(1 - start_margin)`` times the
            refined score of ``x0`` itself (a refinement prefers the initial labelling when the partial
            view cannot tell them apart).
        trim: fraction of correspondences kept (the closest) in each direction.
        free_space_tol_m: a visible model point this far in front of the measured depth violates free space.
        free_space_weight: weight of the violation fraction, in units of the box diagonal, in the score.
        model_to_observed: also pair camera-facing asset samples with their nearest observed points.
        fit_scale: estimate the per-axis size (False: rigid ICP keeping the starting size).
        min_points: fewest observed points to register at all (fewer: stop at once).
        max_scale_change: per-axis size stays within ``[1/f, f]`` times its starting value.
        max_updates: ``update_pose`` turns at most (the second one removes the two-decimal rounding).
        seed: seed of the subsampling and of the surface samples.
    """

    hypotheses: str = "relabel"
    model_points: int = 400
    max_observed: int = 500
    coarse_iters: int = 8
    refine_iters: int = 20
    keep: int = 3
    start_margin: float = 0.2
    trim: float = 0.9
    free_space_tol_m: float = 0.01
    free_space_weight: float = 0.1
    model_to_observed: bool = True
    fit_scale: bool = True
    min_points: int = 30
    max_scale_change: float = 2.5
    max_updates: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        if self.hypotheses not in ("relabel", "single"):
            raise PolicyError(f"ICPConfig.hypotheses must be 'relabel' or 'single', got {self.hypotheses!r}")
        if not 0 < self.trim <= 1 or self.keep < 1 or self.model_points < 16 or self.max_scale_change < 1:
            raise PolicyError("ICPConfig: trim in (0, 1], keep >= 1, model_points >= 16, max_scale_change >= 1")


@dataclass
class Registration:
    """Result of :func:`register_asset`."""

    pose: PoseState
    """The registered pose."""
    score: float
    """Lower is better: trimmed mean residual (m) + free-space penalty."""
    residual_m: float
    """Trimmed mean distance of the observed points to the registered asset samples (m)."""
    free_space_violation: float
    """Fraction of camera-facing asset samples in front of the measured depth by more than the tolerance."""
    hypothesis: int
    """Index of the winning start (0 = ``x0`` itself)."""


def relabelled_starts(x0: PoseState) -> list[PoseState]:
    """``x0`` and its 23 axis re-labellings: ``R M`` with the size permuted so that the world box is the same."""
    out = []
    for ex, ez in AXIS_PERMUTATIONS:
        m = permutation_matrix(ex, ez)
        size = np.abs(m.T) @ x0.size
        out.append(PoseState(center=x0.center, rotation=orthonormalize(x0.rotation @ m), size=size))
    ident = next(i for i, (ex, ez) in enumerate(AXIS_PERMUTATIONS) if (ex, ez) == ("x", "z"))
    out.insert(0, out.pop(ident))
    return out


def _kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation minimising ``sum |R a_i + t - b_i|^2``."""
    ca, cb = a.mean(0), b.mean(0)
    h = (a - ca).T @ (b - cb)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cb - r @ ca


class _Problem:
    """The data of one registration: asset samples and normals (canonical), observed points, camera."""

    def __init__(self, model_pts, model_normals, observed, cfg: ICPConfig, depth=None, K=None, cam_to_world=None):
        self.v = np.asarray(model_pts, np.float64)
        self.n = np.asarray(model_normals, np.float64)
        self.q = np.asarray(observed, np.float64)
        self.cfg = cfg
        self.tree_q = cKDTree(self.q)
        self.depth, self.K = depth, K
        self.c2w = np.eye(4) if cam_to_world is None else np.asarray(cam_to_world, np.float64)
        self.cam = self.c2w[:3, 3]

    def world(self, p, r, s):
        return p + (self.v * s) @ r.T

    def visible(self, w, r, s):
        nw = (self.n / s) @ r.T  # normals transform with the inverse transpose of R diag(s)
        return ((self.cam - w) * nw).sum(1) > 0

    def pairs(self, p, r, s):
        """Trimmed correspondences (canonical model point, observed point) in both directions."""
        w = self.world(p, r, s)
        d_qm, j = cKDTree(w).query(self.q)
        keep = d_qm <= np.quantile(d_qm, self.cfg.trim)
        vs, qs = [self.v[j[keep]]], [self.q[keep]]
        vis = self.visible(w, r, s)
        if self.cfg.model_to_observed and vis.sum() >= 8:
            d_mq, i = self.tree_q.query(w[vis])
            k2 = d_mq <= np.quantile(d_mq, self.cfg.trim)
            vs.append(self.v[vis][k2])
            qs.append(self.q[i[k2]])
        return np.concatenate(vs), np.concatenate(qs), float(d_qm[keep].mean())

    def step(self, p, r, s, s_lo, s_hi):
        v, q, _ = self.pairs(p, r, s)
        for _ in range(2):  # alternate: rigid part for fixed size, then per-axis size for fixed rigid part
            r, p = _kabsch(v * s, q)
            u = (q - p) @ r  # = R^T (q - p)
            num, den = (u * v).sum(0), (v * v).sum(0)
            if self.cfg.fit_scale:
                s = np.clip(np.where(num > 0, num / np.maximum(den, 1e-12), s), s_lo, s_hi)
        return p, orthonormalize(r), s

    def free_space(self, p, r, s) -> float:
        if self.depth is None:
            return 0.0
        w = self.world(p, r, s)
        w = w[self.visible(w, r, s)]
        if len(w) == 0:
            return 0.0
        w2c = np.linalg.inv(self.c2w)
        pc = w @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[:, 2]
        front = z > 1e-6
        uv = (pc[front, :2] / z[front, None]) @ self.K[:2, :2].T + self.K[:2, 2]
        px = np.round(uv).astype(int)
        h, wd = self.depth.shape
        inside = (px[:, 0] >= 0) & (px[:, 0] < wd) & (px[:, 1] >= 0) & (px[:, 1] < h)
        d = self.depth[px[inside, 1], px[inside, 0]]
        zf = z[front][inside]
        measured = d > 0
        viol = (zf[measured] < d[measured] - self.cfg.free_space_tol_m).sum()
        return float(viol / len(w))

    def score(self, p, r, s) -> tuple[float, float, float]:
        _, _, res = self.pairs(p, r, s)
        fs = self.free_space(p, r, s)
        return res + self.cfg.free_space_weight * float(np.linalg.norm(s)) * fs, res, fs


def register_asset(model_points: np.ndarray, model_normals: np.ndarray, observed_points: np.ndarray, x0: PoseState, *,
                   config: ICPConfig | None = None, depth: np.ndarray | None = None, K: np.ndarray | None = None,
                   cam_to_world: np.ndarray | None = None) -> Registration:
    """Scaled ICP (rotation, translation and a per-axis scale) of the asset to a partial point cloud.

    Each iteration pairs every observed point with its nearest asset sample and every camera-facing asset
    sample with its nearest observed point (both trimmed to the closest ``trim`` fraction), then alternates
    a Kabsch fit of the rigid part for the current size with the closed-form per-axis size
    ``s_k = sum(u_k v_k) / sum(v_k^2)`` (``u`` = observed points in the box frame, ``v`` = canonical samples).
    Starts are ``x0`` or ``x0`` and its re-labellings (``config.hypotheses``); each runs ``coarse_iters``, the
    ``keep`` best by score run ``refine_iters`` more, and the best score wins. The score is the trimmed mean
    residual plus, when ``depth`` and ``K`` are given, ``free_space_weight x diagonal x`` the fraction of
    camera-facing samples that lie in front of the measured depth (space the camera saw through).

    Args:
        model_points: (M, 3) asset surface samples in the canonical (unit-box) frame.
        model_normals: (M, 3) their outward unit normals (canonical frame).
        observed_points: (N, 3) world points of the target (N >= 3).
        x0: the starting pose.
        config: knobs (:class:`ICPConfig`).
        depth: (H, W) depth of the frame the points came from (m, 0 = missing), for the free-space term.
        K: (3, 3) its intrinsics.
        cam_to_world: (4, 4) its camera pose (identity if None).

    Returns:
        The best :class:`Registration`.

    Raises:
        PolicyError: fewer than 3 observed points or mismatched shapes.
    """
    cfg = config or ICPConfig()
    q = np.asarray(observed_points, np.float64)
    if q.ndim != 2 or q.shape[1] != 3 or len(q) < 3:
        raise PolicyError(f"observed_points: expected (N >= 3, 3), got {q.shape}")
    if np.shape(model_points) != np.shape(model_normals):
        raise PolicyError("model_points and model_normals must have the same shape")
    prob = _Problem(model_points, model_normals, q, cfg, depth, K, cam_to_world)
    starts = relabelled_starts(x0) if cfg.hypotheses == "relabel" else [x0]
    runs = []
    for h, st in enumerate(starts):
        lo = np.maximum(st.size / cfg.max_scale_change, SIZE_MIN_M)
        hi = np.minimum(st.size * cfg.max_scale_change, SIZE_MAX_M)
        p, r, s = st.center, st.rotation, st.size
        for _ in range(cfg.coarse_iters):
            p, r, s = prob.step(p, r, s, lo, hi)
        runs.append([prob.score(p, r, s)[0], h, p, r, s, lo, hi])
    runs.sort(key=lambda x: (x[0], x[1]))
    chosen = runs[: cfg.keep] + [r for r in runs[cfg.keep:] if r[1] == 0]  # x0's own start is always refined
    best, own = None, None
    for _, h, p, r, s, lo, hi in chosen:
        for _ in range(cfg.refine_iters):
            p, r, s = prob.step(p, r, s, lo, hi)
        sc, res, fs = prob.score(p, r, s)
        reg = Registration(PoseState(center=p, rotation=r, size=s), sc, res, fs, h)
        if h == 0:
            own = reg
        elif best is None or sc < best.score:
            best = reg
    if best is None or best.score >= (1 - cfg.start_margin) * own.score:
        best = own
    return best


def _clip(v: float, lo: float, hi: float) -> float:
    return float(min(max(v, lo), hi))


def update_towards(state: PoseState, goal: PoseState) -> UpdatePose | None:
    """The ``update_pose`` that moves ``state`` to ``goal`` (exact inverse of Eq. 5, deltas clipped to the
    action bounds), or None when every delta would print as 0.00."""
    rot, trans, scale = solve_update_pose(state, goal)
    bounds = {"rotate": (-ROTATE_BOUND_DEG, ROTATE_BOUND_DEG), "translate": (-TRANSLATE_BOUND, TRANSLATE_BOUND),
              "scale": (SCALE_DELTA_MIN, SCALE_DELTA_MAX)}
    fields = {}
    for name, d in (("rotate", rot), ("translate", trans), ("scale", scale)):
        kept = {k: _clip(v, *bounds[name]) for k, v in d.items() if abs(v) >= PRECISION}
        if kept:
            fields[name] = kept
    return UpdatePose(**fields) if fields else None


class ICPPolicy(Policy):
    """Scaled-ICP registration from the initial pose, then ``update_pose`` turns to reach it, then ``stop``.

    On the first turn it registers the asset (``env.unwrapped.task``'s mesh) to the main view's depth
    inside the target mask; the target pose is never read. Later turns send the remaining delta from the
    current pose (``info["pose"]``) to the registered pose until it prints as zero (at most
    ``max_updates`` updates), then stop. With fewer than ``min_points`` observed points it stops at once.

    Args:
        config: :class:`ICPConfig`.
    """

    name = "icp"
    needs_images = False  # reads the capture and the asset through env.unwrapped.task

    def __init__(self, config: ICPConfig | None = None):
        self.config = config or ICPConfig()
        self.goal: PoseState | None = None
        self.registration: Registration | None = None
        self._updates = 0
        self._cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def reset(self, seed: int | None = None) -> None:
        self.goal, self.registration, self._updates = None, None, 0

    def _asset_samples(self, task) -> tuple[np.ndarray, np.ndarray]:
        import trimesh

        key = task.task_id
        if key not in self._cache:
            mesh = trimesh.Trimesh(task.asset_vertices.astype(np.float64), task.asset_faces, process=False)
            pts, face = trimesh.sample.sample_surface(mesh, self.config.model_points, seed=self.config.seed)
            self._cache = {key: (np.asarray(pts, np.float64), np.asarray(mesh.face_normals[face], np.float64))}
        return self._cache[key]

    def _register(self, env, state: PoseState) -> None:
        from gizmo_gym.tasks import observed_target_points

        task = env.unwrapped.task
        try:
            obs_pts = observed_target_points(task, 0)
        except GizmoError:
            obs_pts = np.zeros((0, 3))
        if len(obs_pts) < self.config.min_points:
            return
        if len(obs_pts) > self.config.max_observed:
            idx = np.random.default_rng(self.config.seed).choice(len(obs_pts), self.config.max_observed, replace=False)
            obs_pts = obs_pts[np.sort(idx)]
        v, n = self._asset_samples(task)
        f = task.frames[0]
        self.registration = register_asset(v, n, obs_pts, state, config=self.config, depth=f.depth, K=f.K,
                                           cam_to_world=f.cam_to_world)
        self.goal = self.registration.pose

    def act(self, obs: PolicyInput) -> str:
        if obs.env is None:
            raise PolicyError("the ICP baseline needs PolicyInput.env (for the capture and the asset mesh)")
        state = PoseState.from_dict(obs.info["pose"])
        if int(obs.info.get("turn", 0)) == 0:
            self.reset()
            self._register(obs.env, state)
        if self.goal is None or self._updates >= self.config.max_updates or int(obs.info["turns_left"]) <= 1:
            return format_action(Stop())
        upd = update_towards(state, self.goal)
        if upd is None:
            return format_action(Stop())
        self._updates += 1
        return format_action(upd)
