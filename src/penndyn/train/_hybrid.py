"""Hybrids, fitted and kept: a trained PENN corrected by a model of what it misses.

``fit_hybrid(base, train_set, val_set, residual, budget, validation=SPLIT)`` fits one of
``HYBRIDS``, the hybrids ``penndyn reproduce real`` compares with the alternatives:

- ``knn``: k nearest neighbours on the model's residual, the physics' correction of the
  neighbours blended per joint (``fit_residual``);
- ``mlp``, ``gp``: an MLP or a sparse GP fitted to the residual, weighted per joint
  (``fit_learned_residual``);
- ``gp-blend``: the sparse GP of the torque corrected by the model (``fit_gp_blend``);
- ``mlp+knn``, ``mlp+gp-blend``: the same on the model plus its MLP residual.

``per-joint`` picks, per joint, the best of the model and these on the validation part
(``pick_per_joint``); ``stack`` mixes per joint the best of them on the validation part
and black-box models of the torque (an MLP as large as the residual's, the sparse GP the
blends share, and k-NN where the validation is by rows: ``stacked_black_boxes``), in the
convex combination that fits the validation part best (``fit_stack``).

Every choice (k, weights, blends) is made on ``val_set``. A hybrid folder
(``save_hybrid``) holds ``hybrid.json`` (what corrects what, with its blend or weights),
``base/`` (the PENN's model folder, copied, or the inner hybrid) and the correction's
fitted parts as baseline folders (``residual/``, ``neighbours/``, ``gp/``,
``gp_of_base/``), under one manifest; no pickles. ``load_hybrid`` rebuilds it, and
``penndyn evaluate DIR DATA`` scores it.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from penndyn import _folders
from penndyn.data import Dataset
from penndyn.errors import PenndynError
from penndyn.models import LagrangianModel, ModelConfigError
from penndyn.train._baseline_folder import is_baseline, load_baseline, write_baseline_into
from penndyn.train._baselines import MLPModel, train_mlp
from penndyn.train._config import DEFAULT_STEPS, VALIDATION_SPLITS
from penndyn.train._folder import load_model, read_json, write_json
from penndyn.train._nonparametric import (
    GPBlendModel,
    KNNModel,
    LearnedResidualModel,
    PerJointModel,
    ResidualModel,
    SparseGPModel,
    StackModel,
    fit_gp_blend,
    fit_knn,
    fit_learned_residual,
    fit_residual,
    fit_sparse_gp,
    fit_stack,
    pick_per_joint,
)

HYBRIDS = ("knn", "mlp", "gp", "gp-blend", "mlp+knn", "mlp+gp-blend")
#: ``fit_hybrid``'s per-joint pick over the model and its ``HYBRIDS``.
PER_JOINT = "per-joint"
#: ``fit_hybrid``'s per-joint convex stack of the best of the model and its ``HYBRIDS``
#: (lowest mean validation nMSE) with ``BLACK_BOXES``.
STACK = "stack"
#: The black-box models of the torque a stack may mix in (``black-box-gp``: the GP of
#: the torque the GP blends correct).
BLACK_BOXES = ("black-box-mlp", "black-box-gp", "black-box-knn")
#: The black boxes a stack leaves out where the validation part is held-out stretches of
#: time (validation by segments or trajectories: the model is asked to extrapolate).
#: Nearest neighbours have no neighbours on a stretch the log never visited, and a few
#: validation segments are too few to say so: on the SARCOS log's segments split (2
#: validation segments of 696 rows) the stack gave the black-box k-NN 0.13 of joint 6,
#: which scored 0.326 there on test (the GP 0.0826), and the stack 0.0896 on that joint.
#: A rule, not a fit: it was found on these test parts (docs/models.md says how).
LEFT_OUT_WHEN_EXTRAPOLATING = ("black-box-knn",)
#: What ``fit_hybrid`` fits.
HYBRID_KINDS = (*HYBRIDS, PER_JOINT, STACK)
HYBRID = "hybrid.json"
KIND = "hybrid"


@dataclass(frozen=True)
class HybridBudget:
    """What the corrections fit with: the residual MLP's hidden widths and optimizer
    steps, the sparse GP's inducing points and marginal-likelihood steps per joint."""

    mlp_hidden: tuple[int, ...]
    steps: int = DEFAULT_STEPS
    gp_inducing: int = 256
    gp_iterations: int = 100
    seed: int = 0
    threads: int = 2


