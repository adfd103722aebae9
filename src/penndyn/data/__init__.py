"""Data sets: (t, q, qd, qdd, tau_m) with ground-truth latent terms when known.

>>> from penndyn.data import Dataset
>>> data = Dataset.load("robot.npz")           # doctest: +SKIP
>>> train, val, test = data.split(seed=0)      # by trajectory    # doctest: +SKIP
>>> rest = data.static(speed_tol=1e-3)         # samples at rest  # doctest: +SKIP
>>> log = read_bag("run.mcap", "/joint_states", ["j1", "j2"])     # doctest: +SKIP
>>> data = preprocess(log, Preprocessing(rate=100.0))              # doctest: +SKIP
"""

from penndyn.data._bag import STAMPS, JointLog, bag_storage, read_bag
from penndyn.data._csv import DEFAULT_COLUMNS, read_csv, write_csv
from penndyn.data._dataset import (
    FORMAT,
    LATENTS,
    SIGNALS,
    STATIC_ACCEL_TOL,
    STATIC_SPEED_TOL,
    UNITS,
    Dataset,
)
from penndyn.data._derive import DEFAULT_ORDER, savgol_derivative
from penndyn.data._diagnose import (
    STATIC_NOISE_FACTOR,
    describe_tolerances,
    diagnose,
    plot_diagnosis,
    qdd_noise,
    static_tolerances,
)
from penndyn.data._plot import plot_dataset
from penndyn.data._prep import (
    DEFAULT_CUTOFF_FRACTION,
    DEFAULT_GAP_STEPS,
    DERIVATIVES,
    Preprocessing,
    join,
    parse_scale,
    preprocess,
)

__all__ = [
    "DEFAULT_CUTOFF_FRACTION",
    "DEFAULT_ORDER",
    "DEFAULT_GAP_STEPS",
    "DERIVATIVES",
    "STAMPS",
    "STATIC_NOISE_FACTOR",
    "DEFAULT_COLUMNS",
    "FORMAT",
    "LATENTS",
    "SIGNALS",
    "STATIC_ACCEL_TOL",
    "STATIC_SPEED_TOL",
    "UNITS",
    "Dataset",
    "JointLog",
    "Preprocessing",
    "bag_storage",
    "describe_tolerances",
    "diagnose",
    "join",
    "plot_diagnosis",
    "qdd_noise",
    "parse_scale",
    "preprocess",
    "read_bag",
    "savgol_derivative",
    "plot_dataset",
    "read_csv",
    "static_tolerances",
    "write_csv",
]
