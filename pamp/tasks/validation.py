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
