"""Derivatives of sampled joint signals by Savitzky-Golay filtering, with the window
chosen from the data.

No fixed window suits every log: on the noise study's clean 100 Hz log of a jerky
motion, 15 samples of order 3 bias qdd by 8 % of its RMS, and with 1e-3 rad of noise on
q, 7 samples of order 5 leave 10 rad/s^2 of noise on it (about 4 times its RMS).
``window="auto"`` picks, per joint and per derivative, the widest window whose
estimate differs from that of every narrower window by no more than the noise explains
(Lepski's method, applied to the RMS of the differences over the whole log):

- the noise std sigma of the signal is estimated robustly from its 4th differences
  (1.4826 x median absolute deviation / sqrt(70), which a smooth motion leaves alone),
  or from the RMS difference of the two narrowest windows' estimates where that is
  larger (noise in bursts, or not white: a median misses it, and the narrowest windows
  differ by little else); both on the signal before any low-pass filter;
- two Savitzky-Golay estimates differ by a linear filter of the signal, so the noise
  part of their difference has the RMS sigma x ||c_w - c_v|| / h^d (the coefficients,
  through the low-pass filter's impulse response where the signal was filtered);
- a window w passes if, for each narrower v, RMS(D_w - D_v)^2 <= ``KAPPA2`` x that
  noise part^2: the bias w adds over v is then at most about the noise it removes.

The scan stops at the first window that fails. Statistics use the samples at least
half a window from a stretch's ends (the ends are fitted off-centre).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.signal import savgol_coeffs, savgol_filter

from penndyn.errors import DataError

#: Polynomial order of the Savitzky-Golay fit unless one is given.
DEFAULT_ORDER = 5
#: Lepski's threshold on (RMS difference / its noise part)^2.
KAPPA2 = 1.5
#: The widest window tried, in seconds of the log (and never beyond its longest stretch).
MAX_WINDOW_SECONDS = 1.0
#: Rows of the log the window statistics look at, at most (evenly spaced).
STAT_ROWS = 100_000


def noise_std(pieces: Sequence[np.ndarray], differences: int = 4) -> np.ndarray:
    """Per column, a robust estimate of the white-noise std of ``pieces`` (stretches of
    one signal, samples along axis 0), in the signal's unit: 1.4826 x the median absolute
    deviation of the ``differences``-th differences over sqrt(C(2n, n)), which a smooth
    signal and its few jumps leave alone."""
    d = [np.diff(p, n=differences, axis=0) for p in pieces if p.shape[0] > differences]
    if not d:
        return np.zeros(pieces[0].shape[1])
    dn = np.concatenate(d)
    mad = np.median(np.abs(dn - np.median(dn, axis=0)), axis=0)
    return 1.4826 * mad / math.sqrt(math.comb(2 * differences, differences))


def smallest_window(order: int) -> int:
    """The narrowest odd window a fit of ``order`` takes."""
    return order + 1 if (order + 1) % 2 else order + 2


def candidate_windows(order: int, longest: int, rate: float) -> list[int]:
    """Odd windows above ``order``, growing by about 15 %, up to ``MAX_WINDOW_SECONDS``
    of samples and the longest stretch."""
    top = min(longest, max(int(rate * MAX_WINDOW_SECONDS), order + 2))
    w = smallest_window(order)
    out = []
    while w <= top:
        out.append(w)
        nxt = int(round(w * 1.15))
        w = max(w + 2, nxt + (1 - nxt % 2))
    return out


def check_window(window: int | str, order: int) -> None:
    """A one-line error unless ``window`` is ``"auto"`` or an odd int above ``order``."""
    if not isinstance(order, int | np.integer) or order < 0:
        raise DataError(f"the Savitzky-Golay order must be an integer >= 0, got {order!r}")
    if window == "auto":
        return
    if (not isinstance(window, int | np.integer) or window % 2 == 0 or window <= order):
        raise DataError(f"the Savitzky-Golay window must be 'auto' or odd and > its order, "
                        f"got {window!r}, {order}")


def savgol_derivative(pieces: Sequence[np.ndarray], rate: float, deriv: int,
                      window: int | str = "auto", order: int = DEFAULT_ORDER,
                      raw: Sequence[np.ndarray] | None = None,
                      response: np.ndarray | None = None
                      ) -> tuple[list[np.ndarray], dict[str, Any]]:
    """The ``deriv``-th time derivative of each stretch in ``pieces`` (uniform at
    ``rate`` Hz, samples along axis 0, one column per joint) and what was done.

    window: odd samples, or ``"auto"`` (chosen per column, see the module docstring).
    raw: the stretches before any low-pass filter, for the noise estimate (default
        ``pieces``); response: that filter's impulse response (None: none).
    The record: ``order``, ``window`` (per column when chosen), the signal's noise std
    (``signal_noise_std``, as the window choice saw it) and the estimate's own noise std
    (``noise_std``, in the signal's unit / s^deriv).
    """
    check_window(window, order)
    dof = pieces[0].shape[1]
    step = 1.0 / rate
    raw = raw if raw is not None else pieces
    sigma = np.maximum(noise_std(raw), _pair_noise(raw, rate, deriv, order))
    longest = max(p.shape[0] for p in pieces)
    if window == "auto":
        windows = _lepski(pieces, rate, deriv, order, sigma, response)
    else:
        windows = [int(window)] * dof
    out = []
    for p in pieces:
        d = np.empty_like(p)
        for w in sorted(set(windows)):
            cols = [j for j in range(dof) if windows[j] == w]
            fit = min(w, _largest_odd(p.shape[0]))
            if fit <= order:
                raise DataError(f"a stretch of {p.shape[0]} samples is too short for a "
                                f"Savitzky-Golay fit of order {order}")
            d[:, cols] = savgol_filter(p[:, cols], fit, order, deriv=deriv, delta=step,
                                       axis=0)
        out.append(d)
    gains = [_gain(w, order, deriv, step, response) for w in windows]
    record = {"method": "savgol", "order": order,
              "window": windows if window == "auto" else int(window),
              "window_choice": "auto" if window == "auto" else "fixed",
              "signal_noise_std": sigma.tolist(),
              "noise_std": [float(s * g) for s, g in zip(sigma, gains, strict=True)]}
    if window == "auto" and any(w == _largest_odd(longest) for w in windows):
        record["note"] = "a window reached the longest stretch"
    return out, record


def _largest_odd(n: int) -> int:
    return n if n % 2 else n - 1


def _kernel(w: int, order: int, deriv: int, step: float, width: int) -> np.ndarray:
    """The centred coefficients of window ``w``, zero-padded to ``width`` (odd)."""
    c = np.zeros(width)
    half, mid = w // 2, width // 2
    c[mid - half:mid + half + 1] = savgol_coeffs(w, order, deriv=deriv, delta=step,
                                                 use="dot")
    return c


def _gain(w: int, order: int, deriv: int, step: float, response: np.ndarray | None
          ) -> float:
    """||coefficients (through the filter's response)||: noise std out / noise std in."""
    c = savgol_coeffs(w, order, deriv=deriv, delta=step, use="dot")
    if response is not None:
        c = np.convolve(c, response)
    return float(np.linalg.norm(c))


def _pair_noise(raw, rate, deriv, order) -> np.ndarray:
    """Per column, the white-noise std that would explain the RMS difference of the two
    narrowest windows' estimates on the unfiltered stretches (zeros if too short)."""
    dof = raw[0].shape[1]
    windows = candidate_windows(order, max(p.shape[0] for p in raw), rate)[:2]
    if len(windows) < 2:
        return np.zeros(dof)
    step = 1.0 / rate
    a, b = windows
    sq, count = np.zeros(dof), 0
    for p in raw:
        if p.shape[0] < b:
            continue
        diff = (savgol_filter(p, b, order, deriv=deriv, delta=step, axis=0)
                - savgol_filter(p, a, order, deriv=deriv, delta=step, axis=0))[b // 2:-(b // 2)]
        sq += np.sum(diff**2, axis=0)
        count += diff.shape[0]
    if count == 0:
        return np.zeros(dof)
    gain = np.sum((_kernel(b, order, deriv, step, b) - _kernel(a, order, deriv, step, b)) ** 2)
    return np.sqrt(sq / count / gain)


def _lepski(pieces, rate, deriv, order, sigma, response) -> list[int]:
    """Per column, the widest window that passes against every narrower one."""
    dof = pieces[0].shape[1]
    step = 1.0 / rate
    windows = candidate_windows(order, max(p.shape[0] for p in pieces), rate)
    if not windows:
        raise DataError(f"the log's stretches are too short for a Savitzky-Golay fit of "
                        f"order {order}")
    total = sum(p.shape[0] for p in pieces)
    stride = max(1, total // STAT_ROWS)
    rows = [np.arange(0, p.shape[0], stride) for p in pieces]
    width = windows[-1]
    chosen = [windows[0]] * dof
    alive = np.ones(dof, bool)
    done: list[tuple[list[np.ndarray | None], np.ndarray]] = []
    for w in windows:
        est = [savgol_filter(p, w, order, deriv=deriv, delta=step, axis=0)[r]
               if p.shape[0] >= w else None for p, r in zip(pieces, rows, strict=True)]
        cw = _kernel(w, order, deriv, step, width)
        ok = alive.copy()
        for prev, cv in done:
            sq, count = np.zeros(dof), 0
            for e, ev, r, p in zip(est, prev, rows, pieces, strict=True):
                if e is None or ev is None:
                    continue
                inner = (r >= w // 2) & (r < p.shape[0] - w // 2)
                sq += np.sum((e[inner] - ev[inner]) ** 2, axis=0)
                count += int(inner.sum())
            if count == 0:
                continue
            diff = cw - cv if response is None else np.convolve(cw - cv, response)
            noise = sigma**2 * float(np.sum(diff**2))
            ok &= sq / count <= KAPPA2 * noise
        for j in np.flatnonzero(ok):
            chosen[j] = w
        alive &= ok
        if not alive.any():
            break
        done.append((est, cw))
    return chosen


def impulse_response(filt, length: int) -> np.ndarray:
    """The impulse response of the linear filter ``filt`` (a function of a 2-D array,
    samples along axis 0), trimmed to where it matters."""
    n = 2 * length + 1
    delta = np.zeros((n, 1))
    delta[length, 0] = 1.0
    g = filt(delta)[:, 0]
    keep = np.flatnonzero(np.abs(g) > 1e-9 * np.abs(g).max())
    half = int(max(length - keep[0], keep[-1] - length))
    return g[length - half:length + half + 1]
