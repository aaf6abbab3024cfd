"""Validation helpers for Revisor's data files (road maps, fleet scenarios).

Data files are checked strictly: an unknown key is an error naming the key's path
(``roads[1].zones[0].rigth_m``), so a typo never silently falls back to a default. Pure Python; the only
I/O is :func:`read_data_file`, which finds and parses a file before validation.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from revisor.errors import InputError, finite_number


def read_data_file(name_or_path: str | Path, folder: Path, kind: str, known: Iterable[str]
                   ) -> tuple[Any, str]:
    """``(parsed JSON, file name)`` of a ``.json`` path, else of ``folder/{name}.json``; ``InputError``
    (a ``ValueError``) for a missing file or malformed JSON."""
    p = Path(name_or_path)
    if p.suffix != ".json":
        p = folder / f"{name_or_path}.json"
    if not p.is_file():
        raise InputError(f"no {kind} {str(name_or_path)!r} (known: {', '.join(known) or 'none'})")
    try:
        return json.loads(p.read_text()), p.name
    except json.JSONDecodeError as exc:
        raise InputError(f"{p.name}: malformed JSON: {exc}") from None


def obj(value: Any, path: str, required: Iterable[str] = (), optional: Iterable[str] = ()) -> dict:
    """``value`` as a dict with exactly the allowed keys; ``InputError`` naming unknown or missing ones."""
    if not isinstance(value, dict):
        raise InputError(f"{path or '<root>'}: expected an object, got {type(value).__name__}")
    req, opt = set(required), set(optional)
    for key in value:
        if key not in req and key not in opt:
            raise InputError(f"{join(path, key)}: unknown key (allowed: {', '.join(sorted(req | opt))})")
    for key in req:
        if key not in value:
            raise InputError(f"{join(path, key)}: missing required key")
    return value


def join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def number(d: dict, key: str, path: str, default: float | None = None, *, lo: float = -math.inf,
           hi: float = math.inf) -> float:
    """A finite number in [lo, hi]."""
    if key not in d:
        if default is None:
            raise InputError(f"{join(path, key)}: missing required number")
        return float(default)
    return finite_number(d[key], join(path, key), lo=lo, hi=hi)


def string(d: dict, key: str, path: str, default: str | None = None,
           choices: Iterable[str] | None = None) -> str:
    if key not in d:
        if default is None:
            raise InputError(f"{join(path, key)}: missing required string")
        return default
    v = d[key]
    if not isinstance(v, str):
        raise InputError(f"{join(path, key)}: expected a string, got {v!r}")
    if choices is not None and v not in set(choices):
        raise InputError(f"{join(path, key)}: {v!r} is not one of {sorted(set(choices))}")
    return v


def boolean(d: dict, key: str, path: str, default: bool) -> bool:
    v = d.get(key, default)
    if not isinstance(v, bool):
        raise InputError(f"{join(path, key)}: expected true/false, got {v!r}")
    return v


def array(d: dict, key: str, path: str, default: list | None = None) -> list:
    if key not in d:
        if default is None:
            raise InputError(f"{join(path, key)}: missing required list")
        return default
    v = d[key]
    if not isinstance(v, list):
        raise InputError(f"{join(path, key)}: expected a list, got {type(v).__name__}")
    return v


def points(d: dict, key: str, path: str, min_len: int = 2) -> list[list[float]]:
    """A polyline ``[[x_m, y_m], ...]`` of finite numbers."""
    pts = array(d, key, path)
    if len(pts) < min_len:
        raise InputError(f"{join(path, key)}: needs at least {min_len} points, got {len(pts)}")
    for i, p in enumerate(pts):
        ok = (isinstance(p, list) and len(p) == 2
              and all(not isinstance(c, bool) and isinstance(c, int | float) and math.isfinite(c) for c in p))
        if not ok:
            raise InputError(f"{join(path, key)}[{i}]: expected [x_m, y_m] finite numbers, got {p!r}")
    return pts
