"""float32 elementwise math, operation for operation as in the generated C (penndyn_rt.h).

Elementwise float32 numpy operations round exactly as C's float operations do (IEEE 754,
round to nearest, no fused multiply-add: the C is built with ``-ffp-contract=off``), so
these functions give the C's bits. Reductions are written as explicit loops in the
callers for the same reason.
"""

from __future__ import annotations

import numpy as np

F = np.float32
_LOG2E = F(1.44269504)
_LN2_HI = F(0.693145751953125)
_LN2_LO = F(1.428606765330187e-06)
_EXP_COEFFS = tuple(F(c) for c in (1 / 5040, 1 / 720, 1 / 120, 1 / 24, 1 / 6, 0.5, 1.0))
_ATANH_COEFFS = tuple(F(1.0 / k) for k in (13, 11, 9, 7, 5, 3))


def round_half_away(y: np.ndarray) -> np.ndarray:
    """C's ``(int32_t)(y >= 0 ? y + 0.5f : y - 0.5f)`` (truncating cast)."""
    y = np.asarray(y, F)
    return np.where(y >= 0, y + F(0.5), y - F(0.5)).astype(np.int64)


def quantize(x: np.ndarray, inverse_scale, limit: float = 127.0) -> np.ndarray:
    """Real values -> integer codes: round(clamp(x * inverse_scale, -limit, limit)) (int8
    codes with the default 127; the networks' int16 inputs with 32767)."""
    y = np.clip(np.asarray(x, F) * np.asarray(inverse_scale, F), F(-limit), F(limit))
    return round_half_away(y)


def _expm1_parts(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(2^k, expm1(r)) with x = k ln2 + r, |r| <= ln2/2; x clamped to [-87, 88]."""
    x = np.clip(np.asarray(x, F), F(-87), F(88))
    kf = x * _LOG2E
    k = round_half_away(kf)
    kf32 = k.astype(F)
    r = (x - kf32 * _LN2_HI) - kf32 * _LN2_LO
    p = _EXP_COEFFS[0]
    for c in _EXP_COEFFS[1:]:
        p = p * r + c
    em1 = p * r
    two_k = ((k + 127) << 23).astype(np.int32).view(F)
    return two_k, em1


def exp(x: np.ndarray) -> np.ndarray:
    two_k, em1 = _expm1_parts(x)
    return two_k * (F(1) + em1)


def expm1(x: np.ndarray) -> np.ndarray:
    two_k, em1 = _expm1_parts(x)
    return two_k * em1 + (two_k - F(1))


def log1p_small(t: np.ndarray) -> np.ndarray:
    """log(1 + t) for t in [0, 1]: 2 atanh(s), s = t / (2 + t) <= 1/3."""
    t = np.asarray(t, F)
    s = t / (F(2) + t)
    s2 = s * s
    p = _ATANH_COEFFS[0]
    for c in _ATANH_COEFFS[1:]:
        p = p * s2 + c
    p = p * s2 + F(1)
    return F(2) * (s * p)


def softplus(x: np.ndarray) -> np.ndarray:
    """log(1 + e^x) = max(x, 0) + log1p(e^-|x|)."""
    x = np.asarray(x, F)
    return np.maximum(x, F(0)) + log1p_small(exp(-np.abs(x)))


def sigmoid(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, F)
    t = exp(-np.abs(x))
    return np.where(x >= 0, F(1) / (F(1) + t), t / (F(1) + t))


def tanh(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, F)
    a = np.minimum(np.abs(x), F(9))
    e = expm1(F(-2) * a)
    t = -e / (F(2) + e)
    return np.where(x < 0, -t, t)
