"""The GizmoAct graphical observation (paper Sec. 2.3.2, Fig. 3a): ``ObservationRenderer``.

One renderer per task. At construction it keeps the static data of the task — the scene point cloud
(sorted once by Morton code), the asset mesh (canonical unit box), the capture frames — and uploads the
asset once. Each call of :meth:`ObservationRenderer.render_views` changes only per-step uniforms (the
asset's model matrix, the camera of each orthographic view), renders every image of the observation
as a tile of one framebuffer, and reads it back once.

Images (every one exactly ``image_size x image_size`` uint8 RGB, caption drawn in the top-left corner):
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
only in the perspective views. On the ``"gl"`` path every view is drawn by GL.

The finished images of the last rendered state are kept by caption: rendering the same state again
(``switch_obs`` leaves it unchanged, so the main pair repeats) reuses them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gizmo_gym.errors import RenderError
from gizmo_gym.pose import PoseState, as_pose
from gizmo_gym.render.camera import Camera, OrthoCamera
from gizmo_gym.render.canonical import ORTHO_UP, CanonicalView, canonical_resolution, composite_view, ortho_frame, signed_axis
from gizmo_gym.render.context import context_generation, get_context
from gizmo_gym.render.overlay import box_overlay, draw_caption, draw_labels, gizmo_overlay
from gizmo_gym.render.rgbd import DEFAULT_AMBIENT, DEFAULT_LIGHT_CAM
from gizmo_gym.render.shaders import program
from gizmo_gym.render.splat import MAX_SPLAT_RADIUS_PX, crop_indices, estimate_point_spacing, morton_order, splat_points

__all__ = ["ObservationRenderer", "ORTHO_UP", "PERMUTE_AXIS_VIEWS", "RENDER_MODES"]

RENDER_MODES = ("default", "permute_axis")
#: The six asset-only views of ``permute_axis`` mode, in order.
PERMUTE_AXIS_VIEWS = ("+x", "-x", "+y", "-y", "+z", "-z")
_AMBIENT = DEFAULT_AMBIENT
#: Default splat radius in units of the cloud's median nearest-neighbour spacing: splats of
#: neighbouring points just overlap, so a sampled surface shows no holes between them.
POINT_RADIUS_SPACING = 0.6
#: Gizmo arrow length as a fraction of the box's largest side: the tips reach beyond the box faces
#: (at most half a side from the centre), so each arrow and its letter read outside the box.
GIZMO_LENGTH = 0.75
#: In an orthographic view the arrows are at most this fraction of the view's half width, so the tips
#: and their letters stay inside the frame whatever the box's aspect ratio.
ORTHO_GIZMO_MAX = 0.85
#: Gap (m) between an orthographic camera and the box's bounding sphere grown by the cloud crop
#: margin: the near plane (0.01 m) never clips the cropped cloud.
ORTHO_CAMERA_CLEARANCE_M = 0.05
#: Distance (canonical units) between a canonical G-buffer camera and the unit box's bounding sphere.
CANONICAL_CAMERA_CLEARANCE = 0.1
#: Largest canonical G-buffer side (texels): bounds the texture size and the memory (14 bytes per
#: texel and axis) at very large image sizes.
MAX_CANONICAL_RESOLUTION = 4096
#: GL_POINTS size cap (px): the same largest square, ``2 r + 1`` pixels a side, as the CPU splat.
GL_MAX_POINT_SIZE_PX = 2.0 * MAX_SPLAT_RADIUS_PX + 1.0
#: Vertices (20 bytes each) the overlay buffer holds before it has to grow: a box and a gizmo need ~130.
_FLAT_VBO_VERTICES = 4096
_QUAD = np.array([[-1, -1], [1, -1], [-1, 1], [-1, 1], [1, -1], [1, 1]], dtype=np.float32)


@dataclass
class _Tile:
    caption: str
    camera: object
    layer: tuple | None  # ("frame", k) / ("ortho", axis): which point-cloud layer, or None (asset alone)
    gizmo_len: float
    axis: str | None = None  # signed axis of an orthographic view
    composite: bool = False  # GL draws only the overlay; the CPU composites asset + cloud (canonical.py)


def _is_closed_outward(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """True when the mesh is watertight, consistently wound and encloses positive volume (outward)."""
    import trimesh

    try:
        m = trimesh.Trimesh(vertices=vertices, faces=faces, process=False, validate=False)
        return bool(m.is_watertight and m.is_winding_consistent and m.volume > 0)
    except Exception:  # a degenerate mesh: draw both sides
        return False


_signed = signed_axis
#: Half side (canonical units) of the square a canonical G-buffer covers: the unit box plus 1 % per side.
_CANON_HALF = 0.51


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
        point_radius: splat radius (m); default 0.6 x the cloud's median nearest-neighbour spacing.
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
    ):
        pts = np.asarray(scene_points, dtype=np.float64)
        cols = np.asarray(scene_colors)
        if pts.ndim != 2 or pts.shape[1] != 3 or cols.shape != pts.shape or not np.isfinite(pts).all():
            raise RenderError(f"scene_points must be finite (N, 3) with scene_colors (N, 3); got {pts.shape}, {cols.shape}")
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
        # fewer varyings make llvmpipe's triangle setup cheaper: a uniform colour when there are no vertex colours
        self._mesh_program = "mesh_obs_vc" if asset_vertex_colors is not None else "mesh_obs_uc"
        self._asset_color = tuple(float(c) / 255.0 for c in np.asarray(asset_color, dtype=np.float64).reshape(3))
        self.cull_back_faces = _is_closed_outward(verts, faces) if cull_back_faces is None else bool(cull_back_faces)

        self.frames: list[tuple[Camera, tuple[int, int, int, int], np.ndarray]] = []
        for k, fr in enumerate(frames):
            try:
                rgb, K, pose = fr
            except (TypeError, ValueError):
                raise RenderError(f"frames[{k}] must be (rgb, K, cam_to_world)") from None
            rgb = np.asarray(rgb)
            if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
                raise RenderError(f"frames[{k}] rgb must be uint8 (h, w, 3), got {rgb.dtype} {rgb.shape}")
            cam, box = Camera(K, pose, rgb.shape[1], rgb.shape[0]).scaled_to(S)
            self.frames.append((cam, box, rgb))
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
        self._cloud_splat = cloud_splat
        self._bg_rgba = np.array(list(np.asarray(background, dtype=np.uint8)) + [255], dtype=np.uint8)
        self._gpu: dict | None = None
        self._gen = -1
        # canonical G-buffers of the orthographic views (CPU arrays: they survive a context release)
        self._canonical: dict[str, CanonicalView] = {}
        self._canon_res = min(MAX_CANONICAL_RESOLUTION, canonical_resolution(S, self.ortho_margin, _CANON_HALF))
        # the finished tiles of the last rendered state, by caption (the env may render a state twice)
        self._tile_cache: tuple[bytes, dict[str, np.ndarray]] = (b"", {})

    # ------------------------------------------------------------------ GPU resources
    def _ensure_gpu(self) -> dict:
        if self._gpu is not None and self._gen == context_generation():
            return self._gpu
        ctx = get_context()
        S = self.image_size
        gpu: dict = {"ctx": ctx}
        mesh = program(self._mesh_program)
        gpu["asset_vbo"] = ctx.buffer(self._asset_vbo_data.tobytes())
        gpu["asset_ibo"] = ctx.buffer(self._asset_faces.tobytes())
        layout = [(gpu["asset_vbo"], "3f 3f 4x", "in_pos", "in_color")] if self._mesh_program == "mesh_obs_vc" else [(gpu["asset_vbo"], "3f 16x", "in_pos")]
        gpu["asset_vao"] = ctx.vertex_array(mesh, layout, index_buffer=gpu["asset_ibo"], index_element_size=4)
        gpu["quad_vbo"] = ctx.buffer(_QUAD.tobytes())
        gpu["layer_vao"] = ctx.vertex_array(program("layer"), [(gpu["quad_vbo"], "2f", "in_ndc")])
        gpu["flat_vbo"] = ctx.buffer(reserve=_FLAT_VBO_VERTICES * 20, dynamic=True)
        gpu["flat_vao"] = ctx.vertex_array(program("flat2d"), [(gpu["flat_vbo"], "2f 3f", "in_px", "in_color")])
        splat = self._cloud_splat
        if splat == "auto":
            splat = "cpu" if "llvmpipe" in ctx.info.get("GL_RENDERER", "").lower() or "softpipe" in ctx.info.get("GL_RENDERER", "").lower() else "gl"
        gpu["splat"] = splat
        if splat == "gl" and len(self._points):
            gpu["pts_vbo"] = ctx.buffer(self._points.tobytes())
            gpu["col_vbo"] = ctx.buffer((self._colors.astype(np.float32) / 255.0).tobytes())
            gpu["pts_vao"] = ctx.vertex_array(program("points"), [(gpu["pts_vbo"], "3f", "in_pos"), (gpu["col_vbo"], "3f", "in_color")])
            gpu["layer_fbo_depth"] = ctx.depth_renderbuffer((S, S))
        gpu["frame_layers"] = {}
        gpu["scratch_layers"] = []
        gpu["fbos"] = {}
        self._gpu, self._gen = gpu, context_generation()
        return gpu

    def _new_layer(self, gpu):
        ctx, S = gpu["ctx"], self.image_size
        color = ctx.texture((S, S), 4)
        depth = ctx.texture((S, S), 1, dtype="f4")
        for t in (color, depth):
            t.filter = (0x2600, 0x2600)  # NEAREST
        fbo = ctx.framebuffer(color_attachments=[color, depth], depth_attachment=gpu["layer_fbo_depth"]) if gpu["splat"] == "gl" else None
        # [colour texture, camera-z texture, its framebuffer (GL path), the tile's ready-made RGBA bytes
        # with the background filled in (CPU path: written straight into the output framebuffer)]
        return [color, depth, fbo, None]

    def _fill_layer(self, gpu, layer, camera, indices=None) -> None:
        color, depth, fbo = layer[:3]
        S = self.image_size
        if gpu["splat"] == "cpu" or len(self._points) == 0 or (indices is not None and len(indices) == 0):
            if len(self._points) == 0 or (indices is not None and len(indices) == 0):
                c, d = np.zeros((S, S, 4), np.uint8), np.zeros((S, S), np.float32)
            else:
                c, d = splat_points(self._points, self._colors, camera, indices=indices, point_radius=self.point_radius, gl_rows=True)
            color.write(c.tobytes())
            depth.write(d.tobytes())
            c[d == 0] = self._bg_rgba
            layer[3] = c.tobytes()
            return
        layer[3] = None
        import moderngl

        ctx = gpu["ctx"]
        prog = program("points")
        fbo.use()
        fbo.viewport = (0, 0, self.image_size, self.image_size)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(moderngl.DEPTH_TEST | moderngl.PROGRAM_POINT_SIZE)
        ctx.disable(moderngl.BLEND)
        ctx.depth_func = "<"
        prog["u_vp"].write(camera.gl_view_projection().T.astype("f4").tobytes())
        prog["u_view"].write(camera.world_to_cam.T.astype("f4").tobytes())
        ortho = isinstance(camera, OrthoCamera)
        prog["u_ortho"].value = ortho
        prog["u_radius_px_m"].value = float(self.point_radius * (camera.pixels_per_metre if ortho else camera.K[0, 0]))
        prog["u_max_px"].value = GL_MAX_POINT_SIZE_PX
        if indices is None:
            gpu["pts_vao"].render(moderngl.POINTS)
        else:  # the crop as an index buffer
            ibo = ctx.buffer(np.ascontiguousarray(indices, dtype=np.int32).tobytes())
            vao = ctx.vertex_array(prog, [(gpu["pts_vbo"], "3f", "in_pos"), (gpu["col_vbo"], "3f", "in_color")], index_buffer=ibo, index_element_size=4)
            vao.render(moderngl.POINTS)
            vao.release()
            ibo.release()
        ctx.disable(moderngl.PROGRAM_POINT_SIZE)

    def _frame_layer(self, gpu, k: int):
        layers = gpu["frame_layers"]
        if k not in layers or not self.cache_static_layers:
            if k not in layers:
                layers[k] = self._new_layer(gpu)
            self._fill_layer(gpu, layers[k], self.frames[k][0])
        return layers[k]

    def _framebuffer(self, gpu, n_tiles: int):
        fbo = gpu["fbos"].get(n_tiles)
        if fbo is None:
            ctx, S = gpu["ctx"], self.image_size
            fbo = gpu["fbos"][n_tiles] = ctx.framebuffer(
                color_attachments=[ctx.texture((S * n_tiles, S), 4)], depth_attachment=ctx.depth_renderbuffer((S * n_tiles, S))
            )
        return fbo

    # ------------------------------------------------------------------ cameras
    def ortho_camera(self, state: PoseState, axis: str) -> OrthoCamera:
        """The orthographic camera of view ``axis`` ("+x", "-y", …) for ``state`` (see the module docs)."""
        e, up, right_local = ortho_frame(axis)
        r = state.rotation
        fwd, down, right = -(r @ e), -(r @ up), r @ right_local
        size = state.size
        visible = [size[i] for i in range(3) if e[i] == 0]
        half = 0.5 * max(visible) * (1.0 + 2.0 * self.ortho_margin)
        pad = self.crop_margin * float(size.max())
        dist = 0.5 * float(np.linalg.norm(size)) + pad + ORTHO_CAMERA_CLEARANCE_M
        pose = np.eye(4)
        pose[:3, 0], pose[:3, 1], pose[:3, 2] = right, down, fwd
        pose[:3, 3] = state.center + (r @ e) * dist
        return OrthoCamera(pose, half, self.image_size, self.image_size, near=0.01, far=2.0 * dist + 1.0)

    def _canonical_view(self, gpu, axis: str) -> CanonicalView:
        """The G-buffer of view ``axis`` at unit size (rendered on first use, then kept for the task)."""
        view = self._canonical.get(axis)
        if view is not None:
            return view
        import moderngl

        ctx, R = gpu["ctx"], self._canon_res
        if "canon_fbo" not in gpu:
            color = ctx.texture((R, R), 4)
            geom = ctx.texture((R, R), 4, dtype="f4")
            gpu["canon_fbo"] = ctx.framebuffer(color_attachments=[color, geom], depth_attachment=ctx.depth_renderbuffer((R, R)))
            name = "gbuf_vc" if self._mesh_program == "mesh_obs_vc" else "gbuf_uc"
            layout = [(gpu["asset_vbo"], "3f 3f 4x", "in_pos", "in_color")] if name == "gbuf_vc" else [(gpu["asset_vbo"], "3f 16x", "in_pos")]
            gpu["canon_vao"] = ctx.vertex_array(program(name), layout, index_buffer=gpu["asset_ibo"], index_element_size=4)
            if name == "gbuf_uc":
                program(name)["u_color"].value = self._asset_color
        e, up, right = ortho_frame(axis)
        dist = 0.5 * np.sqrt(3.0) + CANONICAL_CAMERA_CLEARANCE
        pose = np.eye(4)
        pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, -up, -e, e * dist
        cam = OrthoCamera(pose, _CANON_HALF, R, R, near=0.01, far=2.0 * dist + 1.0)
        fbo = gpu["canon_fbo"]
        fbo.use()
        fbo.viewport = (0, 0, R, R)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        prog = gpu["canon_vao"].program
        prog["u_mvp"].write(cam.gl_view_projection().T.astype("f4").tobytes())
        prog["u_mv"].write(cam.world_to_cam.T.astype("f4").tobytes())
        ctx.disable(moderngl.BLEND)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.depth_func = "<"
        if self.cull_back_faces:
            ctx.enable(moderngl.CULL_FACE)
            ctx.cull_face = "back"
        gpu["canon_vao"].render(moderngl.TRIANGLES)
        ctx.disable(moderngl.CULL_FACE | moderngl.DEPTH_TEST)
        color = np.frombuffer(fbo.read(attachment=0, components=4), np.uint8).reshape(R, R, 4)[::-1]
        geom = np.frombuffer(fbo.read(attachment=1, components=4, dtype="f4"), np.float32).reshape(R, R, 4)[::-1]
        # normals as int16 (the composite renormalises, so the scale drops out), height towards the camera
        normal = np.rint(np.clip(geom[..., :3], -1.0, 1.0) * 32767.0).astype(np.int16)
        height = np.where(color[..., 3] > 0, dist - geom[..., 3], 0.0).astype(np.float32)
        view = self._canonical[axis] = CanonicalView(axis, np.ascontiguousarray(color), normal, height, _CANON_HALF)
        return view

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
        import moderngl

        st = as_pose(state)
        if mode not in RENDER_MODES:
            raise RenderError(f"mode must be one of {RENDER_MODES}, got {mode!r}")
        main = [self._check_frame(k) for k in main_frames]
        aux = [self._check_frame(k) for k in aux_frames] if mode == "default" else []
        axes = [_signed(a) for a in ortho_axes] if mode == "default" else list(PERMUTE_AXIS_VIEWS)
        gpu = self._ensure_gpu()
        S = self.image_size
        glen = GIZMO_LENGTH * float(st.size.max())
        composite = gpu["splat"] == "cpu"  # orthographic views from the canonical G-buffers

        # tiles already rendered for exactly this state (same pose bytes) are reused as they are
        key = st.center.tobytes() + st.rotation.tobytes() + st.size.tobytes()
        if self._tile_cache[0] != key:
            self._tile_cache = (key, {})
        done = self._tile_cache[1]

        tiles: list[_Tile] = []
        for k in main:
            tiles.append(_Tile(f"main {k}: render", self.frames[k][0], ("frame", k), glen))
        for k in aux:
            tiles.append(_Tile(f"aux {k}: render", self.frames[k][0], ("frame", k), glen))
        ortho_captions = []
        for a in axes:
            cam = self.ortho_camera(st, a)
            right_vec = ortho_frame(a)[2]
            ri = int(np.argmax(np.abs(right_vec)))
            right = ("+" if right_vec[ri] > 0 else "-") + "xyz"[ri]
            prefix = "ortho" if mode == "default" else "asset"
            cap = f"{prefix} {a} | right {right}, up +{ORTHO_UP[a]}"
            ortho_captions.append(cap)
            layer = ("ortho", a) if mode == "default" else None
            tiles.append(_Tile(cap, cam, layer, min(glen, ORTHO_GIZMO_MAX * cam.half_width), axis=a, composite=composite))
        seen = set()
        todo = []
        for t in tiles:  # each distinct image once, and only if not cached for this state
            if t.caption not in done and t.caption not in seen:
                seen.add(t.caption)
                todo.append(t)

        # point-cloud layers: the capture cameras' are cached; orthographic ones are splatted from one crop
        crop = None
        if any(t.layer is not None and t.layer[0] == "ortho" for t in todo) and len(self._points):
            pad = self.crop_margin * float(st.size.max())
            w2l = np.hstack([st.rotation.T, (-st.rotation.T @ st.center)[:, None]])
            crop = crop_indices(self._points, w2l, 0.5 * st.size + pad)
        layers, clouds = [], []
        scratch_i = 0
        for t in todo:
            layer = cloud = None
            if t.layer is not None and t.layer[0] == "frame":
                layer = self._frame_layer(gpu, t.layer[1])
            elif t.layer is not None and t.composite:
                if crop is not None and len(crop):
                    cloud = splat_points(self._points, self._colors, t.camera, indices=crop, point_radius=self.point_radius)
            elif t.layer is not None:
                while len(gpu["scratch_layers"]) <= scratch_i:
                    gpu["scratch_layers"].append(self._new_layer(gpu))
                layer = gpu["scratch_layers"][scratch_i]
                scratch_i += 1
                self._fill_layer(gpu, layer, t.camera, crop if crop is not None else np.zeros(0, np.int64))
            layers.append(layer)
            clouds.append(cloud)
        canon = {t.axis: self._canonical_view(gpu, t.axis) for t in todo if t.composite}

        if todo:
            ctx = gpu["ctx"]
            fbo = self._framebuffer(gpu, len(todo))
            fbo.use()
            bg = self._options["background"]
            fbo.viewport = (0, 0, S * len(todo), S)
            fbo.clear(float(bg[0]), float(bg[1]), float(bg[2]), 1.0, depth=1.0)
            mesh, lay, flat = program(self._mesh_program), program("layer"), program("flat2d")
            if self._mesh_program == "mesh_obs_uc":
                mesh["u_color"].value = self._asset_color
            model = st.matrix()
            mesh["u_ambient"].value = _AMBIENT
            mesh["u_light_cam"].value = tuple(float(x) for x in DEFAULT_LIGHT_CAM)
            mesh["u_occ_color"].value = self._options["occ_color"]
            mesh["u_layer_color"].value = 0
            mesh["u_layer_depth"].value = 1
            lay["u_layer_color"].value = 0
            lay["u_layer_depth"].value = 1
            lay["u_background"].value = tuple(float(x) for x in bg)
            flat["u_size"].value = (float(S), float(S))
            ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
            ctx.cull_face = "back"
            labels_of = []
            for i, (t, layer) in enumerate(zip(todo, layers)):
                fbo.viewport = (i * S, 0, S, S)
                if t.composite:  # the overlay alone, on a transparent tile
                    fbo.clear(0.0, 0.0, 0.0, 0.0, viewport=(i * S, 0, S, S))
                else:
                    if layer is not None:
                        layer[0].use(0)
                        layer[1].use(1)
                        # the cloud (or background) first, without depth: the asset pass then decides per pixel
                        if layer[3] is not None:
                            fbo.color_attachments[0].write(layer[3], viewport=(i * S, 0, S, S))
                        else:
                            ctx.disable(moderngl.DEPTH_TEST)
                            lay["u_tile_origin"].value = (i * S, 0)
                            gpu["layer_vao"].render(moderngl.TRIANGLES)
                    ctx.enable(moderngl.DEPTH_TEST)
                    ctx.depth_func = "<"
                    mv = t.camera.world_to_cam @ model
                    mesh["u_mvp"].write((t.camera.gl_projection() @ mv).T.astype("f4").tobytes())
                    mesh["u_mv"].write(mv.T.astype("f4").tobytes())
                    mesh["u_ortho"].value = isinstance(t.camera, OrthoCamera)
                    mesh["u_use_layer"].value = layer is not None
                    mesh["u_tile_origin"].value = (i * S, 0)
                    mesh["u_occ_tol"].value, mesh["u_occ_cap"].value = self.occlusion_tolerance(st, t.camera)
                    if self.cull_back_faces:
                        ctx.enable(moderngl.CULL_FACE)
                    gpu["asset_vao"].render(moderngl.TRIANGLES)
                    ctx.disable(moderngl.CULL_FACE)
                    ctx.disable(moderngl.DEPTH_TEST)
                bv, bc = box_overlay(st, t.camera)
                gv, gc, labels = gizmo_overlay(st, t.camera, t.gizmo_len)
                labels_of.append(labels)
                data = np.hstack([np.vstack([bv, gv]), np.vstack([bc, gc])]).astype(np.float32)
                if len(data):
                    raw = data.tobytes()
                    if len(raw) > gpu["flat_vbo"].size:
                        gpu["flat_vbo"].orphan(len(raw))
                    gpu["flat_vbo"].write(raw)
                    gpu["flat_vao"].render(moderngl.TRIANGLES, vertices=len(data))
            raw = np.frombuffer(fbo.read(viewport=(0, 0, S * len(todo), S), components=4), dtype=np.uint8)
            strip = raw.reshape(S, S * len(todo), 4)  # GL rows: bottom-up
            for i, (t, cloud, labels) in enumerate(zip(todo, clouds, labels_of)):
                tile = strip[:, i * S : (i + 1) * S]
                if t.composite:
                    img = composite_view(
                        canon[t.axis], st, t.camera, strip, overlay_column=i * S, cloud=cloud,
                        light_cam=DEFAULT_LIGHT_CAM, ambient=_AMBIENT, background=self._bg_rgba[:3],
                        occ_color=np.asarray(self._options["occ_color"][:3]) * 255.0, occ_alpha=self._options["occ_color"][3],
                        occ_tol=self.occlusion_tolerance(st, t.camera)[0], occ_cap=self.occlusion_tolerance(st, t.camera)[1],
                    )
                else:
                    img = np.ascontiguousarray(tile[::-1, :, :3])
                draw_labels(img, labels)
                draw_caption(img, t.caption)
                done[t.caption] = img

        out: list[tuple[str, np.ndarray]] = []
        for k in main:
            if k not in self._input_cache:
                self._input_cache[k] = draw_caption(self.input_image(k), f"main {k}: input")
            out.append((f"main {k}: input", self._input_cache[k].copy()))
            out.append((f"main {k}: render", done[f"main {k}: render"].copy()))
        for k in aux:
            out.append((f"aux {k}: render", done[f"aux {k}: render"].copy()))
        out.extend((c, done[c].copy()) for c in ortho_captions)
        return out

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
        gpu, self._gpu = self._gpu, None
        if gpu is None or self._gen != context_generation():
            return
        objs = [gpu.get(k) for k in ("asset_vao", "canon_vao", "asset_vbo", "asset_ibo", "layer_vao", "quad_vbo", "flat_vao", "flat_vbo", "pts_vao", "pts_vbo", "col_vbo", "layer_fbo_depth")]
        for layer in list(gpu["frame_layers"].values()) + gpu["scratch_layers"]:
            objs.extend(layer[:3])
        for fbo in list(gpu["fbos"].values()) + ([gpu["canon_fbo"]] if "canon_fbo" in gpu else []):
            objs.extend([*fbo.color_attachments, fbo.depth_attachment, fbo])
        for o in objs:
            if o is not None:
                o.release()

    def __enter__(self) -> "ObservationRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
