"""Small helpers for the envs' checks: reading an integer action, naming bad input in one line, and the
error for an env whose outputs are wrong."""

from __future__ import annotations

from typing import Any

import numpy as np


def as_int(value: Any, floats: bool = False) -> int | None:
    """`value` as an int if it is an integer (a Python or numpy int, or a 0-d integer array; not a
    bool), or with `floats` a float with an integer value; else None."""
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value[()]
    if isinstance(value, np.generic):
        kind = value.dtype.kind  # "b" bool, "m" timedelta (a numpy integer subclass): not actions
    elif isinstance(value, bool):
        return None
    elif isinstance(value, int):
        kind = "i"
    elif isinstance(value, float):
        kind = "f"
    else:
        return None
    if kind in "iu" or (floats and kind == "f" and float(value).is_integer()):
        return int(value)
    return None


def describe(value: Any, limit: int = 60) -> str:
    """A short one-line repr of `value` for an error message (numpy scalars as their Python value)."""
    if isinstance(value, np.generic):
        value = value.item()
    try:
        text = repr(value)
    except Exception:  # a broken __repr__ must not hide the real error
        text = f"<{type(value).__name__} object>"
    text = " ".join(text.split())  # arrays print on several lines
    return text if len(text) <= limit else text[: limit - 3] + "..."


class EnvOutputError(ValueError):
    """An env returned something the training cannot use (a NaN, a wrong shape, a missing flag, ...).
    The message is one line naming the env, the step, the agent and what was wrong."""
