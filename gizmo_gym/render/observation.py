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
      letters, drawn over everything) and the occlusion cue (asset pixels that lie behind the cloud from
      that camera show the cloud under a semi-transparent green layer).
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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gizmo_gym.errors import RenderError
from gizmo_gym.pose import AXIS_VECTORS, PoseState, as_pose
from gizmo_gym.render.camera import Camera, OrthoCamera
from gizmo_gym.render.context import context_generation, get_context
from gizmo_gym.render.overlay import box_overlay, draw_caption, draw_labels, gizmo_overlay
from gizmo_gym.render.rgbd import DEFAULT_LIGHT_CAM
from gizmo_gym.render.shaders import program
from gizmo_gym.render.splat import crop_indices, estimate_point_spacing, morton_order, splat_points

__all__ = ["ObservationRenderer", "ORTHO_UP", "PERMUTE_AXIS_VIEWS", "RENDER_MODES"]

RENDER_MODES = ("default", "permute_axis")
#: Signed view axis -> the local axis shown as image "up" in that orthographic view.
ORTHO_UP = {"+x": "z", "-x": "z", "+y": "z", "-y": "z", "+z": "y", "-z": "y"}
#: The six asset-only views of ``permute_axis`` mode, in order.
PERMUTE_AXIS_VIEWS = ("+x", "-x", "+y", "-y", "+z", "-z")
_QUAD = np.array([[-1, -1], [1, -1], [-1, 1], [-1, 1], [1, -1], [1, 1]], dtype=np.float32)


@dataclass
class _Tile:
    caption: str
    camera: object
    layer: tuple | None  # (color texture, depth texture) of the point-cloud layer, or None
    gizmo_len: float


