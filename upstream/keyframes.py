"""Geometry-aware keyframe selection (paper Sec. 2.2, Eq. 1), the uniform baseline, and coverage.

Eq. 1, for frames ``i, j`` with sampled 3D points ``P_i`` (world frame, back-projected from depth)::

    C_{i->j} = { p in P_i : |D_{i->j}(p) - D_j(pi_j(p))| <= delta }
    c_{i->j} = |C_{i->j}| / |P_i|
    s(i, j)  = 2 c_{i->j} c_{j->i} / max(c_{i->j} + c_{j->i}, eps) * (lam + (1 - lam) exp(-|i - j| / tau))

``D_{i->j}(p)`` is the z-depth of ``p`` in camera ``j`` and ``D_j(pi_j(p))`` the depth map of ``j`` at the
nearest pixel of ``p``'s projection. A point that lands behind camera ``j``, outside its image or on an
invalid depth pixel is *not* covisible (it stays in ``|P_i|``). A frame with no valid depth has
``c = 0`` towards every frame. ``eps`` (default ``1e-6``) only guards the harmonic mean against 0/0
when neither frame sees the other; then ``s = 0``.

Traversal: frame 0 is always a keyframe; frames are visited in temporal order and frame ``i`` becomes a
keyframe when ``s(i, k) < threshold`` for every keyframe ``k`` kept so far. ``|i - j|`` counts positions
in the given sequence (so ``tau`` is in frames of the sequence as passed, after any subsampling).

Conventions: depths are z-depth in metres, 0 (or non-finite) = invalid; pixel ``(row, col)`` has its
centre at image coordinates ``(u, v) = (col, row)``, so a pixel back-projects to
``z K^-1 [col, row, 1]`` and a projection is read at ``(round(v), round(u))`` (round half up). Poses are
camera-to-world, 4x4. Points are sampled per frame without replacement from the valid pixels, seeded,
so results are deterministic; when a frame has at most ``n_points`` valid pixels, all of them are used.

Coverage (how well a keyframe set represents the capture): a sampled point of any frame is covered
when it is covisible (same test, same ``delta``) with at least one keyframe. ``coverage`` is the
fraction of all frames' sampled points that are covered, ``worst`` the smallest per-frame fraction.

Everything is vectorised numpy: one selection step projects the candidate's points into all kept
keyframes and all keyframes' points into the candidate at once. Imports numpy and the project's errors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from upstream.errors import CaptureError

__all__ = [
    "DEFAULT_DELTA_M",
    "DEFAULT_LAMBDA",
    "DEFAULT_TAU",
    "DEFAULT_THRESHOLD",
    "DEFAULT_N_POINTS",
    "EPS",
    "FramePoints",
    "sample_points",
    "covisible_mask",
    "directional_covisibility",
    "similarity",
    "temporal_weight",
    "similarity_matrix",
    "select_keyframes",
    "uniform_keyframes",
    "Coverage",
    "CoverageIndex",
    "coverage",
]

DEFAULT_DELTA_M = 0.05  #: depth tolerance delta (m): a few times consumer RGB-D noise at 1-3 m.
DEFAULT_LAMBDA = 0.5  #: lambda: weight floor of the temporal term (far-apart frames count half).
DEFAULT_TAU = 30.0  #: tau (frames of the sequence as given): decay length of the temporal term.
DEFAULT_THRESHOLD = 0.5  #: keep a frame when its similarity to every keyframe is below this.
DEFAULT_N_POINTS = 1024  #: sampled points per frame (|P_i|).
EPS = 1e-6  #: epsilon of Eq. 1's harmonic-mean denominator.


@dataclass(frozen=True)
class FramePoints:
    """Sampled world points of every frame, padded to a common count.

    Attributes:
        points: (N, n, 3) float64 world coordinates (padding rows are 0).
        valid: (N, n) bool, False on padding.
    """

    points: np.ndarray
    valid: np.ndarray

    @property
    def counts(self) -> np.ndarray:
        """(N,) number of real points per frame (``|P_i|``)."""
        return self.valid.sum(axis=1)


def _check_capture(depths, intrinsics, poses) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate and normalise (depths, intrinsics, poses); invalid depth becomes 0."""
    d = np.asarray(depths)
    if d.ndim != 3 or d.shape[0] < 1 or d.shape[1] < 1 or d.shape[2] < 1:
        raise CaptureError(f"depths must be (N, H, W) with N >= 1, got shape {d.shape}")
    if not np.issubdtype(d.dtype, np.number):
        raise CaptureError(f"depths must be numeric metres, got dtype {d.dtype}")
    d = d.astype(np.float32, copy=True)
    bad = ~np.isfinite(d) | (d <= 0)
    d[bad] = 0.0
    n = d.shape[0]
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.shape == (3, 3):
        k = np.broadcast_to(k, (n, 3, 3))
    if k.shape != (n, 3, 3):
        raise CaptureError(f"intrinsics must be (3, 3) or (N, 3, 3) with N={n}, got {k.shape}")
    if not np.isfinite(k).all():
        raise CaptureError("intrinsics contain a non-finite value")
    if not np.allclose(k[:, 2], [0.0, 0.0, 1.0]) or (k[:, 0, 0] <= 0).any() or (k[:, 1, 1] <= 0).any():
        raise CaptureError("intrinsics must be pinhole matrices [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    t = np.asarray(poses, dtype=np.float64)
    if t.shape != (n, 4, 4):
        raise CaptureError(f"poses must be camera-to-world (N, 4, 4) with N={n}, got {t.shape}")
    if not np.isfinite(t).all():
        raise CaptureError("poses contain a non-finite value")
    rot = t[:, :3, :3]
    # Real trackers store slightly non-orthonormal rotations (7-Scenes: up to 4e-4); accept 1e-2.
    if not np.allclose(rot @ np.swapaxes(rot, 1, 2), np.eye(3), atol=1e-2) or not np.allclose(t[:, 3], [0, 0, 0, 1]):
        raise CaptureError("poses must be (near-)rigid camera-to-world transforms [R | t; 0 0 0 1]")
    return d, np.ascontiguousarray(k), t


def _world_to_camera(poses: np.ndarray) -> np.ndarray:
    """Invert camera-to-world transforms (N, 4, 4) exactly (not by transposing a nearly-rigid R)."""
    return np.linalg.inv(poses)


def sample_points(depths, intrinsics, poses, *, n_points: int = DEFAULT_N_POINTS, seed: int = 0) -> FramePoints:
    """Back-project up to ``n_points`` random valid pixels of every frame into world coordinates.

    Args:
        depths: (N, H, W) z-depth in metres, 0 = invalid.
        intrinsics: (3, 3) shared or (N, 3, 3).
        poses: (N, 4, 4) camera-to-world.
        n_points: points per frame; a frame with fewer valid pixels contributes all of them.
        seed: seed of the per-frame sampling (frame ``i`` uses ``default_rng([seed, i])``).

    Returns:
        A ``FramePoints`` with (N, n, 3) world points, n = ``min(n_points, max valid count)``.
    """
    d, k, t = _check_capture(depths, intrinsics, poses)
    if int(n_points) < 1:
        raise CaptureError(f"n_points must be >= 1, got {n_points}")
    return _sample(d, k, t, int(n_points), int(seed))


def _sample(d: np.ndarray, k: np.ndarray, t: np.ndarray, n_points: int, seed: int) -> FramePoints:
    n_frames, _, w = d.shape
    flat = d.reshape(n_frames, -1)
    chosen = []
    for i in range(n_frames):
        idx = np.flatnonzero(flat[i] > 0)
        if idx.size > n_points:
            idx = np.sort(np.random.default_rng([seed, i]).choice(idx, size=n_points, replace=False))
        chosen.append(idx)
    n = max(1, max(c.size for c in chosen))
    pts = np.zeros((n_frames, n, 3))
    valid = np.zeros((n_frames, n), dtype=bool)
    for i, idx in enumerate(chosen):
        if idx.size == 0:
            continue
        row, col = np.divmod(idx, w)
        z = flat[i, idx].astype(np.float64)
        pix = np.stack([col, row, np.ones_like(col)], axis=0).astype(np.float64)
        cam = (np.linalg.inv(k[i]) @ pix) * z  # (3, m)
        pts[i, : idx.size] = (t[i, :3, :3] @ cam).T + t[i, :3, 3]
        valid[i, : idx.size] = True
    return FramePoints(points=pts, valid=valid)


def covisible_mask(points: np.ndarray, valid: np.ndarray, depths: np.ndarray, intrinsics: np.ndarray,
                   world_to_cam: np.ndarray, delta: float) -> np.ndarray:
    """Per-point covisibility test of Eq. 1 from A point sets into B target frames.

    Args:
        points: (A, n, 3) world points; valid: (A, n) bool.
        depths: (B, H, W) target depth maps (metres, 0 = invalid).
        intrinsics: (B, 3, 3); world_to_cam: (B, 4, 4) target extrinsics.
        delta: depth tolerance in metres.

    Returns:
        (A, B, n) bool: point ``p`` of set ``a`` lies in ``C_{a->b}``.
    """
    _, h, w = depths.shape
    # One 3x4 projection per target, K [R | t]; K's last row is (0, 0, 1), so the third output is z.
    proj = intrinsics @ world_to_cam[:, :3, :]  # (B, 3, 4)
    homog = np.concatenate([points, np.ones(points.shape[:2] + (1,))], axis=2)  # (A, n, 4)
    pix = np.matmul(homog[:, None], np.swapaxes(proj, 1, 2)[None])  # (A, B, n, 3)
    z = pix[..., 2]
    front = z > 1e-9
    zs = np.where(front, z, 1.0)
    col = np.floor(pix[..., 0] / zs + 0.5)
    row = np.floor(pix[..., 1] / zs + 0.5)
    inside = front & (col >= 0) & (col <= w - 1) & (row >= 0) & (row <= h - 1) & valid[:, None, :]
    ci = np.where(inside, col, 0).astype(np.intp)
    ri = np.where(inside, row, 0).astype(np.intp)
    bi = np.broadcast_to(np.arange(depths.shape[0])[None, :, None], ci.shape)
    target = depths[bi, ri, ci]
    return inside & (target > 0) & (np.abs(z - target) <= delta)


def directional_covisibility(points: np.ndarray, valid: np.ndarray, depths: np.ndarray, intrinsics: np.ndarray,
                             world_to_cam: np.ndarray, delta: float) -> np.ndarray:
    """``c_{a->b} = |C_{a->b}| / |P_a|`` as an (A, B) matrix (0 where ``|P_a| = 0``); arguments as ``covisible_mask``."""
    hits = covisible_mask(points, valid, depths, intrinsics, world_to_cam, delta).sum(axis=2)
    counts = valid.sum(axis=1)[:, None]
    return np.where(counts > 0, hits / np.maximum(counts, 1), 0.0)


def temporal_weight(gap, lam: float = DEFAULT_LAMBDA, tau: float = DEFAULT_TAU) -> np.ndarray:
    """The temporal factor of Eq. 1, ``lam + (1 - lam) exp(-|gap| / tau)``."""
    return lam + (1.0 - lam) * np.exp(-np.abs(np.asarray(gap, dtype=np.float64)) / tau)


def similarity(c_ij, c_ji, gap, lam: float = DEFAULT_LAMBDA, tau: float = DEFAULT_TAU, eps: float = EPS) -> np.ndarray:
    """Eq. 1: harmonic combination of the two directional covisibilities times the temporal weight.

    Example:
        >>> float(similarity(0.5, 1.0, 0, lam=0.5, tau=10.0))  # 2*0.5*1/1.5 = 2/3, gap 0 -> weight 1
        0.6666666666666666
    """
    c_ij = np.asarray(c_ij, dtype=np.float64)
    c_ji = np.asarray(c_ji, dtype=np.float64)
    harmonic = 2.0 * c_ij * c_ji / np.maximum(c_ij + c_ji, eps)
    return harmonic * temporal_weight(gap, lam, tau)


def _check_params(delta, lam, tau, threshold, eps) -> None:
    if not (np.isfinite(delta) and delta >= 0):
        raise CaptureError(f"delta must be a finite depth tolerance >= 0 m, got {delta}")
    if not (np.isfinite(lam) and 0.0 <= lam <= 1.0):
        raise CaptureError(f"lam must be in [0, 1], got {lam}")
    if not (np.isfinite(tau) and tau > 0):
        raise CaptureError(f"tau must be > 0 frames, got {tau}")
    if not np.isfinite(threshold):
        raise CaptureError(f"threshold must be finite, got {threshold}")
    if not (np.isfinite(eps) and eps > 0):
        raise CaptureError(f"eps must be > 0, got {eps}")


def similarity_matrix(depths, intrinsics, poses, *, delta: float = DEFAULT_DELTA_M, lam: float = DEFAULT_LAMBDA,
                      tau: float = DEFAULT_TAU, eps: float = EPS, n_points: int = DEFAULT_N_POINTS,
                      seed: int = 0, chunk: int = 16) -> np.ndarray:
    """The full (N, N) matrix of Eq. 1 similarities (symmetric, for analysis and tests).

    Costs N^2 n projections; ``select_keyframes`` never builds it. Arguments as ``select_keyframes``.
    """
    _check_params(delta, lam, tau, 0.0, eps)
    d, k, t = _check_capture(depths, intrinsics, poses)
    fp = _sample(d, k, t, int(n_points), int(seed))
    w2c = _world_to_camera(t)
    n = d.shape[0]
    c = np.zeros((n, n))
    for a in range(0, n, chunk):
        sl = slice(a, min(n, a + chunk))
        c[sl] = directional_covisibility(fp.points[sl], fp.valid[sl], d, k, w2c, delta)
    idx = np.arange(n)
    return similarity(c, c.T, idx[:, None] - idx[None, :], lam, tau, eps)


def select_keyframes(depths, intrinsics, poses, *, delta: float = DEFAULT_DELTA_M, lam: float = DEFAULT_LAMBDA,
                     tau: float = DEFAULT_TAU, threshold: float = DEFAULT_THRESHOLD, eps: float = EPS,
                     n_points: int = DEFAULT_N_POINTS, seed: int = 0) -> list[int]:
    """Geometry-aware keyframes by the paper's Eq. 1 and temporal traversal.

    Args:
        depths: (N, H, W) z-depth in metres, 0 = invalid.
        intrinsics: (3, 3) shared or (N, 3, 3) pinhole matrices.
        poses: (N, 4, 4) camera-to-world.
        delta: depth tolerance of the covisibility test (m).
        lam: temporal weight floor lambda in [0, 1] (1 = no temporal term).
        tau: temporal decay length (frames of the given sequence).
        threshold: a frame is kept when ``s(i, k) < threshold`` for every keyframe ``k`` so far.
        eps: epsilon of the harmonic-mean denominator.
        n_points: sampled points per frame.
        seed: sampling seed.

    Returns:
        Sorted unique frame indices, starting with 0.

    Raises:
        CaptureError: malformed arrays or parameters.

    Example:
        >>> depth = np.full((3, 4, 4), 2.0)            # three identical views of a wall at 2 m
        >>> K = np.array([[4.0, 0, 1.5], [0, 4.0, 1.5], [0, 0, 1]])
        >>> select_keyframes(depth, K, np.stack([np.eye(4)] * 3))
        [0]
    """
    _check_params(delta, lam, tau, threshold, eps)
    d, k, t = _check_capture(depths, intrinsics, poses)
    if int(n_points) < 1:
        raise CaptureError(f"n_points must be >= 1, got {n_points}")
    fp = _sample(d, k, t, int(n_points), int(seed))
    w2c = _world_to_camera(t)
    keep = [0]
    for i in range(1, d.shape[0]):
        kk = np.asarray(keep)
        c_ik = directional_covisibility(fp.points[i : i + 1], fp.valid[i : i + 1], d[kk], k[kk], w2c[kk], delta)[0]
        c_ki = directional_covisibility(fp.points[kk], fp.valid[kk], d[i : i + 1], k[i : i + 1], w2c[i : i + 1], delta)[:, 0]
        s = similarity(c_ik, c_ki, i - kk, lam, tau, eps)
        if (s < threshold).all():
            keep.append(i)
    return keep


def uniform_keyframes(n_frames: int, k: int) -> list[int]:
    """Temporal uniform sampling, the ablation baseline: ``k`` indices evenly spread over ``[0, n_frames - 1]``.

    Indices are ``round(j (n_frames - 1) / (k - 1))`` for ``j = 0..k-1`` (both ends included; ``k = 1``
    gives ``[0]``), so they are sorted, unique and start at 0.

    Example:
        >>> uniform_keyframes(10, 4)
        [0, 3, 6, 9]
    """
    n_frames, k = int(n_frames), int(k)
    if n_frames < 1:
        raise CaptureError(f"n_frames must be >= 1, got {n_frames}")
    if not 1 <= k <= n_frames:
        raise CaptureError(f"k must be in [1, n_frames={n_frames}], got {k}")
    if k == 1:
        return [0]
    return [int(x) for x in np.floor(np.arange(k) * (n_frames - 1) / (k - 1) + 0.5)]


@dataclass(frozen=True)
class Coverage:
    """How well a keyframe set covers a capture.

    Attributes:
        mean: fraction of all frames' sampled points covisible with at least one keyframe.
        worst: smallest per-frame covered fraction.
        per_frame: (N,) covered fraction of every frame (frames without valid depth count as 1).
    """

    mean: float
    worst: float
    per_frame: np.ndarray


class CoverageIndex:
    """Precomputed per-point covisibility of every frame's samples with every candidate keyframe.

    Column ``k`` (which sampled points of all frames are covisible with frame ``k``) is computed once on
    first use and cached bit-packed, so sweeping many keyframe sets costs one OR per keyframe.

    Args:
        depths, intrinsics, poses: the capture, as in ``select_keyframes``.
        delta: depth tolerance (m); n_points, seed: the point sampling.
    """

    def __init__(self, depths, intrinsics, poses, *, delta: float = DEFAULT_DELTA_M,
                 n_points: int = DEFAULT_N_POINTS, seed: int = 0) -> None:
        _check_params(delta, 0.5, 1.0, 0.0, 1.0)
        self._d, self._k, t = _check_capture(depths, intrinsics, poses)
        self._w2c = _world_to_camera(t)
        self._fp = _sample(self._d, self._k, t, int(n_points), int(seed))
        self.delta = float(delta)
        self._cols: dict[int, np.ndarray] = {}
        self._counts = self._fp.counts

    @property
    def n_frames(self) -> int:
        return self._d.shape[0]

    def _column(self, k: int) -> np.ndarray:
        col = self._cols.get(k)
        if col is None:
            m = covisible_mask(self._fp.points, self._fp.valid, self._d[k : k + 1], self._k[k : k + 1],
                               self._w2c[k : k + 1], self.delta)[:, 0]
            col = np.packbits(m, axis=1)
            self._cols[k] = col
        return col

    def evaluate(self, keyframes) -> Coverage:
        """Coverage of a keyframe set (indices into the capture)."""
        kf = sorted({int(x) for x in keyframes})
        if not kf or kf[0] < 0 or kf[-1] >= self.n_frames:
            raise CaptureError(f"keyframes must be a non-empty set of indices in [0, {self.n_frames - 1}]")
        acc = self._column(kf[0]).copy()
        for k in kf[1:]:
            acc |= self._column(k)
        hits = np.unpackbits(acc, axis=1, count=self._fp.valid.shape[1]).sum(axis=1)
        counts = self._counts
        per_frame = np.where(counts > 0, hits / np.maximum(counts, 1), 1.0)
        return Coverage(mean=float(hits.sum() / max(counts.sum(), 1)), worst=float(per_frame.min()),
                        per_frame=per_frame)


def coverage(depths, intrinsics, poses, keyframes, *, delta: float = DEFAULT_DELTA_M,
             n_points: int = DEFAULT_N_POINTS, seed: int = 0) -> Coverage:
    """One-shot ``CoverageIndex(...).evaluate(keyframes)``."""
    return CoverageIndex(depths, intrinsics, poses, delta=delta, n_points=n_points, seed=seed).evaluate(keyframes)
