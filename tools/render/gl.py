"""Offscreen OpenGL renderer (moderngl on EGL): the creature's skinned mesh beside the performer.

One frame is two panels side by side: the creature on the left half, the performer's 15-joint
skeleton on the right half. Each panel has a vertical-gradient background, a fading ground
disc with a grid and, for the creature, a planar shadow. Frames come back as ``(H, W, 3)``
``uint8`` arrays (row 0 at the top).

Decisions:

- Skinning runs on the GPU (linear blend skinning in the vertex shader with the same
  ``global @ inverse_bind`` matrices as :meth:`Creature.skin`), so a frame uploads one matrix
  per joint instead of every vertex, and normals are skinned too (the shading needs them).
- Cameras are fixed for a whole render, framing bounds given by the caller (for a video: every
  pose of the take), so the creature never leaves the frame and the camera does not swim.
  The creature is seen in three-quarter view from its front right and slightly above.
- The performer is drawn as seen from the sensor, mirrored (the performer's right on the
  screen's right), as a performer watching themselves expects from a mirror.
- Shading: vertex colours (a neutral clay colour when the mesh has none), Lambert from one
  directional light above the camera plus a hemisphere ambient and a faint specular; normals
  are flipped towards the viewer so inconsistent winding still shades correctly.
- The shadow is the mesh flattened onto the ground along the light, drawn opaque in a darker
  ground colour (no blending, so overlapping triangles do not darken twice).
- Multisampling (default 4x) is resolved into a plain framebuffer before reading pixels; the
  same inputs give bit-identical frames (llvmpipe is deterministic).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Self

import numpy as np
from numpy.typing import NDArray

from puppetry.human import JOINTS, NUM_JOINTS, PARENT_INDEX
from puppetry.rig.model import Creature

FloatArray = NDArray[np.float64]

#: Debian packages that provide EGL with Mesa's software (llvmpipe) driver.
DEBIAN_PACKAGES = ("libegl1", "libegl-mesa0", "libgl1-mesa-dri")

DEFAULT_COLOR = (0.72, 0.64, 0.54)


class RenderUnavailableError(RuntimeError):
    """No offscreen OpenGL here; the message names what to install."""


def create_context() -> Any:
    """A standalone OpenGL 3.3+ context on EGL (headless), or :class:`RenderUnavailableError`."""
    try:
        import moderngl
    except ImportError as exc:
        raise RenderUnavailableError(
            f"the offline renderer needs moderngl ({exc}): pip install 'creature-puppetry[render]'"
        ) from None
    try:
        ctx = moderngl.create_standalone_context(backend="egl")  # type: ignore[arg-type]
    except Exception as exc:  # noqa: BLE001 - glcontext raises bare Exceptions for a missing libEGL
        raise RenderUnavailableError(
            f"cannot create an OpenGL context through EGL ({type(exc).__name__}: {exc}); "
            f"install the Debian packages {' '.join(DEBIAN_PACKAGES)} "
            f"(apt-get install -y {' '.join(DEBIAN_PACKAGES)})"
        ) from None
    if ctx.version_code < 330:
        version = ctx.version_code
        ctx.release()
        raise RenderUnavailableError(
            f"the EGL context offers OpenGL {version}, the renderer needs 3.3; install Mesa's "
            f"drivers: {' '.join(DEBIAN_PACKAGES)}"
        )
    return ctx


# ---------------------------------------------------------------------------------------------
# Camera math (column vectors; matrices are sent to GL transposed, i.e. column-major)
# ---------------------------------------------------------------------------------------------


def _normalize(v: FloatArray) -> FloatArray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def look_at(
    eye: FloatArray, target: FloatArray, up: tuple[float, float, float] = (0.0, 1.0, 0.0)
) -> FloatArray:
    """World-to-camera matrix (camera looks along its -z)."""
    eye = np.asarray(eye, dtype=np.float64)
    fwd = _normalize(np.asarray(target, dtype=np.float64) - eye)
    right = _normalize(np.cross(fwd, up))
    true_up = np.cross(right, fwd)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = right, true_up, -fwd
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def perspective(fovy_deg: float, aspect: float, near: float, far: float) -> FloatArray:
    """OpenGL perspective projection."""
    f = 1.0 / math.tan(math.radians(fovy_deg) / 2.0)
    m = np.zeros((4, 4))
    m[0, 0] = f / aspect
    m[1, 1] = f
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2.0 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


@dataclass
class Camera:
    """A perspective camera; ``mirror`` flips the image left-right."""

    eye: FloatArray
    target: FloatArray
    fovy_deg: float
    near: float
    far: float
    mirror: bool = False

    def view_projection(self, aspect: float) -> FloatArray:
        vp = perspective(self.fovy_deg, aspect, self.near, self.far) @ look_at(
            self.eye, self.target
        )
        if self.mirror:
            vp = np.diag([-1.0, 1.0, 1.0, 1.0]) @ vp
        return vp

    def to_light(self) -> FloatArray:
        """Direction towards the light: above the camera and a little to its left."""
        view = look_at(self.eye, self.target)
        back, right = view[2, :3], view[0, :3]
        return _normalize(0.8 * back - 0.35 * right + np.array([0.0, 1.4, 0.0]))


def fit_camera(
    lo: FloatArray,
    hi: FloatArray,
    aspect: float,
    direction: FloatArray,
    *,
    fovy_deg: float = 30.0,
    fill: float = 0.82,
    mirror: bool = False,
) -> Camera:
    """A camera looking at box ``[lo, hi]`` from ``direction`` (target -> eye) that fits it.

    The distance is the smallest at which every box corner projects inside ``fill`` of the
    normalised view in both axes (closed form: for a corner at view-space offset (x, y, z)
    from the target, ``d >= z + f |x| / (aspect fill)`` and ``d >= z + f |y| / fill``).
    """
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    target = 0.5 * (lo + hi)
    direction = _normalize(direction)
    rot = look_at(direction, np.zeros(3))[:3, :3]  # world -> camera axes
    f = 1.0 / math.tan(math.radians(fovy_deg) / 2.0)
    corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T - target
    v = corners @ rot.T  # (8, 3): x right, y up, z towards the eye
    d = float(
        np.max(
            np.maximum(
                v[:, 2] + f * np.abs(v[:, 0]) / (aspect * fill),
                v[:, 2] + f * np.abs(v[:, 1]) / fill,
            )
        )
    )
    radius = float(np.linalg.norm(hi - lo)) / 2.0 + 1e-6
    d = max(d, radius * 1.05)
    return Camera(
        eye=target + d * direction,
        target=target,
        fovy_deg=fovy_deg,
        near=max(d - 3.0 * radius, d * 0.02),
        far=d + 4.0 * radius,
        mirror=mirror,
    )


def creature_view_direction(azimuth_deg: float = 50.0, elevation_deg: float = 14.0) -> FloatArray:
    """Target -> eye direction: azimuth from the creature's front (+z) towards its side (+x)."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])


