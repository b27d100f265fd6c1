"""Exceptions and argument checks shared by the package."""

from __future__ import annotations

import math


class SimulationDiverged(RuntimeError):
    """A simulation produced non-finite values or left the physical regime.

    Attributes:
        step: the first step at which the problem was detected, as the state's own step
            counter (``ParticleState.step`` before that step; 0-based), so a resumed run
            reports the same step as the uninterrupted one.
        quantity: name of the offending diagnostic (e.g. ``"density_error_max"``).
        value: its value.
    """

    def __init__(self, step: int, quantity: str, value: float, advice: str = ""):
        self.step = step
        self.quantity = quantity
        self.value = value
        msg = f"simulation diverged at step {step}: {quantity} = {value:.6g}"
        if advice:
            msg += f". {advice}"
        super().__init__(msg)


class NeighborOverflow(RuntimeError):
    """A neighbour table could not hold all neighbours and growing was not allowed."""


DIVERGENCE_ADVICE = (
    "Try a smaller dt, more pressure iterations (pressure_iterations or a pressure_tolerance), or a larger viscosity"
)


def check_positive(name: str, value, allow_zero: bool = False) -> float:
    """Return ``float(value)`` or raise ``ValueError`` naming ``name`` and the allowed range."""
    if isinstance(value, (str, bytes, bool)):  # float("0.002") would pass and fail later
        raise ValueError(f"{name} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    ok = v >= 0 if allow_zero else v > 0
    if not ok or not math.isfinite(v):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {bound}, got {value!r}")
    return v


class UnsafeOutput(ValueError):
    """A write under an output folder would leave it through a symbolic link (or the path is not
    writable as asked); the message names the path and the link."""


class Interrupted(Exception):
    """A command was stopped by Ctrl-C; the message says what was written and how to resume."""
