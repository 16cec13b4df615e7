"""Small scene builders for tests (dataclasses directly, no files), and shared monkeypatches."""
from taichi_apic import extras, runtime
from taichi_apic.scene import schema as S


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