# ---------------------------------------------------------------------------------------------
# Geometry helpers
# ---------------------------------------------------------------------------------------------


def _cylinder(segments: int = 12) -> tuple[FloatArray, FloatArray]:
    """Unit-radius open cylinder from y=0 to y=1: triangle positions and normals (T*3, 3)."""
    a = np.linspace(0.0, 2.0 * math.pi, segments + 1)
    ring = np.stack([np.cos(a), np.zeros_like(a), np.sin(a)], axis=1)
    pos, nrm = [], []
    for i in range(segments):
        p0, p1 = ring[i], ring[i + 1]
        quad = [p0, p1, p1 + (0, 1, 0), p0, p1 + (0, 1, 0), p0 + (0, 1, 0)]
        pos += quad
        nrm += [p0, p1, p1, p0, p1, p0]
    return np.array(pos), np.array(nrm)


def _sphere(stacks: int = 8, slices: int = 12) -> tuple[FloatArray, FloatArray]:
    """Unit sphere as triangles (positions == normals)."""
    th = np.linspace(0.0, math.pi, stacks + 1)
    ph = np.linspace(0.0, 2.0 * math.pi, slices + 1)

    def pt(i: int, j: int) -> FloatArray:
        return np.array(
            [math.sin(th[i]) * math.cos(ph[j]), math.cos(th[i]), math.sin(th[i]) * math.sin(ph[j])]
        )

    tris = []
    for i in range(stacks):
        for j in range(slices):
            a, b, c, d = pt(i, j), pt(i + 1, j), pt(i + 1, j + 1), pt(i, j + 1)
            tris += [a, b, c, a, c, d]
    p = np.array(tris)
    return p, p.copy()


