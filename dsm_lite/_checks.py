"""Argument checks shared by the public entry points (one helper per kind of check)."""

from __future__ import annotations

import functools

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


def renamed(module: str, names: dict):
    """A module ``__getattr__`` for public names that were renamed or moved.

    ``names`` maps each old name to what replaced it (``"save_results(path, rows)"``,
    ``"dsm_lite.checkpoint.load_model"``). Asking for an old name, as ``module.old`` or
    ``from module import old``, raises an :class:`ImportError` that names the replacement (an
    ``AttributeError`` would be turned into Python's generic "cannot import name" by the import
    statement); any other unknown name raises the usual ``AttributeError``. So ``hasattr`` and
    ``getattr(module, old, default)`` raise too, for an old name: asking for it is the mistake.
    """
    def __getattr__(name):
        if name in names:
            raise ImportError(f"{module}.{name} was renamed: use {names[name]}")
        raise AttributeError(f"module {module!r} has no attribute {name!r}")
    return __getattr__


def refuse_renamed_keywords(kwargs: dict, names: dict, where: str) -> None:
    """Refuse keyword arguments under old spellings: ``names`` maps each old keyword to the new one.

    Raises
    ------
    TypeError
        "``where``: the keyword ``old`` was renamed ``new``", for the first old keyword in ``kwargs``;
        or the usual unexpected-keyword message for any other leftover keyword.
    """
    for key in kwargs:
        if key in names:
            raise TypeError(f"{where}: the keyword {key!r} was renamed {names[key]!r}")
        raise TypeError(f"{where} got an unexpected keyword argument {key!r}")


def renamed_keywords(where: str | None = None, **names):
    """Make a function refuse the old keyword spellings ``names`` (old -> new) of its arguments.

    The check runs before the call binds its arguments, so ``dame(P_ref, P=x, F=faces)`` raises
    the :func:`refuse_renamed_keywords` message naming ``P_rec`` rather than Python's "missing
    required argument". ``where`` names the function in the message (its qualified name and ``()``
    by default).
    """
    def decorate(fn):
        label = where or f"{fn.__qualname__}()"

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            refuse_renamed_keywords({key: kwargs[key] for key in names if key in kwargs}, names, label)
            return fn(*args, **kwargs)
        return wrapper
    return decorate
