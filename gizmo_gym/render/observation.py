"""The GizmoAct graphical observation (paper Sec. 2.3.2, Fig. 3a): ``ObservationRenderer``.

One renderer per task. At construction it keeps the static data of the task — the scene point cloud
(sorted once by Morton code), the asset mesh (canonical unit box), the capture frames — and uploads the
asset once. Each call of :meth:`ObservationRenderer.render_views` changes only per-step uniforms (the
asset's model matrix, the camera of each orthographic view), renders every image of the observation
as a tile of one framebuffer, and reads it back once.

Images (every one exactly ``image_size x image_size`` uint8 RGB, caption drawn in the top-left corner
unless ``draw_captions`` is off):
    * ``"main k: input"`` — capture frame ``k`` resized and letterboxed (aspect kept, centred, black bars).
    * ``"main k: render"`` / ``"aux k: render"`` — the overlay from capture camera ``k`` (its intrinsics
      scaled exactly like the letterboxed input, so both images of a pair align pixel for pixel):
      point-cloud splats, the asset at the current pose (flat Lambert shading, vertex colours when
      present), the yellow 3D box wireframe, the gizmo (red / green / blue = local x / y / z, arrows with
      letters, drawn over everything) and the occlusion cue (asset pixels that lie clearly behind the
      cloud from that camera, by more than :meth:`ObservationRenderer.occlusion_tolerance`, show the
      cloud under a semi-transparent green layer).
    * ``"ortho +x"`` etc. — orthographic overlay looking at the box from its ``+x`` side (the camera sits
      on the local +x axis and looks along -x), framed on the two visible box extents with a margin;
      the cloud is cropped to the box grown by ``crop_margin * max(size)`` on every side.
    * ``"asset +x"`` … ``"asset -z"`` — ``permute_axis`` mode: the asset alone along the six signed
      local axes, with its gizmo.

``draw_asset=False`` leaves the asset (and with it the occlusion cue) out of the overlay renders (main,
aux, orthographic): they show the cloud, the box and the gizmo. ``draw_gizmo=False`` leaves the gizmo
arrows and letters out of them (the box stays). The ``"asset ..."`` views draw both either way.

Image "up" in the orthographic views: local +z for the ±x and ±y views, local +y for the ±z views
(listed in ``ORTHO_UP``); the caption names the right and up axes.

Cloud splatting: ``cloud_splat="cpu"`` splats with compiled numba code (fastest on llvmpipe, where GL
points cost per-point setup), ``"gl"`` draws GL_POINTS (fastest on a GPU); ``"auto"`` picks by the
GL renderer string. The point-cloud layers of the capture cameras never change during a task, so they
are rendered once and cached on the GPU.

Orthographic views on the CPU path: they look along the box's own axes, so the asset in them is the
canonical asset under an axis-aligned scaling. Its colour / normal / height G-buffer is rendered once per
task and axis and resampled each step (:mod:`~gizmo_gym.render.canonical`), composited with the CPU
splat of the cropped cloud, the occlusion cue and the GL-drawn box and gizmo; GL rasterises the asset
only in the perspective views. Without the asset an orthographic view composites an empty G-buffer (none
is baked). On the ``"gl"`` path every view is drawn by GL.

The finished images of the last rendered state are kept by caption: rendering the same state again
(``switch_obs`` leaves it unchanged, so the main pair repeats) reuses them.

Layout: this module checks the inputs and runs one call; :mod:`~gizmo_gym.render.compose` plans the
tiles and finishes them on the CPU, :mod:`~gizmo_gym.render.gl_passes` owns the GL objects and passes.
"""

from __future__ import annotations

import numpy as np

