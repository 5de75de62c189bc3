"""``run_stream`` of this tree against that of another commit, in one
process: :func:`magfilter.stream.run_stream` and ``magfilter/stream.py`` at
``REV`` (``git show REV:magfilter/stream.py``, loaded as a module of this
package, so both run on this tree's formatter and kernels; with ``--block``
REV's side also runs REV's ``Tracker.step_block``, its source compiled in
this tree's ``ukf`` module and bound to REV's Tracker; with ``--ndjson`` REV's side
also formats with REV's ``magfilter/ndjson.py``, compiled here without numba's
cache), alternated over
the same blocks of 64 from the same running Tracker (the stream benchmark's
shot: sand_target, ``ten``, 30 coils, 1 % noise, seed 1) as fast as
possible, to a publisher that keeps each block's bytes; CPU time a sample,
and whether the two texts are identical but for the measured ``latency_s``.

Usage: python benchmarks/stream_ab.py [REV] [PAIRS] [RATE] [--block] [--ndjson]
"""

from __future__ import annotations

import ast
import atexit
import copy
import importlib.util
import os
import re
import subprocess
import sys
import tempfile
import textwrap
import time
import types

import numpy as np
from stream import alternated, medians, running_frames, shot_at

from magfilter.estimators import ukf
from magfilter.stream import run_stream


def _module_at(rev: str, path: str, name: str, edit=lambda src: src):
    """The module ``path`` at ``rev`` (its source through ``edit``), loaded as ``magfilter.NAME``."""
    src = edit(subprocess.run(["git", "show", f"{rev}:{path}"], capture_output=True, text=True, check=True).stdout)
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as fh:
        fh.write(src)
    spec = importlib.util.spec_from_file_location(f"magfilter.{name}", fh.name)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    atexit.register(os.unlink, fh.name)          # (kernel_cache reads the callee modules' files)
    return mod


def other(rev: str, ndjson: bool = False):
    """``run_stream`` of ``magfilter/stream.py`` at ``rev`` (with ``ndjson``, on ``magfilter/ndjson.py`` at ``rev``,
    compiled without numba's cache)."""
    edit = lambda src: src                                   # noqa: E731
    if ndjson:
        _module_at(rev, "magfilter/ndjson.py", "ndjson_at_rev", lambda src: src.replace("cache=True", "cache=False"))
        edit = lambda src: src.replace("from .ndjson import", "from .ndjson_at_rev import")   # noqa: E731
    return _module_at(rev, "magfilter/stream.py", "stream_at_rev", edit).run_stream


def old_step_block(rev: str):
    """``Tracker.step_block`` of ``magfilter/estimators/ukf.py`` at ``rev``, defined in this tree's ``ukf`` module."""
    src = subprocess.run(["git", "show", f"{rev}:magfilter/estimators/ukf.py"], capture_output=True, text=True,
                         check=True).stdout
    cls = next(n for n in ast.parse(src).body if isinstance(n, ast.ClassDef) and n.name == "Tracker")
    fn = next(n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == "step_block")
    scope = dict(vars(ukf))
    exec(textwrap.dedent(ast.get_source_segment(src, fn)), scope)
    return scope["step_block"]


class _Keep:
    """A publisher that keeps each block's bytes."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []

    def lines(self, buf: np.ndarray, ends: np.ndarray) -> None:
        self.parts.append(buf.tobytes())


def main() -> None:
    block = "--block" in sys.argv
    ndjson = "--ndjson" in sys.argv
    args = [a for a in sys.argv[1:] if a not in ("--block", "--ndjson")]
    rev = args[0] if args else "HEAD"
    pairs = int(args[1]) if len(args) > 1 else 8
    shot = shot_at(float(args[2]) if len(args) > 2 else 1e5)
    tr0, n, frames = running_frames(shot)
    step_block = old_step_block(rev) if block else None

    def timed(fn, old=False):
        def run():
            tr, pub = copy.deepcopy(tr0), _Keep()
            if old and step_block is not None:
                tr.step_block = types.MethodType(step_block, tr)
            c0 = time.process_time()
            fn(shot.coils, frames(), pub, tracker=tr)
            cpu = (time.process_time() - c0) / n * 1e6
            return cpu, re.sub(rb'"latency_s": [^}]*', b"", b"".join(pub.parts))
        return run

    fns = {"this tree": timed(run_stream), rev: timed(other(rev, ndjson), old=True)}
    texts = {a: f()[1] for a, f in fns.items()}
    cpu = alternated({a: lambda f=f: f()[0] for a, f in fns.items()}, pairs)
    a, b = texts.values()
    nl = a.count(b"\n")
    print(f"{shot.sample_rate:.0f} Hz, {n} running samples in blocks of 64"
          + (f" ({rev}'s Tracker.step_block on its side)" if block else "")
          + (f" ({rev}'s ndjson formatter on its side)" if ndjson else "") + f"; {nl} lines, identical text "
          f"but for latency_s: {a == b}")
    print("\n".join(medians(cpu)))
    d = np.array(cpu["this tree"]) - np.array(cpu[rev])
    print(f"median of the pair differences (this tree - {rev}) {np.median(d):.3f} us; load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
