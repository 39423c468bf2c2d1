"""Plausibility of a platform's numbers: warn when a value is far outside the class of vehicle modeled.

The model describes push-and-slide aerial robots of the paper's class (4.04 kg, wheel distance
84 mm, tip height 0.3 m, pushing forces of 5-15 N). A value orders of magnitude away is legal
and is used, but is more likely a unit slip (84 instead of 0.084, grams instead of kilograms)
than a design, so the scenario loader and the log reader warn with
:class:`~symslide.errors.PlausibilityWarning`, naming the file and the key.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Mapping

from .errors import PlausibilityWarning

__all__ = ["PLATFORM_RANGES", "check_platform"]

#: name -> (low, high, unit): the range of the platform class; outside it a warning is issued.
PLATFORM_RANGES: dict[str, tuple[float, float, str]] = {
    "wheel_distance": (0.005, 2.0, "m"),
    "tip_height": (0.01, 3.0, "m"),
    "mass": (0.1, 100.0, "kg"),
    "push_force": (0.0, 500.0, "N"),
}


def check_platform(where: str, stacklevel: int = 2, labels: Mapping[str, str] | None = None,
                   **values: Any) -> list[str]:
    """Warn for each value outside :data:`PLATFORM_RANGES`; returns the warning messages.

    ``values`` by their :data:`PLATFORM_RANGES` names; ``labels`` maps a name to the key as the
    file spells it (``wheel_distance`` -> ``geometry.wheel_distance``). None is skipped.
    """
    labels = labels or {}
    messages = []
    for key, value in values.items():
        if value is None or key not in PLATFORM_RANGES:
            continue
        try:
            v = float(value)
        except (TypeError, ValueError):
            continue
        lo, hi, unit = PLATFORM_RANGES[key]
        if math.isfinite(v) and not lo <= v <= hi:
            messages.append(f"{where}: {labels.get(key, key)} = {v:g} {unit} is far outside the platform class "
                            f"({lo:g} to {hi:g} {unit}); a unit slip? (used as given)")
    for msg in messages:
        warnings.warn(msg, PlausibilityWarning, stacklevel=stacklevel + 1)
    return messages