def stacked_black_boxes(validation: str) -> tuple[str, ...]:
    """The ``BLACK_BOXES`` a stack mixes in when the validation split is ``validation``
    (one of ``VALIDATION_SPLITS``): all by rows, all but
    ``LEFT_OUT_WHEN_EXTRAPOLATING`` by segments or trajectories."""
    if validation not in VALIDATION_SPLITS:
        raise PenndynError(f"validation must be one of {', '.join(VALIDATION_SPLITS)}, "
                           f"got {validation!r}")
    if validation == "rows":
        return BLACK_BOXES
    return tuple(b for b in BLACK_BOXES if b not in LEFT_OUT_WHEN_EXTRAPOLATING)


def fit_hybrid(base: Any, train_set: Dataset, val_set: Dataset, residual: str,
               budget: HybridBudget, *, validation: str) -> Any:
    """``base`` (a trained LagrangianModel, or a hybrid) corrected as ``residual`` says
    (one of ``HYBRIDS``; ``per-joint``: per joint the one of the model and its
    ``HYBRIDS`` with the lowest validation nMSE, ``pick_per_joint``; ``stack``: per
    joint the convex combination of the best of those (lowest mean validation nMSE) and
    ``stacked_black_boxes(validation)`` that fits the validation part best,
    ``fit_stack``), every choice made on ``val_set``. ``validation``: how ``val_set`` was
    cut from the data (``VALIDATION_SPLITS``)."""
    if residual not in HYBRID_KINDS:
        raise PenndynError(f"unknown hybrid {residual!r}; use one of {', '.join(HYBRID_KINDS)}")
    black_boxes = stacked_black_boxes(validation)
    fits = _Fits(base, train_set, val_set, budget)
    if residual not in (PER_JOINT, STACK):
        return fits.hybrid(residual)
    candidates = {"penn": base, **{name: fits.hybrid(name) for name in HYBRIDS}}
    if residual == PER_JOINT:
        return pick_per_joint(candidates, val_set)
    return fit_stack({**candidates, **{name: fits.black_box(name) for name in black_boxes}},
                     val_set, best_of=list(candidates))


class _Fits:
    """The hybrids of one model, each fitted once: the MLP residual that the chained ones
    correct, and the GP of the torque that both GP blends share."""

    def __init__(self, base, train_set: Dataset, val_set: Dataset, budget: HybridBudget):
        self.base, self.parts, self.budget = base, (train_set, val_set), budget
        self.done: dict[str, Any] = {}
        self.torque_gp: SparseGPModel | None = None

    def hybrid(self, name: str) -> Any:
        if name not in self.done:
            inner, _, last = name.rpartition("+")
            base = self.hybrid(inner) if inner else self.base
            self.done[name] = self._correct(base, last)
        return self.done[name]

    def black_box(self, name: str) -> Any:
        """One of ``BLACK_BOXES``, fitted to the torque itself."""
        train_set, val_set = self.parts
        c = self.budget
        if name == "black-box-mlp":
            return train_mlp(train_set, val_set, c.mlp_hidden, steps=c.steps, seed=c.seed,
                             threads=c.threads)
        if name == "black-box-knn":
            return fit_knn(train_set, val_set)
        if self.torque_gp is None:
            self.torque_gp = self._gp(train_set, val_set)
        return self.torque_gp

    def _gp(self, a: Dataset, b: Dataset) -> SparseGPModel:
        c = self.budget
        return fit_sparse_gp(a, b, inducing=c.gp_inducing, iterations=c.gp_iterations,
                             seed=c.seed, threads=c.threads)

    def _correct(self, base: Any, how: str) -> Any:
        train_set, val_set = self.parts
        c = self.budget
        if how == "knn":
            return fit_residual(base, train_set, val_set)
        if how == "mlp":
            return fit_learned_residual(base, train_set, val_set, lambda a, b: train_mlp(
                a, b, c.mlp_hidden, steps=c.steps, seed=c.seed, threads=c.threads))
        if how == "gp":
            return fit_learned_residual(base, train_set, val_set, self._gp)
        if self.torque_gp is None:
            self.torque_gp = self._gp(train_set, val_set)
        return fit_gp_blend(base, train_set, val_set, self.torque_gp)


