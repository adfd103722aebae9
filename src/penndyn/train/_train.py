"""Training of Lagrangian models: ``train`` composes the rooms of this package: the
scaling policy (``_scaling``), the split (``_split``), the phases (``_phases``), the loop
over each (``_loop``, on one ``RunState``) and the checkpoint (``_checkpoint``), inside
the model folder's writing sequence (``penndyn._folders.writing``)."""

from __future__ import annotations

import os
import time
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from penndyn import _folders
from penndyn._seeding import keeps_global_rng
from penndyn.data import Dataset
from penndyn.errors import DataError, PenndynError, PenndynWarning
from penndyn.metrics import joint_scores
from penndyn.models import LagrangianModel, ModelConfig, ModelConfigError, build, predict
from penndyn.progress import Progress
from penndyn.train import _folder as folder
from penndyn.train._checkpoint import read_checkpoint, read_log
from penndyn.train._config import TrainConfig, TrainResult, config_dict
from penndyn.train._loop import convergence, run_phase
from penndyn.train._phases import phases_for
from penndyn.train._scaling import scale_model
from penndyn.train._split import data_warnings, split_for_training, split_seed
from penndyn.train._state import RunState


def train(
    data: Dataset,
    model_config: ModelConfig,
    config: TrainConfig = TrainConfig(),
    out: str | os.PathLike[str] | None = None,
    alpha: float | str | None = "auto",
    resume: bool = False,
    progress: bool | Progress = False,
    force: bool = False,
) -> TrainResult:
    """Train a model on ``data`` and write the model folder to ``out`` (if given).

    alpha: ``"scalar"`` (the paper's one alpha, chosen from the training split's tau_m,
    see ``choose_alpha``), ``"per-joint"`` (per-joint scaling and input normalization
    chosen from the training split, see ``choose_joint_scaling``), ``"auto"`` (per joint,
    exponent ``AUTO_JOINT_SCALE_EXPONENT``, when the joints' RMS torques differ by
    ``auto_spread(kind)`` or more, else scalar), a number (that scalar alpha), or ``None`` to
    keep ``model_config``'s scaling. ``resume`` continues from
    the checkpoint in ``out``. ``out`` must be new, empty or a model folder penndyn
    wrote; a finished model there is replaced only with ``force``, by a rename after the
    new one is trained (``penndyn._folders``). One writer per folder at a time.
    ``progress`` (see ``penndyn.progress``): one task per phase, ``train KIND (PHASE)``,
    in epochs, with ``info`` ``train_loss`` and ``val_loss`` (virtual units).
    """
    if data.dof != model_config.dof:
        raise DataError(
            f"the data set has {data.dof} joints but the model is configured for "
            f"{model_config.dof}"
        )
    out_dir = None if out is None else Path(out)
    train_set, val_set, test_set = split_for_training(data, config)
    model_config, alpha_source = scale_model(model_config, train_set, alpha)
    parts = _Parts(data, train_set, val_set, test_set)
    if out_dir is None:
        if resume:
            raise PenndynError("resume needs the model folder (out)")
        return _train_in(parts, model_config, config, None, None, progress, alpha_source)
    with _folders.writing(out_dir, "model", force=force, resumable=True, resume=resume,
                          exists=f"{out_dir} already holds a trained model; use --force "
                          "(force=True) or another --out") as written:
        written.manifest = False  # _run writes the model folder's manifests
        work, state = written.path, None
        if resume:
            if not (work / folder.CHECKPOINT).is_file():
                raise PenndynError(f"nothing to resume in {out_dir}: no {folder.CHECKPOINT}")
            state = read_checkpoint(work)
            saved = ModelConfig.from_dict(state["model"])
            if saved != model_config:
                raise ModelConfigError(
                    f"{out_dir} was started with another model configuration ({saved}); "
                    "resume with the same settings or use a new folder"
                )
            config = TrainConfig.from_dict(state["train"])
        elif (work / folder.CHECKPOINT).exists():
            raise PenndynError(f"{out_dir} holds an unfinished run; pass resume=True "
                               "(--resume) or use a new folder")
        result = _train_in(parts, model_config, config, work, state, progress, alpha_source)
        if written.replaces:  # built beside: swapped in when the block ends
            result.folder = out_dir
        return result


class _Parts(NamedTuple):
    """The data set and the training, validation and test parts cut from it."""

    data: Dataset
    train: Dataset
    val: Dataset
    test: Dataset


