import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from taichi_apic import runtime  # noqa: E402
from tests.util import fresh_taichi  # noqa: E402

# One Taichi program at a time per test process; the kernel profiler is on only for the tests
# that count launches (``@pytest.mark.kernel_profiler``, or ``KERNEL_PROFILER = True`` for a whole
# module): it changes every kernel's cache key, so with it off the tests share compiled kernels
# with the CLI runs (subprocesses) of the same scenes.
fresh_taichi()

# Each test module compiles into an offline-cache folder of its own, under the one configured
# (TI_OFFLINE_CACHE_FILE_PATH, or Taichi's default), which the CLI subprocesses it starts inherit.
# Taichi merges a folder's whole index into its file at every program's end and, past 100 MB,
# evicts a quarter of the folder: one folder for the whole suite grew to thousands of kernels,
# each of the suite's ~600 program ends paid for the merge, and evictions dropped kernels that
# later tests needed.  A module's tests (and its subprocesses) share most of their kernels.
_CACHE_ROOT = runtime.cache_folder()


def _module_cache(mod):
    return os.path.join(_CACHE_ROOT, "tests", (mod or "none").rsplit(".", 1)[-1])


# Taichi keys a compiled kernel (in memory and in its offline cache on disk) by its IR, and the
# IR names every field by its SNode id, which counts up for the life of the program.  So a
# second Simulation of the very same scene in one process compiles every kernel again (1.2 s
# for a toy 2D scene, 3.5 s in 3D), while a fresh program numbers the fields of the same scene
# the same way and loads them from the cache (0.5 and 0.8 s; a ti.init costs 0.15 s).  Each
# test therefore starts on a fresh program when the one before it touched Taichi: tests that
# build the same scene, in this worker, another worker or a CLI subprocess, share its kernels.
# Modules that keep Taichi objects between their tests (module-scoped fixtures, a _CACHE dict,
# lru-cached builders) get a fresh program only where a new module starts.
# It also keeps a worker below the 512 SNode trees Taichi's LLVM back ends allow per program
# (a worker that built a few hundred simulations in one program crashed in the next allocation).
_last_module = [None]
_shares_taichi = {}


def _profiler_on() -> bool:
    from taichi.lang import impl
    return bool(impl.current_cfg().kernel_profiler)


def _snode_trees() -> int:
    from taichi.lang import impl
    return int(impl.get_runtime().prog.get_snode_tree_size())


def _module_caches(mod):
    """The module's caches of Taichi objects: _CACHE dicts and lru-cached functions."""
    out = []
    cache = getattr(mod, "_CACHE", None)
    if isinstance(cache, dict):
        out.append(cache.clear)
    for v in vars(mod).values():
        if callable(getattr(v, "cache_clear", None)) and getattr(v, "__module__", None) == mod.__name__:
            out.append(v.cache_clear)
    return out


def _fixture_scope(obj):
    """A fixture's scope, or None for anything else (pytest 8.4+ wraps fixtures in an object)."""
    marker = getattr(obj, "_fixture_function_marker", None) or getattr(obj, "_pytestfixturefunction", None)
    scope = getattr(marker, "scope", None)
    return scope if isinstance(scope, str) or scope is None else "module"


def _keeps_taichi_objects(item) -> bool:
    """Whether the item's module holds Taichi objects from one test to the next: it has a
    module-scoped fixture (unless it says ``MODULE_FIXTURES_HOLD_TAICHI = False``) or a cache."""
    mod = item.module
    if mod not in _shares_taichi:
        scoped = any(_fixture_scope(v) not in (None, "function") for v in vars(mod).values())
        _shares_taichi[mod] = (scoped and getattr(mod, "MODULE_FIXTURES_HOLD_TAICHI", True)) \
            or bool(_module_caches(mod))
    return _shares_taichi[mod]


def pytest_configure(config):
    config.addinivalue_line("markers", "kernel_profiler: run the test on a Taichi program with the kernel profiler on")


def pytest_runtest_setup(item):
    mod = item.module.__name__ if item.module is not None else None
    profiled = bool(getattr(item.module, "KERNEL_PROFILER", False)) \
        or item.get_closest_marker("kernel_profiler") is not None
    boundary = mod != _last_module[0] or not _keeps_taichi_objects(item)
    cache = _module_cache(mod)
    if (_last_module[0] is not None and boundary and _snode_trees() > 0) or profiled != _profiler_on() \
            or cache != os.environ.get("TI_OFFLINE_CACHE_FILE_PATH"):
        os.environ["TI_OFFLINE_CACHE_FILE_PATH"] = cache
        for name, m in list(sys.modules.items()):
            if name.startswith("tests.") or name.startswith("test_"):
                for clear in _module_caches(m):
                    clear()
        fresh_taichi(profiler=profiled)
    _last_module[0] = mod
