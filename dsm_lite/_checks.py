"""Argument checks shared by the public entry points (one helper per kind of check)."""

from __future__ import annotations

import numpy as np


def check_int(value, name: str, low: int | None = None, high: int | None = None) -> int:
    """Return ``value`` as an int if it is an integer (not a bool) within ``[low, high]``.

    Parameters
    ----------
    value : object
        What the caller passed.
    name : str
        The argument's name, for the message.
    low, high : int, optional
        Inclusive bounds; ``None`` leaves that side open.

    Raises
    ------
    ValueError
        "``name`` must be an integer in [low, high], got ``value``" (or ``>= low``, ``<= high``,
        or no range when both are open), with ``value`` as its repr.
    """
    if low is not None and high is not None:
        wanted = f"an integer in [{low}, {high}]"
    elif low is not None:
        wanted = f"an integer >= {low}"
    elif high is not None:
        wanted = f"an integer <= {high}"
    else:
        wanted = "an integer"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be {wanted}, got {value!r}")
    if (low is not None and value < low) or (high is not None and value > high):
        raise ValueError(f"{name} must be {wanted}, got {value!r}")
    return int(value)
