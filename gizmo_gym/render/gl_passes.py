"""GL resources and passes of one :class:`~gizmo_gym.render.observation.ObservationRenderer`.

``ObservationGL`` holds what one renderer keeps on the current context — the asset's buffers, the
overlay buffer, the cloud as GL points (``"gl"`` splat), the point-cloud layers, one framebuffer per
tile count and the canonical G-buffer target — and draws with them:

* :meth:`ObservationGL.fill_layer`: a point-cloud layer (colour + camera-z textures) from the CPU
  splat or from GL_POINTS; :meth:`~ObservationGL.frame_layer` keeps one per capture camera.
* :meth:`ObservationGL.bake_canonical`: the canonical G-buffer of one orthographic axis
  (:mod:`~gizmo_gym.render.canonical`).
* :meth:`ObservationGL.draw_strip`: the tiles of one call side by side in one framebuffer — the cloud
  layer, the asset with the occlusion cue, the box and the gizmo (asset and gizmo only where the tile
  draws them: ``Tile.draw_asset`` / ``draw_gizmo``) — read back once.

Every object is bound to the context it was made on; :attr:`ObservationGL.generation` is the
:func:`~gizmo_gym.render.context.context_generation` it belongs to.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gizmo_gym.render.camera import OrthoCamera
from gizmo_gym.render.canonical import CanonicalView, canonical_camera
from gizmo_gym.render.compose import Tile
from gizmo_gym.render.context import context_generation, get_context
from gizmo_gym.render.overlay import box_overlay, gizmo_overlay
from gizmo_gym.render.rgbd import DEFAULT_AMBIENT, DEFAULT_LIGHT_CAM
from gizmo_gym.render.shaders import program
from gizmo_gym.render.splat import MAX_SPLAT_RADIUS_PX, splat_points

__all__ = ["ObservationGL", "CloudLayer", "resolve_splat", "GL_MAX_POINT_SIZE_PX"]

#: GL_POINTS size cap (px): the same largest square, ``2 r + 1`` pixels a side, as the CPU splat.
GL_MAX_POINT_SIZE_PX = 2.0 * MAX_SPLAT_RADIUS_PX + 1.0
#: Vertices (20 bytes each) the overlay buffer holds before it has to grow: a box and a gizmo need ~130.
_FLAT_VBO_VERTICES = 4096
_QUAD = np.array([[-1, -1], [1, -1], [-1, 1], [-1, 1], [1, -1], [1, 1]], dtype=np.float32)
_NEAREST = (0x2600, 0x2600)  # GL_NEAREST for minification and magnification


def resolve_splat(choice: str, ctx) -> str:
    """``"cpu"`` or ``"gl"``: ``"auto"`` is ``"cpu"`` on a software rasteriser (llvmpipe / softpipe)."""
    if choice != "auto":
        return choice
    renderer = ctx.info.get("GL_RENDERER", "").lower()
    return "cpu" if "llvmpipe" in renderer or "softpipe" in renderer else "gl"


@dataclass
class CloudLayer:
    """The cloud seen from one camera, as textures the asset pass samples.

    Attributes:
        color: RGBA8 texture of the splat colours.
        depth: R32F texture of the camera z (0 = no point).
        fbo: the framebuffer GL_POINTS draw into (``"gl"`` splat only).
        rgba: the tile's RGBA bytes with the background filled in (CPU splat: written straight into the
            output framebuffer), or None (GL: the layer pass copies the textures).
    """

    color: object
    depth: object
    fbo: object | None
    rgba: bytes | None = None

    def release(self) -> None:
        for obj in (self.color, self.depth, self.fbo):
            if obj is not None:
                obj.release()


class ObservationGL:
    """The GL objects of one renderer on the current context, and the passes that draw with them.

    Args:
        image_size: side of every tile (px).
        asset_vbo_data: (V, 7) float32 asset vertices: position, colour in [0, 1], padding.
        asset_faces: (F, 3) int32 triangles.
        vertex_colors: the asset has vertex colours (else it is drawn in ``asset_color``).
        asset_color: (3,) float RGB in [0, 1] without vertex colours.
        points: (N, 3) float32 scene cloud (kept by reference, never modified).
        colors: (N, 3) uint8 cloud colours.
        background_rgba: (4,) uint8 colour of empty layer pixels.
        cloud_splat: ``"auto"`` | ``"cpu"`` | ``"gl"`` (see :func:`resolve_splat`).
    """

    def __init__(self, image_size, asset_vbo_data, asset_faces, vertex_colors, asset_color, points, colors,
                 background_rgba, cloud_splat):
        self.ctx = ctx = get_context()
        self.generation = context_generation()
        self.size = S = int(image_size)
        self.points, self.colors, self.background_rgba = points, colors, background_rgba
        self.vertex_colors, self.asset_color = bool(vertex_colors), asset_color
        # fewer varyings make llvmpipe's triangle setup cheaper: a uniform colour when there are no vertex colours
        self.mesh_program = "mesh_obs_vc" if self.vertex_colors else "mesh_obs_uc"
        self.asset_vbo = ctx.buffer(np.asarray(asset_vbo_data).tobytes())
        self.asset_ibo = ctx.buffer(np.asarray(asset_faces).tobytes())
        self.asset_vao = self._asset_vao(program(self.mesh_program))
        self.quad_vbo = ctx.buffer(_QUAD.tobytes())
        self.layer_vao = ctx.vertex_array(program("layer"), [(self.quad_vbo, "2f", "in_ndc")])
        self.flat_vbo = ctx.buffer(reserve=_FLAT_VBO_VERTICES * 20, dynamic=True)
        self.flat_vao = ctx.vertex_array(program("flat2d"), [(self.flat_vbo, "2f 3f", "in_px", "in_color")])
        self.splat = resolve_splat(cloud_splat, ctx)
        self.pts_vbo = self.col_vbo = self.pts_vao = self.layer_fbo_depth = None
        if self.splat == "gl" and len(points):
            self.pts_vbo = ctx.buffer(points.tobytes())
            self.col_vbo = ctx.buffer((colors.astype(np.float32) / 255.0).tobytes())
            self.pts_vao = ctx.vertex_array(program("points"), self._points_layout())
            self.layer_fbo_depth = ctx.depth_renderbuffer((S, S))
        self.frame_layers: dict[int, CloudLayer] = {}
        self.scratch_layers: list[CloudLayer] = []
        self.fbos: dict[int, object] = {}
        self.canon_fbo = self.canon_vao = None

    def _asset_vao(self, prog):
        if self.vertex_colors:
            layout = [(self.asset_vbo, "3f 3f 4x", "in_pos", "in_color")]
        else:
            layout = [(self.asset_vbo, "3f 16x", "in_pos")]
        return self.ctx.vertex_array(prog, layout, index_buffer=self.asset_ibo, index_element_size=4)

    def _points_layout(self):
        return [(self.pts_vbo, "3f", "in_pos"), (self.col_vbo, "3f", "in_color")]

    # ------------------------------------------------------------------ point-cloud layers
    def new_layer(self) -> CloudLayer:
        ctx, S = self.ctx, self.size
        color = ctx.texture((S, S), 4)
        depth = ctx.texture((S, S), 1, dtype="f4")
        for t in (color, depth):
            t.filter = _NEAREST
        fbo = ctx.framebuffer(color_attachments=[color, depth], depth_attachment=self.layer_fbo_depth) if self.splat == "gl" else None
        return CloudLayer(color, depth, fbo)

    def frame_layer(self, k: int, camera, point_radius: float, cached: bool) -> CloudLayer:
        """The layer of capture camera ``k``: filled on first use, refilled on each call unless ``cached``."""
        layer = self.frame_layers.get(k)
        if layer is None or not cached:
            if layer is None:
                layer = self.frame_layers[k] = self.new_layer()
            self.fill_layer(layer, camera, point_radius)
        return layer

    def scratch_layer(self, i: int) -> CloudLayer:
        """The ``i``-th layer for views whose camera changes every call (created on first use)."""
        while len(self.scratch_layers) <= i:
            self.scratch_layers.append(self.new_layer())
        return self.scratch_layers[i]

    def fill_layer(self, layer: CloudLayer, camera, point_radius: float, indices=None) -> None:
        """Draw the cloud (every point, or the ``indices``) from ``camera`` into ``layer``."""
        empty = len(self.points) == 0 or (indices is not None and len(indices) == 0)
        if self.splat == "cpu" or empty:
            S = self.size
            if empty:
                c, d = np.zeros((S, S, 4), np.uint8), np.zeros((S, S), np.float32)
            else:
                c, d = splat_points(self.points, self.colors, camera, indices=indices, point_radius=point_radius, gl_rows=True)
            layer.color.write(c.tobytes())
            layer.depth.write(d.tobytes())
            c[d == 0] = self.background_rgba
            layer.rgba = c.tobytes()
        else:
            layer.rgba = None
            self._draw_points(layer, camera, point_radius, indices)

    def _draw_points(self, layer: CloudLayer, camera, point_radius: float, indices) -> None:
        import moderngl

        ctx, prog = self.ctx, program("points")
        layer.fbo.use()
        layer.fbo.viewport = (0, 0, self.size, self.size)
        layer.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(moderngl.DEPTH_TEST | moderngl.PROGRAM_POINT_SIZE)
        ctx.disable(moderngl.BLEND)
        ctx.depth_func = "<"
        prog["u_vp"].write(camera.gl_view_projection().T.astype("f4").tobytes())
        prog["u_view"].write(camera.world_to_cam.T.astype("f4").tobytes())
        ortho = isinstance(camera, OrthoCamera)
        prog["u_ortho"].value = ortho
        prog["u_radius_px_m"].value = float(point_radius * (camera.pixels_per_metre if ortho else camera.K[0, 0]))
        prog["u_max_px"].value = GL_MAX_POINT_SIZE_PX
        if indices is None:
            self.pts_vao.render(moderngl.POINTS)
        else:  # the crop as an index buffer
            ibo = ctx.buffer(np.ascontiguousarray(indices, dtype=np.int32).tobytes())
            vao = ctx.vertex_array(prog, self._points_layout(), index_buffer=ibo, index_element_size=4)
            vao.render(moderngl.POINTS)
            vao.release()
            ibo.release()
        ctx.disable(moderngl.PROGRAM_POINT_SIZE)

    # ------------------------------------------------------------------ canonical G-buffers
    def bake_canonical(self, axis: str, resolution: int, cull_back_faces: bool) -> CanonicalView:
        """Render the canonical G-buffer of view ``axis`` (``resolution`` texels a side) and read it back."""
        import moderngl

        ctx, R = self.ctx, int(resolution)
        if self.canon_fbo is None:
            color = ctx.texture((R, R), 4)
            geom = ctx.texture((R, R), 4, dtype="f4")
            self.canon_fbo = ctx.framebuffer(color_attachments=[color, geom], depth_attachment=ctx.depth_renderbuffer((R, R)))
            self.canon_vao = self._asset_vao(program("gbuf_vc" if self.vertex_colors else "gbuf_uc"))
        prog = self.canon_vao.program
        if not self.vertex_colors:  # the program is shared by every renderer on the context
            prog["u_color"].value = self.asset_color
        cam, dist = canonical_camera(axis, R)
        fbo = self.canon_fbo
        fbo.use()
        fbo.viewport = (0, 0, R, R)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        prog["u_mvp"].write(cam.gl_view_projection().T.astype("f4").tobytes())
        prog["u_mv"].write(cam.world_to_cam.T.astype("f4").tobytes())
        ctx.disable(moderngl.BLEND)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.depth_func = "<"
        if cull_back_faces:
            ctx.enable(moderngl.CULL_FACE)
            ctx.cull_face = "back"
        self.canon_vao.render(moderngl.TRIANGLES)
        ctx.disable(moderngl.CULL_FACE | moderngl.DEPTH_TEST)
        color = np.frombuffer(fbo.read(attachment=0, components=4), np.uint8).reshape(R, R, 4)[::-1]
        geom = np.frombuffer(fbo.read(attachment=1, components=4, dtype="f4"), np.float32).reshape(R, R, 4)[::-1]
        return CanonicalView.from_gbuffer(axis, color, geom, dist)

    # ------------------------------------------------------------------ the observation pass
    def framebuffer(self, n_tiles: int):
        """The framebuffer of a strip of ``n_tiles`` tiles (kept per tile count)."""
        fbo = self.fbos.get(n_tiles)
        if fbo is None:
            ctx, S = self.ctx, self.size
            fbo = self.fbos[n_tiles] = ctx.framebuffer(
                color_attachments=[ctx.texture((S * n_tiles, S), 4)], depth_attachment=ctx.depth_renderbuffer((S * n_tiles, S))
            )
        return fbo

    def draw_strip(self, tiles: list[Tile], layers: list, state, *, background, occ_color, cull_back_faces: bool):
        """Draw ``tiles`` side by side and read them back.

        Tile ``i`` (its ``occlusion`` set) goes to columns ``i * S ..``: with ``layers[i]`` (a
        :class:`CloudLayer` or None) under the asset (unless ``draw_asset`` is off), or — a ``composite``
        tile — the box and gizmo alone on a transparent tile, for the CPU composite.

        Args:
            background: (3,) float RGB in [0, 1] of empty pixels.
            occ_color: (4,) float RGBA in [0, 1] of the occlusion cue.

        Returns:
            ``(strip (S, S * n, 4) uint8 in GL row order (bottom-up), labels)``, ``labels[i]`` the gizmo
            letters of tile ``i`` (see :func:`~gizmo_gym.render.overlay.gizmo_overlay`).
        """
        S, n = self.size, len(tiles)
        fbo = self.framebuffer(n)
        self._begin_strip(fbo, n, background, occ_color)
        model = state.matrix()
        labels_of = []
        for i, (tile, layer) in enumerate(zip(tiles, layers)):
            fbo.viewport = (i * S, 0, S, S)
            if tile.composite:  # the overlay alone, on a transparent tile
                fbo.clear(0.0, 0.0, 0.0, 0.0, viewport=(i * S, 0, S, S))
            else:
                self._draw_scene_tile(fbo, i, tile, layer, model, cull_back_faces)
            labels_of.append(self._draw_overlay(tile, state))
        raw = np.frombuffer(fbo.read(viewport=(0, 0, S * n, S), components=4), dtype=np.uint8)
        return raw.reshape(S, S * n, 4), labels_of

    def _begin_strip(self, fbo, n: int, background, occ_color) -> None:
        """Clear the strip and set the uniforms shared by its tiles."""
        import moderngl

        S = self.size
        fbo.use()
        fbo.viewport = (0, 0, S * n, S)
        fbo.clear(float(background[0]), float(background[1]), float(background[2]), 1.0, depth=1.0)
        mesh, lay, flat = program(self.mesh_program), program("layer"), program("flat2d")
        if not self.vertex_colors:
            mesh["u_color"].value = self.asset_color
        mesh["u_ambient"].value = DEFAULT_AMBIENT
        mesh["u_light_cam"].value = tuple(float(x) for x in DEFAULT_LIGHT_CAM)
        mesh["u_occ_color"].value = occ_color
        mesh["u_layer_color"].value = 0
        mesh["u_layer_depth"].value = 1
        lay["u_layer_color"].value = 0
        lay["u_layer_depth"].value = 1
        lay["u_background"].value = tuple(float(x) for x in background)
        flat["u_size"].value = (float(S), float(S))
        self.ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        self.ctx.cull_face = "back"

    def _draw_scene_tile(self, fbo, i: int, tile: Tile, layer: CloudLayer | None, model, cull_back_faces: bool) -> None:
        """Tile ``i``: the cloud layer (or the background), then — if ``tile.draw_asset`` — the asset tested
        against the layer."""
        import moderngl

        ctx, S, mesh = self.ctx, self.size, program(self.mesh_program)
        if layer is not None:
            layer.color.use(0)
            layer.depth.use(1)
            # the cloud (or background) first, without depth: the asset pass then decides per pixel
            if layer.rgba is not None:
                fbo.color_attachments[0].write(layer.rgba, viewport=(i * S, 0, S, S))
            else:
                ctx.disable(moderngl.DEPTH_TEST)
                program("layer")["u_tile_origin"].value = (i * S, 0)
                self.layer_vao.render(moderngl.TRIANGLES)
        if not tile.draw_asset:
            ctx.disable(moderngl.DEPTH_TEST)  # the state the asset pass leaves: the overlay goes on top
            return
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.depth_func = "<"
        mv = tile.camera.world_to_cam @ model
        mesh["u_mvp"].write((tile.camera.gl_projection() @ mv).T.astype("f4").tobytes())
        mesh["u_mv"].write(mv.T.astype("f4").tobytes())
        mesh["u_ortho"].value = isinstance(tile.camera, OrthoCamera)
        mesh["u_use_layer"].value = layer is not None
        mesh["u_tile_origin"].value = (i * S, 0)
        mesh["u_occ_tol"].value, mesh["u_occ_cap"].value = tile.occlusion
        if cull_back_faces:
            ctx.enable(moderngl.CULL_FACE)
        self.asset_vao.render(moderngl.TRIANGLES)
        ctx.disable(moderngl.CULL_FACE)
        ctx.disable(moderngl.DEPTH_TEST)

    def _draw_overlay(self, tile: Tile, state) -> list:
        """The box wireframe and (if ``tile.draw_gizmo``) the gizmo over the current tile; returns the gizmo's
        letters (none without the gizmo)."""
        import moderngl

        bv, bc = box_overlay(state, tile.camera)
        if tile.draw_gizmo:
            gv, gc, labels = gizmo_overlay(state, tile.camera, tile.gizmo_len)
        else:
            gv, gc, labels = np.zeros((0, 2)), np.zeros((0, 3), np.float32), []
        data = np.hstack([np.vstack([bv, gv]), np.vstack([bc, gc])]).astype(np.float32)
        if len(data):
            raw = data.tobytes()
            if len(raw) > self.flat_vbo.size:
                self.flat_vbo.orphan(len(raw))
            self.flat_vbo.write(raw)
            self.flat_vao.render(moderngl.TRIANGLES, vertices=len(data))
        return labels

    # ------------------------------------------------------------------ lifetime
    def release(self) -> None:
        """Free every object (only while the context they were made on is current)."""
        objs = [self.asset_vao, self.canon_vao, self.asset_vbo, self.asset_ibo, self.layer_vao, self.quad_vbo,
                self.flat_vao, self.flat_vbo, self.pts_vao, self.pts_vbo, self.col_vbo, self.layer_fbo_depth]
        for layer in list(self.frame_layers.values()) + self.scratch_layers:
            layer.release()
        for fbo in list(self.fbos.values()) + ([self.canon_fbo] if self.canon_fbo is not None else []):
            objs.extend([*fbo.color_attachments, fbo.depth_attachment, fbo])
        for o in objs:
            if o is not None:
                o.release()
