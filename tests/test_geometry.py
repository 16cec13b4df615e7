"""Geometry in: mesh, polygon and image bodies, mesh and polygon colliders (taichi_apic/geometry.py).

Expected values come from the shapes themselves (analytic volumes and areas, a sphere
collider's closed form), not from earlier output of the code."""
import math
import os

import numpy as np
import pytest

from taichi_apic import geometry as G
from taichi_apic.cli import main
from taichi_apic.scene.loader import SceneError, apply_overrides, load_scene, scene_from_dict
from taichi_apic.seeding import seed_scene

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ASSETS = os.path.join(ROOT, "scenes", "assets")


# ---------------------------------------------------------------------------
# Small meshes and files
# ---------------------------------------------------------------------------
CUBE_V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
CUBE_F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                   [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def uv_sphere(n=24, m=48, r=1.0):
    """A closed UV sphere (poles single vertices), outward."""
    V = [[0.0, -r, 0.0]]
    for i in range(1, n):
        th = -math.pi / 2 + math.pi * i / n
        for j in range(m):
            ph = 2 * math.pi * j / m
            V.append([r * math.cos(th) * math.cos(ph), r * math.sin(th), r * math.cos(th) * math.sin(ph)])
    V.append([0.0, r, 0.0])
    V = np.array(V)
    ring = lambda i, j: 1 + i * m + j % m          # noqa: E731
    F = []
    for j in range(m):
        F.append([0, ring(0, j), ring(0, j + 1)])
        for i in range(n - 2):
            F += [[ring(i, j), ring(i + 1, j), ring(i + 1, j + 1)], [ring(i, j), ring(i + 1, j + 1), ring(i, j + 1)]]
        F.append([len(V) - 1, ring(n - 2, j + 1), ring(n - 2, j)])
    F = np.array(F)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    if np.einsum("ij,ij->", a, np.cross(b, c)) < 0:
        F = F[:, [0, 2, 1]]
    return V, F


def write_obj(path, V, F):
    with open(path, "w") as f:
        for v in V:
            f.write(f"v {float(v[0])!r} {float(v[1])!r} {float(v[2])!r}\n")
        for t in F:
            f.write(f"f {t[0] + 1} {t[1] + 1} {t[2] + 1}\n")
    return str(path)


def mpm_scene(dim, bodies, colliders=(), res=32, size=None, gravity=None):
    return {"dim": dim, "domain": {"size": size or [1.0] * dim, "resolution": res},
            "gravity": gravity if gravity is not None else [0.0] * dim,
            "materials": {"jelly": {"model": "elastic", "E": 2e4, "nu": 0.3}},
            "bodies": list(bodies), "colliders": list(colliders),
            "render": {"resolution": [48, 48]}, "output": {"video": "none"}}


# ---------------------------------------------------------------------------
# Winding numbers and distances
# ---------------------------------------------------------------------------
def test_winding_number_of_a_closed_mesh_is_one_inside_zero_outside():
    rng = np.random.default_rng(1)
    P = rng.uniform(-0.5, 1.5, (4000, 3))
    inside = np.all((P > 0) & (P < 1), axis=1)
    w = G.winding_number_3d(CUBE_V, CUBE_F, P)
    np.testing.assert_allclose(w[inside], 1.0, atol=1e-9)
    np.testing.assert_allclose(w[~inside], 0.0, atol=1e-9)
    # the other orientation: -1 inside; the inside test takes |w|
    w_rev = G.winding_number_3d(CUBE_V, CUBE_F[:, ::-1], P)
    np.testing.assert_allclose(w_rev, -w, atol=1e-12)
    cube = G.Shape("mesh", 3, V=CUBE_V, E=CUBE_F[:, ::-1])
    assert np.array_equal(cube.inside(P), inside)
    assert cube.volume == pytest.approx(1.0, rel=1e-12) and cube.boundary_edges == 0
    np.testing.assert_allclose(cube.centroid, [0.5, 0.5, 0.5], atol=1e-12)


def test_winding_number_tolerates_a_small_hole():
    """A unit sphere with one quad (two triangles) next to its pole removed (a hole a few
    percent of the radius across): points inside are still inside, points outside outside."""
    V, F = uv_sphere()
    holed = G.Shape("mesh", 3, V=V, E=np.delete(F, [1, 2], axis=0))
    assert holed.boundary_edges == 4 and G.Shape("mesh", 3, V=V, E=F).boundary_edges == 0
    rng = np.random.default_rng(2)
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(0.0, 0.9, 3000)
    assert holed.inside(d * r[:, None]).all()
    w = holed.winding(d * r[:, None])
    assert w.min() > 0.9                  # the hole takes its solid angle, no more
    assert not holed.inside(d * rng.uniform(1.1, 3.0, 3000)[:, None]).any()


def test_block_shortcut_equals_the_pointwise_winding_number():
    V, F = G.read_mesh(os.path.join(ASSETS, "torus.obj"))
    torus = G.Shape("mesh", 3, V=V, E=F)
    ax = np.arange(-1.5, 1.5, 0.07) + 0.013
    P = np.stack(np.meshgrid(ax, ax, np.arange(-0.5, 0.5, 0.07) + 0.01, indexing="ij"), -1).reshape(-1, 3)
    assert np.array_equal(torus.inside(P, block=0.14), torus.inside(P))


@pytest.mark.parametrize("name", ["torus.obj", "bowl.obj", "trefoil.obj"])
def test_the_fast_winding_number_of_a_watertight_mesh_is_the_exact_integer(name):
    """The shipped meshes are watertight, so their winding number is an integer off the surface
    and ``winding_at`` takes the tree's dipole far field (``WindingTree``) rounded: on a lattice
    over the mesh and at points 1e-4 of its size off the surface on either side, it equals the
    exact sum rounded, and the tree alone is within ``FAST_WINDING_TRUST`` of that integer at
    every point (no exact fallback needed).  With one triangle flipped the mesh is not
    watertight, and ``winding_at`` is the exact (fractional) sum."""
    V, F = G.read_mesh(os.path.join(ASSETS, name))
    mesh = G.Shape("mesh", 3, V=V, E=F)
    assert mesh.watertight
    lo, hi = V.min(axis=0), V.max(axis=0)
    axes = [np.linspace(a - 0.05 * (b - a), b + 0.05 * (b - a), 21) + 1e-3 for a, b in zip(lo, hi)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(4)
    f = rng.integers(0, len(F), 2000)
    u = rng.random((2000, 2))
    u[u.sum(axis=1) > 1] = 1 - u[u.sum(axis=1) > 1]
    A, B, C = (V[F[f, k]] for k in range(3))
    n = np.cross(B - A, C - A)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    on = A + u[:, :1] * (B - A) + u[:, 1:] * (C - A)
    eps = 1e-4 * float(np.max(hi - lo))
    P = np.concatenate([P, on + eps * n, on - eps * n])
    exact = G.winding_number_3d(V, F, P)
    assert np.abs(exact - np.round(exact)).max() < 1e-9            # integers: watertight
    assert np.array_equal(mesh.winding_at(P), np.round(exact))
    tree = G.WindingTree(V, F).winding(P)
    assert np.abs(tree - np.round(exact)).max() < G.FAST_WINDING_TRUST
    # each pair of points off one surface point straddles the surface: one inside, one outside
    assert np.array_equal(np.abs(np.round(exact[-4000:-2000])) + np.abs(np.round(exact[-2000:])), np.ones(2000))
    flipped = G.Shape("mesh", 3, V=V, E=np.concatenate([F[:1, ::-1], F[1:]]))
    assert not flipped.watertight and flipped.boundary_edges == 0
    np.testing.assert_array_equal(flipped.winding_at(P[:2000]), G.winding_number_3d(V, flipped.E, P[:2000]))


def test_a_point_the_fast_winding_number_leaves_ambiguous_is_summed_exactly(monkeypatch):
    """With no margin trusted, every point of a watertight mesh is summed exactly: ``winding_at``
    then returns the exact sums themselves, unrounded."""
    V, F = G.read_mesh(os.path.join(ASSETS, "torus.obj"))
    ax = np.linspace(-1.5, 1.5, 30) + 1e-3
    P = np.stack(np.meshgrid(ax, ax, np.linspace(-0.5, 0.5, 10), indexing="ij"), -1).reshape(-1, 3)
    assert len(P) * len(F) >= G.FAST_WINDING_PAIRS
    monkeypatch.setattr(G, "FAST_WINDING_TRUST", -1.0)
    exact = G.winding_number_3d(V, F, P)
    assert np.array_equal(G.Shape("mesh", 3, V=V, E=F).winding_at(P), exact)
    assert not np.array_equal(exact, np.round(exact))      # (round-off: unrounded sums)


def _star(n=40, r_in=0.45):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = np.where(np.arange(n) % 2 == 0, 1.0, r_in)
    return np.stack([r * np.cos(t), r * np.sin(t)], 1)


@pytest.mark.parametrize("kind", ["mesh", "slivers", "polygon"])
def test_pairs_the_sdf_skips_are_never_nearer_than_the_band(kind):
    """The collider SDF measures only pairs its two lower bounds (bounding ball; the vertices'
    offsets along the element's normal) do not put at ``h`` or beyond: for random points around
    a torus, random collinear (degenerate) triangles and a star polygon, every skipped pair's
    exact distance is at least h, and the bounds skip a share of the pairs of the elements'
    dilated bounding boxes."""
    rng = np.random.default_rng(5)
    if kind == "mesh":
        V, F = G.read_mesh(os.path.join(ASSETS, "torus.obj"))
        shape = G.Shape("mesh", 3, V=V, E=F)
    elif kind == "slivers":
        a, d = rng.normal(size=(2000, 3)), rng.normal(size=(2000, 3))
        t = rng.uniform(-1, 1, (2000, 2))
        V = np.concatenate([a, a + t[:, :1] * d, a + t[:, 1:] * d])        # three points on a line
        shape = G.Shape("mesh", 3, V=V, E=np.arange(6000).reshape(3, 2000).T)
    else:
        shape = G.polygon_shape(_star())
    e = rng.integers(0, len(shape.E), 60000)
    lo, hi = shape._element_boxes()
    h = 0.1
    P = rng.uniform(lo[e] - h, hi[e] + h)                 # the dilated boxes' points, as the SDF visits
    skip = shape.surely_beyond(P, e, h)
    d = shape.distance_pairs(P, e)
    assert (d[skip] >= h).all()
    assert 0.02 < skip.mean() < 1.0 and (d[~skip] < h).any()


@pytest.mark.parametrize("res", [24, 40, 64])
def test_the_sdf_is_the_same_with_and_without_the_skipped_pairs(res, monkeypatch):
    """Skipping pairs leaves every node's value as measuring them gives, bit for bit: a box
    whose faces lie on grid planes (distances tie with the band at many nodes), the shipped
    bowl, and a star polygon."""
    V, F = np.array([[x, y, z] for x in (0.3, 0.7) for y in (0.2, 0.6) for z in (0.1, 0.9)]), CUBE_F
    bowl_V, bowl_F = G.read_mesh(os.path.join(ASSETS, "bowl.obj"))
    shapes = [G.Shape("mesh", 3, V=V, E=F), G.Shape("mesh", 3, V=0.45 * bowl_V + 0.5, E=bowl_F),
              G.polygon_shape(0.3 * _star() + 0.5)]
    dx = 1.0 / res
    got = [G._signed_distance(s, (res + 1,) * s.dim, dx, 4) for s in shapes]
    monkeypatch.setattr(G.Shape, "surely_beyond", lambda self, P, e, h: np.zeros(len(P), bool))
    want = [G._signed_distance(s, (res + 1,) * s.dim, dx, 4) for s in shapes]
    for g, w in zip(got, want):
        assert np.array_equal(g, w)


def test_polygon_winding_number_is_exact_either_orientation():
    L = [[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]]         # an L: area 3
    for verts in (L, L[::-1]):
        s = G.polygon_shape(verts)
        assert s.volume == pytest.approx(3.0, rel=1e-12)
        P = np.array([[0.5, 0.5], [1.5, 0.5], [0.5, 1.5], [1.5, 1.5], [3.0, 0.5], [-0.1, 1.0]])
        assert s.inside(P).tolist() == [True, True, True, False, False, False]
    np.testing.assert_allclose(G.polygon_shape(L).centroid, [5 / 6, 5 / 6], atol=1e-12)


def test_point_triangle_distance():
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    P = np.array([[0.2, 0.2, 0.5], [2.0, 0.0, 0.0], [-1.0, -1.0, 0.0], [0.5, 0.5, 1.0], [0.0, 0.5, -2.0]])
    n = len(P)
    d = G.point_triangle_distance(P, np.tile(a, (n, 1)), np.tile(b, (n, 1)), np.tile(c, (n, 1)))
    np.testing.assert_allclose(d, [0.5, 1.0, math.sqrt(2), 1.0, 2.0], atol=1e-12)


def test_mesh_signed_distance_on_the_nodes_is_a_sphere_distance():
    """A mesh sphere's SDF on the grid: within the band, |phi - (|x - c| - R)| is below the
    chord error of the tessellation; beyond, the clamp; the sign everywhere right."""
    V, F = uv_sphere(24, 48)
    R, c, dx, cells = 0.25, np.array([0.5, 0.5, 0.5]), 1.0 / 24, (24, 24, 24)
    s = G.Shape("mesh", 3, V=V * R + c, E=F)
    phi, grad = G.signed_distance_nodes(s, cells, dx)
    X = np.stack(np.meshgrid(*[np.arange(25) * dx] * 3, indexing="ij"), -1)
    exact = np.linalg.norm(X - c, axis=-1) - R
    band = np.abs(exact) < (G.SDF_BAND - 0.5) * dx
    chord = R * (1 - math.cos(math.pi / 24))
    assert np.abs(phi[band] - exact[band]).max() < chord + 1e-9
    assert np.all(np.sign(phi[np.abs(exact) > dx]) == np.sign(exact[np.abs(exact) > dx]))
    assert np.all(np.abs(phi) <= G.SDF_BAND * dx + 1e-12)
    g = grad[band & (np.abs(exact) < 2 * dx)]
    r = (X - c)[band & (np.abs(exact) < 2 * dx)]
    cos = np.einsum("ij,ij->i", g, r) / np.linalg.norm(g, axis=1) / np.linalg.norm(r, axis=1)
    assert cos.min() > 0.99                                        # the normal points outward


# ---------------------------------------------------------------------------
# Seeding
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("sampling", ["regular", "jitter"])
def test_unit_cube_obj_seeds_like_a_box(tmp_path, sampling):
    """A cube OBJ (edge 1, scaled to 0.3125 m: 20 lattice spacings) seeds as a box body of the
    same place does, and both hold ppc x volume / dx^3 particles to within 1 %."""
    obj = write_obj(tmp_path / "cube.obj", CUBE_V, CUBE_F)
    lo, L = [0.31, 0.22, 0.27], 0.3125
    mesh = {"shape": "mesh", "material": "jelly", "file": obj, "scale": L, "translate": lo, "ppc": 8,
            "sampling": sampling}
    box = {"shape": "box", "material": "jelly", "min": lo, "max": [a + L for a in lo], "ppc": 8,
           "sampling": sampling}
    n_mesh = len(seed_scene(scene_from_dict(mpm_scene(3, [mesh]), str(tmp_path / "s.toml"))).x)
    n_box = len(seed_scene(scene_from_dict(mpm_scene(3, [box]), str(tmp_path / "s.toml"))).x)
    analytic = 8 * L ** 3 / (1.0 / 32) ** 3
    assert abs(n_mesh - n_box) <= 0.01 * n_box
    assert abs(n_mesh - analytic) <= 0.01 * analytic


def test_torus_has_no_particle_in_its_hole(tmp_path):
    """The shipped torus (R = 1, r = 0.4 about z) scaled by 0.2: no particle nearer the axis
    than the inner equator (R - r) s, none farther than (R + r) s, and the count is the
    analytic volume 2 pi^2 R r^2 s^3 x ppc / dx^3 to within 3 % (the 48 x 24 tessellation
    holds 1.4 % less)."""
    s, c = 0.2, np.array([0.5, 0.5, 0.5])
    body = {"shape": "mesh", "material": "jelly", "file": os.path.join(ASSETS, "torus.obj"), "scale": s,
            "translate": list(c), "ppc": 8, "sampling": "regular"}
    x = seed_scene(scene_from_dict(mpm_scene(3, [body], res=40), str(tmp_path / "s.toml"))).x
    rho = np.linalg.norm((x - c)[:, :2], axis=1)
    assert rho.min() > (1.0 - 0.4) * s * math.cos(math.pi / 48) - 1e-9
    assert rho.max() < (1.0 + 0.4) * s
    assert np.abs(x[:, 2] - c[2]).max() < 0.4 * s
    analytic = 2 * math.pi ** 2 * 1.0 * 0.4 ** 2 * s ** 3 * 8 / (1.0 / 40) ** 3
    assert abs(len(x) - analytic) <= 0.03 * analytic


def test_png_disk_seeds_like_a_sphere_body(tmp_path):
    import imageio.v3 as iio
    n = 200
    c = (np.arange(n) + 0.5) / n
    X, Y = np.meshgrid(c, c)
    img = (((X - 0.5) ** 2 + (Y - 0.5) ** 2 < 0.4 ** 2) * 255).astype(np.uint8)     # radius 0.4 of the width
    iio.imwrite(tmp_path / "disk.png", img)
    W, centre = 0.5, [0.45, 0.5]
    image = {"shape": "image", "material": "jelly", "file": "disk.png", "size": W,
             "min": [centre[0] - W / 2, centre[1] - W / 2], "ppc": 9, "sampling": "regular"}
    disk = {"shape": "sphere", "material": "jelly", "center": centre, "radius": 0.4 * W, "ppc": 9,
            "sampling": "regular"}
    sc = scene_from_dict(mpm_scene(2, [image], res=64), str(tmp_path / "s.toml"))
    assert sc.bodies[0].size == (W, W)                  # the height from the aspect ratio
    n_img = len(seed_scene(sc).x)
    n_disk = len(seed_scene(scene_from_dict(mpm_scene(2, [disk], res=64), str(tmp_path / "s.toml"))).x)
    analytic = math.pi * (0.4 * W) ** 2 * 9 * 64 ** 2
    assert abs(n_img - n_disk) <= 0.01 * n_disk
    assert abs(n_img - analytic) <= 0.01 * analytic
    # invert: the dark pixels, i.e. the square minus the disk
    inv = dict(image, invert=True)
    n_inv = len(seed_scene(scene_from_dict(mpm_scene(2, [inv], res=64), str(tmp_path / "s.toml"))).x)
    assert abs(n_inv - (W * W * 9 * 64 ** 2 - analytic)) <= 0.02 * n_inv


def test_polygon_square_seeds_like_a_box(tmp_path):
    lo, hi = [0.3, 0.21], [0.7, 0.63]
    sq = [[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]
    for sampling in ("regular", "jitter"):
        poly = {"shape": "polygon", "material": "jelly", "vertices": sq, "ppc": 9, "sampling": sampling}
        box = {"shape": "box", "material": "jelly", "min": lo, "max": hi, "ppc": 9, "sampling": sampling}
        n_poly = len(seed_scene(scene_from_dict(mpm_scene(2, [poly], res=64))).x)
        n_box = len(seed_scene(scene_from_dict(mpm_scene(2, [box], res=64))).x)
        assert abs(n_poly - n_box) <= 0.01 * n_box
        assert abs(n_poly - 0.4 * 0.42 * 9 * 64 ** 2) <= 0.01 * n_box
    # rotated by 90 degrees about the square's corner and moved back: the same square
    rot = {"shape": "polygon", "material": "jelly", "vertices": [[0, 0], [0.42, 0], [0.42, 0.4], [0, 0.4]],
           "rotate": 90.0, "translate": [hi[0], lo[1]], "ppc": 9, "sampling": "regular"}
    b = scene_from_dict(mpm_scene(2, [rot], res=64)).bodies[0]
    np.testing.assert_allclose(G.shape_of(b).bounds, [lo, hi], atol=1e-12)


# ---------------------------------------------------------------------------
# Colliders
# ---------------------------------------------------------------------------
def _drop_on_sphere(tmp_path, collider):
    """A jelly ball dropped off-centre onto a sphere collider: its centre of mass per frame."""
    from taichi_apic.simulation import Simulation
    d = mpm_scene(3, [{"shape": "sphere", "material": "jelly", "center": [0.56, 0.66, 0.5], "radius": 0.1,
                       "ppc": 8, "sampling": "regular"}], [collider], res=24, gravity=[0.0, -9.81, 0.0])
    d["time"] = {"fps": 24, "frames": 8}
    sim = Simulation(scene_from_dict(d, str(tmp_path / "s.toml")), p2g_mode="atomic")
    path = []
    for _ in range(8):
        sim.advance_frame()
        path.append(sim.solver.x.to_numpy()[: sim.solver.state.count()].mean(axis=0))
    return np.array(path), sim


def test_mesh_sphere_collider_follows_the_analytic_sphere(tmp_path):
    """Within one cell of the analytic sphere collider's trajectory, frame by frame, while the
    ball lands on it and slides off (so the normal, not only the distance, matters)."""
    from taichi_apic.boundary import Collider, GridSDFCollider
    V, F = uv_sphere(24, 48)
    obj = write_obj(tmp_path / "sphere.obj", V, F)
    ref, sim_a = _drop_on_sphere(tmp_path, {"type": "sphere", "center": [0.5, 0.3, 0.5], "radius": 0.15})
    got, sim_m = _drop_on_sphere(tmp_path, {"type": "mesh", "file": obj, "scale": 0.15,
                                            "translate": [0.5, 0.3, 0.5]})
    assert [type(c) for c in sim_a.solver.colliders] == [Collider]
    assert [type(c) for c in sim_m.solver.colliders] == [GridSDFCollider]
    dx = 1.0 / 24
    assert ref[-1][1] > 0.3 + 0.15 - 0.05 and ref[-1][0] > ref[0][0] + 0.01   # resting on it, sliding off
    assert np.abs(got - ref).max() < dx, np.abs(got - ref).max(axis=0)


def test_analytic_colliders_allocate_no_sdf_field():
    """A scene whose colliders are plane, box or sphere builds only constant colliders: no node
    field, no GridSDFCollider; the plan says what a mesh collider is when there is one."""
    from taichi_apic.boundary import Collider
    from taichi_apic.simulation import Simulation
    sc = apply_overrides(load_scene(os.path.join(ROOT, "scenes", "jelly_drop_2d.toml")), grid=24)
    sim = Simulation(sc, p2g_mode="atomic")
    assert sim.solver.colliders and all(type(c) is Collider for c in sim.solver.colliders)
    assert not any(hasattr(c, "phi") for c in sim.solver.colliders)
    assert "signed distance" not in sim.plan.describe()
    mesh = load_scene(os.path.join(ROOT, "scenes", "jelly_torus_3d.toml"))
    from taichi_apic import effects
    assert "bowl.obj" in effects.plan(mesh).describe() and "signed distance" in effects.plan(mesh).describe()


def test_polygon_collider_holds_a_block_like_a_box_collider(tmp_path):
    """2D: a polygon rectangle collider and the analytic box collider of the same rectangle
    hold a falling block at the same height (within one cell)."""
    from taichi_apic.simulation import Simulation
    out = []
    for col in ({"type": "box", "min": [0.2, 0.1], "max": [0.8, 0.3]},
                {"type": "polygon", "vertices": [[0.2, 0.1], [0.8, 0.1], [0.8, 0.3], [0.2, 0.3]]}):
        d = mpm_scene(2, [{"shape": "box", "material": "jelly", "min": [0.4, 0.45], "max": [0.6, 0.6], "ppc": 4}],
                      [col], res=32, gravity=[0.0, -9.81])
        d["time"] = {"fps": 24, "frames": 10}
        sim = Simulation(scene_from_dict(d), p2g_mode="atomic")
        for _ in range(10):
            sim.advance_frame()
        out.append(sim.solver.x.to_numpy().mean(axis=0))
    assert out[0][1] > 0.3 and abs(out[0][1] - out[1][1]) < 1.0 / 32 and abs(out[0][0] - out[1][0]) < 1.0 / 32


# ---------------------------------------------------------------------------
# Loader checks: one line, exit code 2
# ---------------------------------------------------------------------------
def _scene_file(tmp_path, body_lines, dim=3, name="s.toml"):
    vec = ", ".join(["1.0"] * dim)
    text = (f'dim = {dim}\n[domain]\nsize = [{vec}]\nresolution = 16\n'
            f'[materials.jelly]\nmodel = "elastic"\n[[bodies]]\nmaterial = "jelly"\n' + body_lines)
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def _check_fails(capsys, path):
    rc = main(["check", path])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    return err[0]


def test_missing_mesh_file(tmp_path, capsys):
    p = _scene_file(tmp_path, 'shape = "mesh"\nfile = "nope.obj"\n')
    line = _check_fails(capsys, p)
    assert line.startswith(f"{p}: bodies[0].file: 'nope.obj' not found") and "allowed:" in line


def test_unparsable_mesh_file(tmp_path, capsys):
    (tmp_path / "bad.stl").write_bytes(b"\x00\x01garbage" * 10)
    line = _check_fails(capsys, _scene_file(tmp_path, 'shape = "mesh"\nfile = "bad.stl"\n'))
    assert "bodies[0].file: 'bad.stl' cannot be read as a mesh" in line
    (tmp_path / "lines.obj").write_text("v 0 0 0\nv 1 0 0\nl 1 2\n")
    line = _check_fails(capsys, _scene_file(tmp_path, 'shape = "mesh"\nfile = "lines.obj"\n'))
    assert "bodies[0].file: 'lines.obj' holds no triangles" in line
    (tmp_path / "bad.png").write_text("not a png")
    line = _check_fails(capsys, _scene_file(tmp_path, 'shape = "image"\nfile = "bad.png"\nmin = [0.2, 0.2]\n'
                                                      'size = 0.3\n', dim=2))
    assert "bodies[0].file: 'bad.png' cannot be read as an image" in line


def test_mesh_out_of_the_domain(tmp_path, capsys):
    write_obj(tmp_path / "cube.obj", CUBE_V, CUBE_F)
    line = _check_fails(capsys, _scene_file(tmp_path, 'shape = "mesh"\nfile = "cube.obj"\nscale = 0.5\n'
                                                      'translate = [0.7, 0.1, 0.1]\n'))
    assert "bodies[0]: the placed mesh spans [0.7, 0.1, 0.1] to [1.2, 0.6, 0.6], outside the domain on axis 0" in line
    line = _check_fails(capsys, _scene_file(tmp_path, 'shape = "polygon"\nvertices = [[0.5, 0.5], [1.5, 0.5], '
                                                      '[0.5, 0.8]]\n', dim=2))
    assert "bodies[0]: the placed polygon spans" in line and "outside the domain on axis 0" in line
    line = _check_fails(capsys, _scene_file(tmp_path, 'shape = "mesh"\nfile = "cube.obj"\n', dim=2))
    assert "bodies[0].shape: a mesh body needs dim = 3" in line


def test_unclosed_mesh_warns_once(tmp_path, capsys):
    obj = write_obj(tmp_path / "open.obj", CUBE_V, CUBE_F[:-1])          # one triangle missing
    p = _scene_file(tmp_path, 'shape = "mesh"\nfile = "open.obj"\nscale = 0.5\ntranslate = [0.2, 0.2, 0.2]\n')
    load_scene(p)
    load_scene(p)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bodies[0].file: warning: 'open.obj' is not closed (3 edges" in err[0], err
    assert G.shape_of(load_scene(p).bodies[0]).boundary_edges == 3 and obj


def test_mesh_body_round_trips_and_estimates_its_count(tmp_path):
    """The scene writer and reader keep a mesh body (the file as an absolute path), and the
    memory estimate counts its particles from the mesh volume."""
    from taichi_apic import memory
    from taichi_apic.scene.loader import scene_to_toml, tomllib
    sc = load_scene(os.path.join(ROOT, "scenes", "jelly_torus_3d.toml"))
    b = sc.bodies[0]
    assert os.path.isabs(b.file) and len(b.scale) == 3 and len(b.rotate) == 3
    assert scene_from_dict(tomllib.loads(scene_to_toml(sc)), sc.source) == sc
    sc = apply_overrides(sc, grid=40)                 # the whole scene re-checked at the new dx
    est = memory.estimate(sc)
    dx, s = sc.domain.dx, b.scale[0]
    torus = 2 * math.pi ** 2 * (1.0 * s) * (0.4 * s) ** 2 * b.ppc / dx ** 3      # the file's R = 1, r = 0.4
    assert abs(est.particles - torus) < 0.02 * torus
    assert abs(len(seed_scene(sc).x) - est.particles) < 0.01 * est.particles
    poly = load_scene(os.path.join(ROOT, "scenes", "jelly_mask_2d.toml"))
    assert scene_from_dict(tomllib.loads(scene_to_toml(poly)), poly.source) == poly


def test_loader_refuses_bad_geometry_keys():
    base = mpm_scene(2, [{"shape": "polygon", "material": "jelly", "vertices": [[0.1, 0.1], [0.5, 0.1]]}])
    with pytest.raises(SceneError, match=r"bodies\[0\]\.vertices: has 2 point\(s\); a polygon needs at least 3"):
        scene_from_dict(base)
    base["bodies"][0]["vertices"] = [[0.1, 0.1], [0.5, 0.1], [0.9, 0.1]]
    with pytest.raises(SceneError, match=r"bodies\[0\]\.vertices: encloses no area"):
        scene_from_dict(base)
    base["bodies"][0].update(vertices=[[0.1, 0.1], [0.5, 0.1], [0.3, 0.4]], scale=-1.0)
    with pytest.raises(SceneError, match=r"bodies\[0\]\.scale: -1.0 is out of range"):
        scene_from_dict(base)
    base["bodies"][0].update(scale=1.0, radius=0.2)
    with pytest.raises(SceneError, match=r"bodies\[0\]\.radius: not a key of a polygon body"):
        scene_from_dict(base)


def test_trefoil_tube_is_closed_and_seeds_inside_its_tube(tmp_path):
    """The shipped knot: closed, its volume the 12-gon cross-section (3 r^2) times the
    centreline's length to within 1 %, and every particle within r of the centreline."""
    V, F = G.read_mesh(os.path.join(ASSETS, "trefoil.obj"))
    knot = G.Shape("mesh", 3, V=V, E=F)
    t = np.arange(4001) * 2 * np.pi / 4000
    line = np.stack([np.sin(t) + 2 * np.sin(2 * t), np.cos(t) - 2 * np.cos(2 * t), -np.sin(3 * t)], -1)
    length = np.linalg.norm(np.diff(line, axis=0), axis=1).sum()
    assert knot.boundary_edges == 0
    assert knot.volume == pytest.approx(3 * 0.45 ** 2 * length, rel=0.01)
    s, c = 0.06, np.array([0.5, 0.5, 0.5])
    body = {"shape": "mesh", "material": "jelly", "file": os.path.join(ASSETS, "trefoil.obj"), "scale": s,
            "translate": list(c), "ppc": 8, "sampling": "regular"}
    x = (seed_scene(scene_from_dict(mpm_scene(3, [body], res=32), str(tmp_path / "s.toml"))).x - c) / s
    d = np.min(np.linalg.norm(x[:, None, :] - line[None, ::4, :], axis=-1), axis=1)
    assert len(x) > 0.9 * knot.volume * s ** 3 * 8 * 32 ** 3 and d.max() < 0.45 + 0.01


def test_polygon_collider_in_the_fluid_solver_matches_the_box_collider():
    """The MAC fluid marks a polygon collider's cells solid and pushes particles out of it as
    it does for a box collider: water poured on the same rectangle ends within one cell of the
    box collider's run, and no particle is left inside the solid."""
    from taichi_apic.simulation import Simulation
    out = []
    for col in ({"type": "box", "min": [0.2, 0.1], "max": [0.8, 0.3]},
                {"type": "polygon", "vertices": [[0.2, 0.1], [0.8, 0.1], [0.8, 0.3], [0.2, 0.3]]}):
        d = {"dim": 2, "solver": "fluid", "domain": {"size": [1.0, 1.0], "resolution": 32},
             "materials": {"water": {"model": "water"}},
             "bodies": [{"shape": "box", "material": "water", "min": [0.35, 0.45], "max": [0.65, 0.7]}],
             "colliders": [col], "time": {"fps": 24, "frames": 8}, "render": {"resolution": [48, 48]},
             "output": {"video": "none"}}
        sim = Simulation(scene_from_dict(d), p2g_mode="atomic")
        for _ in range(8):
            sim.advance_frame()
        x = sim.solver.x.to_numpy()[: sim.solver.state.count()]
        inside = (x[:, 0] > 0.2 + 1e-3) & (x[:, 0] < 0.8 - 1e-3) & (x[:, 1] > 0.1 + 1e-3) & (x[:, 1] < 0.3 - 1e-3)
        assert not inside.any(), x[inside][:5]
        out.append(x.mean(axis=0))
    assert np.abs(out[0] - out[1]).max() < 1.0 / 32, out


# ---------------------------------------------------------------------------
# Set-up kept on disk (taichi_apic/geometry_cache.py)
# ---------------------------------------------------------------------------
def _placed_torus(shift=0.0):
    """The torus body of scenes/jelly_torus_3d.toml (2304 triangles), placed as there."""
    return G.mesh_shape(os.path.join(ASSETS, "torus.obj"), [0.15] * 3, [55.0, 0.0, 30.0], [0.44 + shift, 0.6, 0.5])


def _refuse_winding(monkeypatch):
    """Make every winding-number sum fail: a result that is read back never calls one."""
    def refuse(*a):
        raise AssertionError("winding number computed")
    monkeypatch.setattr(G, "winding_number_3d", refuse)
    monkeypatch.setattr(G, "winding_number_2d", refuse)


def test_a_mesh_bodys_inside_test_and_a_colliders_sdf_are_read_back_bit_for_bit(tmp_path, monkeypatch):
    """The winding-number results a mesh body and a mesh collider are set up from go to disk and
    come back, bit for bit, for the same inputs, with no winding number computed; any changed
    input (the placement, the points, the block, the grid) computes afresh; a corrupt entry is
    computed again and replaced; a folder that cannot be written costs only the time; a small
    shape is not kept."""
    from taichi_apic import geometry_cache
    folder = tmp_path / "geometry"
    monkeypatch.setattr(geometry_cache, "_folder", str(folder))
    torus = _placed_torus()
    lo, hi = torus.bounds
    P = lo + np.random.default_rng(3).random((4000, 3)) * (hi - lo)       # 9.2e6 pairs: kept
    dx = 1.0 / 64
    inside = torus.inside(P, block=dx)
    phi, grad = G.signed_distance_nodes(torus, (32, 32, 32), 1.0 / 32)
    assert np.array_equal(inside, np.abs(G.winding_number_3d(torus.V, torus.E, P)) > 0.5)
    entries = sorted(p.name.split("-")[0] for p in folder.iterdir())
    assert entries == ["inside", "sdf"], entries
    with monkeypatch.context() as m:
        _refuse_winding(m)
        assert np.array_equal(_placed_torus().inside(P, block=dx), inside)
        phi2, grad2 = G.signed_distance_nodes(_placed_torus(), (32, 32, 32), 1.0 / 32)
        assert np.array_equal(phi2, phi) and np.array_equal(grad2, grad)
        for call in (lambda: _placed_torus(1e-9).inside(P, block=dx),               # moved
                     lambda: torus.inside(P[::-1], block=dx),                      # other points
                     lambda: torus.inside(P, block=dx / 2),                        # other blocks
                     lambda: G.signed_distance_nodes(torus, (32, 32, 31), 1.0 / 32),   # other grid
                     lambda: G.signed_distance_nodes(torus, (32, 32, 32), 1.0 / 32, band=5)):
            with pytest.raises(AssertionError, match="winding number computed"):
                call()
    sdf = next(p for p in folder.iterdir() if p.name.startswith("sdf"))
    sdf.write_bytes(b"not an npz")
    phi3, _ = G.signed_distance_nodes(torus, (32, 32, 32), 1.0 / 32)
    assert np.array_equal(phi3, phi)
    with np.load(sdf) as z:
        assert np.array_equal(z["a0"], phi)                   # replaced by the recomputed entry
    blocked = tmp_path / "a_file"
    blocked.write_text("")
    monkeypatch.setattr(geometry_cache, "_folder", str(blocked / "geometry"))
    assert np.array_equal(torus.inside(P, block=dx), inside)
    monkeypatch.setattr(geometry_cache, "_folder", str(tmp_path / "small"))
    square = G.polygon_shape([[0, 0], [1, 0], [1, 1], [0, 1]])
    assert square.inside(np.array([[0.5, 0.5], [2.0, 0.5]])).tolist() == [True, False]
    assert not (tmp_path / "small").exists()


def test_the_geometry_folder_keeps_the_recently_used_entries_under_its_limit(tmp_path, monkeypatch):
    """Past ``LIMIT_BYTES`` the entries used longest ago are deleted until 3/4 of it is left; a
    read refreshes an entry, so it outlives older unread ones."""
    import time
    from taichi_apic import geometry_cache as gc
    monkeypatch.setattr(gc, "_folder", str(tmp_path))
    monkeypatch.setattr(gc, "LIMIT_BYTES", 550_000)            # room for 5 entries, not 6
    block = np.zeros(100_000 // 8)                                    # about 100 kB an entry
    t0 = time.time() - 1000

    def put(i):
        out = gc.memo("test", (i,), gc.MIN_PAIRS, lambda: (block + i,))
        path = tmp_path / (gc.key("test", i) + ".npz")
        return out, path
    paths = []
    for i in range(5):
        _, p = put(i)
        os.utime(p, (t0 + i, t0 + i))
        paths.append(p)
    assert all(p.exists() for p in paths)                             # 5 entries: at the limit
    got = gc.memo("test", (0,), gc.MIN_PAIRS, lambda: pytest.fail("entry 0 was not kept"))
    assert np.array_equal(got[0], block)                              # read: entry 0 is now the newest
    put(5)                                                # 6 entries: trimmed to 3/4, the 2 oldest go
    left = {p.name for p in tmp_path.iterdir()}
    assert paths[0].name in left and paths[4].name in left
    assert paths[1].name not in left and paths[2].name not in left
    assert sum(p.stat().st_size for p in tmp_path.iterdir()) <= 0.75 * gc.LIMIT_BYTES


def test_a_mesh_scene_built_again_computes_no_winding_number(monkeypatch):
    """Through the solver, as a run sets it up (runtime.init points the geometry cache at the
    Taichi cache folder): a second build of the torus-in-a-bowl scene seeds the same particles
    and bakes the same collider field without one winding number."""
    from taichi_apic import geometry_cache, runtime
    from taichi_apic.simulation import Simulation
    assert geometry_cache.folder() == os.path.join(runtime.cache_folder(), geometry_cache.SUBFOLDER)
    sc = apply_overrides(load_scene(os.path.join(ROOT, "scenes", "jelly_torus_3d.toml")), grid=24)
    first = Simulation(sc)
    x, phi = first.particles()["x"], first.solver.colliders[0].phi.to_numpy()
    _refuse_winding(monkeypatch)
    second = Simulation(sc)
    assert np.array_equal(second.particles()["x"], x)
    assert np.array_equal(second.solver.colliders[0].phi.to_numpy(), phi)
