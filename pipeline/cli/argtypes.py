"""Argument types of the command line: a size, count, rate or resolution is checked when parsed.

``type=positive_int`` makes argparse refuse ``--batch-size 0`` with a usage error that names the
option, instead of a ZeroDivisionError (or a silent default) deep inside a stage.
"""

from __future__ import annotations

import argparse
import math


def _number(text: str, kind: type) -> int | float:
    try:
        value = kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1 (sizes, counts, steps, workers)."""
    value = _number(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def nonnegative_int(text: str) -> int:
    """An integer >= 0 (a count where 0 means none, e.g. --samples)."""
    value = _number(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0 (rates, resolutions, extents, learning rates)."""
    value = _number(text, float)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {value}")
    return value


def image_size(text: str) -> tuple[int, int]:
    """``HxW`` with two positive integers, e.g. ``128x352``."""
    parts = text.lower().split("x")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"want HxW, e.g. 128x352, got {text!r}")
    return positive_int(parts[0]), positive_int(parts[1])
