"""GLSL sources of the renderer (OpenGL 3.3 core), compiled once per context by :func:`program`.

* ``MESH``: triangles, flat Lambert shading from screen-space derivatives (no normals needed, works for
  any indexed mesh, two-sided), camera-frame depth and an object id in extra colour attachments, and the
  occlusion cue: when a point-cloud layer is bound, a fragment lying behind the cloud depth of its pixel
  by more than ``min(u_occ_tol / cos(normal, view), u_occ_cap)`` shows the cloud colour under a
  semi-transparent green layer instead of the asset.
* ``LAYER``: a full-viewport pass, drawn before the asset without depth test, that copies a point-cloud
  layer (colour + camera depth textures) into the framebuffer (the GL-points path; the CPU path writes
  the splatted tile into the framebuffer's colour texture directly).
* ``POINTS``: the cloud as GL_POINTS squares into a layer (the GPU path and the benchmark baseline).
* ``FLAT2D``: screen-space triangles in pixel units, for the box wireframe and the gizmo overlay.
* ``GBUF_FS``: the asset into a canonical G-buffer (colour + alpha, and the camera-frame face normal
  facing the camera with the camera z), resampled per step by :mod:`~gizmo_gym.render.canonical`.
"""

from __future__ import annotations

from gizmo_gym.render.context import context_cache, get_context

__all__ = ["program", "MESH_VS", "MESH_FS", "LAYER_VS", "LAYER_FS", "POINTS_VS", "POINTS_FS", "FLAT2D_VS", "FLAT2D_FS", "GBUF_FS"]

MESH_VS = """
#version 330
uniform mat4 u_mvp;      // model -> clip
uniform mat4 u_mv;       // model -> camera (OpenCV frame, z forward)
in vec3 in_pos;
in vec3 in_color;
in float in_id;
out vec3 v_cam;
out vec3 v_color;
flat out float v_id;
void main() {
    vec4 p = vec4(in_pos, 1.0);
    gl_Position = u_mvp * p;
    v_cam = (u_mv * p).xyz;
    v_color = in_color;
    v_id = in_id;
}
"""

MESH_FS = """
#version 330
uniform vec3 u_light_cam;     // unit vector towards the light, camera frame
uniform float u_ambient;
uniform bool u_ortho;
uniform bool u_use_layer;     // occlusion cue against a point-cloud layer
uniform sampler2D u_layer_color;
uniform sampler2D u_layer_depth;   // camera z of the cloud, 0 = no point
uniform ivec2 u_tile_origin;       // viewport origin in the framebuffer (window pixels)
uniform float u_occ_tol;           // metres: the cloud must be this much in front of the surface ...
uniform float u_occ_cap;           // ... measured along the surface normal, so along the ray up to this
uniform vec4 u_occ_color;          // rgb + alpha of the green layer
in vec3 v_cam;
in vec3 v_color;
flat in float v_id;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_z;
layout(location = 2) out float f_id;
void main() {
    vec3 view = u_ortho ? vec3(0.0, 0.0, -1.0) : normalize(-v_cam);
    vec3 n = cross(dFdx(v_cam), dFdy(v_cam));
    float len = length(n);
    n = len > 1e-20 ? n / len : view;
    if (dot(n, view) < 0.0) n = -n;
    float lambert = max(dot(n, u_light_cam), 0.0);
    vec3 shaded = v_color * (u_ambient + (1.0 - u_ambient) * lambert);
    f_color = vec4(shaded, 1.0);
    if (u_use_layer) {
        ivec2 px = ivec2(gl_FragCoord.xy) - u_tile_origin;
        float cz = texelFetch(u_layer_depth, px, 0).r;
        float tol = min(u_occ_tol / max(dot(n, view), 1e-3), u_occ_cap);
        if (cz > 0.0 && cz < v_cam.z - tol) {
            vec3 cloud = texelFetch(u_layer_color, px, 0).rgb;
            f_color = vec4(mix(cloud, u_occ_color.rgb, u_occ_color.a), 1.0);
        }
    }
    f_z = v_cam.z;
    f_id = v_id + 1.0;
}
"""

LAYER_VS = """
#version 330
in vec2 in_ndc;
void main() { gl_Position = vec4(in_ndc, 0.0, 1.0); }
"""

LAYER_FS = """
#version 330
uniform sampler2D u_layer_color;
uniform sampler2D u_layer_depth;
uniform ivec2 u_tile_origin;
uniform vec3 u_background;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_z;
layout(location = 2) out float f_id;
void main() {
    ivec2 px = ivec2(gl_FragCoord.xy) - u_tile_origin;
    float cz = texelFetch(u_layer_depth, px, 0).r;
    f_color = cz > 0.0 ? vec4(texelFetch(u_layer_color, px, 0).rgb, 1.0) : vec4(u_background, 1.0);
    f_z = cz;
    f_id = 0.0;
}
"""

