"""Offscreen particle rasterizer written in Taichi kernels (any arch, no Vulkan, no GUI).

2D: the domain box is letterboxed into the image (aspect ratio kept, centred, y up)
and every particle is a filled disc with a one-pixel anti-aliased edge.  Splatting is
order independent, so it can run in parallel and still give the same image every run:
each disc adds, per pixel, its optical depth ``tau = -ln(1 - a)`` (``a`` the pixel
coverage) and ``tau * colour`` into integer (fixed-point) accumulators with
``atomic_add``, and the pixel becomes ``alpha * mean_colour + (1 - alpha) * background``
with ``alpha = 1 - exp(-sum tau)`` and ``mean_colour = sum(tau c) / sum(tau)``.

3D: a pinhole camera (look-at, vertical fov) and every particle a ray-cast sphere
impostor.  The depth test is race free and deterministic:

1. ``atomic_min`` of the hit depth, its float bits read as an ``i32`` (positive IEEE
   floats order like their bit patterns), into a per-pixel depth buffer;
2. every particle whose depth at a pixel equals the stored minimum (within
   ``DEPTH_TIE_ULPS`` float steps, against recomputation rounding) claims the pixel with
   ``atomic_min`` of its index, so ties go to the lowest index;
3. one pass per pixel shades the winner (Lambert + ambient + Blinn-Phong specular from
   a key light fixed relative to the camera, a little depth fog) over a floor (the
   domain's bottom face with a grid and a soft shadow) and the domain box's edges.

Static colliders (plane / box / sphere, as in the scene's ``[[colliders]]``) are baked into
a per-pixel layer at construction (3D: again on ``set_camera``), so they cost nothing per
frame.  2D: their union's signed distance at each pixel centre, cut to the domain box,
gives a slate-grey fill with a lighter one-pixel anti-aliased line just inside their own
surface; particles are composited over it.  3D: each pixel ray is cast against them
(analytic sphere and slab box, both cut to the domain box; a plane as its part inside the
box), the hit is shaded matte grey with the particles' key light (ambient + Lambert, fog)
and its depth seeds the depth buffer, so particles in front cover it and particles behind
are hidden; spheres and boxes also add a fixed soft shadow to the floor's shadow map.
Moving colliders (``motion.py``) are drawn the same way from their declared shape and their
pose at the frame's time: ``at_time(t)`` re-bakes the layer, evaluating the shape at
``p0 + R^T (x - p)`` (2D) or casting the ray in the collider's own frame (3D).

All kernel arithmetic is ``ti.f32`` whatever ``ti.init(default_fp=...)`` says.  Fields
are allocated once in ``__init__``; ``draw`` copies the first N particles in.
"""

import math

import numpy as np
import taichi as ti

from taichi_apic.hostio import FieldPack

F32 = ti.f32
I32 = ti.i32
INT_MAX = 2147483647

FIXED_ONE = 4096.0        # fixed-point scale of the 2D optical-depth accumulators
COVER_MAX = 1.0 - 1.0 / 1024.0   # coverage clamp so that tau = -ln(1 - a) stays finite
TAU_FULL = int(-math.log(1.0 - COVER_MAX) * FIXED_ONE + 0.5)   # fixed-point tau of a covered pixel
MIN_RADIUS_PX = 0.7       # a particle never shrinks below this many pixels
NEAR = 1e-3               # near plane, metres
DEPTH_TIE_ULPS = 2        # depths this close (in float ulps) count as equal in pass 2
SHADOW_RES = 128          # floor shadow map cells along the floor's longer side

LINE_COLOR = (0.55, 0.60, 0.68)
LINE_ALPHA_2D = 0.9
LINE_ALPHA_3D = 0.65
AMBIENT, DIFFUSE, SPECULAR, SHININESS = 0.28, 0.72, 0.28, 40.0
FOG = 0.22                # fraction of background mixed into the farthest particles
FLOOR_LIFT = 0.045        # floor brightness above the background
GRID_LIFT = 0.06          # grid-line brightness above the floor
SHADOW_DARK = 0.55        # darkest a fully shadowed floor gets (fraction removed)
LIGHT_CAM = (-0.45, 0.80, -0.40)   # key light direction in camera axes (x right, y up, z forward)
COLLIDER_FILL_2D = (0.30, 0.34, 0.40)    # slate grey solid of a 2D collider
COLLIDER_EDGE_2D = (0.47, 0.52, 0.59)    # its 1-px outline, a little lighter
COLLIDER_3D = (0.50, 0.53, 0.57)         # matte grey albedo of a 3D collider
COLLIDER_SHADOW = 1.2     # floor-shadow coverage (cell areas) under a 3D sphere or box collider
SHADOW_SUB = 3            # shadow rays per shadow-map cell side for the collider shadows
FAR = 3.0e38              # "no hit" depth


