"""Layer rows at a column: segmented, fitted across the needle's shadow, or unknown."""

from __future__ import annotations

import numpy as np

from shared.layers import layer_row_at


def test_segmented_fitted_under_the_shadow_or_none():
    cols = np.arange(512, dtype=float)
    rows = 600.0 + 0.1 * cols
    valid = np.ones(512, bool)
    assert layer_row_at(rows, valid, 100.4) == rows[100]
    shadow = valid.copy()
    shadow[90:260] = False  # the shaft's shadow from the tip at column 100 back towards the base
    assert abs(layer_row_at(rows, shadow, 100.0) - rows[100]) < 1e-9  # fitted from columns 76-89
    assert layer_row_at(rows, shadow, 200.0) is None  # nothing segmented within 24 columns
    few = shadow.copy()
    few[:86] = False  # only 4 columns (86-89) within reach
    assert layer_row_at(rows, few, 100.0) is None
    assert layer_row_at(rows, valid, -1.0) is None and layer_row_at(rows, valid, 512.0) is None
    nan_rows = rows.copy()
    nan_rows[100] = np.nan  # valid but not finite counts as not segmented
    assert abs(layer_row_at(nan_rows, valid, 100.0) - rows[100]) < 1e-9