from gizmo_gym.errors import RenderError
from gizmo_gym.pose import PoseState, as_pose
from gizmo_gym.render.camera import Camera, OrthoCamera
from gizmo_gym.render.canonical import (
    CANONICAL_HALF_WIDTH,
    MAX_CANONICAL_RESOLUTION,
    ORTHO_UP,
    CanonicalView,
    canonical_resolution,
    ortho_view_camera,
    signed_axis,
)
from gizmo_gym.render.compose import Tile, assemble, finish_tile, ortho_crop, pending, plan_tiles
from gizmo_gym.render.context import context_generation
from gizmo_gym.render.gl_passes import ObservationGL
from gizmo_gym.render.overlay import draw_caption
from gizmo_gym.render.splat import estimate_point_spacing, morton_order, splat_points

__all__ = ["ObservationRenderer", "ORTHO_UP", "PERMUTE_AXIS_VIEWS", "RENDER_MODES"]

RENDER_MODES = ("default", "permute_axis")
#: The six asset-only views of ``permute_axis`` mode, in order.
PERMUTE_AXIS_VIEWS = ("+x", "-x", "+y", "-y", "+z", "-z")
#: Default splat radius in units of the cloud's median nearest-neighbour spacing: splats of
#: neighbouring points just overlap, so a sampled surface shows no holes between them.
POINT_RADIUS_SPACING = 0.6


