"""The checkpoint of a run (one file, written by rename) and its log: what a killed
run resumes from."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch

from penndyn._io import read_json_lines
from penndyn.errors import PenndynError
from penndyn.models import ModelConfigError
from penndyn.train import _folder as folder
from penndyn.train._config import config_dict
from penndyn.train._state import Best, RunState


def write_checkpoint(run: RunState, optimizer: torch.optim.Optimizer | None, best: Best,
                     phase: int, epoch: int) -> None:
    """One file, one rename: the weights, the best weights, the optimizer (None: a
    fresh one, as at the start of a phase) and the state to resume at ``phase``,
    ``epoch``."""
    opt_tensors, groups = {}, []
    if optimizer is not None:
        sd = optimizer.state_dict()
        for idx, st in sd["state"].items():
            for key, value in st.items():
                opt_tensors[f"{idx}.{key}"] = torch.as_tensor(value)
        groups = sd["param_groups"]
    state = {"model": run.model_config.to_dict(), "train": config_dict(run.config),
             "phase": phase, "epoch": epoch,
             "best_loss": best.loss if math.isfinite(best.loss) else None,
             "best_epoch": best.epoch, "bad": best.bad, "optimizer_groups": groups}
    weights = best.weights if best.weights is not None else run.model.state_dict()
    folder.write_checkpoint(run.out_dir / folder.CHECKPOINT,
                            {"model": run.model.state_dict(), "best": weights,
                             "optimizer": opt_tensors}, state)


def read_checkpoint(out_dir: Path) -> dict[str, Any]:
    """The checkpoint's state, checked, with its tensors under "tensors"."""
    path = out_dir / folder.CHECKPOINT
    if not path.is_file():
        raise PenndynError(f"nothing to resume in {out_dir}: no {folder.CHECKPOINT}")
    parts, state = folder.read_checkpoint(path)
    ints = ("phase", "epoch", "best_epoch", "bad")
    bad_keys = [k for k in ints if not (isinstance(state.get(k), int)
                                         and not isinstance(state.get(k), bool))]
    bad_keys += [k for k in ("model", "train") if not isinstance(state.get(k), dict)]
    if not isinstance(state.get("optimizer_groups"), list):
        bad_keys.append("optimizer_groups")
    loss = state.get("best_loss")
    if loss is not None and not isinstance(loss, int | float):
        bad_keys.append("best_loss")
    if bad_keys or not ("model" in parts and "best" in parts):
        raise ModelConfigError(f"{path}: the checkpoint's state is damaged (bad or missing "
                               f"{', '.join(bad_keys) or 'tensors'}); it cannot be resumed")
    if not (0 <= state["phase"] <= 3 and state["epoch"] >= 0 and state["bad"] >= 0
            and state["best_epoch"] >= -1):
        raise ModelConfigError(f"{path}: phase {state['phase']}, epoch {state['epoch']} is not "
                               "a point a run can be at; it cannot be resumed")
    state["best_loss"] = math.inf if loss is None else float(loss)
    state["tensors"] = parts
    return state


def load_optimizer(optimizer, state: dict[str, Any]) -> None:
    groups = state.get("optimizer_groups") or []
    if not groups:
        return
    per_param: dict[int, dict[str, torch.Tensor]] = {}
    for name, value in state["tensors"].get("optimizer", {}).items():
        idx, key = name.split(".", 1)
        per_param.setdefault(int(idx), {})[key] = value
    try:
        optimizer.load_state_dict({"state": per_param, "param_groups": groups})
    except (ValueError, KeyError, TypeError, RuntimeError) as exc:
        raise ModelConfigError(f"the checkpoint's optimizer state does not fit this run "
                               f"({exc}); it cannot be resumed") from None


def read_log(out_dir: Path, phase_index: int, epoch: int) -> list[dict[str, Any]]:
    """Log lines before the checkpoint; the log is rewritten to them (atomically), as the
    epochs after the checkpoint run again. A damaged line is skipped, never ends it."""
    records, _ = read_json_lines(out_dir / folder.LOG)
    kept = [r for r in records
            if isinstance(r.get("phase_index"), int) and isinstance(r.get("epoch"), int)
            and (r["phase_index"] < phase_index
                 or (r["phase_index"] == phase_index and r["epoch"] < epoch))]
    if (out_dir / folder.LOG).exists():
        folder.atomic_write_text(out_dir / folder.LOG,
                                 "".join(json.dumps(r) + "\n" for r in kept))
    return kept
