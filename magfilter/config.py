"""Strict TOML reading shared by layouts, scenarios and estimator configs:
unknown keys, wrong types, non-finite numbers and values outside their
allowed range are refused in one line naming the file and the key."""

from __future__ import annotations

import importlib.resources
import math
import tomllib
from pathlib import Path
from typing import Any

from .data import MagfilterError


def builtin_dir() -> Path:
    """The built-in scenarios and layouts: the package data ``magfilter.builtin``.

    In a checkout this is the repository's ``scenarios/`` folder (mapped onto
    the package by ``pyproject.toml``); in a wheel it is installed inside the
    package.
    """
    return Path(str(importlib.resources.files("magfilter.builtin")))


def read_toml(path: str | Path) -> dict:
    """Parse a TOML file; any failure is a :class:`MagfilterError`."""
    import stat

    p = Path(path)
    try:
        if p.exists() and not stat.S_ISREG(p.stat().st_mode) and not p.is_dir():
            raise MagfilterError(str(p), "", "is not a regular file (a FIFO or device); give the file itself")
        with open(p, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise MagfilterError(str(p), "", "no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise MagfilterError(str(p), "", f"not valid TOML ({str(e).splitlines()[0] if str(e) else e})") from None
    except UnicodeDecodeError as e:
        raise MagfilterError(str(p), "", f"is not UTF-8 text (undecodable byte at offset {e.start}); "
                                         "TOML files are UTF-8") from None
    except IsADirectoryError:
        raise MagfilterError(str(p), "", "is a folder, expected a TOML file") from None
    except OSError as e:
        raise MagfilterError(str(p), "", f"cannot be read ({e.strerror})") from None


def check_keys(table: dict, allowed: dict[str, type | tuple], source: str, where: str,
               required: tuple[str, ...] = ()) -> None:
    """Refuse unknown keys, missing required keys and values of the wrong type.

    Parameters
    ----------
    table : dict
        The parsed TOML table.
    allowed : dict key -> type or tuple of types
        ``float`` accepts ints too.
    source, where : str
        File name and table path, for the error message.
    """
    if not isinstance(table, dict):
        raise MagfilterError(source, where, "must be a table")
    for key in table:
        if key not in allowed:
            raise MagfilterError(source, f"{where}.{key}" if where else key,
                                 f"unknown key (allowed: {', '.join(sorted(allowed))})")
    for key in required:
        if key not in table:
            raise MagfilterError(source, f"{where}.{key}" if where else key, "is required")
    for key, val in table.items():
        types = allowed[key] if isinstance(allowed[key], tuple) else (allowed[key],)
        name = f"{where}.{key}" if where else key
        if isinstance(val, float) and not math.isfinite(val):
            raise MagfilterError(source, name, f"is {val}, must be a finite number")
        if float in types and isinstance(val, int) and not isinstance(val, bool):
            continue
        if not isinstance(val, types) or (isinstance(val, bool) and bool not in types):
            names = "/".join(t.__name__ for t in types)
            raise MagfilterError(source, name, f"must be {names}, got {type(val).__name__}")


def vector(val: Any, source: str, where: str, n: int = 3) -> list[float]:
    """A list of ``n`` finite numbers from TOML."""
    if not isinstance(val, list) or len(val) != n or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in val):
        raise MagfilterError(source, where, f"must be a list of {n} numbers")
    if not all(math.isfinite(x) for x in val):
        raise MagfilterError(source, where, f"is {val}, must be finite numbers")
    return [float(x) for x in val]


INF = math.inf

RANGES: dict[str, tuple] = {
    # key: (low, high, low_open, high_open) for numbers, or a tuple of allowed strings
    "model.q_accel": (0.0, INF, False, True),
    "model.q_dipole": (0.0, INF, False, True),
    "model.model_error": (0.0, 1.0, False, False),
    "model.source": ("auto", "dipole", "multipole", "cylinder"),
    "seed.min_channels": (6, INF, False, True),
    "seed.max_position_std": (0.0, INF, True, True),
    "seed.init_position_std": (0.0, INF, True, True),
    "seed.snr": (0.0, INF, False, True),
    "seed.min_relative_signal": (0.0, 1.0, False, True),
    "seed.workers": (1, 256, False, False),
    "seed.chunk": (1, INF, False, True),
    "seed.derivative_half_width": (1, INF, False, True),
    "seed.init_window": (3, INF, False, True),
    "ukf.alpha": (0.0, 1.0, True, False),
    "ukf.beta": (0.0, INF, False, True),
    "ukf.kappa": (-12.0, INF, True, True),
    "ukf.gate": (0.0, INF, True, True),
    "ukf.divergence_window": (1, INF, False, True),
    "ukf.backend": ("fast", "filterpy"),
    "ukf.update": ("iekf", "ukf"),
    "ukf.iterations": (1, 50, False, False),
    "ukf.smoother_passes": (1, 10, False, False),
    "ukf.recoveries": (0, 1000, False, False),
    "graph.robust": ("huber", "cauchy", "none"),
    "graph.robust_k": (0.0, INF, True, True),
    "graph.max_iterations": (1, INF, False, True),
    "graph.offset_prior": (0.0, INF, True, True),
    "graph.gain_prior": (0.0, INF, True, True),
    "graph.lag": (0.0, INF, False, True),
    "health.offsets": ("auto", "pretrigger"),
    "graph.fixedlag_solver": ("filter", "gtsam"),
    "graph.max_position_std": (0.0, INF, True, True),
    "graph.drag_model": ("none", "poncelet"),
    "graph.pretrigger_offsets": ("variables", "fixed"),
    "graph.drag_q_accel": (0.0, INF, False, True),
}
"""Allowed values of the estimator configuration, checked at load time."""


def _interval(lo, hi, lo_open: bool, hi_open: bool) -> str:
    fmt = lambda x: "inf" if x == INF else f"{x:g}"  # noqa: E731
    return f"{'(' if lo_open else '['}{fmt(lo)}, {fmt(hi)}{')' if hi_open else ']'}"


def check_ranges(cfg: dict, source: str, ranges: dict[str, tuple] | None = None) -> None:
    """Refuse any configured value outside its allowed range or set.

    Parameters
    ----------
    cfg : dict table -> dict key -> value
        The merged configuration.
    source : str
        The config file (for the message).
    ranges : dict, optional
        ``"table.key"`` -> ``(low, high, low_open, high_open)`` or a tuple of
        allowed strings; default :data:`RANGES`.  Keys absent from ``cfg``
        are skipped.

    Raises
    ------
    MagfilterError
        Naming the key, its value and the allowed range.
    """
    for dotted, rule in (RANGES if ranges is None else ranges).items():
        table, key = dotted.split(".", 1)
        if key not in cfg.get(table, {}):
            continue
        val = cfg[table][key]
        if all(isinstance(r, str) for r in rule):
            if val not in rule:
                raise MagfilterError(source, dotted, f"is {val!r}, allowed: {', '.join(map(repr, rule))}")
            continue
        lo, hi, lo_open, hi_open = rule
        bad = (isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val)
               or val < lo or val > hi or (lo_open and val == lo) or (hi_open and val == hi))
        if bad:
            raise MagfilterError(source, dotted, f"is {val!r}, allowed range {_interval(lo, hi, lo_open, hi_open)}")


def resolve(name_or_path: str | Path, kind: str) -> Path:
    """A built-in name (``eight``, ``sand_target``) or a file path.

    Parameters
    ----------
    kind : {'layouts', 'scenarios'}
    """
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    root = builtin_dir()
    base = root / "layouts" if kind == "layouts" else root
    cand = base / f"{name_or_path}.toml"
    if cand.exists():
        return cand
    known = sorted(q.stem for q in base.glob("*.toml")) if base.exists() else []
    raise MagfilterError(str(name_or_path), "", f"no such {kind[:-1]} file or built-in name "
                                                f"(built-in: {', '.join(known) or 'none'})")
