"""Argument types shared by the benchmark programs (imported as a sibling module: the programs run as scripts)."""

from __future__ import annotations

import argparse


def particles_per_axis(text: str) -> tuple[int, ...]:
    """``"33x41x33"`` -> ``(33, 41, 33)``: fluid particles per axis (2 or 3 positive integers), for argparse."""
    try:
        particles = tuple(int(n) for n in text.lower().split("x"))
    except ValueError:
        particles = ()
    if len(particles) not in (2, 3) or min(particles) < 1:
        raise argparse.ArgumentTypeError(f"must be positive integers per axis such as 33x41x33, got {text!r}")
    return particles
