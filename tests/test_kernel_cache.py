"""numba's cache of a module dropped where the modules its kernels call
changed (:mod:`magfilter.kernel_cache`)."""

from __future__ import annotations

import os
import subprocess
import sys

from magfilter import kernel_cache


def test_drop_stale_deletes_the_modules_cache_files_where_the_stamp_changed(tmp_path):
    mine = ["ukf.causal_block-3178.py311.nbi", "ukf.causal_block-3178.py311.1.nbc", "ukf.f-9.py312.nbi"]
    others = ["ukfx.f-1.py311.nbi", "physics.f-1.py311.nbi", "physics.f-1.py311.1.nbc", "ukf.cpython-311.pyc",
              "xukf.f-1.py311.nbi"]

    def make(names):
        for name in names:
            (tmp_path / name).write_bytes(b"x")

    make(mine + others)
    assert kernel_cache.drop_stale(tmp_path, "ukf", "a1")            # no stamp yet: dropped
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(others + ["ukf" + kernel_cache.STAMP_SUFFIX])
    make(mine)
    assert not kernel_cache.drop_stale(tmp_path, "ukf", "a1")        # the same stamp: kept
    assert all((tmp_path / name).exists() for name in mine + others)
    assert kernel_cache.drop_stale(tmp_path, "ukf", "b2")            # changed: dropped
    assert not any((tmp_path / name).exists() for name in mine)
    assert all((tmp_path / name).exists() for name in others)
    assert (tmp_path / ("ukf" + kernel_cache.STAMP_SUFFIX)).read_text() == "b2"


def test_every_module_whose_kernels_take_others_code_refreshes():
    """The package's kernel modules that call (or inline) other modules'
    kernels, or read their constants, all drop their stale cache at import;
    ukf's running step is found to take code from all five it does."""
    from numba.core.dispatcher import Dispatcher

    import magfilter.estimators.fluxfit
    import magfilter.estimators.ukf
    import magfilter.stream  # noqa: F401

    assert set(kernel_cache.callee_modules("magfilter.estimators.ukf")) >= {
        "magfilter.physics", "magfilter.models", "magfilter.estimators.filter_kernels",
        "magfilter.estimators.causal_kernel", "magfilter.estimators.offset_states"}
    for name, module in sorted(sys.modules.items()):
        if not name.startswith("magfilter"):
            continue
        own = [v for v in vars(module).values() if isinstance(v, Dispatcher) and v.py_func.__module__ == name]
        if own and kernel_cache.callee_modules(name):
            assert name in kernel_cache.refreshed, name


_A = """
from numba import njit

K = {k}


@njit(cache=True)
def f(x):
    return x + K


@njit(cache=True, inline="always")
def f2(x):
    return x * {m}
"""

_B = """
from numba import njit

import kernel_cache

from .a import f, f2


@njit(cache=True)
def g(x):
    return f(x) + f2(x)


kernel_cache.refresh(__name__)
"""

_RUN = """
import importlib.util, sys
spec = importlib.util.spec_from_file_location("kernel_cache", {path!r})
sys.modules["kernel_cache"] = importlib.util.module_from_spec(spec)
spec.loader.exec_module(sys.modules["kernel_cache"])
from pkg import b
print(b.g(1.0), b.g.stats.cache_hits.get((b.g.signatures[0]), 0))
"""


def test_an_edited_callee_is_not_run_from_a_stale_cache(tmp_path):
    """Two tiny modules, ``b.g`` calling ``a.f`` and an inlined ``a.f2``
    (and ``f`` reading ``a.K``), each run in a fresh interpreter sharing
    numba's cache: after an edit of ``a.py`` alone, ``g`` gives the new
    result (numba alone gives the old one from its cache), and with no edit
    ``g`` is read back from the cache.  (The module is loaded from its file,
    not with the package, to keep the three interpreters' start short.)"""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "b.py").write_text(_B)
    cache = tmp_path / "nbcache"
    env = dict(os.environ, PYTHONPATH=str(tmp_path), NUMBA_CACHE_DIR=str(cache))

    def run(k, m):
        (pkg / "a.py").write_text(_A.format(k=k, m=m))
        out = subprocess.run([sys.executable, "-c", _RUN.format(path=kernel_cache.__file__)], capture_output=True, text=True,
                             env=env, timeout=120, cwd=tmp_path)
        assert out.returncode == 0, out.stderr
        value, hits = out.stdout.split()
        return float(value), int(hits)

    assert run("1.0", "3.0") == (5.0, 0)
    assert run("100.0", "5.0") == (106.0, 0)                 # compiled again: a's new code and constant
    assert run("100.0", "5.0") == (106.0, 1)                 # nothing changed: read back from the cache
    stamps = list(cache.rglob("b" + kernel_cache.STAMP_SUFFIX))
    assert len(stamps) == 1 and not (pkg / "__pycache__").exists()  # beside numba's cache, nowhere else