def _is_closed_outward(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """True when the mesh is watertight, consistently wound and encloses positive volume (outward)."""
    import trimesh

    try:
        m = trimesh.Trimesh(vertices=vertices, faces=faces, process=False, validate=False)
        return bool(m.is_watertight and m.is_winding_consistent and m.volume > 0)
    except Exception:  # a degenerate mesh: draw both sides
        return False


def _checked_cloud(scene_points, scene_colors) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(scene_points, dtype=np.float64)
    cols = np.asarray(scene_colors)
    if pts.ndim != 2 or pts.shape[1] != 3 or cols.shape != pts.shape or not np.isfinite(pts).all():
        raise RenderError(f"scene_points must be finite (N, 3) with scene_colors (N, 3); got {pts.shape}, {cols.shape}")
    return pts, cols


def _checked_asset(asset_vertices, asset_faces, asset_vertex_colors) -> tuple[np.ndarray, np.ndarray]:
    verts = np.asarray(asset_vertices, dtype=np.float64)
    faces = np.asarray(asset_faces)
    if verts.ndim != 2 or verts.shape[1] != 3 or not np.isfinite(verts).all() or len(verts) == 0:
        raise RenderError(f"asset_vertices must be finite (V, 3), got {verts.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer) or len(faces) == 0:
        raise RenderError(f"asset_faces must be a non-empty integer (F, 3) array, got {faces.dtype} {faces.shape}")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise RenderError("asset_faces index outside the vertex array")
    if asset_vertex_colors is not None and np.asarray(asset_vertex_colors).shape != verts.shape:
        raise RenderError("asset_vertex_colors must be (V, 3) like asset_vertices")
    return verts, faces


def _letterboxed_frames(frames, size: int) -> list[tuple[Camera, tuple[int, int, int, int], np.ndarray]]:
    """``(camera scaled to size, letterbox box, rgb)`` of each ``(rgb, K, cam_to_world)`` frame."""
    out = []
    for k, fr in enumerate(frames):
        try:
            rgb, K, pose = fr
        except (TypeError, ValueError):
            raise RenderError(f"frames[{k}] must be (rgb, K, cam_to_world)") from None
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise RenderError(f"frames[{k}] rgb must be uint8 (h, w, 3), got {rgb.dtype} {rgb.shape}")
        cam, box = Camera(K, pose, rgb.shape[1], rgb.shape[0]).scaled_to(size)
        out.append((cam, box, rgb))
    return out


class ObservationRenderer:
    """Renders every image of a GizmoAct observation for one task.

    Args:
        scene_points: (N, 3) float world points of the scene cloud (m).
        scene_colors: (N, 3) uint8 colours.
        asset_vertices: (V, 3) float canonical asset vertices (axis-aligned unit box centred at 0).
        asset_faces: (F, 3) int triangles.
        asset_vertex_colors: (V, 3) uint8 or None (then ``asset_color``).
        frames: capture frames, a list of ``(rgb uint8 (h, w, 3), K (3, 3) for that resolution,
            cam_to_world (4, 4))``.
        image_size: side of every returned image (px).
        point_radius: splat radius (m); default ``POINT_RADIUS_SPACING`` (0.6) x the cloud's median
            nearest-neighbour spacing.
        sort_points: sort the cloud by Morton code once (cache locality); off only for baselines.
        cloud_splat: ``"auto"`` | ``"cpu"`` | ``"gl"`` (see the module docstring).
        cache_static_layers: keep the capture cameras' cloud layers between calls.
        asset_color: (3,) uint8 asset colour without vertex colours.
        background: (3,) uint8 colour of empty render pixels.
        ortho_margin: margin around the box in orthographic views, as a fraction of the larger visible
            extent on each side.
        crop_margin: the cloud in orthographic views is cropped to the box grown by
            ``crop_margin * max(size)`` on every side.
        occlusion_alpha: opacity of the green occlusion layer.
        occlusion_tolerance: floor (m) of the occlusion tolerance: the cloud must be at least this much
            nearer than the asset surface to show the green cue.
        occlusion_rel_tolerance: the tolerance grows to this fraction of the box's depth extent along
            the view (its size along the axis of an orthographic view).
        occlusion_spacing_tolerance: ... and to this many point radii (a splat square on a surface
            inclined at up to atan of this value stays within the tolerance of that surface).
            The tolerance is a distance from the asset surface along its normal; along the view ray it
            is ``tolerance / cos(normal, view)``, at most ``occlusion_slope_cap`` x the depth extent.
        occlusion_color: (3,) uint8 colour of the occlusion layer.
        cull_back_faces: skip triangles facing away from the camera (about 2x faster on llvmpipe).
            Only correct for a closed, consistently outward-wound mesh; None = decide by checking that.
        draw_asset: draw the asset (and the occlusion cue) in the overlay renders; the ``"asset ..."``
            views of ``permute_axis`` mode always show it.
        draw_gizmo: draw the gizmo arrows and letters in the overlay renders (the box always); the
            ``"asset ..."`` views always show it.
        draw_captions: draw each image's caption into it (``render_views`` returns the captions anyway).

    Raises:
        RenderError: for inconsistent shapes or no EGL context.
    """

    def __init__(
        self,
        scene_points,
        scene_colors,
        asset_vertices,
        asset_faces,
        asset_vertex_colors=None,
        frames=(),
        image_size: int = 448,
        *,
        point_radius: float | None = None,
        sort_points: bool = True,
        cloud_splat: str = "auto",
        cache_static_layers: bool = True,
        asset_color=(200, 200, 212),
        background=(20, 20, 20),
        ortho_margin: float = 0.15,
        crop_margin: float = 0.25,
        occlusion_alpha: float = 0.45,
        occlusion_tolerance: float = 0.005,
        occlusion_rel_tolerance: float = 0.1,
        occlusion_spacing_tolerance: float = 2.0,
        occlusion_slope_cap: float = 0.5,
        occlusion_color=(0, 255, 0),
        cull_back_faces: bool | None = None,
        draw_asset: bool = True,
        draw_gizmo: bool = True,
        draw_captions: bool = True,
    ):
        pts, cols = _checked_cloud(scene_points, scene_colors)
        verts, faces = _checked_asset(asset_vertices, asset_faces, asset_vertex_colors)
        if int(image_size) != image_size or not 32 <= image_size <= 4096:
            raise RenderError(f"image_size must be an integer in [32, 4096], got {image_size}")
        if cloud_splat not in ("auto", "cpu", "gl"):
            raise RenderError(f"cloud_splat must be 'auto', 'cpu' or 'gl', got {cloud_splat!r}")
        self.image_size = S = int(image_size)

        if sort_points and len(pts):
            order = morton_order(pts)
            pts, cols = pts[order], cols[order]
        self._points = np.ascontiguousarray(pts, dtype=np.float32)
        self._colors = np.ascontiguousarray(cols, dtype=np.uint8)
        self.point_radius = float(point_radius) if point_radius is not None else POINT_RADIUS_SPACING * estimate_point_spacing(pts)
        if not (np.isfinite(self.point_radius) and self.point_radius > 0):
            raise RenderError(f"point_radius must be positive, got {self.point_radius}")

        if asset_vertex_colors is not None:
            vcol = np.asarray(asset_vertex_colors, dtype=np.float32) / 255.0
        else:
            vcol = np.broadcast_to(np.asarray(asset_color, dtype=np.float32) / 255.0, verts.shape)
        self._asset_vbo_data = np.hstack([verts.astype(np.float32), vcol, np.zeros((len(verts), 1), np.float32)])
        self._asset_faces = np.ascontiguousarray(faces, dtype=np.int32)
        self._vertex_colors = asset_vertex_colors is not None
        self._asset_color = tuple(float(c) / 255.0 for c in np.asarray(asset_color, dtype=np.float64).reshape(3))
        self.cull_back_faces = _is_closed_outward(verts, faces) if cull_back_faces is None else bool(cull_back_faces)

        self.frames = _letterboxed_frames(frames, S)
        self._input_cache: dict[int, np.ndarray] = {}
        self._options = dict(
            background=np.asarray(background, dtype=np.float32) / 255.0,
            occ_color=tuple(float(c) / 255.0 for c in occlusion_color) + (float(occlusion_alpha),),
            occ_tol=float(occlusion_tolerance),
            occ_rel=float(occlusion_rel_tolerance),
            occ_spacing=float(occlusion_spacing_tolerance),
            occ_cap=float(occlusion_slope_cap),
        )
        if min(self._options["occ_tol"], self._options["occ_rel"], self._options["occ_spacing"], self._options["occ_cap"]) < 0:
            raise RenderError("occlusion tolerances must be >= 0")
        self.ortho_margin, self.crop_margin = float(ortho_margin), float(crop_margin)
        self.cache_static_layers = bool(cache_static_layers)
        self.draw_asset, self.draw_gizmo, self.draw_captions = bool(draw_asset), bool(draw_gizmo), bool(draw_captions)
        self._cloud_splat = cloud_splat
        self._bg_rgba = np.array(list(np.asarray(background, dtype=np.uint8)) + [255], dtype=np.uint8)
        self._gl: ObservationGL | None = None
        # canonical G-buffers of the orthographic views (CPU arrays: they survive a context release)
        self._canonical: dict[str, CanonicalView] = {}
        self._canon_res = min(MAX_CANONICAL_RESOLUTION, canonical_resolution(S, self.ortho_margin, CANONICAL_HALF_WIDTH))
        # the finished tiles of the last rendered state, by caption (the env may render a state twice)
        self._tile_cache: tuple[bytes, dict[str, np.ndarray]] = (b"", {})

    # ------------------------------------------------------------------ cameras and inputs
    def main_camera(self, k: int) -> Camera:
        """Capture camera ``k`` rescaled and letterboxed to ``image_size`` (the render's camera)."""
        self._check_frame(k)
        return self.frames[k][0]

    def _check_frame(self, k) -> int:
        if not isinstance(k, (int, np.integer)) or not 0 <= k < len(self.frames):
            raise RenderError(f"frame index {k!r} out of range: this task has {len(self.frames)} frames")
        return int(k)

    def input_image(self, k: int) -> np.ndarray:
        """Capture frame ``k`` resized and letterboxed to ``image_size`` (no caption)."""
        k = self._check_frame(k)
        from PIL import Image

        cam, (x0, y0, nw, nh), rgb = self.frames[k]
        out = np.zeros((self.image_size, self.image_size, 3), np.uint8)
        out[y0 : y0 + nh, x0 : x0 + nw] = np.asarray(Image.fromarray(rgb).resize((nw, nh), Image.BILINEAR))
        return out

    def ortho_camera(self, state: PoseState, axis: str) -> OrthoCamera:
        """The orthographic camera of view ``axis`` ("+x", "-y", …) for ``state`` (see the module docs)."""
        return ortho_view_camera(state, axis, self.image_size, self.ortho_margin, self.crop_margin)

    # ------------------------------------------------------------------ rendering
    def render_views(self, state, *, mode: str = "default", main_frames=(0,), aux_frames=(), ortho_axes=("x", "y", "z")):
        """Render every image of one observation.

        Args:
            state: the asset's current :class:`~gizmo_gym.pose.PoseState` (or a ``(p, R, s)`` tuple).
            mode: ``"default"`` (main pairs, aux overlays, orthographic overlays) or ``"permute_axis"``
                (main pairs + six asset-only orthographic views along +x, -x, +y, -y, +z, -z).
            main_frames: capture frame indices of the main views (1 to 4).
            aux_frames: capture frame indices of the auxiliary overlays (default mode only).
            ortho_axes: orthographic overlay views (default mode), e.g. ``("x", "y", "z")`` or ``("-z",)``.

        Returns:
            list of ``(caption, image uint8 (S, S, 3))``, in the order: for each main frame its input
            then its render, then aux renders, then orthographic views. The images are the caller's.

        Raises:
            RenderError: unknown mode or axis, a frame index out of range, no EGL.
        """
        st = as_pose(state)
        if mode not in RENDER_MODES:
            raise RenderError(f"mode must be one of {RENDER_MODES}, got {mode!r}")
        main = [self._check_frame(k) for k in main_frames]
        aux = [self._check_frame(k) for k in aux_frames] if mode == "default" else []
        axes = [signed_axis(a) for a in ortho_axes] if mode == "default" else list(PERMUTE_AXIS_VIEWS)
        gl = self._ensure_gl()
        tiles = plan_tiles(
            st, [(k, self.frames[k][0]) for k in main], [(k, self.frames[k][0]) for k in aux],
            [(a, self.ortho_camera(st, a)) for a in axes], asset_only=mode == "permute_axis", composite=gl.splat == "cpu",
            draw_asset=self.draw_asset, draw_gizmo=self.draw_gizmo,
        )
        # tiles already rendered for exactly this state (same pose bytes) are reused as they are
        key = st.center.tobytes() + st.rotation.tobytes() + st.size.tobytes()
        if self._tile_cache[0] != key:
            self._tile_cache = (key, {})
        done = self._tile_cache[1]
        todo = pending(tiles, done)
        if todo:
            self._draw(gl, st, todo, done)
        for k in main:
            if k not in self._input_cache:
                img = self.input_image(k)
                self._input_cache[k] = draw_caption(img, f"main {k}: input") if self.draw_captions else img
        return assemble(main, tiles, self._input_cache, done)

    def _draw(self, gl: ObservationGL, st: PoseState, todo: list[Tile], done: dict) -> None:
        """Render ``todo`` (one GL strip, then the CPU composites) into ``done`` by caption."""
        layers, clouds = self._cloud_layers(gl, st, todo)
        canon = {t.axis: self._canonical_view(gl, t.axis) for t in todo if t.composite and t.draw_asset}
        for t in todo:
            t.occlusion = self.occlusion_tolerance(st, t.camera)
        o = self._options
        strip, labels = gl.draw_strip(todo, layers, st, background=o["background"], occ_color=o["occ_color"],
                                      cull_back_faces=self.cull_back_faces)
        occ_rgb = np.asarray(o["occ_color"][:3]) * 255.0
        for i, (t, cloud) in enumerate(zip(todo, clouds)):
            done[t.caption] = finish_tile(t, strip, i * self.image_size, labels[i], st, canonical=canon.get(t.axis),
                                          cloud=cloud, background=self._bg_rgba[:3], occ_color=occ_rgb, occ_alpha=o["occ_color"][3],
                                          caption=self.draw_captions)

    def _cloud_layers(self, gl: ObservationGL, st: PoseState, todo: list[Tile]) -> tuple[list, list]:
        """Per tile: its GL cloud layer (or None) and its CPU splat (composite tiles, or None).

        The capture cameras' layers are cached; the orthographic views' are splatted from one crop.
        """
        crop = None
        if any(t.layer is not None and t.layer[0] == "ortho" for t in todo) and len(self._points):
            crop = ortho_crop(self._points, st, self.crop_margin)
        layers, clouds, scratch = [], [], 0
        for t in todo:
            layer = cloud = None
            if t.layer is not None and t.layer[0] == "frame":
                k = t.layer[1]
                layer = gl.frame_layer(k, self.frames[k][0], self.point_radius, self.cache_static_layers)
            elif t.layer is not None and t.composite:
                if crop is not None and len(crop):
                    cloud = splat_points(self._points, self._colors, t.camera, indices=crop, point_radius=self.point_radius)
            elif t.layer is not None:
                layer = gl.scratch_layer(scratch)
                scratch += 1
                gl.fill_layer(layer, t.camera, self.point_radius, crop if crop is not None else np.zeros(0, np.int64))
            layers.append(layer)
            clouds.append(cloud)
        return layers, clouds

    def _canonical_view(self, gl: ObservationGL, axis: str) -> CanonicalView:
        """The G-buffer of view ``axis`` at unit size (rendered on first use, then kept for the task)."""
        view = self._canonical.get(axis)
        if view is None:
            view = self._canonical[axis] = gl.bake_canonical(axis, self._canon_res, self.cull_back_faces)
        return view

    def _ensure_gl(self) -> ObservationGL:
        if self._gl is None or self._gl.generation != context_generation():
            self._gl = ObservationGL(self.image_size, self._asset_vbo_data, self._asset_faces, self._vertex_colors,
                                     self._asset_color, self._points, self._colors, self._bg_rgba, self._cloud_splat)
        return self._gl

    def occlusion_tolerance(self, state: PoseState, camera) -> tuple[float, float]:
        """How far (m) in front of the asset surface the cloud must be to show the occlusion cue.

        Returns ``(tol, cap)``: a cloud point counts as in front of an asset pixel when it is nearer than
        the surface by more than ``min(tol / cos(theta), cap)`` along the view ray, ``theta`` the angle
        between the surface normal and the view direction (so ``tol`` is a distance from the surface):

            * ``tol = max(occlusion_tolerance, occlusion_rel_tolerance * extent,
              occlusion_spacing_tolerance * point_radius)``;
            * ``cap = max(tol, occlusion_slope_cap * extent)``;

        with ``extent`` the box's depth extent along the viewing direction through its centre
        (``sum_i s_i |d . R e_i|``; its size along the axis in an orthographic view). The object's own
        points (depth noise, a slightly different shape, splats on steep walls seen edge-on) then do not
        mark an asset lying on them, while anything clearly in front still does.
        """
        st = as_pose(state)
        if isinstance(camera, OrthoCamera):
            d = camera.cam_to_world[:3, 2]
        else:
            d = st.center - camera.position
            n = float(np.linalg.norm(d))
            d = d / n if n > 0 else camera.cam_to_world[:3, 2]
        extent = float(np.abs(d @ st.rotation) @ st.size)
        o = self._options
        tol = max(o["occ_tol"], o["occ_rel"] * extent, o["occ_spacing"] * self.point_radius)
        return tol, max(tol, o["occ_cap"] * extent)

    def release(self) -> None:
        """Free this renderer's GPU objects (the shared context stays; see ``release_context``)."""
        gl, self._gl = self._gl, None
        if gl is not None and gl.generation == context_generation():
            gl.release()

    def __enter__(self) -> "ObservationRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
