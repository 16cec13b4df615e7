"""Boundary conditions on grid velocities: domain walls, static and moving colliders.

A boundary condition acts on a velocity v at a point with outward solid normal
n (pointing from the solid into the material):

* sticky:   v = 0
* slip:     the normal part is removed, v <- v - (v.n) n
* separate: as slip, but only when v.n < 0 (moving into the solid); material
            may leave the wall freely.

slip and separate take an optional Coulomb friction: the tangential part shrinks
by ``friction * |v.n|`` (and stops if that is more than it has).

Colliders are baked into the kernels at set-up (``ti.static`` loops over a
Python list): a scene without colliders compiles no collider code.  Plane, box and
sphere colliders are constants in the kernels; a mesh or polygon collider
(``GridSDFCollider``) is a signed distance sampled on the grid nodes, two node
fields allocated only for a scene that declares one (``build_colliders``).

A moving collider (``MovingCollider``: a plane, box or sphere with a prescribed motion,
``motion.py``) keeps its shape's constants and reads its pose from a small field written
once per substep (``ColliderPoses``); its condition acts on the velocity relative to the
solid, ``v <- v_s + bc(v - v_s)``.  Only a scene that declares a motion has that field.
"""

import math

import numpy as np
import taichi as ti

from taichi_apic.hostio import FieldPack


@ti.func
def apply_bc(v, n, kind: ti.template(), friction: ti.template()):
    """Project v against a static solid with unit normal n (see module docstring)."""
    out = v
    if ti.static(kind == "sticky"):
        out = ti.zero(v)
    else:
        vn = v.dot(n)
        hit = vn < 0.0
        if ti.static(kind == "slip"):
            hit = True
        if hit:
            vt = v - vn * n
            if ti.static(friction > 0.0):
                t = vt.norm()
                if t > 1e-12:
                    vt *= ti.max(0.0, 1.0 - friction * ti.abs(vn) / t)
                else:
                    vt = ti.zero(vt)
            out = vt
    return out


class Collider:
    """A static solid, compiled to constants.  ``sdf`` > 0 outside the solid."""

    moving = False

    def __init__(self, spec, dim, real):
        self.spec = spec
        self.type = spec.type
        self.kind = spec.boundary
        self.friction = float(spec.friction)
        self.dim = dim
        self.real = real
        if spec.type == "plane":
            n = list(spec.normal)
            s = math.sqrt(sum(c * c for c in n))
            self.n = tuple(float(c) / s for c in n)
            self.p = tuple(float(c) for c in spec.point)
        elif spec.type == "sphere":
            self.c = tuple(float(c) for c in spec.center)
            self.r = float(spec.radius)
        else:
            self.lo = tuple(float(c) for c in spec.min)
            self.hi = tuple(float(c) for c in spec.max)

    @ti.func
    def sdf_normal(self, x):
        """Signed distance (negative inside the solid) and outward unit normal at x."""
        d = ti.cast(0.0, self.real)
        n = ti.Vector.zero(self.real, self.dim)
        if ti.static(self.type == "plane"):
            n = ti.Vector([self.real(c) for c in ti.static(self.n)])
            d = (x - ti.Vector([self.real(c) for c in ti.static(self.p)])).dot(n)
        elif ti.static(self.type == "sphere"):
            r = x - ti.Vector([self.real(c) for c in ti.static(self.c)])
            L = r.norm()
            d = L - self.real(self.r)
            n = r / ti.max(L, 1e-12)
            if L <= 1e-12:
                n[1] = 1.0
        else:
            lo = ti.Vector([self.real(c) for c in ti.static(self.lo)])
            hi = ti.Vector([self.real(c) for c in ti.static(self.hi)])
            c = 0.5 * (lo + hi)
            h = 0.5 * (hi - lo)
            q = ti.abs(x - c) - h
            qmax = q.max()
            if qmax > 0.0:
                # outside: distance to the box, normal along the clamped offset
                qo = ti.max(q, 0.0)
                d = qo.norm()
                for k in ti.static(range(self.dim)):
                    n[k] = ti.math.sign(x[k] - c[k]) * qo[k]
                n /= ti.max(d, 1e-12)
            else:
                # inside: nearest face
                d = qmax
                best = 0
                for k in ti.static(range(self.dim)):
                    if q[k] >= qmax:
                        best = k
                for k in ti.static(range(self.dim)):
                    if k == best:
                        n[k] = ti.math.sign(x[k] - c[k])
                        if n[k] == 0.0:
                            n[k] = 1.0
        return d, n

    @ti.func
    def project(self, x, v):
        """Velocity after this collider's condition at x (unchanged outside the solid)."""
        d, n = self.sdf_normal(x)
        out = v
        if d < 0.0:
            out = apply_bc(v, n, self.kind, self.friction)
        return out