POINTS_VS = """
#version 330
uniform mat4 u_vp;           // world -> clip
uniform mat4 u_view;         // world -> camera
uniform float u_radius_px_m; // pixel radius = u_radius_px_m / z (perspective) or itself (ortho)
uniform bool u_ortho;
uniform float u_max_px;
in vec3 in_pos;
in vec3 in_color;
out vec3 v_color;
out float v_z;
void main() {
    vec4 p = vec4(in_pos, 1.0);
    gl_Position = u_vp * p;
    v_z = (u_view * p).z;
    v_color = in_color;
    float r = u_ortho ? u_radius_px_m : u_radius_px_m / max(v_z, 1e-6);
    gl_PointSize = clamp(2.0 * r + 1.0, 1.0, u_max_px);
}
"""

POINTS_FS = """
#version 330
in vec3 v_color;
in float v_z;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_z;
void main() {
    f_color = vec4(v_color, 1.0);
    f_z = v_z;
}
"""

FLAT2D_VS = """
#version 330
uniform vec2 u_size;   // viewport size in pixels
in vec2 in_px;         // image pixel coordinates (integer centres, row 0 at the top)
in vec3 in_color;
out vec3 v_color;
void main() {
    vec2 ndc = vec2(2.0 * (in_px.x + 0.5) / u_size.x - 1.0, 1.0 - 2.0 * (in_px.y + 0.5) / u_size.y);
    gl_Position = vec4(ndc, 0.0, 1.0);
    v_color = in_color;
}
"""

FLAT2D_FS = """
#version 330
in vec3 v_color;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_z;
layout(location = 2) out float f_id;
void main() {
    f_color = vec4(v_color, 1.0);
    f_z = 0.0;
    f_id = 0.0;
}
"""

GBUF_FS = """
#version 330
in vec3 v_cam;
in vec3 v_color;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec4 f_geom;    // xyz: unit face normal (camera frame) towards the camera, w: z
void main() {
    vec3 view = vec3(0.0, 0.0, -1.0);     // orthographic: the direction towards the camera
    vec3 n = cross(dFdx(v_cam), dFdy(v_cam));
    float len = length(n);
    n = len > 1e-20 ? n / len : view;
    if (dot(n, view) < 0.0) n = -n;
    f_color = vec4(v_color * 1.0, 1.0);  // the uniform-colour variant substitutes u_color
    f_geom = vec4(n, v_cam.z);
}
"""


def _obs_variant(src: str, vertex_colors: bool) -> str:
    """The mesh shader for observations: no id output, and no colour varying without vertex colours."""
    out = src.replace("flat out float v_id;", "").replace("v_id = in_id;", "").replace("flat in float v_id;", "")
    out = out.replace("layout(location = 1) out float f_z;", "").replace("layout(location = 2) out float f_id;", "")
    out = out.replace("    f_z = v_cam.z;\n    f_id = v_id + 1.0;\n", "")
    if not vertex_colors:
        out = out.replace("in vec3 in_color;", "uniform vec3 u_color;").replace("out vec3 v_color;", "").replace("v_color = in_color;", "")
        out = out.replace("in vec3 v_color;", "uniform vec3 u_color;").replace("v_color *", "u_color *")
    return out


_SOURCES = {
    "mesh_obs_vc": (_obs_variant(MESH_VS, True), _obs_variant(MESH_FS, True)),
    "mesh_obs_uc": (_obs_variant(MESH_VS, False), _obs_variant(MESH_FS, False)),
    "mesh": (MESH_VS, MESH_FS),
    "layer": (LAYER_VS, LAYER_FS),
    "points": (POINTS_VS, POINTS_FS),
    "flat2d": (FLAT2D_VS, FLAT2D_FS),
    "gbuf_vc": (_obs_variant(MESH_VS, True), _obs_variant(GBUF_FS, True)),
    "gbuf_uc": (_obs_variant(MESH_VS, False), _obs_variant(GBUF_FS, False)),
}


def program(name: str):
    """The compiled program ``name`` on the current context: "mesh", "mesh_obs_vc" / "mesh_obs_uc"
    (observation variants with / without vertex colours), "layer", "points", "flat2d", "gbuf_vc" /
    "gbuf_uc" (canonical G-buffer with / without vertex colours)."""
    cache = context_cache().setdefault("programs", {})
    prog = cache.get(name)
    if prog is None:
        vs, fs = _SOURCES[name]
        prog = cache[name] = get_context().program(vertex_shader=vs, fragment_shader=fs)
    return prog
