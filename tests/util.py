"""Small scene builders for tests (dataclasses directly, no files), a probe of the materials'
hooks, and shared monkeypatches."""
import numpy as np
import taichi as ti

from taichi_apic import extras, materials, runtime
from taichi_apic.constants import Constants
from taichi_apic.scene import schema as S


@ti.data_oriented
class ModelProbe:
    """Stress, energy and return mapping of ``n`` particles of materials ``mat`` (indices into
    ``specs``) in f64, through a kernel that branches over ``materials.build_groups`` as the
    solvers do; the numbers compiled in (``runtime=False``, a test's own kernel) or read from a
    table.  ``model``: the first material's."""

    def __init__(self, specs, dim, n, runtime=False):
        self.dim, self.n = dim, n
        self.consts = Constants(ti.f64, runtime=runtime)
        self.models, self.groups = materials.build_groups(specs, list(range(len(specs))), dim, ti.f64,
                                                          self.consts)
        self.model = self.models[0]
        self.consts.place()
        self.mat = ti.field(ti.i32, n)
        self.F, self.C, self.tau, self.Fp = (ti.Matrix.field(dim, dim, ti.f64, n) for _ in range(4))
        self.Jp, self.psi, self.Jp_out = (ti.field(ti.f64, n) for _ in range(3))

    @ti.kernel
    def run(self):
        for p in self.F:
            F = self.F[p]
            J = F.determinant()
            m = self.mat[p]
            for g in ti.static(self.groups):
                if g.holds(m):
                    row = g.row(m)
                    self.tau[p] = g.model.kirchhoff(F, J, self.Jp[p], self.C[p], row)
                    self.psi[p] = g.model.energy(F, J, self.Jp[p], row)
                    self.Fp[p], self.Jp_out[p] = g.model.plasticity(F, self.Jp[p], 1e-3, row)

    def eval(self, F, Jp=None, C=None, mat=None):
        """(tau, psi, F after the return mapping, J_p after it) per particle; J_p 1, C 0 and
        material 0 unless given."""
        n, d = self.n, self.dim
        self.F.from_numpy(F)
        self.Jp.from_numpy(np.ones(n) if Jp is None else Jp)
        self.C.from_numpy(np.zeros((n, d, d)) if C is None else C)
        self.mat.from_numpy(np.zeros(n, np.int32) if mat is None else np.asarray(mat, np.int32))
        self.run()
        return self.tau.to_numpy(), self.psi.to_numpy(), self.Fp.to_numpy(), self.Jp_out.to_numpy()


def disk_scene(scheme="apic", alpha=0.95, res=48, radius_cells=16, ppc=4, omega=1.0, dim=2,
               model="elastic", solver="mpm", order=2):
    dx = 1.0 / res
    c = (0.5,) * dim
    mat = S.Material(name="m", model=model, E=1e4, nu=0.3, density=1000.0)
    w = (omega,) if dim == 2 else (0.0, 0.0, omega)
    body = S.Body(shape="sphere", material="m", center=c, radius=radius_cells * dx, ppc=ppc,
                  angular_velocity=w, sampling="regular")
    return S.Scene(name="disk", solver=solver, dim=dim, domain=S.Domain(size=(1.0,) * dim, resolution=res),
                   gravity=(0.0,) * dim, materials=(mat,), bodies=(body,),
                   transfer=S.Transfer(scheme=scheme, flip_alpha=alpha, order=order))


def hide_modules(monkeypatch, *modules):
    """import_module of these modules raises ImportError (as if the extra were not installed)."""
    real = extras.importlib.import_module

    def fake(name, *a, **k):
        if name.split(".")[0] in modules:
            raise ImportError(f"No module named {name!r}")
        return real(name, *a, **k)
    monkeypatch.setattr(extras.importlib, "import_module", fake)


def fresh_taichi(profiler=False):
    """A new Taichi program (the old one writes its compiled kernels to the offline cache): the
    fields built next get the SNode ids a fresh process gives them, so kernels compiled for the
    same scene by an earlier test, worker or process load from the cache (see conftest.py).
    The kernel profiler is off, as in a CLI run (it is part of every kernel's cache key), unless
    asked for: tests that count launches are marked ``@pytest.mark.kernel_profiler`` (or set
    ``KERNEL_PROFILER = True`` in their module)."""
    runtime.finalize()
    runtime.init(arch="cpu", precision="f32", profiler=profiler)
