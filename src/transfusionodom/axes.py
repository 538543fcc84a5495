"""The six motion axes of a pair, in the order every array, file and report of the package uses.

    AXES = ("x", "y", "z", "roll", "pitch", "yaw")   translation (m) then rotation (rad)

Log-variances, sigmas, covariances and per-axis tables are indexed in this order.
"""

from __future__ import annotations

AXES = ("x", "y", "z", "roll", "pitch", "yaw")
TRANSLATION_AXES = AXES[:3]
ROTATION_AXES = AXES[3:]


def axis_indices(names) -> list[int]:
    """Indices into :data:`AXES` of axis names (``["roll", "yaw"]`` -> ``[3, 5]``); an unknown name raises
    ValueError naming it."""
    out = []
    for n in names:
        if n not in AXES:
            raise ValueError(f"unknown axis {n!r} (one of {', '.join(AXES)})")
        out.append(AXES.index(n))
    return out