@ti.data_oriented
class GridSDFCollider:
    """A static solid given by its signed distance sampled on the grid nodes (mesh, polygon).

    ``phi`` (negative inside) and its gradient ``grad_phi`` are computed once at set-up
    (``geometry.signed_distance_nodes``: exact within ``geometry.SDF_BAND`` cells of the
    surface, clamped beyond) and held in two node fields, which exist only for a scene that
    declares such a collider.  ``sdf_normal`` interpolates both multilinearly at x (exactly
    the node values at a node) and normalises the gradient into the outward normal; where
    the gradient vanishes (deep inside, beyond the band), ``project`` sets the velocity to
    zero.  Otherwise the condition is the analytic colliders' ``apply_bc``."""

    moving = False

    def __init__(self, spec, dim, real, cells, dx):
        import numpy as np

        from taichi_apic import geometry
        self.spec = spec
        self.type = spec.type
        self.kind = spec.boundary
        self.friction = float(spec.friction)
        self.dim = dim
        self.real = real
        self.dx = float(dx)
        self.nodes = tuple(int(c) + 1 for c in cells)
        phi, grad = geometry.signed_distance_nodes(geometry.shape_of(spec), cells, dx)
        self.phi = ti.field(real, self.nodes)
        self.grad_phi = ti.Vector.field(dim, real, self.nodes)
        np_real = np.float64 if real == ti.f64 else np.float32
        FieldPack({"phi": self.phi, "grad_phi": self.grad_phi}).from_numpy(
            {"phi": phi.astype(np_real), "grad_phi": grad.astype(np_real)})

    @ti.func
    def sdf_normal(self, x):
        """Signed distance (negative inside) and outward unit normal at x, interpolated."""
        X = x / self.real(self.dx)
        base = ti.Vector.zero(ti.i32, self.dim)
        f = ti.Vector.zero(self.real, self.dim)
        for k in ti.static(range(self.dim)):
            b = ti.min(ti.max(ti.cast(ti.floor(X[k]), ti.i32), 0), self.nodes[k] - 2)
            base[k] = b
            f[k] = ti.min(ti.max(X[k] - ti.cast(b, self.real), 0.0), 1.0)
        d = ti.cast(0.0, self.real)
        g = ti.Vector.zero(self.real, self.dim)
        for o in ti.static(ti.grouped(ti.ndrange(*((2,) * self.dim)))):
            w = ti.cast(1.0, self.real)
            for k in ti.static(range(self.dim)):
                if ti.static(o[k] == 1):
                    w *= f[k]
                else:
                    w *= 1.0 - f[k]
            d += w * self.phi[base + o]
            g += w * self.grad_phi[base + o]
        L = g.norm()
        n = ti.Vector.zero(self.real, self.dim)
        if L > 1e-6:
            n = g / L
        return d, n

    @ti.func
    def project(self, x, v):
        """Velocity after this collider's condition at x (unchanged outside the solid)."""
        d, n = self.sdf_normal(x)
        out = v
        if d < 0.0:
            if n.norm_sqr() > 0.0:
                out = apply_bc(v, n, self.kind, self.friction)
            else:
                out = ti.zero(v)
        return out


POSE_NOW, POSE_NEXT = 0, 1      # slots of ColliderPoses: the pose at t and at t + dt


@ti.data_oriented
class ColliderPoses:
    """The frames of the moving colliders, a small field written once per substep.

    Row ``(slot, k)`` holds collider k's pose (``motion.Pose``) at the substep's start t
    (slot 0, what the grid stages use) and at its end t + dt (slot 1, where the fluid pushes
    advected particles out): pivot p (dim numbers), R row by row (dim^2), pivot velocity v
    (dim) and angular velocity omega (1 in 2D, 3 in 3D).  The motion is a function of t
    (``motion.Motion``), computed on the host in float64; nothing here is checkpointed."""

    def __init__(self, specs, dim, real, size=None):
        from taichi_apic.motion import Motion, reach
        self.dim = dim
        size = size if size is not None else (1.0,) * dim
        self.reach = [reach(s, dim, size) for s in specs]     # farthest point from the pivot (m)
        self.na = 1 if dim == 2 else 3
        self.width = 2 * dim + dim * dim + self.na
        self.motions = [Motion(s, dim) for s in specs]
        self.field = ti.field(real, (2, len(specs), self.width))
        self.np_real = np.float64 if real == ti.f64 else np.float32
        self.update(0.0, 0.0)

    def rows(self, t):
        out = np.zeros((len(self.motions), self.width))
        for k, m in enumerate(self.motions):
            pose = m.at(t)
            out[k] = list(pose.p) + [c for r in pose.R for c in r] + list(pose.v) + list(pose.omega)
        return out

    def max_speed(self, t, horizon):
        """The fastest any moving collider's surface goes over [t, t + horizon] (m/s, host,
        ``Motion.max_speed``): what the time step's CFL bound adds to the material's speed."""
        return max(m.max_speed(t, horizon, r) for m, r in zip(self.motions, self.reach))

    def update(self, t, dt):
        """Poses at t and t + dt into the field (one host-to-device copy)."""
        self.field.from_numpy(np.stack([self.rows(t), self.rows(t + dt)]).astype(self.np_real))