def _column_major(m: FloatArray) -> bytes:
    """Matrices (..., 4, 4) as GL column-major float32 bytes."""
    return np.ascontiguousarray(np.swapaxes(np.asarray(m), -1, -2), dtype="f4").tobytes()


def bone_matrices(a: FloatArray, b: FloatArray, radius: float) -> FloatArray:
    """Model matrices (K, 4, 4) taking the unit cylinder onto segments a -> b of ``radius``."""
    d = b - a
    length = np.linalg.norm(d, axis=1)
    y = d / np.where(length > 1e-9, length, 1.0)[:, None]
    y[length <= 1e-9] = (0.0, 1.0, 0.0)
    helper = np.where(np.abs(y[:, 1:2]) < 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    x = np.cross(helper, y)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    z = np.cross(x, y)
    m = np.zeros((len(a), 4, 4))
    m[:, :3, 0] = x * radius
    m[:, :3, 1] = y * length[:, None]
    m[:, :3, 2] = z * radius
    m[:, :3, 3] = a
    m[:, 3, 3] = 1.0
    return m


def _sphere_matrices(p: FloatArray, radius: FloatArray) -> FloatArray:
    m = np.zeros((len(p), 4, 4))
    idx = np.arange(3)
    m[:, idx, idx] = np.asarray(radius, dtype=np.float64)[:, None]
    m[:, :3, 3] = p
    m[:, 3, 3] = 1.0
    return m


# Bones of the performer: (parent, child) joint index pairs.
BONES: tuple[tuple[int, int], ...] = tuple((p, c) for c, p in enumerate(PARENT_INDEX) if p >= 0)


def _side_color(name: str) -> tuple[float, float, float]:
    if name.startswith("left_"):
        return (0.30, 0.55, 0.95)
    if name.startswith("right_"):
        return (0.95, 0.55, 0.25)
    return (0.85, 0.85, 0.82)


JOINT_COLORS = np.array([_side_color(j) for j in JOINTS])
MISSING_COLOR = np.array((0.45, 0.45, 0.45))
BONE_RADIUS_M = 0.03
JOINT_RADIUS_M = 0.045
HEAD_RADIUS_M = 0.1


# ---------------------------------------------------------------------------------------------
# Shaders
# ---------------------------------------------------------------------------------------------

_LIT_FS = """
#version 330
uniform vec3 u_eye;
uniform vec3 u_to_light;
uniform int u_flat;
uniform vec3 u_flat_color;
in vec3 v_world;
in vec3 v_nrm;
in vec3 v_col;
out vec4 f_color;
void main() {
    if (u_flat == 1) { f_color = vec4(u_flat_color, 1.0); return; }
    vec3 n = normalize(v_nrm);
    vec3 v = normalize(u_eye - v_world);
    if (dot(n, v) < 0.0) n = -n;
    float diff = max(dot(n, u_to_light), 0.0);
    float hemi = 0.5 + 0.5 * n.y;
    vec3 h = normalize(u_to_light + v);
    float spec = pow(max(dot(n, h), 0.0), 32.0) * 0.12;
    f_color = vec4(v_col * (0.22 + 0.22 * hemi + 0.62 * diff) + vec3(spec), 1.0);
}
"""

_SHADOW_GLSL = """
vec4 flatten(vec4 w) {
    // Project along the light onto the ground plane y = u_ground.
    float k = (w.y - u_ground) / max(u_to_light.y, 0.05);
    w.xyz -= u_to_light * k;
    w.y = u_ground;
    return w;
}
"""

_LIT_VS = """
#version 330
uniform mat4 u_vp;
MODEL_UNIFORMS
uniform int u_shadow;
uniform vec3 u_to_light;
uniform float u_ground;
in vec3 in_pos;
in vec3 in_nrm;
MODEL_INPUTS
out vec3 v_world;
out vec3 v_nrm;
out vec3 v_col;
SHADOW
void main() {
MODEL_MATRIX
    vec4 w = m * vec4(in_pos, 1.0);
    if (u_shadow == 1) w = flatten(w);
    v_world = w.xyz;
    v_nrm = mat3(m) * in_nrm;
    v_col = VERTEX_COLOR;
    gl_Position = u_vp * w;
}
"""


def _lit_vs(uniforms: str, inputs: str, matrix: str, color: str) -> str:
    """The vertex shader of :data:`_LIT_FS`: a vertex placed by a model matrix ``m`` (the GLSL
    ``matrix`` lines compute it from the extra ``uniforms`` and ``inputs``), flattened onto the
    ground along the light in the shadow pass (``SHADOW`` is replaced by :data:`_SHADOW_GLSL`
    when the program is built), with the colour ``color``."""
    return (
        _LIT_VS.replace("MODEL_UNIFORMS\n", uniforms)
        .replace("MODEL_INPUTS\n", inputs)
        .replace("MODEL_MATRIX\n", matrix)
        .replace("VERTEX_COLOR", color)
    )


#: Skinned: four bone influences a vertex (``NUM_BONES`` is replaced by the rig's joint count).
_MESH_VS = _lit_vs(
    "uniform mat4 u_bones[NUM_BONES];\n",
    "in vec3 in_col;\nin vec4 in_jnt;\nin vec4 in_wgt;\n",
    """    mat4 m = in_wgt.x * u_bones[int(in_jnt.x)] + in_wgt.y * u_bones[int(in_jnt.y)]
           + in_wgt.z * u_bones[int(in_jnt.z)] + in_wgt.w * u_bones[int(in_jnt.w)];
""",
    "in_col",
)
#: Instanced: a model matrix and a colour per instance.
_INSTANCED_VS = _lit_vs(
    "",
    "in vec4 i_m0;\nin vec4 i_m1;\nin vec4 i_m2;\nin vec4 i_m3;\nin vec3 i_col;\n",
    "    mat4 m = mat4(i_m0, i_m1, i_m2, i_m3);\n",
    "i_col",
)

_BG_VS = """
#version 330
in vec2 in_pos;
out float v_y;
void main() { v_y = in_pos.y * 0.5 + 0.5; gl_Position = vec4(in_pos, 0.0, 1.0); }
"""
_BG_FS = """
#version 330
uniform vec3 u_top;
uniform vec3 u_bottom;
in float v_y;
out vec4 f_color;
void main() { f_color = vec4(mix(u_bottom, u_top, clamp(v_y, 0.0, 1.0)), 1.0); }
"""

_GROUND_VS = """
#version 330
uniform mat4 u_vp;
in vec3 in_pos;
out vec3 v_world;
void main() { v_world = in_pos; gl_Position = u_vp * vec4(in_pos, 1.0); }
"""
_GROUND_FS = """
#version 330
uniform vec3 u_color;
uniform vec2 u_center;
uniform float u_radius;
uniform float u_alpha;
in vec3 v_world;
out vec4 f_color;
void main() {
    float r = length(v_world.xz - u_center) / u_radius;
    f_color = vec4(u_color, u_alpha * (1.0 - smoothstep(0.55, 1.0, r)));
}
"""


@dataclass
class Style:
    """Colours and switches of a frame."""

    sky_top: tuple[float, float, float] = (0.20, 0.23, 0.29)
    sky_bottom: tuple[float, float, float] = (0.46, 0.49, 0.54)
    ground: tuple[float, float, float] = (0.58, 0.60, 0.62)
    grid: tuple[float, float, float] = (0.40, 0.42, 0.45)
    shadow_darkness: float = 0.55
    grid_lines: bool = True
    shadow: bool = True


@dataclass
class Panel:
    """Where a panel goes in the frame (pixels, origin top-left) and how it is seen."""

    x: int
    width: int
    height: int
    camera: Camera
    ground_y: float
    ground_center: tuple[float, float]
    ground_radius: float
    grid_step: float

    @property
    def aspect(self) -> float:
        return self.width / self.height


def _grid_lines(cx: float, cz: float, radius: float, step: float, y: float) -> FloatArray:
    n = math.ceil(radius / step)
    ox, oz = math.floor(cx / step) * step, math.floor(cz / step) * step
    pts = []
    for k in range(-n, n + 1):
        x = ox + k * step
        pts += [(x, y, oz - n * step), (x, y, oz + n * step)]
        z = oz + k * step
        pts += [(ox - n * step, y, z), (ox + n * step, y, z)]
    return np.array(pts)


def _nice_step(extent: float) -> float:
    """A grid spacing of 1, 2 or 5 times a power of ten, about extent / 6."""
    raw = max(extent / 6.0, 1e-3)
    p = 10.0 ** math.floor(math.log10(raw))
    return float(min((m * p for m in (1.0, 2.0, 5.0, 10.0)), key=lambda s: abs(s - raw)))


class SceneRenderer:
    """Renders frames of one creature beside one performer into numpy arrays.

    ``creature_bounds``/``skeleton_bounds`` are ``(lo, hi)`` boxes the fixed cameras frame
    (defaults: the creature's rest pose; a standing person 2.5 m from the sensor). Call
    :meth:`release` (or use as a context manager) to free the GL context.
    """

    def __init__(
        self,
        creature: Creature,
        width: int = 1280,
        height: int = 720,
        *,
        samples: int = 4,
        style: Style | None = None,
        creature_bounds: tuple[FloatArray, FloatArray] | None = None,
        skeleton_bounds: tuple[FloatArray, FloatArray] | None = None,
        floor_y: float | None = None,
    ) -> None:
        if width < 16 or height < 16:
            raise ValueError(f"frame size {width}x{height} is too small")
        self.creature = creature
        self.width, self.height = int(width), int(height)
        self.style = style or Style()
        self.ctx = create_context()
        try:
            self._setup(samples, creature_bounds, skeleton_bounds, floor_y)
        except BaseException:
            self.ctx.release()
            raise

    # -- setup -------------------------------------------------------------------------------

    def _setup(
        self,
        samples: int,
        creature_bounds: tuple[FloatArray, FloatArray] | None,
        skeleton_bounds: tuple[FloatArray, FloatArray] | None,
        floor_y: float | None,
    ) -> None:
        ctx, w, h = self.ctx, self.width, self.height
        max_samples = int(ctx.info.get("GL_MAX_SAMPLES", 0) or 0)
        self.samples = int(min(max(samples, 0), max_samples)) if samples > 1 else 0
        self._fbo = ctx.framebuffer(
            color_attachments=[ctx.renderbuffer((w, h), 4, samples=self.samples)],
            depth_attachment=ctx.depth_renderbuffer((w, h), samples=self.samples),
        )
        self._resolve = (
            ctx.framebuffer(color_attachments=[ctx.renderbuffer((w, h), 4)])
            if self.samples
            else self._fbo
        )
        c = self.creature
        rest_vertices = c.skin(c.rest_values())
        self.rest_min_y = float(rest_vertices[:, 1].min())
        if creature_bounds is None:
            creature_bounds = (rest_vertices.min(axis=0), rest_vertices.max(axis=0))
        lo, hi = (np.asarray(b, dtype=np.float64) for b in creature_bounds)
        # A creature standing on the ground stands at its rest pose's lowest point; a swimmer
        # gets a floor a quarter of its height below its lowest point.
        height_m = float(hi[1] - lo[1])
        ground = self.rest_min_y if c.ground_contact else float(lo[1]) - 0.25 * height_m
        lo_g = lo.copy()
        lo_g[1] = min(lo[1], ground)
        half = w // 2
        self.panels = [
            self._panel(0, half, lo_g, hi, ground, creature_view_direction(), mirror=False),
        ]
        if skeleton_bounds is None:
            skeleton_bounds = (np.array([-0.5, -1.0, 2.2]), np.array([0.5, 0.85, 2.8]))
        slo, shi = (np.asarray(b, dtype=np.float64) for b in skeleton_bounds)
        floor = float(slo[1]) if floor_y is None else float(floor_y)
        slo = slo.copy()
        slo[1] = min(slo[1], floor)
        # Seen from the sensor (which looks along +z): the eye is on the -z side of the person.
        sdir = _normalize(np.array([0.0, 0.18, -1.0]))
        self.panels.append(self._panel(half, w - half, slo, shi, floor, sdir, mirror=True))

        # Programs.
        shadow = _SHADOW_GLSL
        nb = max(c.rig.num_joints, 1)
        self._mesh_prog = ctx.program(
            vertex_shader=_MESH_VS.replace("NUM_BONES", str(nb)).replace("SHADOW", shadow),
            fragment_shader=_LIT_FS,
        )
        self._inst_prog = ctx.program(
            vertex_shader=_INSTANCED_VS.replace("SHADOW", shadow), fragment_shader=_LIT_FS
        )
        self._bg_prog = ctx.program(vertex_shader=_BG_VS, fragment_shader=_BG_FS)
        self._ground_prog = ctx.program(vertex_shader=_GROUND_VS, fragment_shader=_GROUND_FS)

        # Creature mesh.
        mesh = c.mesh
        nv = mesh.num_vertices
        normals = mesh.normals if mesh.normals is not None else _vertex_normals(mesh)
        colors = (
            np.asarray(mesh.colors, dtype=np.float64)[:, :3]
            if mesh.colors is not None
            else np.broadcast_to(DEFAULT_COLOR, (nv, 3))
        )
        joints = np.asarray(mesh.joints, dtype=np.float64)
        weights = np.asarray(mesh.weights, dtype=np.float64)
        if joints.shape[1] < 4:
            pad = 4 - joints.shape[1]
            joints = np.pad(joints, ((0, 0), (0, pad)))
            weights = np.pad(weights, ((0, 0), (0, pad)))
        verts = np.concatenate(
            [mesh.vertices, normals, colors, joints[:, :4], weights[:, :4]], axis=1
        ).astype("f4")
        self._mesh_vbo = ctx.buffer(verts.tobytes())
        self._mesh_ibo = ctx.buffer(np.asarray(mesh.triangles, dtype="u4").tobytes())
        self._mesh_vao = ctx.vertex_array(
            self._mesh_prog,
            [(self._mesh_vbo, "3f 3f 3f 4f 4f", "in_pos", "in_nrm", "in_col", "in_jnt", "in_wgt")],
            index_buffer=self._mesh_ibo,
            index_element_size=4,
        )

        # Skeleton instances.
        self._inst_vaos = {}
        self._inst_bufs = {}
        for name, (p, n), count in (
            ("bones", _cylinder(), len(BONES)),
            ("joints", _sphere(), NUM_JOINTS),
        ):
            vbo = ctx.buffer(np.concatenate([p, n], axis=1).astype("f4").tobytes())
            ibuf = ctx.buffer(reserve=count * 19 * 4, dynamic=True)
            self._inst_bufs[name] = ibuf
            self._inst_vaos[name] = ctx.vertex_array(
                self._inst_prog,
                [
                    (vbo, "3f 3f", "in_pos", "in_nrm"),
                    (ibuf, "4f 4f 4f 4f 3f/i", "i_m0", "i_m1", "i_m2", "i_m3", "i_col"),
                ],
            )

        # Background, ground discs and grids.
        quad = np.array([[-1, -1], [3, -1], [-1, 3]], dtype="f4")
        self._bg_vao = ctx.vertex_array(
            self._bg_prog, [(ctx.buffer(quad.tobytes()), "2f", "in_pos")]
        )
        self._ground_vaos = []
        for pnl in self.panels:
            cx, cz = pnl.ground_center
            r, y = pnl.ground_radius, pnl.ground_y
            disc = np.array(
                [
                    [cx - r, y, cz - r],
                    [cx + r, y, cz - r],
                    [cx + r, y, cz + r],
                    [cx - r, y, cz - r],
                    [cx + r, y, cz + r],
                    [cx - r, y, cz + r],
                ],
                dtype="f4",
            )
            grid = _grid_lines(cx, cz, r, pnl.grid_step, y).astype("f4")
            self._ground_vaos.append(
                (
                    ctx.vertex_array(
                        self._ground_prog, [(ctx.buffer(disc.tobytes()), "3f", "in_pos")]
                    ),
                    ctx.vertex_array(
                        self._ground_prog, [(ctx.buffer(grid.tobytes()), "3f", "in_pos")]
                    ),
                )
            )

    def _panel(
        self,
        x: int,
        width: int,
        lo: FloatArray,
        hi: FloatArray,
        ground: float,
        direction: FloatArray,
        *,
        mirror: bool,
    ) -> Panel:
        aspect = width / self.height
        cam = fit_camera(lo, hi, aspect, direction, mirror=mirror)
        extent = float(max(hi[0] - lo[0], hi[2] - lo[2], hi[1] - lo[1]))
        return Panel(
            x=x,
            width=width,
            height=self.height,
            camera=cam,
            ground_y=ground,
            ground_center=(float(0.5 * (lo[0] + hi[0])), float(0.5 * (lo[2] + hi[2]))),
            ground_radius=1.3 * extent,
            grid_step=_nice_step(extent),
        )

    # -- drawing -----------------------------------------------------------------------------

    def skinning_matrices(self, values: FloatArray) -> FloatArray:
        """Per-joint skinning matrices ``global @ inverse_bind`` (J, 4, 4), as Creature.skin."""
        return self.creature.global_transforms(values) @ self.creature.rig.inverse_bind

    def _panel_setup(self, index: int) -> tuple[Panel, FloatArray, FloatArray]:
        import moderngl

        pnl = self.panels[index]
        ctx = self.ctx
        # GL viewports count from the bottom; panels span the full height.
        ctx.viewport = (pnl.x, 0, pnl.width, self.height)
        ctx.disable(moderngl.DEPTH_TEST)
        st = self.style
        self._bg_prog["u_top"].value = st.sky_top
        self._bg_prog["u_bottom"].value = st.sky_bottom
        self._bg_vao.render(moderngl.TRIANGLES)
        vp = pnl.camera.view_projection(pnl.aspect)
        to_light = pnl.camera.to_light()
        gp = self._ground_prog
        gp["u_vp"].write(_column_major(vp))
        gp["u_center"].value = pnl.ground_center
        gp["u_radius"].value = pnl.ground_radius
        ctx.enable(moderngl.BLEND)
        ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA
        disc, grid = self._ground_vaos[index]
        gp["u_color"].value = st.ground
        gp["u_alpha"].value = 1.0
        disc.render(moderngl.TRIANGLES)
        if st.grid_lines:
            gp["u_color"].value = st.grid
            gp["u_alpha"].value = 0.9
            grid.render(moderngl.LINES)
        ctx.disable(moderngl.BLEND)
        return pnl, vp, to_light

    def _set_lit(self, prog: Any, pnl: Panel, vp: FloatArray, to_light: FloatArray) -> None:
        prog["u_vp"].write(_column_major(vp))
        prog["u_eye"].value = tuple(float(x) for x in pnl.camera.eye)
        prog["u_to_light"].value = tuple(float(x) for x in to_light)
        prog["u_ground"].value = pnl.ground_y
        prog["u_flat_color"].value = tuple(
            float(x) * self.style.shadow_darkness for x in self.style.ground
        )

    def _draw_creature(self, values: FloatArray) -> None:
        import moderngl

        pnl, vp, to_light = self._panel_setup(0)
        prog = self._mesh_prog
        self._set_lit(prog, pnl, vp, to_light)
        prog["u_bones"].write(_column_major(self.skinning_matrices(values)))
        if self.style.shadow:
            prog["u_shadow"].value = 1
            prog["u_flat"].value = 1
            self._mesh_vao.render(moderngl.TRIANGLES)
        prog["u_shadow"].value = 0
        prog["u_flat"].value = 0
        self.ctx.enable(moderngl.DEPTH_TEST)
        self._mesh_vao.render(moderngl.TRIANGLES)

    def _draw_skeleton(
        self, positions: FloatArray | None, conf: FloatArray | None, lost: bool
    ) -> None:
        import moderngl

        pnl, vp, to_light = self._panel_setup(1)
        if positions is None:
            return
        pos = np.asarray(positions, dtype=np.float64).reshape(NUM_JOINTS, 3)
        seen = np.ones(NUM_JOINTS, bool) if conf is None else np.asarray(conf).reshape(-1) > 0.0
        colors = np.where(seen[:, None] & (not lost), JOINT_COLORS, MISSING_COLOR)
        par = np.array([b[0] for b in BONES])
        chi = np.array([b[1] for b in BONES])
        bones = bone_matrices(pos[par], pos[chi], BONE_RADIUS_M)
        radii = np.full(NUM_JOINTS, JOINT_RADIUS_M)
        radii[JOINTS.index("head")] = HEAD_RADIUS_M
        spheres = _sphere_matrices(pos, radii)
        self._inst_bufs["bones"].write(_instances(bones, colors[chi]))
        self._inst_bufs["joints"].write(_instances(spheres, colors))
        prog = self._inst_prog
        self._set_lit(prog, pnl, vp, to_light)
        for shadow in (1, 0) if self.style.shadow else (0,):
            prog["u_shadow"].value = shadow
            prog["u_flat"].value = shadow
            if not shadow:
                self.ctx.enable(moderngl.DEPTH_TEST)
            self._inst_vaos["bones"].render(moderngl.TRIANGLES, instances=len(BONES))
            self._inst_vaos["joints"].render(moderngl.TRIANGLES, instances=NUM_JOINTS)

    def render(
        self,
        values: FloatArray | None,
        skeleton: FloatArray | None = None,
        conf: FloatArray | None = None,
        *,
        lost: bool = False,
    ) -> NDArray[np.uint8]:
        """One frame ``(H, W, 3)`` uint8: the creature at DOF ``values`` (None: no creature)
        and the performer at joint ``skeleton`` positions (15, 3) (None: no performer).

        Joints with ``conf`` 0, and the whole figure when ``lost``, are drawn grey.
        """
        self._fbo.use()
        self.ctx.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
        if values is None:
            self._panel_setup(0)
        else:
            v = np.asarray(values, dtype=np.float64)
            if v.shape != (self.creature.num_dofs,):
                raise ValueError(
                    f"expected {self.creature.num_dofs} DOF values for {self.creature.name}, "
                    f"got shape {v.shape}"
                )
            self._draw_creature(v)
        self._draw_skeleton(skeleton, conf, lost)
        if self._resolve is not self._fbo:
            self.ctx.copy_framebuffer(self._resolve, self._fbo)
        data = self._resolve.read(components=3, alignment=1)
        img = np.frombuffer(data, dtype=np.uint8).reshape(self.height, self.width, 3)
        return np.ascontiguousarray(img[::-1])

    def project(self, panel: int, points: FloatArray) -> FloatArray:
        """Pixel coordinates (K, 2) (x right, y down, frame origin) of world ``points`` (K, 3)
        in ``panel`` (0 = creature, 1 = performer)."""
        pnl = self.panels[panel]
        vp = pnl.camera.view_projection(pnl.aspect)
        p = np.concatenate([np.asarray(points, float), np.ones((len(points), 1))], axis=1) @ vp.T
        ndc = p[:, :2] / p[:, 3:4]
        x = pnl.x + (ndc[:, 0] + 1.0) * 0.5 * pnl.width
        y = (1.0 - ndc[:, 1]) * 0.5 * self.height
        return np.stack([x, y], axis=1)

    def release(self) -> None:
        """Free the GL context and everything in it. Idempotent."""
        if self.ctx is not None:
            self.ctx.release()
            self.ctx = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _instances(models: FloatArray, colors: FloatArray) -> bytes:
    """Per-instance rows: the model matrix's four columns, then the colour (19 floats)."""
    cols = np.swapaxes(models, -1, -2).reshape(len(models), 16)
    return np.concatenate([cols, colors], axis=1).astype("f4").tobytes()


def _vertex_normals(mesh: Any) -> FloatArray:
    v = np.asarray(mesh.vertices, dtype=np.float64)
    tri = np.asarray(mesh.triangles, dtype=np.int64)
    fn = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, tri[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