def _is_closed_outward(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """True when the mesh is watertight, consistently wound and encloses positive volume (outward)."""
    import trimesh

    try:
        m = trimesh.Trimesh(vertices=vertices, faces=faces, process=False, validate=False)
        return bool(m.is_watertight and m.is_winding_consistent and m.volume > 0)
    except Exception:  # a degenerate mesh: draw both sides
        return False


def _signed(axis: str) -> str:
    a = str(axis).strip().lower()
    a = a if a[:1] in "+-" else "+" + a
    if a not in ORTHO_UP:
        raise RenderError(f"orthographic axis must be one of x, y, z, +x, -x, +y, -y, +z, -z; got {axis!r}")
    return a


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
        occlusion_tolerance: the cloud must be this much (m) in front of the asset surface to count.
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
        occlusion_tolerance: float = 0.01,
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
        self.point_radius = float(point_radius) if point_radius is not None else 0.6 * estimate_point_spacing(pts)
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
        )
        self.ortho_margin, self.crop_margin = float(ortho_margin), float(crop_margin)
        self.cache_static_layers = bool(cache_static_layers)
        self._cloud_splat = cloud_splat
        self._bg_rgba = np.array(list(np.asarray(background, dtype=np.uint8)) + [255], dtype=np.uint8)
        self._gpu: dict | None = None
        self._gen = -1
        self._asset_view_cache: tuple[bytes, list] | None = None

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
        gpu["flat_vbo"] = ctx.buffer(reserve=4096 * 20, dynamic=True)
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
        self._asset_view_cache = None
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
        prog["u_max_px"].value = 17.0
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
        a = _signed(axis)
        e, up = AXIS_VECTORS[a.lstrip("+")], AXIS_VECTORS[ORTHO_UP[a]]
        r = state.rotation
        fwd, down = -(r @ e), -(r @ up)
        right = np.cross(down, fwd)
        size = state.size
        visible = [size[i] for i in range(3) if e[i] == 0]
        half = 0.5 * max(visible) * (1.0 + 2.0 * self.ortho_margin)
        pad = self.crop_margin * float(size.max())
        dist = 0.5 * float(np.linalg.norm(size)) + pad + 0.05
        pose = np.eye(4)
        pose[:3, 0], pose[:3, 1], pose[:3, 2] = right, down, fwd
        pose[:3, 3] = state.center + (r @ e) * dist
        return OrthoCamera(pose, half, self.image_size, self.image_size, near=0.01, far=2.0 * dist + 1.0)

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
            then its render, then aux renders, then orthographic views.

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
        glen = 0.75 * float(st.size.max())

        tiles: list[_Tile] = []
        for k in main:
            tiles.append(_Tile(f"main {k}: render", self.frames[k][0], ("frame", k), glen))
        for k in aux:
            tiles.append(_Tile(f"aux {k}: render", self.frames[k][0], ("frame", k), glen))
        ortho_tiles = []
        for a in axes:
            cam = self.ortho_camera(st, a)
            up = ORTHO_UP[a]
            right_vec = st.rotation.T @ cam.cam_to_world[:3, 0]
            ri = int(np.argmax(np.abs(right_vec)))
            right = ("+" if right_vec[ri] > 0 else "-") + "xyz"[ri]
            prefix = "ortho" if mode == "default" else "asset"
            cap = f"{prefix} {a} | right {right}, up +{up}"
            ortho_tiles.append(_Tile(cap, cam, ("ortho", a) if mode == "default" else None, min(glen, 0.85 * cam.half_width)))

        cached_asset_views = None
        if mode == "permute_axis":
            key = st.size.tobytes() + bytes([S % 256])
            if self._asset_view_cache is not None and self._asset_view_cache[0] == key:
                cached_asset_views = self._asset_view_cache[1]
            else:
                tiles.extend(ortho_tiles)
        else:
            tiles.extend(ortho_tiles)

        # point-cloud layers: static ones cached, orthographic ones re-splatted from one crop
        layers = []
        crop = None
        scratch_i = 0
        for t in tiles:
            if t.layer is None:
                layers.append(None)
            elif t.layer[0] == "frame":
                layers.append(self._frame_layer(gpu, t.layer[1]))
            else:
                if crop is None and len(self._points):
                    pad = self.crop_margin * float(st.size.max())
                    w2l = np.hstack([st.rotation.T, (-st.rotation.T @ st.center)[:, None]])
                    crop = crop_indices(self._points, w2l, 0.5 * st.size + pad)
                while len(gpu["scratch_layers"]) <= scratch_i:
                    gpu["scratch_layers"].append(self._new_layer(gpu))
                layer = gpu["scratch_layers"][scratch_i]
                scratch_i += 1
                self._fill_layer(gpu, layer, t.camera, crop if crop is not None else np.zeros(0, np.int64))
                layers.append(layer)

        images: list[np.ndarray] = []
        all_labels = []
        if tiles:
            ctx = gpu["ctx"]
            fbo = self._framebuffer(gpu, len(tiles))
            fbo.use()
            bg = self._options["background"]
            fbo.viewport = (0, 0, S * len(tiles), S)
            fbo.clear(float(bg[0]), float(bg[1]), float(bg[2]), 1.0, depth=1.0)
            mesh, lay, flat = program(self._mesh_program), program("layer"), program("flat2d")
            if self._mesh_program == "mesh_obs_uc":
                mesh["u_color"].value = self._asset_color
            model = st.matrix()
            mesh["u_ambient"].value = 0.35
            mesh["u_light_cam"].value = tuple(float(x) for x in DEFAULT_LIGHT_CAM)
            mesh["u_occ_tol"].value = self._options["occ_tol"]
            mesh["u_occ_color"].value = self._options["occ_color"]
            mesh["u_layer_color"].value = 0
            mesh["u_layer_depth"].value = 1
            lay["u_layer_color"].value = 0
            lay["u_layer_depth"].value = 1
            lay["u_background"].value = tuple(float(x) for x in bg)
            flat["u_size"].value = (float(S), float(S))
            ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
            ctx.cull_face = "back"
            for i, (t, layer) in enumerate(zip(tiles, layers)):
                fbo.viewport = (i * S, 0, S, S)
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
                if self.cull_back_faces:
                    ctx.enable(moderngl.CULL_FACE)
                gpu["asset_vao"].render(moderngl.TRIANGLES)
                ctx.disable(moderngl.CULL_FACE)
                ctx.disable(moderngl.DEPTH_TEST)
                bv, bc = box_overlay(st, t.camera)
                gv, gc, labels = gizmo_overlay(st, t.camera, t.gizmo_len)
                all_labels.append(labels)
                data = np.hstack([np.vstack([bv, gv]), np.vstack([bc, gc])]).astype(np.float32)
                if len(data):
                    raw = data.tobytes()
                    if len(raw) > gpu["flat_vbo"].size:
                        gpu["flat_vbo"].orphan(len(raw))
                    gpu["flat_vbo"].write(raw)
                    gpu["flat_vao"].render(moderngl.TRIANGLES, vertices=len(data))
            raw = np.frombuffer(fbo.read(viewport=(0, 0, S * len(tiles), S), components=3), dtype=np.uint8)
            strip = raw.reshape(S, S * len(tiles), 3)[::-1]
            images = [np.ascontiguousarray(strip[:, i * S : (i + 1) * S]) for i in range(len(tiles))]

        out: list[tuple[str, np.ndarray]] = []
        rendered = {}
        for t, img, labels in zip(tiles, images, all_labels):
            draw_labels(img, labels)
            draw_caption(img, t.caption)
            rendered[t.caption] = img
        for k in main:
            if k not in self._input_cache:
                self._input_cache[k] = draw_caption(self.input_image(k), f"main {k}: input")
            out.append((f"main {k}: input", self._input_cache[k].copy()))
            out.append((f"main {k}: render", rendered[f"main {k}: render"]))
        for k in aux:
            out.append((f"aux {k}: render", rendered[f"aux {k}: render"]))
        if cached_asset_views is not None:
            out.extend((c, im.copy()) for c, im in cached_asset_views)
        else:
            views = [(t.caption, rendered[t.caption]) for t in ortho_tiles]
            out.extend(views)
            if mode == "permute_axis":
                self._asset_view_cache = (st.size.tobytes() + bytes([S % 256]), [(c, im.copy()) for c, im in views])
        return out

    def release(self) -> None:
        """Free this renderer's GPU objects (the shared context stays; see ``release_context``)."""
        gpu, self._gpu = self._gpu, None
        if gpu is None or self._gen != context_generation():
            return
        objs = [gpu.get(k) for k in ("asset_vao", "asset_vbo", "asset_ibo", "layer_vao", "quad_vbo", "flat_vao", "flat_vbo", "pts_vao", "pts_vbo", "col_vbo", "layer_fbo_depth")]
        for layer in list(gpu["frame_layers"].values()) + gpu["scratch_layers"]:
            objs.extend(layer[:3])
        for fbo in gpu["fbos"].values():
            objs.extend([*fbo.color_attachments, fbo.depth_attachment, fbo])
        for o in objs:
            if o is not None:
                o.release()

    def __enter__(self) -> "ObservationRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
