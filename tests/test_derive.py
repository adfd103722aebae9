"""Derived qd and qdd: the Savitzky-Golay window chosen from the log's noise
(``data._derive``), checked against the simulator's accelerations."""

from __future__ import annotations

import numpy as np
import pytest

from penndyn import robots, sim
from penndyn.cli import main
from penndyn.data import (
    Dataset,
    JointLog,
    Preprocessing,
    diagnose,
    preprocess,
    savgol_derivative,
)
from penndyn.data._derive import candidate_windows, impulse_response, noise_std
from penndyn.errors import DataError

RATE = 100.0
INNER = slice(40, -40)  # away from the ends, where any window is fitted off-centre


@pytest.fixture(scope="module")
def clean():
    """Four trajectories of 8 s at 100 Hz of robot-a: via points with holds (jerky)."""
    arm = robots.load("robot-a")
    refs = sim.random_trajectories(arm, 4, 8.0, "mixed", seed=11)
    return sim.simulate(arm, refs, 8.0, rate=RATE, seed=11)


def _pieces(data, q_std, seed=0):
    rng = np.random.default_rng(seed)
    return [data.q[data.trajectory == i] + q_std * rng.standard_normal(
        data.q[data.trajectory == i].shape) for i in data.trajectory_ids]


def _rms(parts, data, name="qdd"):
    truth = getattr(data, name)
    err = [p[INNER] - truth[data.trajectory == i][INNER]
           for p, i in zip(parts, data.trajectory_ids, strict=True)]
    return np.sqrt(np.mean(np.concatenate(err) ** 2, axis=0))


@pytest.mark.parametrize("q_std", [1e-4, 1e-3, 3e-3])
@pytest.mark.parametrize("deriv", [1, 2])
def test_the_chosen_window_is_near_the_best_fixed_one(clean, q_std, deriv):
    """Per joint, the error of the chosen window is within 35 % of the best fixed window
    of the same order (an oracle that knows the truth), at every noise level; and it
    beats the old fixed default (15 samples, order 3) on qdd."""
    pieces = _pieces(clean, q_std)
    name = "qd" if deriv == 1 else "qdd"
    auto, record = savgol_derivative(pieces, RATE, deriv)
    assert record["window_choice"] == "auto" and len(record["window"]) == 3
    chosen = _rms(auto, clean, name)
    fixed = np.stack([_rms(savgol_derivative(pieces, RATE, deriv, w)[0], clean, name)
                      for w in candidate_windows(5, 800, RATE)])
    assert np.all(chosen <= 1.35 * fixed.min(axis=0)), (record["window"], chosen,
                                                        fixed.min(axis=0))
    if deriv == 2:
        old = _rms(savgol_derivative(pieces, RATE, 2, 15, 3)[0], clean)
        assert np.all(chosen < old), (chosen, old)


def test_a_clean_log_gets_a_narrow_window(clean):
    """Without measurement noise the only error left is the simulator's own (its
    integration error, not white): a narrow window is taken and qd and qdd are
    within 0.2 % and 7 % of their RMS (on qdd, 1.9-3.0 % measured; 15 samples of order 3
    leave 1.5-1.9 % here: this error is not white, and the choice cannot tell it apart
    from bias)."""
    pieces = _pieces(clean, 0.0)
    for deriv, name, bound in ((1, "qd", 0.002), (2, "qdd", 0.07)):
        out, record = savgol_derivative(pieces, RATE, deriv)
        assert max(record["window"]) <= 11, record
        rms = np.sqrt(np.mean(getattr(clean, name) ** 2, axis=0))
        assert np.all(_rms(out, clean, name) < bound * rms)


def test_the_window_grows_with_the_noise(clean):
    windows = [savgol_derivative(_pieces(clean, s), RATE, 2)[1]["window"]
               for s in (0.0, 1e-4, 1e-3)]
    assert all(a < b for a, b in zip(np.min(windows, 1)[:-1], np.min(windows, 1)[1:],
                                     strict=True)), windows


def test_noise_estimates_match_the_noise(clean):
    """The signal's noise std is estimated to 10 %, and the recorded noise std of qdd
    (sigma through the chosen coefficients) is what the noise alone puts on qdd."""
    q_std = 1e-3
    noisy, smooth = _pieces(clean, q_std), _pieces(clean, 0.0)
    np.testing.assert_allclose(noise_std(noisy), q_std, rtol=0.1)
    assert np.all(noise_std(smooth) < 0.01 * q_std)  # a smooth motion is not noise
    out, record = savgol_derivative(noisy, RATE, 2)
    for j, w in enumerate(record["window"]):  # the noise part alone: same coefficients
        same = savgol_derivative(smooth, RATE, 2, w)[0]
        part = np.concatenate([a[INNER, j] - b[INNER, j]
                               for a, b in zip(out, same, strict=True)])
        assert np.sqrt(np.mean(part**2)) == pytest.approx(record["noise_std"][j], rel=0.15)


