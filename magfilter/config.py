"""Strict TOML reading shared by layouts, scenarios and estimator configs."""

from __future__ import annotations

import importlib.resources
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
    p = Path(path)
    try:
        with open(p, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise MagfilterError(str(p), "", "no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise MagfilterError(str(p), "", f"not valid TOML ({e})") from None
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
        if float in types and isinstance(val, int) and not isinstance(val, bool):
            continue
        if not isinstance(val, types) or (isinstance(val, bool) and bool not in types):
            names = "/".join(t.__name__ for t in types)
            raise MagfilterError(source, f"{where}.{key}" if where else key,
                                 f"must be {names}, got {type(val).__name__}")


def vector(val: Any, source: str, where: str, n: int = 3) -> list[float]:
    """A list of ``n`` finite numbers from TOML."""
    if not isinstance(val, list) or len(val) != n or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in val):
        raise MagfilterError(source, where, f"must be a list of {n} numbers")
    return [float(x) for x in val]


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