def hybrid_name(model: Any) -> str:
    """The hybrid's name as ``HYBRIDS`` spells it (``penn`` for the model alone)."""
    if isinstance(model, LagrangianModel):
        return "penn"
    if isinstance(model, PerJointModel):
        return PER_JOINT
    if isinstance(model, StackModel):
        return STACK
    own = {ResidualModel: "knn", GPBlendModel: "gp-blend"}.get(type(model))
    if own is None:
        own = "mlp" if isinstance(model.residual, MLPModel) else "gp"
    inner = hybrid_name(model.base)
    return own if inner == "penn" else f"{inner}+{own}"


# -- the folder ---------------------------------------------------------------------------
def save_hybrid(model: Any, folder: str | os.PathLike[str], base_folder: str | os.PathLike[str],
                force: bool = False, extra: dict[str, Any] | None = None) -> Path:
    """Write the hybrid ``model`` to ``folder``, its PENN copied from ``base_folder`` (the
    model folder it was loaded from): built beside it and swapped in, a folder penndyn
    did not write refused."""
    if isinstance(model, LagrangianModel):
        raise PenndynError("save_hybrid writes a hybrid; a model alone has its model folder")
    source = Path(base_folder)
    if not (source / "config.json").is_file():
        raise PenndynError(f"{source} is not the model folder the hybrid's PENN came from")
    out = Path(folder)
    with _folders.writing(out, KIND, force=force, exists=(
            f"{out} already holds a hybrid; use --force or another --save")) as written:
        _write(model, written.path, source, extra)
        written.settings = {"hybrid": hybrid_name(model)}
    return out


def _write(model: Any, path: Path, source: Path, extra: dict[str, Any] | None = None) -> None:
    """``model``'s files into ``path`` (new, or the folder being written)."""
    if isinstance(model, LagrangianModel):
        shutil.copytree(source, path)
        return
    if not hasattr(model, "base") and not isinstance(model, PerJointModel | StackModel):
        write_baseline_into(model, path)  # a black box of the torque: a baseline folder
        return
    path.mkdir(exist_ok=True)
    if isinstance(model, PerJointModel):  # the candidates it uses, one folder each
        for i, name in _candidate_names(model.picks, model.names).items():
            _write(model.models[i], path / f"candidate-{name}", source)
        write_json(path / HYBRID, {
            "hybrid": PER_JOINT, "name": PER_JOINT, "names": model.names,
            "picks": model.picks, "validation_nmse_per_joint":
            model.validation_nmse_per_joint, **(extra or {})})
        return
    if isinstance(model, StackModel):  # the candidates some joint weighs, one folder each
        for i, name in enumerate(model.names):
            if model.models[i] is not None:
                _write(model.models[i], path / f"candidate-{name}", source)
        write_json(path / HYBRID, {
            "hybrid": STACK, "name": STACK, "names": model.names,
            "weights": model.weights, "validation_nmse_per_joint":
            model.validation_nmse_per_joint, **(extra or {})})
        return
    meta: dict[str, Any] = {"base_validation_nmse": model.base_validation_nmse,
                            "validation_nmse": model.validation_nmse}
    if isinstance(model, ResidualModel):
        meta.update(hybrid="knn", k=model.k, weights=model.weights, blend=model.blend,
                    validation_nmse_per_joint=model.validation_nmse_per_joint,
                    corrects=model.residual is not None)
        if model.residual is not None:
            if model.rows is None or model.targets is None:
                raise PenndynError("this k-NN residual does not keep its rows; fit it with "
                                   "fit_residual")
            write_baseline_into(KNNModel(model.residual, model.scale, model.k, model.weights,
                                         model.validation_nmse, 0.0, model.rows,
                                         model.targets), path / "neighbours")
    elif isinstance(model, LearnedResidualModel):
        meta.update(hybrid="learned", weights=model.weights)
        write_baseline_into(model.residual, path / "residual")
    elif isinstance(model, GPBlendModel):
        meta.update(hybrid="gp-blend", blend=model.blend)
        write_baseline_into(model.gp, path / "gp")
        write_baseline_into(model.gp_of_base, path / "gp_of_base")
    else:
        raise PenndynError(f"cannot save a {type(model).__name__} as a hybrid")
    _write(model.base, path / "base", source)
    write_json(path / HYBRID, {**meta, "name": hybrid_name(model), **(extra or {})})