def test_a_filtered_signal_gets_the_window_its_filtered_noise_needs(clean):
    """After a 10 Hz Butterworth, the noise is no longer white: the choice goes through
    the filter's impulse response and stays within 35 % of the best fixed window."""
    from penndyn.data._prep import _lowpass

    raw = _pieces(clean, 1e-3)
    pieces = [_lowpass(p, 10.0, RATE) for p in raw]
    response = impulse_response(lambda x: _lowpass(x, 10.0, RATE), 200)
    assert abs(response.sum() - 1.0) < 1e-6  # a low-pass keeps the mean
    auto, record = savgol_derivative(pieces, RATE, 2, raw=raw, response=response)
    chosen = _rms(auto, clean)
    fixed = np.stack([_rms(savgol_derivative(pieces, RATE, 2, w)[0], clean)
                      for w in candidate_windows(5, 800, RATE)])
    assert np.all(chosen <= 1.35 * fixed.min(axis=0)), (record["window"], chosen, fixed)
    # ignoring the filter (white noise assumed) would misjudge the noise
    white = savgol_derivative(pieces, RATE, 2, raw=raw)[1]
    assert white["noise_std"] != record["noise_std"]
    # a clean log stays narrow after the filter: what the filter left of the motion is
    # not noise (the noise is judged on the signal before the filter)
    smooth = _pieces(clean, 0.0)
    filtered = [_lowpass(p, 10.0, RATE) for p in smooth]
    narrow = savgol_derivative(filtered, RATE, 2, raw=smooth, response=response)[1]
    assert max(narrow["window"]) <= 11, narrow["window"]


def test_preprocess_records_the_windows_and_info_uses_their_noise(clean):
    """An imported log says which window each derivative took per joint, and ``data info``
    takes the noise those windows leave on qdd (which the smoothed qdd's own differences
    hide) into its estimate."""
    one = clean.select(clean.trajectory == 0)
    rng = np.random.default_rng(3)
    log = JointLog(("a", "b", "c"), one.t, one.q + 1e-3 * rng.standard_normal(one.q.shape),
                   None, one.tau_m)
    data = preprocess(log, Preprocessing(cutoff={}))
    derived = data.metadata["import"]["derived"]
    assert derived["qd"]["from"] == "q" and derived["qdd"]["from"] == "q"
    assert all(isinstance(w, int) and w % 2 for w in derived["qdd"]["window"])
    propagated = np.asarray(derived["qdd"]["noise_std"]) / np.sqrt(np.mean(data.qdd**2, 0))
    from penndyn.data import qdd_noise

    seen = qdd_noise(data)  # what the old estimate saw: less than the noise there is
    assert np.all(seen < propagated), (seen, propagated)
    np.testing.assert_allclose(diagnose(data)["qdd_noise_relative"], propagated)


def test_bad_windows_are_one_line(clean, tmp_path, capsys):
    pieces = _pieces(clean, 0.0)
    for window, order in ((4, 3), (5, 5), ("wide", 3)):
        with pytest.raises(DataError, match="window must be 'auto' or odd"):
            savgol_derivative(pieces, RATE, 2, window, order)
    with pytest.raises(DataError, match="order must be an integer"):
        savgol_derivative(pieces, RATE, 2, "auto", -1)
    path = clean.save(tmp_path / "d.npz")
    for value in ("4", "auto5"):
        out = tmp_path / "o.npz"
        status = main(["data", "import", str(path), "--savgol-window", value, "--out",
                       str(out)])
        err = capsys.readouterr().err
        assert status == 2 and not out.exists()
        assert "--savgol-window" in err and len(err.strip().splitlines()) == 1, err


