"""The one validation error of Revisor, and the one check of a number.

Whatever is malformed (a wire message, a data file, a revision request built by a caller) raises
:class:`InputError`, a ``ValueError`` whose message starts with the path of the offending field
(``obstacles[1].vx_mps``, ``roads[0].zones[1].rigth_m``, ``State: ... at $.x_m``). Processes catch this
one type, log the reason once and answer with their safe default; nothing else is expected.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["InputError", "finite_number"]


class InputError(ValueError):
    """Input that does not follow its contract; the message names the field."""


def finite_number(value: Any, name: str, *, lo: float = -math.inf, hi: float = math.inf) -> float:
    """``value`` as a finite float in ``[lo, hi]``; :class:`InputError` naming ``name`` otherwise.

    Booleans are not numbers here (``True`` for a speed is a bug, not 1 m/s); huge integers (a 401-digit
    number) are rejected, not overflowed.
    """
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise InputError(f"{name} must be a finite number, got {type(value).__name__} {value!r:.40}")
    try:
        out = float(value)
    except OverflowError:
        raise InputError(f"{name} must be a finite number, got an integer too large for a float") from None
    if not math.isfinite(out):
        raise InputError(f"{name} must be a finite number, got {out}")
    if not lo <= out <= hi:
        raise InputError(f"{name} must be within [{lo:g}, {hi:g}], got {out:g}")
    return out
