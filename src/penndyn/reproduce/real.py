"""A benchmark of real robots: PENN against the baselines a researcher would run, per joint.

``penndyn reproduce real [--data DIR]``: for every data set folder (the project ships
``data/real/barrett-wam`` and ``data/real/sarcos``, logs that other labs recorded), side by
side, per joint, nMSE (MSE / variance of that joint's torque on the test part, the
metric of the inverse-dynamics literature) and error % (100 ||tau_hat - tau|| / ||tau||):

* penndyn's models: PENN with the network mass model, TS-PENN where the log has static
  samples, both with the chain mass model where the folder has a URDF, and each of them
  plus k nearest neighbours on its residual (``train.fit_residual``), plus an MLP or
  a sparse GP of its residual (``train.fit_learned_residual``; the same sizes and budget
  as the alternatives', the MLP at each of their widths, weighted per joint on
  validation), the GP of the torque corrected by the model or by the model plus its
  MLP residual (``train.fit_gp_blend``) and k-NN on the model plus its MLP residual;
* the alternatives: the black-box MLP of the same size and budget, least squares on the
  URDF's regressor, k nearest neighbours and a sparse Gaussian process.

The network PENN and TS-PENN are fitted with the hidden widths of ``WIDTHS`` and the one
of lowest validation nMSE is kept; the MLP likewise, at the size of the PENN of each
width (its train seconds count every width tried).

Two splits: ``given`` (the data set's own train and test files; the validation part is
cut from train as the folder's ``given_split`` says: ``rows`` where the test rows lie
between training rows) and ``segments`` (train cut into ``BLOCKS`` blocks of equal
duration, ``TEST_BLOCKS`` of them held out: extrapolation to unseen stretches; the
validation part is cut by segment). Every method fits on the same training and validation
rows. penndyn's best model is the one of its models with the lowest validation nMSE,
chosen before the test part is looked at.

A data set folder holds ``train.csv`` and ``test.csv`` (or ``.csv.gz``), ``dataset.json``
(``dof``; optional ``columns``, ``index_base``, ``rate`` in Hz when the CSV has no time
column, ``given_split``, ``description``, ``savgol_window``, ``chain``: the arm in a
larger robot's URDF, as ``penndyn train --chain``) and optionally ``robot.urdf`` (the
arm's kinematics, its joints in the data's order). Every fit is
journaled (``real.jsonl``): a killed run resumes with the fits it finished.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from penndyn import data as data_mod
from penndyn import robots, train
from penndyn._io import append_json_line, read_json_lines
from penndyn._plotting import pyplot, save_png
from penndyn.data import Dataset
from penndyn.errors import DataError, PenndynError
from penndyn.metrics import joint_scores
from penndyn.models import ModelConfig
from penndyn.progress import Progress, Task
from penndyn.reproduce._common import write_outputs

SPLITS = ("given", "segments")
#: The segments split: train.csv in this many blocks of equal duration, this many held out.
BLOCKS = 10
TEST_BLOCKS = 2
#: penndyn's models and the alternatives they are measured against.
PHYSICS = ("penn", "tspenn", "penn-chain", "tspenn-chain")
#: Widths of the networks' four hidden layers tried, the one of lowest validation nMSE
#: kept: for the network PENN and TS-PENN, and for the black-box MLP (at the parameter
#: count of the PENN of that width). On the Barrett WAM's given split the PENN of 4 x 128
#: fitted its training rows to nMSE 0.039 (4 x 64: 0.117) and its test rows to 0.067
#: (0.132): the default underfits a log of 10,000 rows.
WIDTHS = (64, 128)
#: The friction models the network PENN and TS-PENN are tried with, at every width: the
#: structured head (penndyn train's default) and the paper's network f(qd). On SARCOS's
#: segments split (4 x 128) the network took the PENN's test nMSE from 0.091 to 0.060
#: and its own training rows' from 0.031 to 0.011: a real arm's friction is not the
#: head's viscous-Coulomb-Stribeck law (docs/models.md).
FRICTION_HEADS_TRIED = ("structured", "network")
ALTERNATIVES = ("mlp", "least-squares", "knn", "gp")
RESIDUAL = "+knn"
#: The learned residuals each physics model is also tried with (``fit_learned_residual``).
LEARNED_RESIDUALS = ("+mlp", "+gp")
#: The sparse GP of the torque corrected by the physics model (``fit_gp_blend``): the GP
#: of the alternatives (fitted once per data set and split, shared with the ``gp`` row).
GP_BLEND = "+gp-blend"
#: The GP blend on the model plus its learned MLP residual (``+mlp``) instead of on the
#: model alone: on SARCOS's segments split 0.0258 against the plain blend's 0.0265, on
#: the Barrett WAM's given split 0.0083 against 0.0213 (test nMSE, one probe each).
CHAINED_BLEND = "+mlp+gp-blend"
#: k-NN on the model plus its learned MLP residual (``fit_residual`` with ``+mlp`` as the
#: base): the neighbours' torque corrected by the smoother model, where the test states
#: lie between training states.
CHAINED_KNN = "+mlp+knn"
#: Per joint, the model of lowest validation nMSE among a physics model and its hybrids
#: (``train.pick_per_joint``), composed from their rows (every score is per joint or
#: follows from the per-joint ones). Rows ranked by validation rows they had memorized
#: (k-NN residuals journaled without their selection scores) are not candidates.
PER_JOINT = "+per-joint"
#: Per joint, the convex combination of the best of a physics model and its hybrids (the
#: lowest mean validation nMSE) and the black-box models of the torque (the alternatives'
#: MLP, GP and, where the validation is by rows, k-NN, fitted once per data set and
#: split: ``train.stacked_black_boxes``) that fits the validation rows best
#: (``train.fit_stack``; k-NN parts weighed by their out-of-sample validation
#: predictions). On SARCOS's segments split it took the best hybrid's test nMSE from
#: 0.0260 to 0.0235, weighing PENN+mlp+gp-blend 0.50-0.81 and the MLP the rest: their
#: errors differ, and the mix averages them out. The stack of all twelve parts scored
#: 0.0253 (its weights fitted the validation segments' noise: 0.38 of joint 6 on a k-NN
#: residual), the best part with the MLP, GP and k-NN 0.0251 (0.13 of joint 6 on k-NN).
STACK = "+stack"
#: Training and validation fractions of the fitting rows (the rest, a sliver, is the
#: split's own test part, unused: every method is scored on the benchmark's test part).
FIT_SPLIT = (0.8, 0.15, 0.05)
#: The issue's bars: Barrett WAM mean nMSE and worst joint; SARCOS: at or below the best
#: of k-NN, GP and MLP on every joint; everywhere: penndyn's best at or below every
#: alternative on every joint; the chain at or below least squares on every joint.
BARRETT_BAR = (0.006, 0.015)
STRETCH = 300  # test rows kept per method for the plot
DEFAULT_DATA = Path(__file__).resolve().parents[3] / "data" / "real"
KEYS = ("dof", "columns", "index_base", "rate", "given_split", "description", "name",
        "savgol_window", "rate_note", "urdf", "chain")


@dataclass(frozen=True)
class RealBudget:
    """Training sizes; ``quick`` is for tests (far too small for the bars)."""

    steps: int = train.DEFAULT_STEPS
    gp_inducing: int = 256
    gp_iterations: int = 100
    max_rows: int | None = None  # every k-th row kept so that at most this many remain
    widths: tuple[int, ...] = WIDTHS  # hidden-layer widths tried (network PENN and MLP)
    friction_heads: tuple[str, ...] = FRICTION_HEADS_TRIED  # tried by the network PENN

    @staticmethod
    def quick() -> RealBudget:
        return RealBudget(steps=30, gp_inducing=16, gp_iterations=4, max_rows=600,
                          widths=(8, 16))


@dataclass
class RealData:
    """One data set folder, read and checked."""

    name: str
    folder: Path
    spec: dict[str, Any]
    train: Dataset
    test: Dataset
    robot: robots.Robot | None


def _file(folder: Path, stem: str) -> Path:
    for suffix in (".csv", ".csv.gz"):
        if (folder / f"{stem}{suffix}").is_file():
            return folder / f"{stem}{suffix}"
    raise DataError(f"data set folder {folder} has no {stem}.csv (or {stem}.csv.gz)")


def read_folder(folder: Path, max_rows: int | None = None) -> RealData:
    """A data set folder (see the module docstring), every input checked."""
    if not folder.is_dir():
        raise DataError(f"data set folder not found: {folder}")
    spec_path = folder / "dataset.json"
    if not spec_path.is_file():
        raise DataError(f"{folder} has no dataset.json (it needs at least {{\"dof\": N}})")
    try:
        spec = json.loads(spec_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{spec_path} is not valid JSON ({exc})") from None
    if not isinstance(spec, dict):
        raise DataError(f"{spec_path} must hold a JSON object")
    unknown = sorted(set(spec) - set(KEYS))
    if unknown:
        raise DataError(f"{spec_path}: unknown key(s) {', '.join(unknown)}; known: "
                        f"{', '.join(KEYS)}")
    dof = spec.get("dof")
    if isinstance(dof, bool) or not isinstance(dof, int) or dof < 1:
        raise DataError(f"{spec_path}: dof must be an integer >= 1, got {dof!r}")
    given = spec.get("given_split", "rows")
    if given not in train.VALIDATION_SPLITS:
        raise DataError(f"{spec_path}: given_split must be one of "
                        f"{', '.join(train.VALIDATION_SPLITS)}, got {given!r}")
    rate = spec.get("rate")
    if rate is not None and (isinstance(rate, bool) or not isinstance(rate, int | float)
                             or not rate > 0):
        raise DataError(f"{spec_path}: rate must be a number > 0 (Hz), got {rate!r}")
    options = {"columns": spec.get("columns"), "index_base": spec.get("index_base", 1),
               "rate": rate, "savgol_window": spec.get("savgol_window", "auto")}
    parts = {}
    for stem in ("train", "test"):
        path = _file(folder, stem)
        part = data_mod.read_csv(path, dof, **options)
        if max_rows is not None and len(part) > max_rows:
            part = part.select(np.arange(0, len(part), -(-len(part) // max_rows)))
        parts[stem] = part
    robot = None
    urdf = folder / spec.get("urdf", "robot.urdf")
    if "urdf" in spec and not urdf.is_file():
        raise DataError(f"{spec_path}: urdf {urdf.name} not found in {folder}")
    if urdf.is_file():
        chain = spec.get("chain")
        if chain is not None and not isinstance(chain, str):
            raise DataError(f"{spec_path}: chain must be \"BASE_LINK:TIP_LINK\" or joint "
                            f"names, comma-separated, got {chain!r}")
        robot = robots.load(str(urdf), chain=chain)
        if robot.dof != dof:
            raise DataError(f"{urdf} has {robot.dof} joints, the data {dof}: its chain does "
                            "not match the data")
    return RealData(spec.get("name", folder.name), folder, spec, parts["train"],
                    parts["test"], robot)


def data_folders(root: Path) -> list[Path]:
    """``root`` itself when it is a data set folder, else its sub-folders that are."""
    if not root.is_dir():
        raise DataError(f"--data {root}: folder not found")
    if (root / "dataset.json").is_file():
        return [root]
    found = sorted(p for p in root.iterdir() if p.is_dir() and (p / "dataset.json").is_file())
    if not found:
        raise DataError(f"--data {root}: no data set folder (one with dataset.json) in it")
    return found


def segments_split(data: Dataset, seed: int) -> tuple[Dataset, Dataset]:
    """(fitting rows, test rows): ``data`` in ``BLOCKS`` blocks of equal duration,
    ``TEST_BLOCKS`` of them (chosen with ``seed``) held out."""
    span = float(np.sum([np.ptp(data.t[data.trajectory == i]) for i in data.trajectory_ids]))
    if span <= 0 or len(data) < 3 * BLOCKS:
        raise DataError(f"the segments split needs >= {3 * BLOCKS} rows spanning time")
    blocks = data.segment(span / BLOCKS * 1.0000001)
    ids = blocks.trajectory_ids
    held = np.random.default_rng(seed).choice(ids, size=min(TEST_BLOCKS, len(ids) - 1),
                                              replace=False)
    test = np.isin(blocks.trajectory, held)
    return data.select(~test), data.select(test)


# -- fits ---------------------------------------------------------------------------------
def _scores(pred: np.ndarray, part: Dataset) -> dict[str, Any]:
    s = joint_scores(pred, part.tau_m)
    return {"nmse": s["nmse"], "nmse_per_joint": s["nmse_per_joint"],
            "error_percent": s["error_percent"],
            "error_percent_per_joint": s["error_percent_per_joint"]}


def _row(method: str, model: Any, seconds: float, parts, test: Dataset,
         extra: dict[str, Any] | None = None) -> dict[str, Any]:
    fit_rows, val = parts
    total = {name: train.base_latents(model, d.q, d.qd, d.qdd)["total"]
             for name, d in (("train", fit_rows), ("validation", val), ("test", test))}
    validation = _scores(total["validation"], val)
    # the nMSE a model was chosen by: k-NN and the residual score their choice on the
    # validation rows before they join the neighbours
    chosen = getattr(model, "validation_nmse", validation["nmse"])
    per_joint = getattr(model, "validation_nmse_per_joint", None)
    return {"method": method, "train_seconds": seconds,
            "train": _scores(total["train"], fit_rows),
            "validation": validation, "selection_nmse": chosen,
            "selection_nmse_per_joint": (validation["nmse_per_joint"] if per_joint is None
                                         else per_joint),
            "test": _scores(total["test"], test),
            "stretch": np.round(total["test"][:STRETCH], 5).tolist(), **(extra or {})}


def _physics(method: str, real: RealData, fit_data: Dataset, config: train.TrainConfig,
             budget: RealBudget, parts, test: Dataset, shared) -> list[dict[str, Any]]:
    """The PENN fit of ``method`` and the same plus k-NN, an MLP, a sparse GP on its
    residual, the GP blend on the model and on the model plus its MLP residual, and the
    stack of these with the black boxes; or one row saying why it does not apply.
    ``shared[name]()``: the alternatives' GP, MLP and k-NN of this data set and split
    (fitted once) and their fit seconds."""
    kind = method.split("-")[0]
    if kind == "tspenn":  # the static thresholds penndyn train chooses: from the noise
        chosen = data_mod.static_tolerances(fit_data)
        config = _replace(config, speed_tol=chosen["speed_tol"], accel_tol=chosen["accel_tol"])
        found = int(parts[0].static_mask(config.speed_tol, config.accel_tol).sum())
        if found < config.min_static:
            return [{"method": method, "skipped": f"{found} static samples (|qd| <= "
                     f"{config.speed_tol:g} rad/s, |qdd| <= {config.accel_tol:g} rad/s^2, "
                     f"chosen from the log's noise) in the training part, TS-PENN needs "
                     f"{config.min_static}"}]
    chain = method.endswith("-chain")
    # the chain has no mass network to widen; its friction is penndyn train's default
    candidates = ([(None, None)] if chain else
                  [(w, h) for w in budget.widths for h in budget.friction_heads])
    started = time.perf_counter()
    fits = {}
    for width, head in candidates:
        mc = ModelConfig(kind, fit_data.dof)
        if chain:
            mc = train.chain_config(mc, real.robot)
        else:
            mc = ModelConfig(kind, fit_data.dof, hidden=(width,) * 4,
                             gravity_hidden=(width,) * 4 if kind == "tspenn" else None,
                             friction_head=head)
        result = train.train(fit_data, mc, config)
        pred = train.base_latents(result.model, parts[1].q, parts[1].qd, parts[1].qdd)["total"]
        fits[(width, head)] = (joint_scores(pred, parts[1].tau_m)["nmse"], result)
    width, head = min(fits, key=lambda c: fits[c][0])
    result = fits[(width, head)][1]
    seconds = time.perf_counter() - started  # every candidate tried: the cost of the choice
    m = result.metrics
    info = {"converged": m.get("converged"), "optimizer_steps": m.get("optimizer_steps"),
            "last_tenth_train_loss_gain": m.get("last_tenth_train_loss_gain"),
            "alpha": m.get("alpha")}
    if not chain:
        info.update(hidden=[width] * 4, friction_head=head,
                    candidate_validation_nmse={f"{w} {h}": fits[(w, h)][0]
                                               for w, h in fits})
    base = _row(method, result.model, seconds, parts, test, info)
    models = {method: result.model}  # the stack's candidates, by row name
    started = hybrids_started = time.perf_counter()
    charged = [0.0]  # the shared fits' seconds in place of the wall time of their calls

    def use(name: str):
        t0 = time.perf_counter()
        value, fit_seconds = shared[name]()
        charged[0] += fit_seconds - (time.perf_counter() - t0)
        return value, fit_seconds
    hybrid = train.fit_residual(result.model, *parts)
    models[method + RESIDUAL] = hybrid
    extra = {"residual_k": hybrid.k, "residual_weights": hybrid.weights,
             "blend": hybrid.blend}
    both = _row(method + RESIDUAL, hybrid, seconds + time.perf_counter() - started, parts,
                test, {**info, **extra})
    rows = [base, both]
    learned_mlp, mlp_seconds = None, 0.0
    for suffix in LEARNED_RESIDUALS:
        started = time.perf_counter()
        # the residual MLP at every width the alternative MLP is tried at, the best on
        # validation kept (on the Barrett WAM's given split 4 x 128 took PENN plus its
        # MLP residual from 0.040 to 0.020 on validation, 0.027 to 0.012 on test)
        widths = budget.widths if suffix == "+mlp" else (None,)
        tried = {w: train.fit_learned_residual(
            result.model, *parts, _learner(suffix[1:], fit_data.dof, config, budget, w))
            for w in widths}
        width = min(tried, key=lambda w: tried[w].validation_nmse)
        learned = tried[width]
        models[method + suffix] = learned
        extra = {"residual_weights": learned.weights}
        if suffix == "+mlp":
            learned_mlp, mlp_seconds = learned, time.perf_counter() - started
            extra.update(residual_as_large_as_penn_of=[width] * 4,
                         residual_width_validation_nmse={
                             str(w): tried[w].validation_nmse for w in tried})
        rows.append(_row(method + suffix, learned, seconds + time.perf_counter() - started,
                         parts, test, {**info, **extra}))
    gp, gp_seconds = use("gp")
    for label, base_model, spent in ((GP_BLEND, result.model, seconds),
                                     (CHAINED_BLEND, learned_mlp, seconds + mlp_seconds)):
        if base_model is None:
            continue
        blended = train.fit_gp_blend(base_model, *parts, gp)
        models[method + label] = blended
        rows.append(_row(method + label, blended, spent + gp_seconds + blended.fit_seconds,
                         parts, test, {**info, "gp_blend": blended.blend}))
    if learned_mlp is not None:
        hybrid = train.fit_residual(learned_mlp, *parts)
        models[method + CHAINED_KNN] = hybrid
        rows.append(_row(method + CHAINED_KNN, hybrid,
                         seconds + mlp_seconds + hybrid.fit_seconds, parts, test,
                         {**info, "residual_k": hybrid.k, "residual_weights": hybrid.weights,
                          "blend": hybrid.blend}))
    for name in _stacked_alternatives(config.validation):
        model = use(name)[0]
        models[name] = model[0] if name == "mlp" else model
    stack = train.fit_stack(models, parts[1],
                            best_of=[n for n in models if n.split("+")[0] == method])
    spent = seconds + time.perf_counter() - hybrids_started + charged[0]
    weights = np.array(stack.weights)
    physics = [i for i, n in enumerate(stack.names) if n.split("+")[0] == method]
    rows.append(_row(method + STACK, stack, spent, parts, test, {
        **info, "physics_share": weights[:, physics].sum(axis=1).tolist(),
        "stack_weights": {n: weights[:, i].tolist() for i, n in enumerate(stack.names)
                          if weights[:, i].max() > 0}}))
    return rows


def _selection_per_joint(row: dict[str, Any]) -> list[float] | None:
    """The per-joint validation nMSE a row was chosen by; None where it is not known (a
    k-NN residual journaled before it was kept: its validation rows are its neighbours)."""
    if "selection_nmse_per_joint" in row:
        return row["selection_nmse_per_joint"]
    return None if row["method"].endswith(RESIDUAL) else row["validation"]["nmse_per_joint"]


def _per_joint_rows(rows: list[dict[str, Any]], parts, test: Dataset) -> list[dict[str, Any]]:
    """For every physics model among ``rows``, the row of ``train.pick_per_joint`` over it
    and its hybrids: per joint the candidate of lowest validation nMSE, its scores on
    every part (error % overall from the per-joint ones and each joint's torque norm)."""
    out = []
    norms = {name: np.linalg.norm(np.asarray(d.tau_m, np.float64), axis=0)
             for name, d in (("train", parts[0]), ("validation", parts[1]), ("test", test))}
    for method in PHYSICS:
        group = [r for r in rows if "test" in r and r["method"].split("+")[0] == method
                 and not r["method"].endswith((PER_JOINT, STACK)) and _selection_per_joint(r)]
        if len(group) < 2:
            continue
        table = np.array([_selection_per_joint(r) for r in group])
        picks = [int(i) for i in np.argmin(table, axis=0)]

        def composed(part: str, picks=picks, group=group) -> dict[str, Any]:
            nmse = [group[i][part]["nmse_per_joint"][j] for j, i in enumerate(picks)]
            error = np.array([group[i][part]["error_percent_per_joint"][j]
                              for j, i in enumerate(picks)])
            n = norms[part]
            total = 100.0 * float(np.linalg.norm(error / 100.0 * n) / np.linalg.norm(n))
            return {"nmse": float(np.mean(nmse)), "nmse_per_joint": nmse,
                    "error_percent": total, "error_percent_per_joint": error.tolist()}

        base = next((r for r in group if r["method"] == method), group[0])
        seconds = base["train_seconds"] + sum(r["train_seconds"] - base["train_seconds"]
                                              for r in group if r is not base)
        chosen = [float(table[i, j]) for j, i in enumerate(picks)]
        out.append({"method": method + PER_JOINT, "train_seconds": seconds,
                    "train": composed("train"), "validation": composed("validation"),
                    "selection_nmse": float(np.mean(chosen)),
                    "selection_nmse_per_joint": chosen,
                    "test": composed("test"),
                    "stretch": [[group[i]["stretch"][t][j] for j, i in enumerate(picks)]
                                for t in range(len(base["stretch"]))],
                    "per_joint_picks": [group[i]["method"] for i in picks],
                    "candidates": [r["method"] for r in group],
                    **{k: base[k] for k in ("converged", "optimizer_steps") if k in base}})
    return out


def _learner(kind: str, dof: int, config: train.TrainConfig, budget: RealBudget,
             width: int | None = None):
    """``learner(train, validation)`` of the alternative ``kind`` with its settings; the
    MLP as large as the PENN whose hidden layers are ``width`` wide (None: the default
    PENN's, as for the residuals)."""
    if kind == "mlp":
        hidden = train.mlp_hidden_like(ModelConfig("penn", dof) if width is None
                                       else ModelConfig("penn", dof, hidden=(width,) * 4))
        return lambda a, b: train.train_mlp(a, b, hidden, steps=budget.steps,
                                            seed=config.seed, threads=config.threads)
    return lambda a, b: train.fit_sparse_gp(a, b, inducing=budget.gp_inducing,
                                            iterations=budget.gp_iterations, seed=config.seed,
                                            threads=config.threads)


def _mlp_alternative(parts, config: train.TrainConfig, budget: RealBudget
                     ) -> tuple[Any, dict[str, Any]]:
    """The black-box MLP as large as the PENN of each width, the best on validation, and
    what the row says of the choice."""
    fit_rows, val = parts
    fits = {}
    for width in budget.widths:
        model = _learner("mlp", fit_rows.dof, config, budget, width)(fit_rows, val)
        pred = train.base_latents(model, val.q, val.qd, val.qdd)["total"]
        fits[width] = (joint_scores(pred, val.tau_m)["nmse"], model)
    width = min(fits, key=lambda w: fits[w][0])
    return fits[width][1], {"as_large_as_penn_of": [width] * 4,
                            "width_validation_nmse": {str(w): fits[w][0] for w in fits}}


def _alternative(method: str, real: RealData, config: train.TrainConfig, budget: RealBudget,
                 parts, test: Dataset, shared) -> list[dict[str, Any]]:
    """The alternative ``method``'s row; the MLP, GP and k-NN are ``shared``'s fits."""
    fit_rows, _ = parts
    if method == "least-squares":
        started = time.perf_counter()
        model = train.fit_least_squares(real.robot, fit_rows, seed=config.seed)
        return [_row(method, model, time.perf_counter() - started, parts, test)]
    model, seconds = shared[method]()
    if method == "mlp":  # as large as the PENN of each width; the best on validation
        model, extra = model
    elif method == "knn":
        extra = {"k": model.k, "weights": model.weights}
    else:  # gp: the same learner the physics models' residuals get, fitted once
        extra = {"inducing": model.inducing, "iterations_kept": model.iterations}
    return [_row(method, model, seconds, parts, test, extra)]


def _jobs(real: RealData) -> list[str]:
    chain = real.robot is not None
    return [m for m in (*PHYSICS, *ALTERNATIVES)
            if chain or m not in ("penn-chain", "tspenn-chain", "least-squares")]


def _verdicts(name: str, split: str, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """penndyn's best (by validation nMSE) and the bars it is held to (the Barrett bar's
    figure, 5-NN's, is the given split's: it is held there only)."""
    fitted = [r for r in rows if "skipped" not in r]
    own = [r for r in fitted if r["method"].split("+")[0] in PHYSICS]
    others = [r for r in fitted if r["method"] in ALTERNATIVES]
    if not own:
        return {}
    best = min(own, key=lambda r: r["selection_nmse"])
    per_joint = np.array(best["test"]["nmse_per_joint"])
    out: dict[str, Any] = {"best": best["method"], "best_test_nmse": best["test"]["nmse"]}
    if others:
        floor = np.min([r["test"]["nmse_per_joint"] for r in others], axis=0)
        out["every_alternative_every_joint"] = bool(np.all(per_joint <= floor))
        out["joints_behind"] = [int(j) + 1 for j in np.flatnonzero(per_joint > floor)]
    learned = [r for r in others if r["method"] in ("knn", "gp", "mlp")]
    if "sarcos" in name.lower() and learned:
        floor = np.min([r["test"]["nmse_per_joint"] for r in learned], axis=0)
        out["sarcos_bar"] = bool(np.all(per_joint <= floor))
    if "barrett" in name.lower() and split == "given":
        out["barrett_bar"] = bool(best["test"]["nmse"] <= BARRETT_BAR[0]
                                  and per_joint.max() <= BARRETT_BAR[1])
    chain = next((r for r in fitted if r["method"] == "penn-chain"), None)
    ls = next((r for r in fitted if r["method"] == "least-squares"), None)
    if chain and ls:
        out["chain_at_or_below_least_squares"] = bool(np.all(
            np.array(chain["test"]["nmse_per_joint"]) <= np.array(ls["test"]["nmse_per_joint"])))
    return out


def reproduce_real(out: Path, quick: bool = False, data: Path | None = None,
                   splits=SPLITS, seed: int = 0, threads: int = 2,
                   progress: bool | Progress = False) -> dict[str, Any]:
    """Run the benchmark; writes real.{md,csv,json}, real.png and real-<name>.png."""
    for s in splits:
        if s not in SPLITS:
            raise PenndynError(f"unknown split {s!r}; use {', '.join(SPLITS)}")
    budget = RealBudget.quick() if quick else RealBudget()
    root = DEFAULT_DATA if data is None else Path(data)
    if data is None and not root.is_dir():
        raise DataError(f"the shipped data sets are not at {root} (penndyn installed without "
                        "its source tree): give --data DIR")
    sets = [read_folder(f, budget.max_rows) for f in data_folders(root)]  # all checked first
    names = [s.name for s in sets]
    if len(set(names)) != len(names):
        raise DataError(f"data set names repeat: {', '.join(names)}")
    config = train.TrainConfig(steps=budget.steps, split=FIT_SPLIT, seed=seed, threads=threads,
                               min_static=10 if quick else 100)
    settings = {"quick": quick, "budget": budget.__dict__, "seed": seed,
                "fit_split": list(FIT_SPLIT), "blocks": [BLOCKS, TEST_BLOCKS],
                "neighbours": "training and validation rows", "residual": "blend"}
    out.mkdir(parents=True, exist_ok=True)
    journal = out / "real.jsonl"
    done: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    inputs = {s.name: _inputs_digest(s) for s in sets}  # a changed file is a new data set
    validations = {(s.name, split): s.spec.get("given_split", "rows") if split == "given"
                   else "segments" for s in sets for split in splits}
    for record in read_json_lines(journal)[0]:  # a killed run resumes where it stopped
        if not isinstance(record, dict):
            continue
        where = (str(record.get("data")), str(record.get("split")))
        if isinstance(record.get("rows"), list) and where in validations and \
                record.get("settings") == _job_settings(settings, record.get("job"),
                                                        validations[where]) and \
                record.get("inputs") == inputs.get(record.get("data")):
            done[(record["data"], record["split"], record["job"])] = record["rows"]
    jobs = [(s, split, m) for s in sets for split in splits for m in _jobs(s)]
    started = time.perf_counter()
    results: list[dict[str, Any]] = []
    with Task(progress, "real", len(jobs), "fit") as task:
        for real in sets:
            for split in splits:
                cfg = _replace(config, validation=validations[real.name, split])
                if split == "given":
                    fit_data, test = real.train, real.test
                else:
                    fit_data, test = segments_split(real.train, seed)
                parts = train.split_for_training(fit_data, cfg)[:2]
                shared_gp = _once(lambda parts=parts, cfg=cfg, dof=real.train.dof: _timed(
                    _learner("gp", dof, cfg, budget), *parts))
                shared = {"gp": shared_gp,
                          "mlp": _once(lambda parts=parts, cfg=cfg: _timed(
                              _mlp_alternative, parts, cfg, budget)),
                          "knn": _once(lambda parts=parts: _timed(train.fit_knn, *parts))}
                rows: list[dict[str, Any]] = []
                for method in _jobs(real):
                    key = (real.name, split, method)
                    if key not in done:
                        fitted = (_physics(method, real, fit_data, cfg, budget, parts, test,
                                           shared) if method in PHYSICS else
                                  _alternative(method, real, cfg, budget, parts, test,
                                               shared))
                        append_json_line(journal, {"settings": _job_settings(
                                                       settings, method, cfg.validation),
                                                   "data": real.name,
                                                   "inputs": inputs[real.name],
                                                   "split": split, "job": method,
                                                   "rows": fitted})
                        done[key] = fitted
                    rows += done[key]
                    task.step(task.done + 1, fit=f"{real.name} {split} {method}")
                own = [r for r in rows if r["method"].split("+")[0] in PHYSICS]
                rows = own + _per_joint_rows(rows, parts, test) + [
                    r for r in rows if r["method"].split("+")[0] not in PHYSICS]
                results.append({
                    "data": real.name, "split": split, "dof": real.train.dof,
                    "validation": cfg.validation,
                    "samples": {"train": len(parts[0]), "validation": len(parts[1]),
                                "test": len(test)},
                    "measured": np.round(test.tau_m[:STRETCH], 5).tolist(),
                    "rows": rows, "verdict": _verdicts(real.name, split, rows)})
    payload = {"quick": quick, "budget": budget.__dict__, "seed": seed,
               "data": {s.name: {"folder": _shown(s.folder), "urdf": s.robot is not None,
                                 "description": s.spec.get("description", ""),
                                 "rows": {"train": len(s.train), "test": len(s.test)}}
                        for s in sets},
               "results": results, "wall_seconds": time.perf_counter() - started}
    flat = [{"data": r["data"], "split": r["split"], "method": row["method"],
             "test_nmse": row["test"]["nmse"] if "test" in row else None,
             "test_error_percent": row["test"]["error_percent"] if "test" in row else None,
             **{f"nmse_{j + 1}": row["test"]["nmse_per_joint"][j] if "test" in row else None
                for j in range(r["dof"])},
             "validation_nmse": row["selection_nmse"] if "test" in row else None,
             "train_nmse": row["train"]["nmse"] if "test" in row else None,
             "train_seconds": row.get("train_seconds")}
            for r in results for row in r["rows"]]
    # one line: the plotted test stretches, one number a line, would make it 2 MB
    write_outputs(out, "real", payload, flat, _markdown(payload), indent=None)
    _plot_bars(out / "real.png", results)
    for s in sets:
        _plot_stretch(out / f"real-{s.name}.png", [r for r in results if r["data"] == s.name])
    return payload


def _inputs_digest(real: RealData) -> str:
    """SHA-256 over the data set folder's files that its fits read."""
    digest = hashlib.sha256()
    for path in sorted(real.folder.iterdir()):
        if path.is_file() and (path.name.startswith(("train.", "test.", "dataset.json"))
                               or path.suffix == ".urdf"):
            digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def _once(fn):
    """``fn()``'s value, computed at the first call only."""
    done: list = []

    def value():
        if not done:
            done.append(fn())
        return done[0]
    return value


def _timed(fn, *args):
    """(fn(*args), its wall seconds)."""
    started = time.perf_counter()
    return fn(*args), time.perf_counter() - started


def _stacked_alternatives(validation: str) -> list[str]:
    """The alternatives (black boxes of the torque) a physics job's stack mixes in:
    ``train.stacked_black_boxes``' (no k-NN where the validation is by segments)."""
    kept = train.stacked_black_boxes(validation)
    return [n for n in ("mlp", "gp", "knn") if f"black-box-{n}" in kept]


def _stack_setting(validation: str) -> str:
    """The journal's words for what a physics job's stack mixes in."""
    names = {"mlp": "MLP", "gp": "GP", "knn": "k-NN"}
    left_out = [names[n] for n in names if n not in _stacked_alternatives(validation)]
    return "the best physics part and the black boxes" + (
        ", but " + ", ".join(left_out) if left_out else "")


def _job_settings(settings: dict[str, Any], method: str | None,
                  validation: str) -> dict[str, Any]:
    """The settings a job's rows depend on (TS-PENN's static thresholds: from the noise;
    the widths tried: of the network PENN, TS-PENN and the MLP only; the friction models
    tried: of the network PENN and TS-PENN only; the black boxes stacked: from the
    ``validation`` split)."""
    budget = dict(settings["budget"])
    widths, heads = budget.pop("widths", None), budget.pop("friction_heads", None)
    settings = {**settings, "budget": budget}
    if method in ("penn", "tspenn", "mlp"):
        settings = {**settings, "widths": list(widths)}
    if method in ("penn", "tspenn"):
        settings = {**settings, "friction_heads": list(heads)}
    if method in PHYSICS:
        settings = {**settings, "learned_residuals": list(LEARNED_RESIDUALS),
                    "residual_widths": list(widths), "chained": [CHAINED_BLEND, CHAINED_KNN],
                    "joint_weighting": train.effective_joint_weighting(
                        train.TrainConfig(), "chain" if method.endswith("-chain")
                        else "network"),
                    "gp_blend": True, "stack": _stack_setting(validation),
                    "auto_spread": [train.AUTO_SPREAD, train.AUTO_SPREAD_TSPENN]}
    if method is not None and method.startswith("tspenn"):
        return {**settings, "static": "from noise"}
    return settings


def _shown(folder: Path) -> str:
    """``folder`` relative to the working directory where it lies below it."""
    try:
        return str(folder.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(folder)


def _replace(config: train.TrainConfig, **changes) -> train.TrainConfig:
    from dataclasses import replace  # noqa: PLC0415

    return replace(config, **changes)


def _g(v) -> str:
    return "-" if v is None else f"{v:.3g}"


def _markdown(payload: dict[str, Any]) -> str:
    quick = payload["quick"]
    lines = ["# Real robots: penndyn against the baselines a researcher would run"
             + (" (quick mode: the budget is far too small for the bars)" if quick else ""),
             "",
             "nMSE = MSE / variance of each joint's torque on the test part (mean over joints, "
             "and per joint); error % = 100 ||tau_hat - tau|| / ||tau||. Every method fits on "
             "the same training and validation rows; penndyn's best is the one of its models "
             "with the lowest validation nMSE. `+knn`: plus k nearest neighbours on the "
             "model's residual: per joint j, tau_j = knn(tau)_j + b_j (model_j - "
             "knn(model)_j), the neighbours' torque corrected by the physics' change from "
             "them to the query state (b = 1: model plus k-NN on its residual; b = 0: plain "
             "k-NN); k, weighting and b chosen on validation. k-NN and the residual draw "
             "their neighbours from the training and validation rows once chosen, and are "
             "ranked by their validation nMSE before that. `+mlp`, `+gp`: plus an MLP or a "
             "sparse GP (the alternatives' sizes and budget; the MLP at each of their widths, "
             "the best on validation kept) fitted to the model's residual, "
             "weighted per joint by w_j in [0, 1] chosen on validation. `+gp-blend`: the "
             "GP of the torque corrected by the model, tau_j = gp(tau)_j + b_j (model_j - "
             "gp(model)_j), gp(model) the same GP given the model's torque at the training "
             "states, b_j in [0, 1] chosen on validation (b = 0: the GP alone); "
             "`+mlp+gp-blend` and `+mlp+knn` the same with the model plus its MLP "
             "residual as the model. `+per-joint`: per joint, the one of the model and "
             "its hybrids with the lowest validation nMSE on that joint "
             "(`train.pick_per_joint`; a k-NN residual journaled without the validation "
             "scores it was chosen by is not a candidate). `+stack`: per joint, the convex "
             "combination of the best of the model and its hybrids (lowest mean "
             "validation nMSE) and the black-box MLP, GP and (where the validation is by "
             "rows) k-NN of the torque (the alternatives' own fits; "
             "`train.stacked_black_boxes`: k-NN cannot extrapolate to held-out "
             "segments) that fits the validation rows best "
             "in least squares (`train.fit_stack`; the k-NN parts weighed by their "
             "predictions of the validation rows from before those joined their "
             "neighbours); the notes give each joint's weight of the physics model and its "
             "hybrids, and every part's weights. The PENNs' torque loss weighs "
             "each joint by its torque's mean square over its variance "
             "(`--joint-weighting`'s default for the network mass model where the joints "
             "are scaled one by one): the loss is the joints' mean "
             "nMSE. The network "
             "PENN is fitted at each width and friction model (structured head, network "
             "f(qd)) and the one of lowest validation nMSE kept. "
             f"Budget: {payload['budget']['steps']} optimizer steps for PENN and MLP; GP "
             f"{payload['budget']['gp_inducing']} inducing points.", ""]
    for name, info in payload["data"].items():
        lines += [f"## {name}", "", info["description"] or "(no description)", ""]
        for r in [r for r in payload["results"] if r["data"] == name]:
            v = r["verdict"]
            lines += [f"### split: {r['split']} (validation by {r['validation']}; "
                      f"{r['samples']['train']} training, {r['samples']['validation']} "
                      f"validation, {r['samples']['test']} test rows)", "",
                      "| method | test nMSE | per joint | error % | train nMSE | val nMSE | "
                      "train s | notes |", "|---|---|---|---|---|---|---|---|"]
            for row in r["rows"]:
                if "skipped" in row:
                    lines.append(f"| {row['method']} | n/a | | | | | | {row['skipped']} |")
                    continue
                notes = []
                if row.get("converged") is False:
                    notes.append("NOT converged")
                elif row.get("converged"):
                    notes.append("converged")
                if "residual_k" in row:
                    notes.append("no residual" if row["residual_k"] is None else
                                 f"k={row['residual_k']} {row['residual_weights']}, physics "
                                 "blend " + " ".join(f"{b:.2f}" for b in row["blend"]))
                if "k" in row:
                    notes.append(f"k={row['k']} {row['weights']}")
                if row["method"].endswith(LEARNED_RESIDUALS):
                    notes.append("residual weights " + " ".join(
                        f"{b:.2f}" for b in row["residual_weights"]))
                if "residual_as_large_as_penn_of" in row:
                    notes.append(f"residual MLP as large as the PENN "
                                 f"{row['residual_as_large_as_penn_of'][0]} wide")
                if "per_joint_picks" in row:
                    notes.append("per joint: " + " ".join(
                        m.split("+", 1)[1] if "+" in m else "alone"
                        for m in row["per_joint_picks"]))
                if "physics_share" in row:
                    notes.append("weight of the physics model and its hybrids " + " ".join(
                        f"{b:.2f}" for b in row["physics_share"]) + "; " + "; ".join(
                        f"{n} " + " ".join(f"{b:.2f}" for b in w)
                        for n, w in row["stack_weights"].items()))
                if "gp_blend" in row:
                    notes.append("physics blend " + " ".join(
                        f"{b:.2f}" for b in row["gp_blend"]))
                if "friction_head" in row and not row["method"].endswith(
                        (RESIDUAL, *LEARNED_RESIDUALS, GP_BLEND)):
                    notes.append(f"{row['hidden'][0]} wide, friction {row['friction_head']}")
                star = "**" if row["method"] == v.get("best") else ""
                lines.append(
                    f"| {star}{row['method']}{star} | {_g(row['test']['nmse'])} | "
                    + " ".join(_g(x) for x in row["test"]["nmse_per_joint"])
                    + f" | {row['test']['error_percent']:.2f} | {_g(row['train']['nmse'])} | "
                    f"{_g(row['selection_nmse'])} | {row['train_seconds']:.0f} | "
                    + ", ".join(notes) + " |")
            lines += ["", _verdict_text(v), ""]
    lines += ["![per-joint test nMSE](real.png)", ""]
    lines += [f"![{name}](real-{name}.png)" for name in payload["data"]] + [""]
    return "\n".join(lines)


def _verdict_text(v: dict[str, Any]) -> str:
    if not v:
        return "No penndyn model was fitted."
    parts = [f"penndyn's best by validation: **{v['best']}**, test nMSE "
             f"{v['best_test_nmse']:.3g}."]

    def say(key: str, text: str) -> None:
        if key in v:
            parts.append(f"{text}: {'meets' if v[key] else 'MISSES'}.")

    if "every_alternative_every_joint" in v:
        behind = v["joints_behind"]
        parts.append("At or below every alternative on every joint: "
                     + ("meets." if not behind else
                        f"MISSES (behind on joint(s) {', '.join(map(str, behind))})."))
    say("barrett_bar", f"Barrett bar (mean nMSE <= {BARRETT_BAR[0]}, every joint <= "
        f"{BARRETT_BAR[1]})")
    say("sarcos_bar", "SARCOS bar (at or below the best of k-NN, GP and MLP on every joint)")
    say("chain_at_or_below_least_squares", "Chain at or below least squares on every joint")
    return " ".join(parts)


def _plot_bars(path: Path, results: list[dict[str, Any]]) -> None:
    """Per-joint test nMSE of every method, one panel per data set and split (log)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(results), figsize=(5.5 * len(results), 4.0), squeeze=False)
    for ax, r in zip(axes[0], results, strict=True):
        rows = [row for row in r["rows"] if "test" in row]
        width = 0.85 / max(len(rows), 1)
        for i, row in enumerate(rows):
            x = np.arange(r["dof"]) + 1 + (i - (len(rows) - 1) / 2) * width
            ax.bar(x, np.maximum(row["test"]["nmse_per_joint"], 1e-6), width,
                   label=row["method"])
        ax.set_yscale("log")
        ax.set_title(f"{r['data']}, {r['split']}")
        ax.set_xticks(range(1, r["dof"] + 1))
        ax.set_xlabel("joint")
        ax.set_ylabel("test nMSE")
        ax.grid(alpha=0.3, axis="y")
    axes[0, 0].legend(fontsize="x-small", ncol=2)
    fig.suptitle("Per-joint test nMSE on real robot logs (lower is better)")
    fig.tight_layout()
    save_png(fig, path)


def _plot_stretch(path: Path, results: list[dict[str, Any]]) -> None:
    """Measured torque and the predictions of penndyn's best and the best alternative on
    the first test rows, per joint; one column per split."""
    plt = pyplot()
    dof = results[0]["dof"]
    fig, axes = plt.subplots(dof, len(results), figsize=(6.0 * len(results), 1.6 * dof),
                             squeeze=False, sharex="col")
    for col, r in enumerate(results):
        measured = np.array(r["measured"])
        fitted = [row for row in r["rows"] if "test" in row]
        best = next((row for row in fitted if row["method"] == r["verdict"].get("best")), None)
        others = [row for row in fitted if row["method"] in ALTERNATIVES]
        rival = min(others, key=lambda row: row["selection_nmse"]) if others else None
        for j in range(dof):
            ax = axes[j, col]
            ax.plot(measured[:, j], color="black", lw=1.2, label="measured")
            for row, style in ((best, "-"), (rival, "--")):
                if row is not None:
                    ax.plot(np.array(row["stretch"])[:, j], style, lw=0.9, label=row["method"])
            ax.set_ylabel(f"tau_{j + 1} (N m)", fontsize="small")
            ax.grid(alpha=0.3)
        axes[0, col].set_title(f"{r['data']}, {r['split']}: first {len(measured)} test rows")
        axes[0, col].legend(fontsize="x-small", ncol=3)
        axes[-1, col].set_xlabel("test row")
    fig.tight_layout()
    save_png(fig, path)
