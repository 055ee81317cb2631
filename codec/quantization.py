"""Dead-zone uniform scalar quantization of wavelet coefficients."""

from __future__ import annotations

import numpy as np

MAX_INDEX = 1 << 40
"""Largest quantization index magnitude (keeps int64 prediction sums exact)."""


def quantize(x: np.ndarray, step: float | np.ndarray, deadzone: float = 0.0) -> np.ndarray:
    """int64 indices `sign(x) * floor(|x| / step + 1/2 - deadzone)`.

    `deadzone` in [0, 1/2) widens the zero bin (0 = plain rounding, error <= step / 2).
    `step` broadcasts against `x` (e.g. one step per coordinate on the last axis).
    """
    if not 0.0 <= deadzone < 0.5:
        raise ValueError(f"deadzone must lie in [0, 0.5), got {deadzone}")
    mag = np.floor(np.abs(x) / step + (0.5 - deadzone))
    if mag.size and not float(np.max(mag)) <= MAX_INDEX:  # also catches inf and NaN
        raise ValueError("quantization step too small for the coefficient range")
    return np.copysign(mag, x).astype(np.int64)


def dequantize(q: np.ndarray, step: float | np.ndarray) -> np.ndarray:
    """float64 reconstruction `q * step` (mid-point of the bin for deadzone 0). A corrupt
    stream's indices and steps may overflow float64: inf, without a warning (the decoders
    refuse non-finite positions with a FormatError)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return q.astype(np.float64) * step