@keeps_global_rng
def _train_in(parts: _Parts, model_config: ModelConfig, config: TrainConfig,
              out_dir: Path | None, state: dict[str, Any] | None, progress,
              alpha_source: str) -> TrainResult:
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _run(parts, model_config, config, out_dir, state, progress, alpha_source)
    finally:
        torch.set_num_threads(previous_threads)


def _run(parts: _Parts, model_config: ModelConfig, config: TrainConfig, out_dir: Path | None,
         state: dict[str, Any] | None, progress, alpha_source: str) -> TrainResult:
    data, train_set, val_set, test_set = parts
    torch.manual_seed(config.seed)
    model = build(model_config)
    phases = phases_for(model, train_set, val_set, config)  # refuses what cannot train
    if state is None:  # what can train but will likely train badly
        for line in data_warnings(train_set, sum(p.numel() for p in model.parameters())):
            warnings.warn(line, PenndynWarning, stacklevel=2)
    if out_dir is not None and _folders.read_manifest(out_dir) is None:
        out_dir.mkdir(parents=True, exist_ok=True)  # penndyn's before its first file
        _folders.write_manifest(out_dir, "model", status="running")
    run = RunState(model, model_config, config, out_dir, progress)
    start_phase, start_epoch = 0, 0
    resumed = state is not None
    if state is not None:
        folder.load_weights(model, state["tensors"]["model"], out_dir / folder.CHECKPOINT)
        start_phase, start_epoch = state["phase"], state["epoch"]
        run.log = read_log(out_dir, start_phase, start_epoch)
    started = time.perf_counter()
    compile_seconds = 0.0
    alpha = model_config.alpha
    for p_index in range(start_phase, len(phases)):
        phase = phases[p_index]
        if phase.epochs == 0:
            continue
        first_epoch = start_epoch if p_index == start_phase else 0
        ph_state = state if (state is not None and p_index == start_phase) else None
        compile_seconds += run_phase(run, phase, p_index, first_epoch, ph_state)
        state = None
    train_seconds = time.perf_counter() - started
    model.eval()
    metrics = {
        "kind": model_config.kind,
        "alpha": alpha,
        "alpha_source": alpha_source,
        "samples": {"train": len(train_set), "validation": len(val_set), "test": len(test_set)},
        "joint_scale": list(model_config.joint_scale) if model_config.joint_scale else None,
        # the torque loss's weight per joint (TrainConfig.joint_weighting); None: unweighted
        "joint_weights": next((list(ph.joint_weights) for ph in phases
                               if ph.joint_weights is not None), None),
        "validation_split": config.validation,
        **_errors(model, train_set, "train"),
        **_errors(model, val_set, "validation"),
        **_errors(model, test_set, "test"),
        **convergence(run.log, phases, config),
        "train_seconds": train_seconds,
        "compile_seconds": compile_seconds,
        # how the chain's rigid-body torque was computed in training
        "chain_training": None if model.chain is None else
        ("regressor" if run.regressors else "newton-euler"),
        "epochs_run": {ph.name: sum(1 for r in run.log if r["phase"] == ph.name)
                       for ph in phases if ph.epochs > 0},
        "resumed": resumed,
        "friction_law": model.friction_law(),
    }
    if out_dir is not None:
        folder.save_model(model, out_dir, {
            "train": config_dict(config),
            "data": {"samples": len(data), "dof": data.dof,
                     "robot": data.metadata.get("robot"), "split_seed": split_seed(config),
                     # how a log was imported (bag, topic, joints, grid, filter, ...)
                     "import": data.metadata.get("import")},
        })
        folder.write_json(out_dir / folder.METRICS, metrics)
        for name in folder.RUN_FILES:
            (out_dir / name).unlink(missing_ok=True)
        _folders.write_manifest(out_dir, "model", {"train": config_dict(config),
                                                   "model": model_config.to_dict()})
    return TrainResult(model, metrics, out_dir, run.log)


def _errors(model: LagrangianModel, data: Dataset, name: str) -> dict[str, Any]:
    """The torque error (%) on ``data`` overall, per joint and the worst joint; the nMSE
    (MSE / variance of each joint's torque on ``data``), mean and per joint."""
    pred = predict(model, data.q, data.qd, data.qdd)["total"]
    scores = joint_scores(pred, data.tau_m)
    per_joint = scores["error_percent_per_joint"]
    return {f"{name}_error_percent": scores["error_percent"],
            f"{name}_error_percent_per_joint": per_joint,
            f"{name}_worst_joint": int(np.argmax(per_joint)),
            f"{name}_nmse": scores["nmse"], f"{name}_nmse_per_joint": scores["nmse_per_joint"]}