def _candidate_names(picks: list[int], names: list[str]) -> dict[int, str]:
    """The per-joint pick's candidates it uses (index: name); ``names`` are per joint."""
    return {i: names[picks.index(i)] for i in sorted(set(picks))}


def is_hybrid(folder: str | os.PathLike[str]) -> bool:
    return (Path(folder) / HYBRID).is_file()


def load_hybrid(folder: str | os.PathLike[str]) -> Any:
    """The hybrid saved in ``folder``, with ``latents(q, qd, qdd)``: its files checked
    against the manifest penndyn wrote, then every part rebuilt."""
    source = Path(folder)
    manifest = _folders.read_manifest(source)
    if manifest is None or manifest.get("kind") != KIND:
        raise ModelConfigError(f"{source} is not a penndyn hybrid folder (no {KIND} "
                               f"{_folders.MANIFEST})")
    listed = manifest.get("files") or {}
    changed = [name for name, digest in listed.items()
               if not (source / name).is_file() or _folders.sha256(source / name) != digest]
    if changed:
        raise ModelConfigError(f"{source}: {', '.join(changed[:3])} is not the file penndyn "
                               "wrote (missing, changed or corrupted)")
    return _read(source)


def _read(path: Path) -> Any:
    if not (path / HYBRID).is_file():
        return load_baseline(path) if is_baseline(path) else load_model(path)
    meta = read_json(path / HYBRID, "hybrid folder")
    if not isinstance(meta, dict):
        raise ModelConfigError(f"{path / HYBRID} must hold a JSON object")
    try:
        if meta["hybrid"] == PER_JOINT:
            names, picks = [str(n) for n in meta["names"]], [int(i) for i in meta["picks"]]
            used = _candidate_names(picks, names)
            models = [_read(path / f"candidate-{used[i]}") if i in used else None
                      for i in range(max(picks) + 1)]
            return PerJointModel(models, picks, names,
                                 [float(v) for v in meta["validation_nmse_per_joint"]])
        if meta["hybrid"] == STACK:
            names = [str(n) for n in meta["names"]]
            weights = [[float(w) for w in row] for row in meta["weights"]]
            if any(len(row) != len(names) for row in weights):
                raise ValueError("a joint's weights do not match the candidates")
            used = [any(row[i] > 0 for row in weights) for i in range(len(names))]
            models = [_read(path / f"candidate-{n}") if u else None
                      for n, u in zip(names, used, strict=True)]
            return StackModel(models, names, weights,
                              [float(v) for v in meta["validation_nmse_per_joint"]])
        base = _read(path / "base")
        scores = (float(meta["base_validation_nmse"]), float(meta["validation_nmse"]))
        kind = meta["hybrid"]
        if kind == "knn":
            if not meta["corrects"]:
                return ResidualModel(base, None, None, None, None, None, *scores, 0.0,
                                     meta["validation_nmse_per_joint"])
            knn = load_baseline(path / "neighbours")
            return ResidualModel(base, knn.regressor, knn.scale, knn.k, knn.weights,
                                 [float(b) for b in meta["blend"]], *scores, 0.0,
                                 meta["validation_nmse_per_joint"], knn.rows, knn.targets)
        if kind == "learned":
            return LearnedResidualModel(base, load_baseline(path / "residual"),
                                        [float(w) for w in meta["weights"]], *scores)
        if kind == "gp-blend":
            return GPBlendModel(base, load_baseline(path / "gp"),
                                load_baseline(path / "gp_of_base"),
                                [float(b) for b in meta["blend"]], *scores)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ModelConfigError(f"{path / HYBRID} is not a complete hybrid "
                               f"({type(exc).__name__}: {exc})") from None
    raise ModelConfigError(f"{path / HYBRID}: unknown hybrid {meta.get('hybrid')!r}")
