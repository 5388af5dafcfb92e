"""Simulated RGB-D capture: ``render_rgbd`` draws triangle meshes from a camera into colour, metric
depth and per-pixel mesh ids, exactly in the camera's geometry (:mod:`gizmo_gym.render.camera`).

Used by task generation to make synthetic captures. Depth is the camera-frame ``z`` of the nearest
surface, interpolated in float32 (not recovered from the depth buffer), so a plane at distance ``d``
reads back ``d`` to float32 precision; ``0`` marks pixels that see nothing. Shading is flat Lambert
(face normals from screen-space derivatives, two-sided) with an ambient term.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gizmo_gym.errors import RenderError
from gizmo_gym.render.camera import Camera, OrthoCamera
from gizmo_gym.render.context import context_cache, get_context
from gizmo_gym.render.shaders import program

__all__ = ["MeshInstance", "render_rgbd", "DEFAULT_LIGHT_CAM", "DEFAULT_AMBIENT"]

#: Default light: a headlight from the camera's upper left, in the camera frame (x right, y down, z forward).
DEFAULT_LIGHT_CAM = np.array([-0.4, -0.6, -1.0]) / np.linalg.norm([-0.4, -0.6, -1.0])
#: Default ambient term of the flat shading (the rest is Lambert from the light): faces turned away
#: from the headlight stay readable, at about a third of their colour.
DEFAULT_AMBIENT = 0.35
#: Framebuffer sizes ``render_rgbd`` keeps on the context (a task renders at one or two sizes).
_CACHED_FBO_SIZES = 4


@dataclass
class MeshInstance:
    """A triangle mesh in world coordinates.

    Attributes:
        vertices: (N, 3) float world coordinates (m).
        faces: (M, 3) int vertex indices.
        vertex_colors: (N, 3) uint8 per-vertex colours, or None to use ``color``.
        color: (3,) uint8 colour used when ``vertex_colors`` is None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None
    color: tuple[int, int, int] | np.ndarray = field(default=(180, 180, 180))

    def checked(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(vertices float32 (N,3), faces int32 (M,3), colours float32 (N,3) in [0, 1])``, validated."""
        v = np.asarray(self.vertices, dtype=np.float64)
        f = np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
            raise RenderError(f"MeshInstance.vertices must be finite (N, 3), got shape {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
            raise RenderError(f"MeshInstance.faces must be an integer (M, 3) array, got {f.dtype} {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise RenderError(f"MeshInstance.faces index outside [0, {len(v)})")
        if self.vertex_colors is not None:
            c = np.asarray(self.vertex_colors)
            if c.shape != v.shape:
                raise RenderError(f"MeshInstance.vertex_colors must be (N, 3) like vertices, got {c.shape}")
            c = c.astype(np.float32) / 255.0
        else:
            col = np.asarray(self.color, dtype=np.float64).reshape(-1)
            if col.shape != (3,):
                raise RenderError(f"MeshInstance.color must be 3 values, got {col.tolist()}")
            c = np.broadcast_to((col / 255.0).astype(np.float32), v.shape)
        return v.astype(np.float32), f.astype(np.int32), c


def _mrt_framebuffer(width: int, height: int):
    """A cached framebuffer with colour (RGBA8), camera z (R32F), id+1 (R32F) and a depth buffer."""
    cache = context_cache().setdefault("rgbd_fbos", {})
    fbo = cache.get((width, height))
    if fbo is None:
        ctx = get_context()
        if len(cache) >= _CACHED_FBO_SIZES:
            old = cache.pop(next(iter(cache)))
            for att in (*old.color_attachments, old.depth_attachment):
                att.release()
            old.release()
        color = ctx.texture((width, height), 4)
        zt = ctx.texture((width, height), 1, dtype="f4")
        idt = ctx.texture((width, height), 1, dtype="f4")
        depth = ctx.depth_renderbuffer((width, height))
        fbo = cache[(width, height)] = ctx.framebuffer(color_attachments=[color, zt, idt], depth_attachment=depth)
    return fbo


def _read(tex, components: int, dtype: str, np_dtype) -> np.ndarray:
    w, h = tex.size
    return np.frombuffer(tex.read(), dtype=np_dtype).reshape(h, w, components)[::-1]


def _light_in_camera(camera, light_dir) -> np.ndarray:
    """The unit direction towards the light in the camera frame (the default headlight for None)."""
    if light_dir is None:
        return DEFAULT_LIGHT_CAM
    l = np.asarray(light_dir, dtype=np.float64).reshape(-1)
    if l.shape != (3,) or not np.isfinite(l).all() or np.linalg.norm(l) < 1e-12:
        raise RenderError(f"light_dir must be a non-zero finite 3-vector, got {l.tolist()}")
    return camera.world_to_cam[:3, :3] @ (l / np.linalg.norm(l))


def _packed_meshes(meshes) -> tuple[np.ndarray, np.ndarray]:
    """All meshes in one vertex array (position, colour, mesh id: (N, 7) float32) and one (M, 3) int32 index array."""
    parts, faces, offset = [np.zeros((0, 7), np.float32)], [np.zeros((0, 3), np.int32)], 0
    for i, mesh in enumerate(meshes):
        if not isinstance(mesh, MeshInstance):
            raise RenderError(f"meshes[{i}] must be a MeshInstance, got {type(mesh).__name__}")
        v, f, c = mesh.checked()
        ids = np.full((len(v), 1), float(i), dtype=np.float32)
        parts.append(np.hstack([v, c, ids]))
        faces.append(f + offset)
        offset += len(v)
    return np.ascontiguousarray(np.vstack(parts), dtype=np.float32), np.ascontiguousarray(np.vstack(faces), dtype=np.int32)


def _draw_meshes(vertices: np.ndarray, faces: np.ndarray, camera, light_cam, ambient: float) -> None:
    """Draw the packed meshes into the bound framebuffer (depth-tested, no culling, no blending)."""
    import moderngl

    ctx, prog = get_context(), program("mesh")
    vbo = ctx.buffer(vertices.tobytes())
    ibo = ctx.buffer(faces.tobytes())
    vao = ctx.vertex_array(prog, [(vbo, "3f 3f 1f", "in_pos", "in_color", "in_id")], index_buffer=ibo, index_element_size=4)
    try:
        prog["u_mvp"].write(camera.gl_view_projection().T.astype("f4").tobytes())
        prog["u_mv"].write(camera.world_to_cam.T.astype("f4").tobytes())
        prog["u_light_cam"].value = tuple(float(x) for x in light_cam)
        prog["u_ambient"].value = ambient
        prog["u_ortho"].value = isinstance(camera, OrthoCamera)
        prog["u_use_layer"].value = False
        ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.depth_func = "<"
        vao.render(moderngl.TRIANGLES)
    finally:
        vao.release()
        vbo.release()
        ibo.release()


def render_rgbd(
    meshes: list[MeshInstance],
    camera: Camera | OrthoCamera,
    *,
    light_dir=None,
    ambient: float = DEFAULT_AMBIENT,
    background=(0, 0, 0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render meshes from a camera into colour, depth and ids.

    Args:
        meshes: the meshes to draw (world coordinates); mesh ``i`` gets id ``i``.
        camera: a pinhole :class:`Camera` (or an :class:`OrthoCamera`).
        light_dir: (3,) world direction *towards* the light, or None for a headlight from the camera's
            upper left.
        ambient: ambient fraction in [0, 1]; a surface facing the light gets full colour.
        background: (3,) uint8 colour of pixels that see nothing.

    Returns:
        ``(rgb uint8 (H, W, 3), depth float32 (H, W) camera z in m with 0 = nothing,
        ids int32 (H, W) with -1 = background)``.

    Raises:
        RenderError: bad geometry, or no EGL context (see :func:`get_context`).

    Example:
        >>> quad = MeshInstance(np.array([[-1, -1, 2], [1, -1, 2], [1, 1, 2], [-1, 1, 2.0]]), np.array([[0, 1, 2], [0, 2, 3]]))
        >>> cam = Camera(Camera.intrinsics_from_fov(60, 32, 32), np.eye(4), 32, 32)
        >>> rgb, depth, ids = render_rgbd([quad], cam)
        >>> float(depth[16, 16]), int(ids[16, 16])
        (2.0, 0)
    """
    if not isinstance(camera, (Camera, OrthoCamera)):
        raise RenderError(f"camera must be a Camera or OrthoCamera, got {type(camera).__name__}")
    if not 0.0 <= float(ambient) <= 1.0:
        raise RenderError(f"ambient must be in [0, 1], got {ambient}")
    bg = np.asarray(background, dtype=np.float64).reshape(-1)
    if bg.shape != (3,) or (bg < 0).any() or (bg > 255).any():
        raise RenderError(f"background must be 3 values in [0, 255], got {bg.tolist()}")
    light_cam = _light_in_camera(camera, light_dir)
    vertices, faces = _packed_meshes(meshes)

    w, h = camera.width, camera.height
    fbo = _mrt_framebuffer(w, h)
    fbo.use()
    fbo.viewport = (0, 0, w, h)
    fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
    if len(vertices) and len(faces):
        _draw_meshes(vertices, faces, camera, light_cam, float(ambient))
    color_t, z_t, id_t = fbo.color_attachments
    rgb = np.ascontiguousarray(_read(color_t, 4, "u1", np.uint8)[:, :, :3])
    depth = np.ascontiguousarray(_read(z_t, 1, "f4", np.float32)[:, :, 0])
    ids = np.rint(_read(id_t, 1, "f4", np.float32)[:, :, 0]).astype(np.int32) - 1
    background_px = ids < 0
    rgb[background_px] = bg.astype(np.uint8)
    depth[background_px] = 0.0
    return rgb, depth, ids