class MovingCollider:
    """A plane, box or sphere carried by a prescribed rigid motion (``motion.py``).

    Its shape is the static ``Collider`` of its spec (constants, in the declared frame); the
    pose (p, R, v, omega) is read from ``ColliderPoses`` at run time, so time never recompiles
    a kernel.  ``sdf_normal`` evaluates the shape at x_body = p0 + R^T (x - p) and turns the
    normal back, n = R n_body; ``project`` applies the condition to the velocity relative to
    the solid's, v <- v_s + bc(v - v_s) with v_s = v + omega x (x - p)."""

    moving = True

    def __init__(self, spec, index, poses, dim, real):
        self.shape = Collider(spec, dim, real)
        self.spec = spec
        self.type = spec.type
        self.kind = self.shape.kind
        self.friction = self.shape.friction
        self.index = index
        self.poses = poses
        self.dim = dim
        self.real = real
        self.p0 = tuple(float(c) for c in spec.pivot)

    @ti.func
    def pose(self, slot: ti.template()):
        """(p, R, v, omega) of this collider in ``slot`` (POSE_NOW or POSE_NEXT)."""
        f = ti.static(self.poses.field)
        k = ti.static(self.index)
        dim = ti.static(self.dim)
        p = ti.Vector([f[slot, k, a] for a in ti.static(range(dim))])
        R = ti.Matrix([[f[slot, k, dim + dim * i + j] for j in ti.static(range(dim))]
                       for i in ti.static(range(dim))])
        v = ti.Vector([f[slot, k, dim + dim * dim + a] for a in ti.static(range(dim))])
        w = ti.Vector([f[slot, k, 2 * dim + dim * dim + a] for a in ti.static(range(self.poses.na))])
        return p, R, v, w

    @ti.func
    def sdf_normal_at(self, x, slot: ti.template()):
        """Signed distance and outward unit normal at x with the collider at ``slot``'s pose."""
        p, R, _v, _w = self.pose(slot)
        p0 = ti.Vector([self.real(c) for c in ti.static(self.p0)])
        d, nb = self.shape.sdf_normal(p0 + R.transpose() @ (x - p))
        return d, R @ nb

    @ti.func
    def sdf_normal(self, x):
        return self.sdf_normal_at(x, POSE_NOW)

    @ti.func
    def velocity_at(self, x, slot: ti.template()):
        """v_s = v + omega x (x - p): the solid's velocity at x (2D: omega (-r_y, r_x))."""
        p, _R, v, w = self.pose(slot)
        r = x - p
        out = v
        if ti.static(self.dim == 2):
            out = v + w[0] * ti.Vector([-r[1], r[0]])
        else:
            out = v + w.cross(r)
        return out

    @ti.func
    def project(self, x, v):
        """Velocity after the condition at x, relative to the moving solid (unchanged outside)."""
        d, n = self.sdf_normal(x)
        out = v
        if d < 0.0:
            vs = self.velocity_at(x, POSE_NOW)
            out = vs + apply_bc(v - vs, n, self.kind, self.friction)
        return out


def build_colliders(plan, real):
    """The plan's colliders: analytic ones (plane, box, sphere) as compile-time constants,
    mesh and polygon ones as ``GridSDFCollider`` node fields, only where the scene has them;
    moving ones (``MovingCollider``) read their pose from one ``ColliderPoses`` field, which
    exists only for a scene that declares a motion."""
    from taichi_apic.scene.schema import GRID_COLLIDER_TYPES
    moving = [c for c in plan.colliders if c.moving]
    poses = ColliderPoses(moving, plan.dim, real, plan.size) if moving else None
    out = []
    for c in plan.colliders:
        if c.moving:
            out.append(MovingCollider(c, len([o for o in out if o.moving]), poses, plan.dim, real))
        elif c.type in GRID_COLLIDER_TYPES:
            out.append(GridSDFCollider(c, plan.dim, real, plan.cells, plan.dx))
        else:
            out.append(Collider(c, plan.dim, real))
    return out


def collider_poses(colliders):
    """The ``ColliderPoses`` of a collider list (None when none moves)."""
    for c in colliders:
        if c.moving:
            return c.poses
    return None