def test_a_csv_without_qd_gets_chosen_windows_and_says_so(clean, tmp_path, capsys):
    """``penndyn data import log.csv`` with q and tau only, q with 1e-4 rad of noise:
    qd and qdd come from the chosen windows (printed), closer to the simulator's than
    the old fixed window's."""
    from penndyn.data import Dataset

    rng = np.random.default_rng(5)
    noisy = clean.q + 1e-4 * rng.standard_normal(clean.q.shape)
    lines = ["t,trajectory," + ",".join(f"q{j}" for j in (1, 2, 3)) + ","
             + ",".join(f"tau{j}" for j in (1, 2, 3))]
    lines += [",".join(map(repr, [float(clean.t[i]), int(clean.trajectory[i]), *noisy[i].tolist(),
                                  *clean.tau_m[i].tolist()])) for i in range(len(clean))]
    path = tmp_path / "log.csv"
    path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "d.npz"
    assert main(["data", "import", str(path), "--robot-dof", "3", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "qdd: Savitzky-Golay of q, order 5, window" in printed and "(auto)" in printed
    data = Dataset.load(out)
    parts = [data.qdd[data.trajectory == i] for i in data.trajectory_ids]
    old = savgol_derivative([noisy[clean.trajectory == i] for i in clean.trajectory_ids],
                            RATE, 2, 15, 3)[0]
    assert np.all(_rms(parts, clean) < _rms(old, clean))  # 12-25 % lower measured


def test_a_sampled_and_held_log_is_derived_from_its_fresh_rows(clean):
    """A logger at 4 times the sensor's rate repeats each reading 4 times: the staircase
    is not motion. Import takes the fresh rows at the sensor's rate and derives qdd as
    well as from the sensor's own log; a rest and a joint that does not move are kept."""
    one = clean.select(clean.trajectory == 0)
    hold = 4
    rows = np.repeat(np.arange(len(one)), hold)
    t = one.t[0] + np.arange(rows.size) / (hold * RATE)
    rest = 50  # the arm then rests for half a second: every row repeats the last one
    rows = np.r_[rows, np.full(rest * hold, rows[-1])]
    t = np.r_[t, t[-1] + np.arange(1, rest * hold + 1) / (hold * RATE)]
    q = one.q[rows].copy()
    held = preprocess(JointLog(("a", "b", "c"), t, q, None, one.tau_m[rows]),
                      Preprocessing(cutoff={}))
    own = preprocess(JointLog(("a", "b", "c"), one.t, one.q, None, one.tau_m),
                     Preprocessing(cutoff={}))
    assert held.metadata["rate_hz"] == RATE
    counts = held.metadata["import"]["counts"]["held_repeats"]
    # every repeat of the hold (the motion's own still stretches may add a few, the
    # rest none)
    for name in ("q", "tau"):
        assert 0.95 * (hold - 1) * len(one) <= counts[name] <= (hold - 1) * len(one), counts
    n = len(own)
    np.testing.assert_allclose(held.q[:n], own.q, atol=1e-12)
    err_held = np.sqrt(np.mean((held.qdd[:n] - one.qdd)[INNER] ** 2, axis=0))
    err_own = np.sqrt(np.mean((own.qdd - one.qdd)[INNER] ** 2, axis=0))
    assert np.all(err_held <= 1.5 * err_own + 1e-9), (err_held, err_own)
    assert np.all(err_held < 0.1 * np.sqrt(np.mean(one.qdd**2, axis=0)))
    # the rest keeps its rows: the grid runs to its end, at rest
    assert held.t[-1] == pytest.approx(t[-1], abs=1.5 / RATE)
    np.testing.assert_allclose(held.q[-10:], np.broadcast_to(one.q[-1], (10, 3)), atol=1e-9)
    # one joint that stands still while the others move is not a hold
    q[:, 2] = 0.5
    moving = preprocess(JointLog(("a", "b", "c"), one.t, one.q * [1, 1, 0] + [0, 0, 0.5],
                                 None, one.tau_m), Preprocessing(cutoff={}))
    assert moving.metadata["import"]["counts"]["held_repeats"]["q"] == 0
    assert len(moving) == len(own)


def test_a_held_csv_is_derived_from_its_fresh_rows(clean, tmp_path, capsys):
    one = clean.select(clean.trajectory == 0)
    rows = np.repeat(np.arange(len(one)), 4)
    t = one.t[0] + np.arange(rows.size) / (4 * RATE)
    header = "t," + ",".join(f"q{j}" for j in (1, 2, 3)) + "," + ",".join(
        f"tau{j}" for j in (1, 2, 3))
    path = tmp_path / "held.csv"
    np.savetxt(path, np.column_stack([t, one.q[rows], one.tau_m[rows]]), delimiter=",",
               header=header, comments="", fmt="%.17g")
    assert main(["data", "import", str(path), "--robot-dof", "3", "--out",
                 str(tmp_path / "held.npz")]) == 0
    out = capsys.readouterr().out
    assert "sampled and held: q " in out and f"sensor's {RATE:g} Hz" in out
    data = Dataset.load(tmp_path / "held.npz")
    assert len(data) == len(one)
    err = np.sqrt(np.mean((data.qdd - one.qdd)[INNER] ** 2, axis=0))
    assert np.all(err < 0.1 * np.sqrt(np.mean(one.qdd**2, axis=0))), err