def _nice_step(length: float) -> float:
    """A 1-2-5 x 10^k grid spacing giving about ten lines over ``length``."""
    raw = length / 10.0
    k = math.floor(math.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * 10.0 ** k >= raw * 0.99:
            return m * 10.0 ** k
    return 10.0 ** (k + 1)


def _parse_colliders(colliders, dim, size):
    """Collider specs -> rows for the constant fields: spheres (centre..., radius), boxes
    (min..., max...) and planes (point..., unit normal...).  In 3D a box is cut to the
    domain box here; a box wholly outside the domain is left out."""
    def vec(c, name):
        v = getattr(c, name, None)
        try:
            out = tuple(float(a) for a in v)
        except TypeError:
            out = ()
        if len(out) != dim or not all(math.isfinite(a) for a in out):
            raise ValueError(f"{c.type} collider {name} must be {dim} finite numbers, got {v!r}")
        return out

    spheres, boxes, planes = [], [], []
    for c in colliders or ():
        kind = getattr(c, "type", None)
        if getattr(c, "moving", False):
            continue            # drawn where they are at each frame (``Rasterizer.at_time``)
        if kind == "sphere":
            v = getattr(c, "radius", None)
            try:
                r = float(v)
            except (TypeError, ValueError):
                r = math.nan
            if not (math.isfinite(r) and r > 0):
                raise ValueError(f"sphere collider radius must be a positive length, got {v!r}")
            spheres.append(vec(c, "center") + (r,))
        elif kind == "box":
            lo, hi = vec(c, "min"), vec(c, "max")
            if not all(a < b for a, b in zip(lo, hi)):
                raise ValueError(f"box collider min {lo} must be below max {hi} on every axis")
            if dim == 3:
                lo = tuple(max(a, 0.0) for a in lo)
                hi = tuple(min(b, s) for b, s in zip(hi, size))
            if all(a < b for a, b in zip(lo, hi)) and all(a < s and b > 0 for a, b, s in zip(lo, hi, size)):
                boxes.append(lo + hi)
        elif kind == "plane":
            n = np.array(vec(c, "normal"))
            norm = float(np.linalg.norm(n))
            if norm == 0.0:
                raise ValueError("plane collider normal must not be the zero vector")
            planes.append(vec(c, "point") + tuple(n / norm))
        elif kind in ("mesh", "polygon"):
            continue            # baked from their shapes by render/shape_layer.py
        else:
            raise ValueError(f"collider type must be plane, box or sphere, got {kind!r}")
    return spheres, boxes, planes


class _Static:
    """A moving collider's spec seen as its static shape (for ``_parse_colliders``)."""

    def __init__(self, spec):
        self._spec = spec
        self.moving = False

    def __getattr__(self, name):
        return getattr(self._spec, name)


@ti.func
def _unit(v):
    """v / |v| in v's own float type (Matrix.normalized divides an int 1, which
    promotes to ti.init's default_fp)."""
    return v / v.norm(F32(0.0))


@ti.data_oriented
class Rasterizer:
    """Splat particles into an RGB image with Taichi kernels; see the module docstring."""

    def __init__(self, dim: int, width: int, height: int, domain_size: tuple, max_particles: int,
                 camera=None, background=(0.07, 0.09, 0.12), colliders=()):
        """An image of ``width`` x ``height`` pixels of the box [0, domain_size] (metres).

        ``max_particles`` sizes the particle fields (draw takes up to that many).
        ``camera`` (3D only): an object with ``position``, ``look_at``, ``up`` (3-tuples,
        metres) and ``fov`` (vertical, degrees); None looks at the box from the front
        (+z) and above.  ``background``: (r, g, b) in [0, 1].
        ``colliders``: static solids drawn under / with the particles, objects with the
        attributes of ``scene.schema.Collider`` (``type`` plane | box | sphere; plane:
        ``point``, ``normal`` pointing into the free side; box: ``min``, ``max``; sphere:
        ``center``, ``radius``).  They are baked here (and on ``set_camera``) into a
        per-pixel layer, so drawing them costs nothing per frame.
        """
        if dim not in (2, 3):
            raise ValueError(f"Rasterizer dim must be 2 or 3, got {dim!r}")
        if int(width) < 1 or int(height) < 1:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        size = tuple(float(s) for s in domain_size)
        if len(size) != dim or not all(math.isfinite(s) and s > 0 for s in size):
            raise ValueError(f"domain_size must be {dim} positive lengths, got {domain_size!r}")
        if int(max_particles) < 1:
            raise ValueError(f"max_particles must be at least 1, got {max_particles!r}")
        bg = tuple(float(c) for c in background)
        if len(bg) != 3:
            raise ValueError(f"background must be an (r, g, b) triple, got {background!r}")
        self.dim, self.width, self.height = dim, int(width), int(height)
        self.domain_size = size
        self.max_particles = int(max_particles)
        self.background = bg
        self.line_alpha = LINE_ALPHA_2D if dim == 2 else LINE_ALPHA_3D
        W, H = self.width, self.height
        self._wf, self._hf = float(W), float(H)     # image size as floats for the kernels

        self.x = ti.Vector.field(dim, F32, shape=self.max_particles)
        self.color = ti.Vector.field(3, F32, shape=self.max_particles)
        # [row, col], row 0 = top: the pixels the kernels loop over; the surface renderer composes into it
        self.rgb = ti.Vector.field(3, F32, shape=(H, W))
        self.bg = ti.Vector.field(3, F32, shape=())
        init = {"bg": np.asarray(bg, np.float32)}      # the small constant fields' first values
        # outline segments in pixel coordinates: (col0, row0, z0, col1, row1, z1)
        self.n_seg = ti.field(I32, shape=())
        self.seg = ti.Vector.field(6, F32, shape=12 if dim == 3 else 4)
        # colliders: small constant fields, baked once into c_rgb (and c_depth in 3D)
        spheres, boxes, planes = _parse_colliders(colliders, dim, size)
        self.n_sph, self.n_box, self.n_pl = len(spheres), len(boxes), len(planes)
        self.n_colliders = self.n_sph + self.n_box + self.n_pl
        self._plane_tol = 1e-5 * max(size)      # a plane point this far outside the box still counts
        self.csph = ti.Vector.field(dim + 1, F32, shape=max(1, self.n_sph))    # centre, radius
        self.cbox = ti.Vector.field(2 * dim, F32, shape=max(1, self.n_box))    # min, max
        self.cpl = ti.Vector.field(2 * dim, F32, shape=max(1, self.n_pl))      # point, unit normal
        for name, rows in (("csph", spheres), ("cbox", boxes), ("cpl", planes)):
            if rows:
                init[name] = np.array(rows, np.float32)
        self.c_rgb = ti.Vector.field(3, F32, shape=(H, W))    # the collider layer's colour
        # moving colliders (``motion.py``): their shape in the declared frame (type 0 sphere:
        # centre, radius; 1 box: min, max; 2 plane: point, unit normal) and their pose at the
        # frame's time (pivot p0, position p, R row by row), re-baked by ``at_time``
        from taichi_apic.motion import Motion
        movers = [c for c in colliders or () if getattr(c, "moving", False)]
        self.n_mov = len(movers)
        self.motions = [Motion(c, dim) for c in movers]
        self._mov_time = None
        if movers:
            geo = np.zeros((self.n_mov, 1 + 2 * dim), np.float32)
            for k, c in enumerate(movers):
                sph, box, pl = _parse_colliders([_Static(c)], dim, (math.inf,) * dim)
                code, row = (0, sph[0]) if sph else (1, box[0]) if box else (2, pl[0])
                geo[k, 0] = code
                geo[k, 1:1 + len(row)] = row
            self.cmov = ti.Vector.field(1 + 2 * dim, F32, shape=self.n_mov)
            self.cmov_pose = ti.Vector.field(2 * dim + dim * dim, F32, shape=self.n_mov)
            init["cmov"], init["cmov_pose"] = geo, self._pose_rows(0.0)
        if dim == 3:
            self.eye = ti.Vector.field(3, F32, shape=())
            self.axes = ti.Matrix.field(3, 3, F32, shape=())   # rows: right, up, forward
            self.focal = ti.field(F32, shape=())                # pixels per unit tan
            self.inv_focal = ti.field(F32, shape=())
            self.light = ti.Vector.field(3, F32, shape=())      # camera axes, unit
            self.fog_z = ti.Vector.field(2, F32, shape=())      # nearest, farthest box depth
        # the small constant fields are written from the host together (``upload``): one
        # kernel for all of them, where each field's own from_numpy / f[None] = compiles one;
        # no kernel writes them, so a partial upload needs no read-back (host_written)
        names = ("bg", "n_seg", "seg", "csph", "cbox", "cpl", "cmov", "cmov_pose",
                 "eye", "axes", "focal", "inv_focal", "light", "fog_z")
        self._uniforms = FieldPack({k: getattr(self, k) for k in names if getattr(self, k, None) is not None},
                                   host_written=True)
        self.upload(**init)
        self.shape_colliders = [c for c in colliders or () if getattr(c, "type", None) in ("mesh", "polygon")]

        if dim == 2:
            margin = max(2.0, 0.02 * min(W, H))
            self.scale = min((W - 2 * margin) / size[0], (H - 2 * margin) / size[1])
            if self.scale <= 0:
                raise ValueError(f"image {W}x{H} is too small to show the domain")
            self.origin = ((W - self.scale * size[0]) / 2.0, (H - self.scale * size[1]) / 2.0)
            self.tau = ti.field(I32, shape=(H, W))
            self.tau_rgb = ti.Vector.field(3, I32, shape=(H, W))
            self._set_outline_2d()
            self._bake_colliders_2d()
            self._bake_shape_colliders()
        else:
            self.depth = ti.field(I32, shape=(H, W))
            self.owner = ti.field(I32, shape=(H, W))
            # The floor is the domain face at the low end of the camera's up axis (fixed
            # here, at construction); the shadow map covers it.
            cam = camera if camera is not None else _default_camera(size)
            up = np.asarray(cam.up, dtype=np.float64)
            self.floor_axis = int(np.argmax(np.abs(up)))
            self.floor_h = 0.0 if up[self.floor_axis] > 0 else size[self.floor_axis]
            self.plane_axes = tuple(a for a in range(3) if a != self.floor_axis)
            ext = [size[a] for a in self.plane_axes]
            self.shadow_cell = max(ext) / SHADOW_RES
            self.shadow_shape = tuple(max(1, int(math.ceil(e / self.shadow_cell))) for e in ext)
            self.shadow = ti.field(I32, shape=self.shadow_shape)
            self.c_depth = ti.field(F32, shape=(H, W))          # collider view depth, < 0: none
            self.c_shadow = ti.field(F32, shape=self.shadow_shape)   # collider floor shadow, fixed point
            self.grid_step = _nice_step(max(ext))
            self.set_camera(cam)

    # ------------------------------------------------------------------ set-up (host)
    def _set_outline_2d(self):
        """The domain rectangle on the pixel rows and columns just outside the domain, through
        pixel centres so the line is crisp, where particles inside never hide it."""
        (x0, y0), (x1, y1) = self.world_to_pixel(np.array([[0.0, 0.0], self.domain_size]))
        x0, x1 = math.floor(x0) - 0.5, math.ceil(x1) + 0.5       # y0: bottom row, y1: top row
        y0, y1 = math.ceil(y0) + 0.5, math.floor(y1) - 0.5
        corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        segs = np.zeros((4, 6), np.float32)
        for k in range(4):
            (a0, a1), (b0, b1) = corners[k], corners[(k + 1) % 4]
            segs[k] = (a0, a1, 1.0, b0, b1, 1.0)
        self.upload(seg=segs, n_seg=np.array(4, np.int32))

    def set_camera(self, camera):
        """Point the 3D camera (``.position``, ``.look_at``, ``.up``, ``.fov`` in degrees)."""
        if self.dim != 3:
            raise ValueError("set_camera is for 3D rasterizers")
        eye = np.asarray(camera.position, np.float64)
        fwd = np.asarray(camera.look_at, np.float64) - eye
        if eye.shape != (3,) or fwd.shape != (3,) or np.linalg.norm(fwd) == 0:
            raise ValueError("camera position and look_at must be distinct 3-vectors")
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, np.asarray(camera.up, np.float64))
        if np.linalg.norm(right) < 1e-9:
            raise ValueError("camera up must not be parallel to the viewing direction")
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        fov = float(camera.fov)
        if not 0.0 < fov < 179.0:
            raise ValueError(f"camera fov must be in (0, 179) degrees, got {fov}")
        self._eye = eye
        self._axes = np.stack([right, up, fwd])
        self._focal = 0.5 * self.height / math.tan(math.radians(fov) / 2.0)
        light = np.asarray(LIGHT_CAM, np.float64)
        self.light_camera = light / np.linalg.norm(light)
        self.light_world = self._axes.T @ self.light_camera

        # box corners and edges in camera coordinates, clipped to the near plane
        size = np.asarray(self.domain_size)
        corners = np.array([[(k >> a) & 1 for a in range(3)] for k in range(8)], np.float64) * size
        cam = (corners - eye) @ self._axes.T
        zs = np.clip(cam[:, 2], NEAR, None)
        fog_z = (float(zs.min()), float(max(zs.max(), zs.min() + 1e-6)))
        segs = []
        for i in range(8):
            for a in range(3):
                j = i | (1 << a)
                if j == i:
                    continue
                p, q = cam[i].copy(), cam[j].copy()
                if p[2] < NEAR and q[2] < NEAR:
                    continue
                if p[2] < NEAR:
                    p = q + (p - q) * (q[2] - NEAR) / (q[2] - p[2])
                elif q[2] < NEAR:
                    q = p + (q - p) * (p[2] - NEAR) / (p[2] - q[2])
                (c0, r0), (c1, r1) = self._project_camera(np.stack([p, q]))
                segs.append((c0, r0, p[2], c1, r1, q[2]))
        arr = np.zeros((12, 6), np.float32)
        if segs:
            arr[:len(segs)] = np.array(segs, np.float32)
        self.upload(eye=eye, axes=self._axes, focal=np.array(self._focal), inv_focal=np.array(1.0 / self._focal),
                    light=self.light_camera, fog_z=np.array(fog_z), seg=arr, n_seg=np.array(len(segs)))
        self._bake_colliders_3d()
        self._bake_shape_colliders()

    def upload(self, **arrays):
        """Set some of the small constant fields (name=array) in one copy."""
        self._uniforms.from_numpy(arrays)

    def _pose_rows(self, t):
        rows = []
        for m in self.motions:
            pose = m.at(t)
            rows.append(list(m.pivot) + list(pose.p) + [c for r in pose.R for c in r])
        return np.array(rows, np.float32)

    def _set_poses(self, t):
        self.upload(cmov_pose=self._pose_rows(t))

    def at_time(self, t):
        """Draw the moving colliders where they are at time t (re-bakes the collider layer;
        nothing to do without moving colliders, or at the time already drawn)."""
        if not self.n_mov or self._mov_time == float(t):
            return
        self._mov_time = float(t)
        self._set_poses(float(t))
        if self.dim == 2:
            self._bake_colliders_2d()
        else:
            self._bake_colliders_3d()
        self._bake_shape_colliders()

    @ti.func
    def _mover(self, i):
        """Moving collider i: its type code, shape row and pose (p0, p, R)."""
        g = self.cmov[i]
        q = self.cmov_pose[i]
        dim = ti.static(self.dim)
        p0 = ti.Vector([q[k] for k in ti.static(range(dim))])
        p = ti.Vector([q[dim + k] for k in ti.static(range(dim))])
        R = ti.Matrix([[q[2 * dim + dim * a + b] for b in ti.static(range(dim))] for a in ti.static(range(dim))])
        return g, p0, p, R

    def _bake_shape_colliders(self):
        """Mesh and polygon colliders into the collider layer (render/shape_layer.py)."""
        if self.shape_colliders:
            from taichi_apic.render import shape_layer
            shape_layer.bake(self, self.shape_colliders)

    def _project_camera(self, cam: np.ndarray) -> np.ndarray:
        z = cam[:, 2]
        col = self.width / 2.0 + self._focal * cam[:, 0] / z
        row = self.height / 2.0 - self._focal * cam[:, 1] / z
        return np.stack([col, row], axis=1)

    def world_to_pixel(self, points: np.ndarray) -> np.ndarray:
        """Continuous pixel coordinates (col, row) of world points, as the kernels use them.

        Pixel (row, col) spans [col, col + 1) x [row, row + 1); its centre is at
        (col + 0.5, row + 0.5).  In 3D a third column holds the camera depth (metres
        along the viewing direction).
        """
        p = np.asarray(points, np.float64).reshape(-1, self.dim)
        if self.dim == 2:
            col = self.origin[0] + self.scale * p[:, 0]
            row = self.height - (self.origin[1] + self.scale * p[:, 1])
            return np.stack([col, row], axis=1)
        cam = (p - self._eye) @ self._axes.T
        return np.concatenate([self._project_camera(cam), cam[:, 2:3]], axis=1)

    # ------------------------------------------------------------------ drawing (host)
    def draw(self, x: np.ndarray, color: np.ndarray, radius: float) -> np.ndarray:
        """Render particles at ``x`` (N, dim) metres with ``color`` (N, 3) in [0, 1].

        ``radius`` is the particle radius in metres.  Returns a (height, width, 3)
        uint8 image, row 0 at the top.  Colour values are written as given
        (value * 255), with no transfer curve.
        """
        x = np.ascontiguousarray(x, dtype=np.float32)
        color = np.ascontiguousarray(color, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"x must have shape (N, {self.dim}), got {x.shape}")
        n = x.shape[0]
        if color.shape != (n, 3):
            raise ValueError(f"color must have shape ({n}, 3), got {color.shape}")
        if n > self.max_particles:
            raise ValueError(f"{n} particles exceed this rasterizer's max_particles={self.max_particles}")
        radius = float(radius)
        if not (math.isfinite(radius) and radius >= 0):
            raise ValueError(f"radius must be a finite non-negative length, got {radius!r}")
        if n == 0:                            # the kernel takes arrays of at least one row
            x, color = np.zeros((1, self.dim), np.float32), np.zeros((1, 3), np.float32)
        r_px = max(radius * self.scale, MIN_RADIUS_PX) if self.dim == 2 else 0.0
        img = np.empty((self.height, self.width, 3), np.float32)
        self._draw(n, x, color, r_px, radius, img)
        return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    # ------------------------------------------------------------------ colliders
    @ti.func
    def _box_sdf(self, x, lo, hi):
        """Signed distance from x to the box lo..hi (negative inside, exact outside)."""
        q = ti.abs(x - F32(0.5) * (lo + hi)) - F32(0.5) * (hi - lo)
        return ti.max(q, F32(0.0)).norm(F32(0.0)) + ti.min(q.max(), F32(0.0))

    @ti.func
    def _collider_sdf(self, x):
        """Signed distance (metres) from x to the union of the colliders, negative inside;
        FAR without colliders."""
        d = F32(FAR)
        for i in range(self.n_sph):
            g = self.csph[i]
            c = ti.Vector([g[k] for k in ti.static(range(self.dim))])
            d = ti.min(d, (x - c).norm(F32(0.0)) - g[self.dim])
        for i in range(self.n_box):
            g = self.cbox[i]
            lo = ti.Vector([g[k] for k in ti.static(range(self.dim))])
            hi = ti.Vector([g[self.dim + k] for k in ti.static(range(self.dim))])
            d = ti.min(d, self._box_sdf(x, lo, hi))
        for i in range(self.n_pl):
            g = self.cpl[i]
            p = ti.Vector([g[k] for k in ti.static(range(self.dim))])
            n = ti.Vector([g[self.dim + k] for k in ti.static(range(self.dim))])
            d = ti.min(d, (x - p).dot(n))
        if ti.static(self.n_mov > 0):
            for i in range(self.n_mov):
                g, p0, p, R = self._mover(i)
                xb = p0 + R.transpose() @ (x - p)        # x in the collider's declared frame
                a = ti.Vector([g[1 + k] for k in ti.static(range(self.dim))])
                b = ti.Vector([g[1 + self.dim + k] for k in ti.static(range(self.dim))])
                if g[0] == 0:
                    d = ti.min(d, (xb - a).norm(F32(0.0)) - b[0])
                elif g[0] == 1:
                    d = ti.min(d, self._box_sdf(xb, a, b))
                else:
                    d = ti.min(d, (xb - a).dot(b))
        return d

    @ti.kernel
    def _bake_colliders_2d(self):
        """The collider layer: per pixel centre (in metres), the colliders' union SDF cut to the
        domain box gives a slate fill with coverage clamp(1/2 - d, 0, 1) (d in pixels) and a
        lighter 1-px anti-aliased line just inside the colliders' own surface."""
        s = F32(self.scale)
        size = ti.Vector([F32(self.domain_size[0]), F32(self.domain_size[1])])
        fill = ti.Vector([F32(COLLIDER_FILL_2D[k]) for k in ti.static(range(3))])
        edge = ti.Vector([F32(COLLIDER_EDGE_2D[k]) for k in ti.static(range(3))])
        for r, c in self.c_rgb:
            pc = self._pixel_centre(r, c)
            x = ti.Vector([(pc[0] - F32(self.origin[0])) / s,
                           (F32(self._hf) - pc[1] - F32(self.origin[1])) / s])
            d = self._collider_sdf(x) * s
            d_dom = self._box_sdf(x, ti.Vector([F32(0.0), F32(0.0)]), size) * s
            inside = ti.min(ti.max(F32(0.5) - d_dom, F32(0.0)), F32(1.0))
            a = ti.min(ti.max(F32(0.5) - ti.max(d, d_dom), F32(0.0)), F32(1.0))
            line = ti.min(ti.max(F32(1.0) - ti.abs(d + F32(0.5)), F32(0.0)), F32(1.0)) * inside
            out = self.bg[None] * (F32(1.0) - a) + fill * a
            self.c_rgb[r, c] = out * (F32(1.0) - line) + edge * line

    @ti.func
    def _slab(self, o, D, lo, hi):
        """Ray o + t D against the box lo..hi (slab method): entry t, exit t and the outward
        normal of the entry face; entry > exit when the ray misses."""
        tn, tf = F32(-FAR), F32(FAR)
        nrm = ti.Vector([F32(0.0), F32(0.0), F32(0.0)])
        for k in ti.static(range(3)):
            if ti.abs(D[k]) < F32(1e-12):
                if o[k] < lo[k] or o[k] > hi[k]:
                    tn = F32(FAR)
            else:
                ta = (lo[k] - o[k]) / D[k]
                tb = (hi[k] - o[k]) / D[k]
                t0, t1 = ti.min(ta, tb), ti.max(ta, tb)
                if t0 > tn:
                    tn = t0
                    nrm = ti.Vector([F32(0.0), F32(0.0), F32(0.0)])
                    nrm[k] = -ti.math.sign(D[k])
                tf = ti.min(tf, t1)
        return tn, tf, nrm

    @ti.func
    def _hit_colliders(self, o, D, tmin, with_planes: ti.template()):
        """Nearest t > tmin where the ray o + t D (world) enters a collider cut to the domain
        box, and the world normal there (facing the ray for planes); t = FAR when it misses.
        Spheres: analytic, intersected with the domain box's slab interval; boxes (already
        cut to the domain): slabs; planes: the plane inside the domain box."""
        lo = ti.Vector([F32(0.0), F32(0.0), F32(0.0)])
        hi = ti.Vector([F32(self.domain_size[k]) for k in ti.static(range(3))])
        bn, bf, bnrm = self._slab(o, D, lo, hi)
        t_best = F32(FAR)
        n_best = ti.Vector([F32(0.0), F32(1.0), F32(0.0)])
        if bn <= bf and bf > tmin:
            for i in range(self.n_sph):
                g = self.csph[i]
                c = ti.Vector([g[0], g[1], g[2]])
                R = g[3]
                oc = o - c
                a = D.dot(D)
                b = oc.dot(D)
                disc = b * b - a * (oc.dot(oc) - R * R)
                if disc >= 0:
                    sq = ti.sqrt(disc)
                    t0, t1 = (-b - sq) / a, (-b + sq) / a
                    t_in, t_out = ti.max(t0, bn), ti.min(t1, bf)
                    if t_in <= t_out and t_in > tmin and t_in < t_best:
                        t_best = t_in
                        if t0 >= bn:
                            n_best = (o + t0 * D - c) / R
                        else:
                            n_best = bnrm
            for i in range(self.n_box):
                g = self.cbox[i]
                tn, tf, nrm = self._slab(o, D, ti.Vector([g[0], g[1], g[2]]), ti.Vector([g[3], g[4], g[5]]))
                if tn <= tf and tn > tmin and tn < t_best:
                    t_best, n_best = tn, nrm
            if ti.static(self.dim == 3 and self.n_mov > 0):
                for i in range(self.n_mov):
                    # the ray in the collider's declared frame (R keeps t), the normal back
                    g, p0, p, R = self._mover(i)
                    ob = p0 + R.transpose() @ (o - p)
                    Db = R.transpose() @ D
                    a = ti.Vector([g[1], g[2], g[3]])
                    b = ti.Vector([g[4], g[5], g[6]])
                    t_in = F32(FAR)
                    nb = ti.Vector([F32(0.0), F32(1.0), F32(0.0)])
                    if g[0] == 0:
                        oc = ob - a
                        qa = Db.dot(Db)
                        qb = oc.dot(Db)
                        disc = qb * qb - qa * (oc.dot(oc) - g[4] * g[4])
                        if disc >= 0:
                            t0 = (-qb - ti.sqrt(disc)) / qa
                            t_in = t0
                            nb = (ob + t0 * Db - a) / g[4]
                    elif g[0] == 1:
                        tn, tf, nrm = self._slab(ob, Db, a, b)
                        if tn <= tf:
                            t_in, nb = tn, nrm
                    elif ti.static(with_planes):
                        den = b.dot(Db)
                        if ti.abs(den) > F32(1e-12):
                            t_in = (a - ob).dot(b) / den
                            nb = b
                            if den > 0:
                                nb = -b
                    if t_in >= bn and t_in <= bf and t_in > tmin and t_in < t_best:
                        t_best = t_in
                        n_best = R @ nb
            if ti.static(with_planes):
                tol = F32(self._plane_tol)
                for i in range(self.n_pl):
                    g = self.cpl[i]
                    p = ti.Vector([g[0], g[1], g[2]])
                    n = ti.Vector([g[3], g[4], g[5]])
                    den = n.dot(D)
                    if ti.abs(den) > F32(1e-12):
                        t = (p - o).dot(n) / den
                        if t > tmin and t < t_best:
                            P = o + t * D
                            inside = True
                            for k in ti.static(range(3)):
                                if P[k] < -tol or P[k] > hi[k] + tol:
                                    inside = False
                            if inside:
                                t_best = t
                                n_best = n
                                if den > 0:
                                    n_best = -n
        return t_best, n_best

    @ti.kernel
    def _bake_colliders_3d(self):
        """The collider layer for the current camera: per pixel, the view depth (ray scaled to
        unit view depth) and colour of the nearest collider, matte grey lit like the particles
        (ambient + Lambert, depth fog); and the colliders' floor shadow: the fraction of
        SHADOW_SUB^2 rays per shadow-map cell from the floor toward the key light that a
        sphere or box collider blocks."""
        eye = self.eye[None]
        A = self.axes[None]
        L = self.light[None]
        alb = ti.Vector([F32(COLLIDER_3D[k]) for k in ti.static(range(3))])
        zr = self.fog_z[None]
        for r, c in self.c_rgb:
            e = self._ray(r, c)
            t, n = self._hit_colliders(eye, A.transpose() @ e, F32(NEAR), True)
            if t < F32(FAR):
                lam = ti.max((A @ n).dot(L), F32(0.0))
                out = alb * (F32(AMBIENT) + F32(DIFFUSE) * lam)
                fog = F32(FOG) * ti.min(ti.max((t - zr[0]) / (zr[1] - zr[0]), F32(0.0)), F32(1.0))
                self.c_rgb[r, c] = out * (F32(1.0) - fog) + self.bg[None] * fog
                self.c_depth[r, c] = t
            else:
                self.c_rgb[r, c] = self.bg[None]
                self.c_depth[r, c] = F32(-1.0)
        Lw = _unit(A.transpose() @ L)
        a = ti.static(self.floor_axis)
        a0, a1 = ti.static(self.plane_axes[0], self.plane_axes[1])
        for i, j in self.c_shadow:
            hits = 0
            if ti.static(self.n_sph + self.n_box > 0):
                for si, sj in ti.ndrange(SHADOW_SUB, SHADOW_SUB):
                    P = ti.Vector([F32(0.0), F32(0.0), F32(0.0)])
                    P[a] = F32(self.floor_h)
                    P[a0] = (ti.cast(i, F32) + (ti.cast(si, F32) + F32(0.5)) / F32(float(SHADOW_SUB))) * F32(self.shadow_cell)
                    P[a1] = (ti.cast(j, F32) + (ti.cast(sj, F32) + F32(0.5)) / F32(float(SHADOW_SUB))) * F32(self.shadow_cell)
                    t, _n = self._hit_colliders(P, Lw, F32(1e-5), False)
                    if t < F32(FAR):
                        hits += 1
            self.c_shadow[i, j] = (F32(COLLIDER_SHADOW * FIXED_ONE / SHADOW_SUB ** 2)
                                   * ti.cast(hits, F32))

    # ------------------------------------------------------------------ kernels
    @ti.kernel
    def _draw(self, n: I32, x: ti.types.ndarray(dtype=F32, ndim=2), color: ti.types.ndarray(dtype=F32, ndim=2),
              r_px: F32, radius: F32, img: ti.types.ndarray(dtype=F32, ndim=3)):
        """A whole frame in one kernel (one compiled kernel, not five, on a cold start): load the
        particles, clear the buffers, splat (2D discs; 3D spheres, depth pass then claim pass),
        compose into ``img`` (H, W, 3)."""
        self._load_body(n, x, color)
        self._clear_body()
        if ti.static(self.dim == 2):
            self._splat_discs(n, r_px)
        else:
            self._splat_spheres(n, radius, False)
            self._splat_spheres(n, radius, True)
        self._compose(radius, img)

    @ti.kernel
    def _load(self, n: I32, x: ti.types.ndarray(dtype=F32, ndim=2),
              color: ti.types.ndarray(dtype=F32, ndim=2)):
        self._load_body(n, x, color)

    @ti.kernel
    def _clear(self):
        self._clear_body()

    @ti.func
    def _load_body(self, n, x: ti.template(), color: ti.template()):
        """Copy the first n particle positions and colours into the fields."""
        for p in range(n):
            for d in ti.static(range(self.dim)):
                self.x[p][d] = x[p, d]
            for k in ti.static(range(3)):
                self.color[p][k] = color[p, k]

    @ti.func
    def _clear_body(self):
        """Reset the per-pixel accumulators (2D) or depth buffer, owners and shadow map (3D)."""
        for r, c in self.rgb:
            if ti.static(self.dim == 2):
                self.tau[r, c] = 0
                self.tau_rgb[r, c] = ti.Vector([0, 0, 0], I32)
            else:
                cz = self.c_depth[r, c]         # colliders occupy the depth buffer first
                self.depth[r, c] = INT_MAX
                if cz > 0:
                    self.depth[r, c] = ti.bit_cast(ti.max(cz, F32(NEAR)), I32)
                self.owner[r, c] = INT_MAX
        if ti.static(self.dim == 3):
            for I in ti.grouped(self.shadow):
                self.shadow[I] = 0

    @ti.func
    def _finite(self, v):
        """True when every component of v is a finite number (NaN fails the comparison)."""
        ok = True
        for d in ti.static(range(v.n)):
            if not (ti.abs(v[d]) < F32(1e30)):
                ok = False
        return ok

    @ti.func
    def _pixel_span(self, lo, hi):
        """Pixel index ranges [c0, c1) x [r0, r1), a superset of the pixels whose centres lie
        in the screen box lo..hi, clamped to the image."""
        W, H = F32(self._wf), F32(self._hf)
        c0 = ti.cast(ti.floor(ti.min(ti.max(lo[0] - F32(0.5), F32(0.0)), W)), I32)
        c1 = ti.cast(ti.ceil(ti.min(ti.max(hi[0] + F32(0.5), F32(0.0)), W)), I32)
        r0 = ti.cast(ti.floor(ti.min(ti.max(lo[1] - F32(0.5), F32(0.0)), H)), I32)
        r1 = ti.cast(ti.ceil(ti.min(ti.max(hi[1] + F32(0.5), F32(0.0)), H)), I32)
        return c0, c1, r0, r1

    @ti.func
    def _pixel_centre(self, r, c):
        """Continuous (col, row) coordinates of the centre of pixel (r, c)."""
        return ti.Vector([ti.cast(c, F32) + F32(0.5), ti.cast(r, F32) + F32(0.5)])

    # ---- 2D
    @ti.func
    def _to_screen_2d(self, x):
        """Domain metres -> continuous pixel coordinates (col, row), y up."""
        s = F32(self.scale)
        return ti.Vector([F32(self.origin[0]) + s * x[0],
                          F32(self._hf) - (F32(self.origin[1]) + s * x[1])])

    @ti.func
    def _splat_discs(self, n, r_px):
        """2D discs: per pixel of each disc's bounding square, coverage a = clamp(r - d + 1/2, 0, 1)
        and optical depth tau = -ln(1 - a) go into fixed-point sums of tau and tau * colour."""
        for p in range(n):
            q = self._to_screen_2d(self.x[p])
            if self._finite(q):
                reach = r_px + F32(0.5)        # coverage is zero beyond r + 1/2
                c0, c1, r0, r1 = self._pixel_span(q - reach, q + reach)
                col = ti.min(ti.max(self.color[p], F32(0.0)), F32(1.0))
                full_rgb = ti.cast(F32(float(TAU_FULL)) * col + F32(0.5), I32)
                full_d = r_px + F32(0.5) - F32(COVER_MAX)   # a >= COVER_MAX inside this
                for r in range(r0, r1):
                    for c in range(c0, c1):
                        e = self._pixel_centre(r, c) - q
                        d2 = e.dot(e)
                        if d2 <= full_d * full_d:
                            ti.atomic_add(self.tau[r, c], TAU_FULL)
                            ti.atomic_add(self.tau_rgb[r, c], full_rgb)
                        elif d2 < reach * reach:
                            a = r_px - ti.sqrt(d2) + F32(0.5)
                            w = ti.cast(-ti.log(F32(1.0) - a) * F32(FIXED_ONE) + F32(0.5), I32)
                            if w > 0:
                                ti.atomic_add(self.tau[r, c], w)
                                ti.atomic_add(self.tau_rgb[r, c],
                                              ti.cast(ti.cast(w, F32) * col + F32(0.5), I32))

    # ---- 3D
    @ti.func
    def _to_camera(self, x):
        """World metres -> camera axes (x right, y up, z forward), metres."""
        return self.axes[None] @ (x - self.eye[None])

    @ti.func
    def _ray(self, r, c):
        """Ray direction e through the centre of pixel (r, c), camera axes, scaled to e.z = 1
        so that the point s e lies at view depth s."""
        pc = self._pixel_centre(r, c)
        g = self.inv_focal[None]
        return ti.Vector([(pc[0] - F32(self._wf) * F32(0.5)) * g,
                          (F32(self._hf) * F32(0.5) - pc[1]) * g, F32(1.0)])

    @ti.func
    def _sphere_radius(self, c, radius):
        """The drawn radius: at least MIN_RADIUS_PX pixels at the sphere's depth."""
        return ti.max(radius, F32(MIN_RADIUS_PX) * c[2] / self.focal[None])

    @ti.func
    def _hit_sphere(self, c, R, e):
        """View depth s of the near surface of the sphere |X - c| = R along the ray s e
        (e.z = 1): with k = e.c / e.e the closest approach, s = k - sqrt((R^2 - |c - k e|^2) / e.e);
        -1 when the ray misses."""
        ee = e.dot(e)
        k = e.dot(c) / ee
        perp = c - k * e
        h2 = R * R - perp.dot(perp)
        s = F32(-1.0)
        if h2 >= 0 and k > 0:
            s = k - ti.sqrt(h2 / ee)
        return s

    @ti.func
    def _sphere_box(self, c, R):
        """Screen bounding box of a sphere (camera coords c, radius R, c.z > R): x/z and y/z
        over the enclosing cube reach their extremes at its corners."""
        zn, zf = c[2] - R, c[2] + R
        f = self.focal[None]
        xmin = ti.min((c[0] - R) / zn, (c[0] - R) / zf)
        xmax = ti.max((c[0] + R) / zn, (c[0] + R) / zf)
        ymin = ti.min((c[1] - R) / zn, (c[1] - R) / zf)
        ymax = ti.max((c[1] + R) / zn, (c[1] + R) / zf)
        lim = F32(4.0) * F32(self._wf + self._hf) / f     # keep the cast to int in range
        xmin, xmax = ti.max(xmin, -lim), ti.min(xmax, lim)
        ymin, ymax = ti.max(ymin, -lim), ti.min(ymax, lim)
        w2, h2 = F32(self._wf) * F32(0.5), F32(self._hf) * F32(0.5)
        lo = ti.Vector([w2 + f * xmin, h2 - f * ymax])
        hi = ti.Vector([w2 + f * xmax, h2 - f * ymin])
        return lo, hi

    @ti.func
    def _floor_coords(self, x):
        """Shadow-map cell of a point dropped onto the floor along the key light."""
        L = self.axes[None].transpose() @ self.light[None]
        a = ti.static(self.floor_axis)
        s = (x[a] - F32(self.floor_h)) / ti.max(ti.abs(L[a]), F32(0.2))
        u = ti.Vector([x[ti.static(self.plane_axes[0])] - s * L[ti.static(self.plane_axes[0])],
                       x[ti.static(self.plane_axes[1])] - s * L[ti.static(self.plane_axes[1])]])
        return u / F32(self.shadow_cell)

    @ti.func
    def _splat_spheres(self, n, radius, claim: ti.template()):
        """3D sphere impostors over each sphere's screen bounding box.  claim=False: pass 1,
        atomic_min of the hit depth bits into the depth buffer (and the floor shadow map).
        claim=True: pass 2, particles whose depth equals the stored minimum take the pixel
        with atomic_min of their index, so ties go to the lowest index."""
        for p in range(n):
            c = self._to_camera(self.x[p])
            R = self._sphere_radius(c, radius)
            if self._finite(c) and c[2] > R + F32(NEAR):
                lo, hi = self._sphere_box(c, R)
                c0, c1, r0, r1 = self._pixel_span(lo, hi)
                for r in range(r0, r1):
                    for cc in range(c0, c1):
                        s = self._hit_sphere(c, R, self._ray(r, cc))
                        if s > 0:
                            key = ti.bit_cast(ti.cast(ti.max(s, F32(NEAR)), F32), I32)
                            if ti.static(not claim):
                                ti.atomic_min(self.depth[r, cc], key)
                            else:
                                if key - self.depth[r, cc] <= DEPTH_TIE_ULPS:
                                    ti.atomic_min(self.owner[r, cc], p)
            if ti.static(not claim):
                if self._finite(self.x[p]):
                    self._splat_shadow(self._floor_coords(self.x[p]), radius / F32(self.shadow_cell))

    @ti.func
    def _splat_shadow(self, u, Rc):
        """Add a disc of radius Rc (cells) at shadow-map point u: cell weights
        w = clamp(Rc - d + 1/2, 0, 1), rescaled so that they sum to the disc area pi Rc^2
        (in cell areas, fixed point), so small and large particles darken alike."""
        reach = Rc + F32(1.0)
        i0 = ti.max(ti.cast(ti.floor(u[0] - reach), I32), 0)
        i1 = ti.min(ti.cast(ti.ceil(u[0] + reach), I32), self.shadow_shape[0])
        j0 = ti.max(ti.cast(ti.floor(u[1] - reach), I32), 0)
        j1 = ti.min(ti.cast(ti.ceil(u[1] + reach), I32), self.shadow_shape[1])
        total = F32(0.0)
        for i in range(i0, i1):
            for j in range(j0, j1):
                d = (ti.Vector([ti.cast(i, F32), ti.cast(j, F32)]) + F32(0.5) - u).norm(F32(0.0))
                total += ti.min(ti.max(Rc - d + F32(0.5), F32(0.0)), F32(1.0))
        if total > 0:
            norm = F32(math.pi) * Rc * Rc / total * F32(FIXED_ONE)
            for i in range(i0, i1):
                for j in range(j0, j1):
                    d = (ti.Vector([ti.cast(i, F32), ti.cast(j, F32)]) + F32(0.5) - u).norm(F32(0.0))
                    w = ti.min(ti.max(Rc - d + F32(0.5), F32(0.0)), F32(1.0))
                    k = ti.cast(w * norm + F32(0.5), I32)
                    if k > 0:
                        ti.atomic_add(self.shadow[i, j], k)

    @ti.func
    def _shadow_at(self, P):
        """Floor shadow opacity at floor point P: SHADOW_DARK (1 - exp(-coverage)), the
        coverage (shadow discs' area per cell area) bilinearly interpolated."""
        a0, a1 = ti.static(self.plane_axes[0], self.plane_axes[1])
        u = ti.Vector([P[a0], P[a1]]) / F32(self.shadow_cell) - F32(0.5)
        i, j = ti.cast(ti.floor(u[0]), I32), ti.cast(ti.floor(u[1]), I32)
        fx, fy = u[0] - ti.cast(i, F32), u[1] - ti.cast(j, F32)
        cover = F32(0.0)
        for di, dj in ti.static(ti.ndrange(2, 2)):
            ii, jj = i + di, j + dj
            w = (di * fx + (1 - di) * (F32(1.0) - fx)) * (dj * fy + (1 - dj) * (F32(1.0) - fy))
            if 0 <= ii < self.shadow_shape[0] and 0 <= jj < self.shadow_shape[1]:
                cover += w * (ti.cast(self.shadow[ii, jj], F32) + self.c_shadow[ii, jj])
        return F32(SHADOW_DARK) * (F32(1.0) - ti.exp(-cover / F32(FIXED_ONE)))

    @ti.func
    def _floor(self, e):
        """Colour and view depth of the floor face along the pixel ray s e (depth < 0: miss).
        A lighter tint than the background, 1-2-5 grid lines with pixel-footprint
        anti-aliasing that fade out before they alias, and the contact shadow."""
        a = ti.static(self.floor_axis)
        D = self.axes[None].transpose() @ e        # world direction, view depth per unit
        eye = self.eye[None]
        out = self.bg[None]
        depth = F32(-1.0)
        denom = D[a]
        if ti.abs(denom) > F32(1e-6):
            t = (F32(self.floor_h) - eye[a]) / denom
            if t > 0:
                P = eye + t * D
                inside = True
                for k in ti.static(self.plane_axes):
                    if P[k] < 0 or P[k] > F32(self.domain_size[k]):
                        inside = False
                if inside:
                    depth = t
                    out = out + F32(FLOOR_LIFT)
                    # world size of a pixel on the floor: ray length / f over the cosine of incidence
                    elen = e.norm(F32(0.0))
                    footprint = t * elen * self.inv_focal[None] / ti.max(ti.abs(denom) / elen, F32(0.15))
                    step = F32(self.grid_step)
                    fade = ti.min(ti.max(F32(1.5) - F32(6.0) * footprint / step, F32(0.0)), F32(1.0))
                    line = F32(0.0)
                    for k in ti.static(self.plane_axes):
                        g = P[k] / step
                        dist = ti.abs(g - ti.round(g)) * step
                        line = ti.max(line, ti.min(ti.max(F32(1.0) - dist / footprint, F32(0.0)), F32(1.0)))
                    out = out + F32(GRID_LIFT) * line * fade
                    out = out * (F32(1.0) - self._shadow_at(P))
        return out, depth

    @ti.func
    def _shade_sphere(self, p, e, radius):
        """Sphere surface colour along the pixel ray s e: c (ambient + diffuse max(n.L, 0)) +
        specular max(n.H, 0)^shininess with H = normalize(L + V), V = -e / |e|, then depth fog
        toward the background.  Returns the colour and the view depth."""
        c = self._to_camera(self.x[p])
        R = self._sphere_radius(c, radius)
        z = ti.max(self._hit_sphere(c, R, e), F32(0.0))
        n = _unit(z * e - c)
        L = self.light[None]
        H = _unit(L - _unit(e))
        lam = ti.max(n.dot(L), F32(0.0))
        spec = ti.pow(ti.max(n.dot(H), F32(0.0)), F32(SHININESS))
        col = ti.min(ti.max(self.color[p], F32(0.0)), F32(1.0))
        out = col * (F32(AMBIENT) + F32(DIFFUSE) * lam) + F32(SPECULAR) * spec
        zr = self.fog_z[None]
        fog = F32(FOG) * ti.min(ti.max((z - zr[0]) / (zr[1] - zr[0]), F32(0.0)), F32(1.0))
        return out * (F32(1.0) - fog) + self.bg[None] * fog, z

    @ti.func
    def _outline(self, out, r, c, z_here):
        """Blend the outline segments over the pixel: coverage clamp(1 - distance, 0, 1) of a
        one-pixel line; in 3D a segment point counts only where it is not behind z_here
        (its depth interpolated perspective-correctly, 1/z linear on screen)."""
        pc = self._pixel_centre(r, c)
        cover = F32(0.0)
        for s in range(self.n_seg[None]):
            g = self.seg[s]
            if (pc[0] < ti.min(g[0], g[3]) - F32(1.0) or pc[0] > ti.max(g[0], g[3]) + F32(1.0)
                    or pc[1] < ti.min(g[1], g[4]) - F32(1.0) or pc[1] > ti.max(g[1], g[4]) + F32(1.0)):
                continue                     # pixel outside the segment's padded bounding box
            a = ti.Vector([g[0], g[1]])
            ab = ti.Vector([g[3], g[4]]) - a
            u = ti.min(ti.max((pc - a).dot(ab) / ti.max(ab.dot(ab), F32(1e-12)), F32(0.0)), F32(1.0))
            dist = (pc - (a + u * ab)).norm(F32(0.0))
            k = ti.min(ti.max(F32(1.0) - dist, F32(0.0)), F32(1.0))
            if ti.static(self.dim == 3):
                z = F32(1.0) / ((F32(1.0) - u) / g[2] + u / g[5])
                if z > z_here * F32(1.002) + F32(1e-5):
                    k = F32(0.0)
            cover = ti.max(cover, k)
        alpha = F32(self.line_alpha) * cover
        line = ti.Vector([F32(LINE_COLOR[0]), F32(LINE_COLOR[1]), F32(LINE_COLOR[2])])
        return out * (F32(1.0) - alpha) + line * alpha

    @ti.func
    def _compose(self, radius, img: ti.template()):
        """Final colour per pixel, into ``img``.  2D: alpha = 1 - exp(-sum tau) of the mean colour
        sum(tau c) / sum(tau) over the background.  3D: the winning sphere, else the floor,
        else the background.  Both: the domain outline on top."""
        for r, c in self.rgb:
            out = self.c_rgb[r, c]              # the background with the colliders baked in
            z_here = F32(3.0e38)
            if ti.static(self.dim == 2):
                w = self.tau[r, c]
                if w > 0:
                    wf = ti.cast(w, F32)
                    alpha = F32(1.0) - ti.exp(-wf / F32(FIXED_ONE))
                    mean = ti.cast(self.tau_rgb[r, c], F32) / wf
                    out = alpha * mean + (F32(1.0) - alpha) * out
            else:
                e = self._ray(r, c)
                p = self.owner[r, c]
                cz = self.c_depth[r, c]
                if p < self.max_particles:          # only particles not behind a collider claim
                    out, z_here = self._shade_sphere(p, e, radius)
                else:
                    fcol, fz = self._floor(e)
                    if cz > 0 and (fz <= 0 or cz <= fz * F32(1.0 + 1e-5)):
                        z_here = cz                 # out: the baked collider colour
                    elif fz > 0:
                        out, z_here = fcol, fz
            out = self._outline(out, r, c, z_here)
            for k in ti.static(range(3)):
                img[r, c, k] = out[k]


class _Camera:
    def __init__(self, position, look_at, up=(0.0, 1.0, 0.0), fov=40.0):
        self.position, self.look_at, self.up, self.fov = position, look_at, up, fov


def _default_camera(size):
    """Look at the box centre from the front (+z), a little above, with the box in view."""
    cx, cy, cz = (s / 2.0 for s in size)
    dist = 1.9 * max(size)
    return _Camera((cx, cy + 0.45 * dist, cz + dist), (cx, 0.8 * cy, cz))
