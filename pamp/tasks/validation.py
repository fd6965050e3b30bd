"""Config validation shared by the task configs: one message format for every range field."""

from __future__ import annotations

import numpy as np


def check_interval(name: str, interval: tuple[float, float], *, nonnegative: bool = False) -> None:
    """Raises ValueError naming ``name`` unless ``interval`` is finite with low <= high (and >= 0)."""
    low, high = interval
    if not (np.isfinite(low) and np.isfinite(high)) or low > high:
        raise ValueError(f"range {name}={interval} must be finite with low <= high")
    if nonnegative and low < 0:
        raise ValueError(f"range {name}={interval} must be non-negative")


def check_unit_share(name: str, value: object, unit: str = "") -> None:
    """Raises ValueError naming ``name`` unless ``value`` is a real number (not a bool) in [0, 1], of ``unit`` if given."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1:
        raise ValueError(f"{name}={value!r} must be a number{f' of {unit}' if unit else ''} in [0, 1]")
