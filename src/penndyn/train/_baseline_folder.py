"""The baselines' model folder: ``penndyn baseline --save DIR`` and ``evaluate DIR``.

A folder holds ``baseline.json`` (the method and its settings), ``arrays.safetensors``
(weights, identified parameters or the stored rows of k-NN and the GP) and penndyn's
manifest; least squares given a URDF keeps a copy of it (``robot.urdf``). No pickles:
scikit-learn's and GPyTorch's models are rebuilt from these arrays.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from penndyn import _folders, robots
from penndyn._io import atomic_write_bytes
from penndyn.errors import PenndynError
from penndyn.models import ModelConfigError
from penndyn.train._baselines import LeastSquaresModel, MLPModel, parameter_names
from penndyn.train._folder import read_json, read_tensors, tensors_to_bytes, write_json
from penndyn.train._nonparametric import KNNModel, SparseGPModel, _regressor, _sgpr, _Standardizer

BASELINE = "baseline.json"
ARRAYS = "arrays.safetensors"
KIND = "baseline"
#: The inducing-point kernel holds the GP's likelihood too: its tensors are the same.
_SHARED = "covar_module.likelihood."


def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a))


def _pack(model: Any, robot_source: str | None) -> tuple[dict[str, Any], dict[str, Any]]:
    """(baseline.json, tensors) of a fitted baseline."""
    if isinstance(model, MLPModel):
        hidden = [m.out_features for m in model.net if isinstance(m, torch.nn.Linear)][:-1]
        return ({"method": "mlp", "dof": model.dof, "hidden": hidden},
                dict(model.state_dict()))
    if isinstance(model, LeastSquaresModel):
        if robot_source is None:
            raise PenndynError("saving least squares needs the robot it was fitted with")
        return ({"method": "least-squares", "dof": model.robot.dof, "robot": robot_source,
                 "coulomb_velocity": model.coulomb_velocity},
                {"columns": _t(model.columns), "theta": _t(model.theta)})
    if isinstance(model, KNNModel):
        if model.rows is None or model.targets is None:
            raise PenndynError("this k-NN model does not keep its rows; fit it with fit_knn")
        return ({"method": "knn", "dof": int(model.targets.shape[1]), "k": model.k,
                 "weights": model.weights, "validation_nmse": model.validation_nmse},
                {"x": _t(model.rows), "y": _t(model.targets), "mean": _t(model.scale.mean),
                 "std": _t(model.scale.std)})
    if isinstance(model, SparseGPModel):
        tensors: dict[str, Any] = {"mean": _t(model.scale.mean), "std": _t(model.scale.std),
                                   "tau_mean": _t(model.tau_mean), "tau_std": _t(model.tau_std)}
        gp, _ = model.joints[0]
        tensors["x"] = gp.train_inputs[0]
        for j, (gp, _) in enumerate(model.joints):
            tensors[f"y.{j}"] = gp.train_targets
            tensors |= {f"joint{j}.{k}": v for k, v in gp.state_dict().items()
                        if not k.startswith(_SHARED)}  # the likelihood, stored once
        return ({"method": "gp", "dof": len(model.joints), "inducing": model.inducing,
                 "iterations": model.iterations}, tensors)
    raise PenndynError(f"cannot save a {type(model).__name__} as a baseline")


def save_baseline(model: Any, folder: str | os.PathLike[str], robot: str | None = None,
                  force: bool = False, extra: dict[str, Any] | None = None) -> Path:
    """Write a fitted baseline (MLP, least squares, k-NN, sparse GP) to ``folder``:
    built beside it and swapped in, a folder penndyn did not write refused."""
    out = Path(folder)
    meta, tensors = _pack(model, None if robot is None else str(robot))
    urdf = robot is not None and str(robot).lower().endswith(".urdf")
    with _folders.writing(out, KIND, force=force, exists=(
            f"{out} already holds a baseline; use --force or another --save")) as written:
        if urdf:
            shutil.copyfile(robot, written.path / "robot.urdf")
            meta["robot"] = "robot.urdf"
        _write_files(written.path, meta, tensors, extra)
        written.settings = {"method": meta["method"]}
    return out


def write_baseline_into(model: Any, folder: Path) -> None:
    """A baseline (MLP, k-NN, sparse GP) as a new folder ``folder`` inside a folder being
    written (a hybrid's parts), with its own manifest, as ``load_baseline`` reads it."""
    meta, tensors = _pack(model, None)
    folder.mkdir()
    _write_files(folder, meta, tensors, None)
    _folders.write_manifest(folder, KIND, {"method": meta["method"]})


def _write_files(folder: Path, meta: dict[str, Any], tensors: dict[str, Any],
                 extra: dict[str, Any] | None) -> None:
    atomic_write_bytes(folder / ARRAYS, tensors_to_bytes(
        {k: torch.as_tensor(v) for k, v in tensors.items()}))
    write_json(folder / BASELINE, {**meta, **(extra or {})})


def is_baseline(folder: str | os.PathLike[str]) -> bool:
    return (Path(folder) / BASELINE).is_file()


def load_baseline(folder: str | os.PathLike[str]) -> Any:
    """The baseline saved in ``folder``, with ``latents(q, qd, qdd)``."""
    source = Path(folder)
    meta = read_json(source / BASELINE, "baseline folder")
    manifest = _folders.read_manifest(source) or {}
    listed = manifest.get("files") or {}
    if ARRAYS in listed and (source / ARRAYS).is_file() and \
            _folders.sha256(source / ARRAYS) != listed[ARRAYS]:
        raise ModelConfigError(f"{source / ARRAYS} is not the file penndyn wrote (its SHA-256 "
                               f"differs from {_folders.MANIFEST}'s): changed or corrupted")
    arrays = read_tensors(source / ARRAYS)
    method = meta.get("method") if isinstance(meta, dict) else None
    try:
        return _unpack(method, meta, arrays, source)
    except (KeyError, RuntimeError, ValueError, TypeError) as exc:
        raise ModelConfigError(f"{source} is not a complete {method} baseline "
                               f"({type(exc).__name__}: {exc})") from None


def _unpack(method, meta, arrays, source: Path) -> Any:
    if method == "mlp":
        sd = arrays
        model = MLPModel(int(meta["dof"]), tuple(meta["hidden"]), sd["mean"].numpy(),
                         sd["std"].numpy(), sd["tau_std"].numpy())
        model.load_state_dict(sd)
        return model.eval()
    if method == "least-squares":
        robot_name = meta["robot"]
        robot = robots.load(source / robot_name if robot_name == "robot.urdf" else robot_name)
        return LeastSquaresModel(robot, arrays["columns"].numpy(), arrays["theta"].numpy(),
                                 float(meta["coulomb_velocity"]), parameter_names(robot))
    scale = _Standardizer(arrays["mean"].numpy(), arrays["std"].numpy())
    if method == "knn":
        x, y = arrays["x"].numpy(), arrays["y"].numpy()
        reg = _regressor(x, y, int(meta["k"]), meta["weights"])
        return KNNModel(reg, scale, int(meta["k"]), meta["weights"],
                        float(meta.get("validation_nmse", float("nan"))), 0.0, x, y)
    if method == "gp":
        x = arrays["x"]
        joints = []
        for j in range(int(meta["dof"])):
            prefix = f"joint{j}."
            state = {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}
            gp, likelihood = _sgpr(x, arrays[f"y.{j}"],
                                   state["covar_module.inducing_points"])
            missing, unexpected = gp.load_state_dict(state, strict=False)
            if unexpected or any(not k.startswith(_SHARED) for k in missing):
                raise KeyError(", ".join([*unexpected, *missing][:4]))
            gp.eval()
            likelihood.eval()
            joints.append((gp, likelihood))
        return SparseGPModel(joints, scale, arrays["tau_mean"].numpy(),
                             arrays["tau_std"].numpy(), int(meta["inducing"]),
                             list(meta["iterations"]))
    raise ModelConfigError(f"{source / BASELINE}: unknown method {method!r}")
