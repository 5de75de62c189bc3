"""numba's on-disk cache kept fresh across modules.

numba keys a cached function (``@njit(cache=True)``) on its *own* source
file only, yet its machine code holds the code of every compiled function it
calls (a plain call, or an inlined copy) and the constants it reads, from
whatever module they come from.  So after an edit of, say,
:mod:`magfilter.physics`, a cached kernel of :mod:`magfilter.estimators.ukf`
read back from the cache runs physics' *old* code: wrong results, until
``ukf.py`` changes or the cache is cleared (numba's documented limitation,
numba issue #1833).

:func:`refresh` mends it for one module.  Called at the end of a module that
compiles others' kernels (before any of its kernels has run, so before numba
has read its index), it computes a stamp of the source files of every module
those kernels can take code or constants from (:func:`callee_modules`,
followed through those modules in turn) and, where the stamp differs from the
one it left beside numba's cache of the module the last time, deletes that
module's cache files (:func:`drop_stale`): numba then compiles the kernels
again and writes them back.  The cache directory is numba's own
(:class:`numba.core.caching.FunctionCache`, whichever of numba's locators
applies: ``__pycache__`` beside the source, ``NUMBA_CACHE_DIR``, a user-wide
directory); nothing is written anywhere else.

Not covered: an edit made while a process that imported the old source still
compiles and saves kernels (that process may store old code under the new
stamp; the project's rule stands: no edits of library files while a run is
using them), and constants a kernel module takes from a module none of whose
functions or classes it takes.
"""

from __future__ import annotations

import hashlib
import os
import sys
import types
from pathlib import Path

import numpy as np
from numba.core.caching import FunctionCache
from numba.core.dispatcher import Dispatcher

STAMP_SUFFIX = ".callees-stamp"
"""The stamp file beside numba's cache: ``<module file stem>.callees-stamp``."""

refreshed: set[str] = set()
"""Names of the modules :func:`refresh` has run for in this process."""

_CONSTANT = (bool, int, float, complex, tuple, np.ndarray, np.generic)
"""Values numba freezes into compiled code as constants."""


def _package_module(name: str, top: str) -> bool:
    return (name == top or name.startswith(top + ".")) and name in sys.modules


def _direct_callees(module: types.ModuleType) -> set[str]:
    """Modules of the package whose compiled functions, tuple types
    (namedtuples) or constants ``module``'s globals hold, other than itself.

    A constant's module is found among the modules the other globals come
    from: the one holding the same object under the same name.
    """
    top = module.__name__.partition(".")[0]
    found: set[str] = set()
    sources: set[str] = set()
    constants = {}
    for key, value in vars(module).items():
        if isinstance(value, Dispatcher):
            found.add(value.py_func.__module__)
        elif isinstance(value, type) and issubclass(value, tuple):
            found.add(value.__module__)
        elif isinstance(value, _CONSTANT) and not key.startswith("__"):
            constants[key] = value
        if isinstance(value, (type, types.FunctionType)):
            sources.add(value.__module__)
    for name in sources - found - {module.__name__}:
        if _package_module(name, top):
            held = vars(sys.modules[name])
            if any(key in held and held[key] is value for key, value in constants.items()):
                found.add(name)
    return {name for name in found if name != module.__name__ and _package_module(name, top)}


def callee_modules(name: str) -> list[str]:
    """The package's modules whose code or constants the compiled functions
    of module ``name`` can hold, followed through those modules' own.

    Parameters
    ----------
    name : str
        An imported module's name.

    Returns
    -------
    list of str
        Sorted; without ``name`` itself.
    """
    seen: set[str] = set()
    todo = [name]
    while todo:
        for callee in _direct_callees(sys.modules[todo.pop()]):
            if callee not in seen and callee != name:
                seen.add(callee)
                todo.append(callee)
    return sorted(seen)


def source_stamp(names: list[str]) -> str:
    """A hash of the named modules' source files (names and contents).

    Parameters
    ----------
    names : list of str
        Imported modules with a source file.

    Returns
    -------
    str
        Hexadecimal SHA-256.
    """
    h = hashlib.sha256()
    for name in sorted(names):
        h.update(name.encode() + b"\0" + hashlib.sha256(Path(sys.modules[name].__file__).read_bytes()).digest())
    return h.hexdigest()


def drop_stale(cache_dir: str | Path, stem: str, stamp: str) -> bool:
    """Delete a module's numba cache files where its stamp changed.

    Parameters
    ----------
    cache_dir : str or Path
        numba's cache directory for the module.
    stem : str
        The module's file name without ``.py``: numba names a function's
        index ``<stem>.<qualname>-<line>.pyXY.nbi`` and its data
        ``<stem>.<qualname>-<line>.pyXY.<n>.nbc``.
    stamp : str
        The module's callees' stamp now (:func:`source_stamp`).

    Returns
    -------
    bool
        Whether the stamp differed (the module's ``.nbi`` and ``.nbc`` files
        then deleted and the new stamp written beside them).
    """
    cache_dir = Path(cache_dir)
    mark = cache_dir / (stem + STAMP_SUFFIX)
    try:
        if mark.read_text(encoding="ascii") == stamp:
            return False
    except (OSError, UnicodeDecodeError):
        pass
    for suffix in (".nbi", ".nbc"):                   # the indices first: no index then names a missing file
        for path in cache_dir.glob(f"{stem}.*{suffix}"):
            if path.name.startswith(stem + "."):      # glob's [...] and ? in a stem are not meant
                path.unlink(missing_ok=True)
    tmp = mark.with_name(f"{mark.name}.{os.getpid()}.tmp")
    tmp.write_text(stamp, encoding="ascii")
    os.replace(tmp, mark)
    return True


def refresh(name: str) -> bool:
    """Drop module ``name``'s numba cache where its callees' sources changed.

    Call at the end of a module whose cached kernels call (or inline)
    compiled functions of other modules, or read their constants, before any
    of its kernels runs.

    Parameters
    ----------
    name : str
        The module's ``__name__``.

    Returns
    -------
    bool
        Whether its cache files were dropped (:func:`drop_stale`); False also
        where the module has no compiled function of its own.
    """
    module = sys.modules[name]
    refreshed.add(name)
    own = [v for v in vars(module).values() if isinstance(v, Dispatcher) and v.py_func.__module__ == name]
    if not own:
        return False
    try:
        cache_dir = FunctionCache(own[0].py_func).cache_path
    except RuntimeError:                              # numba has nowhere to cache this module
        return False
    return drop_stale(cache_dir, Path(module.__file__).stem, source_stamp(callee_modules(name)))
