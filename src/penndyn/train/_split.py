"""The training, validation and test parts of a data set, and what makes a training
part too small or degenerate to learn from."""

from __future__ import annotations

import numpy as np

from penndyn.data import Dataset
from penndyn.errors import DataError
from penndyn.train._config import SEGMENTS, TrainConfig


def split_for_training(data: Dataset, config: TrainConfig) -> tuple[Dataset, Dataset, Dataset]:
    """Train/validation/test as ``config.validation`` says: by trajectory (a data set of
    fewer than 3 trajectories is first cut into 10 pieces of equal duration), by
    segment (``SEGMENTS`` pieces of equal duration) or by random rows."""
    if config.validation == "rows":
        return _split_rows(data, config.split, split_seed(config))
    if config.validation == "segments":
        span = float(np.sum([np.ptp(data.t[data.trajectory == i])
                             for i in data.trajectory_ids]))
        if span <= 0:
            raise DataError("data set too short to split into segments")
        data = data.segment(span / SEGMENTS * 1.0000001)
    elif data.trajectory_ids.size < 3:
        span = float(np.ptp(data.t))
        if span <= 0:
            raise DataError("data set too short to split")
        data = data.segment(span / 10 * 1.0000001)
    return data.split(config.split, seed=split_seed(config))


#: Below this range (rad) a joint has not moved: H's column and f of it are not learnt.
STILL_RANGE = 1e-3


def data_warnings(train_set: Dataset, parameters: int) -> list[str]:
    """What makes a training split too small or too degenerate to learn from: fewer
    torque equations (samples x joints) than the model has parameters, every sample at
    one pose, a joint that does not move. One line each; empty when none applies."""
    out = []
    n, dof = len(train_set), train_set.dof
    if n * dof < parameters:
        out.append(f"{n} training samples give {n * dof} torque equations for a model of "
                   f"{parameters} parameters: {'far ' if n * dof * 10 < parameters else ''}"
                   "too few to pin it down, it can fit the noise; record more motion (or "
                   "use a smaller model, --hidden)")
    if n > 1 and len(np.unique(np.round(train_set.q / STILL_RANGE), axis=0)) == 1:
        out.append("every training sample is at one pose: nothing about how H and g vary "
                   "with q can be learnt")
    else:
        still = [j + 1 for j in range(dof) if np.ptp(train_set.q[:, j]) < STILL_RANGE]
        if still:
            out.append(f"joint(s) {', '.join(map(str, still))} do not move in the training "
                       f"split (range < {STILL_RANGE:g} rad): their inertia and friction are "
                       "not learnt")
    return out


def _split_rows(data: Dataset, fractions, seed: int) -> tuple[Dataset, Dataset, Dataset]:
    """Random rows for each part, in their order in time within each part."""
    n = len(data)
    if n < 3:
        raise DataError(f"splitting by rows needs >= 3 samples, the data set has {n}")
    order = np.random.default_rng(seed).permutation(n)
    cuts = np.round(np.cumsum(fractions)[:2] * n).astype(int)
    cuts = np.clip(cuts, [1, 2], [n - 2, n - 1])
    cuts[1] = max(cuts[1], cuts[0] + 1)
    return tuple(data.select(np.sort(part)) for part in np.split(order, cuts))


def split_seed(config: TrainConfig) -> int:
    return config.seed if config.split_seed is None else config.split_seed
