"""A cheaper ``np.stack(cols, axis=-1)`` for the hot loops (np.stack's checks cost more than the math here)."""

from __future__ import annotations

import numpy as np


def pack(*cols) -> np.ndarray:
    """Stack same-shaped arrays or scalars along a new last axis (broadcasting scalars)."""
    shape = np.broadcast_shapes(*(np.shape(c) for c in cols))
    out = np.empty(shape + (len(cols),))
    for k, c in enumerate(cols):
        out[..., k] = c
    return out
