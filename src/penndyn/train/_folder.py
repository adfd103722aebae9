"""The model folder: config.json, weights.safetensors, metrics.json, train_log.jsonl.

Weights are safetensors (no code runs on load); everything else is JSON. Every file is
written atomically.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from penndyn import _folders
from penndyn._io import atomic_write_bytes, atomic_write_text
from penndyn.models import LagrangianModel, ModelConfig, ModelConfigError, build

CONFIG = "config.json"
WEIGHTS = "weights.safetensors"
METRICS = "metrics.json"
LOG = "train_log.jsonl"
CHECKPOINT = "checkpoint.safetensors"
STATE = "checkpoint.json"
CHECKPOINT_BEST = "checkpoint_best.safetensors"
OPTIMIZER = "checkpoint_optimizer.safetensors"
RUN_FILES = (CHECKPOINT, STATE, CHECKPOINT_BEST, OPTIMIZER)


def write_json(path: Path, payload: Any) -> None:
    atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=True) + "\n")


def read_json(path: Path, what: str) -> Any:
    if not path.is_file():
        raise ModelConfigError(f"{path.parent} has no {path.name}: not a penndyn {what}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelConfigError(f"{path} is not valid JSON ({exc})") from None


def tensors_to_bytes(tensors: dict[str, torch.Tensor]) -> bytes:
    return save_tensors({k: v.detach().contiguous().cpu() for k, v in tensors.items()})


def read_tensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise ModelConfigError(f"missing weights file {path}")
    try:
        return load_tensors(path.read_bytes())
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise ModelConfigError(f"{path} is corrupt or not safetensors ({exc})") from None


def save_model(
    model: LagrangianModel, folder: str | os.PathLike[str], extra: dict | None = None
) -> Path:
    """Write ``config.json`` (the model configuration plus ``extra``) and the weights."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / WEIGHTS, tensors_to_bytes(model.state_dict()))
    write_json(out / CONFIG, {"model": model.config.to_dict(), **(extra or {})})
    return out


def load_model(folder: str | os.PathLike[str], dtype: torch.dtype = torch.float32):
    """The model saved in ``folder`` (config.json + weights.safetensors)."""
    source = Path(folder)
    if not source.is_dir():
        raise ModelConfigError(f"model folder not found: {source}")
    meta = read_json(source / CONFIG, "model folder")
    if not isinstance(meta, dict) or "model" not in meta:
        raise ModelConfigError(f"{source / CONFIG} has no 'model' configuration")
    manifest = _folders.read_manifest(source)
    listed = (manifest or {}).get("files") or {}
    if WEIGHTS in listed and (source / WEIGHTS).is_file() and \
            _folders.sha256(source / WEIGHTS) != listed[WEIGHTS]:
        raise ModelConfigError(f"{source / WEIGHTS} is not the file penndyn wrote (its SHA-256 "
                               f"differs from {_folders.MANIFEST}'s): changed or corrupted")
    model = build(ModelConfig.from_dict(meta["model"]))
    load_weights(model, read_tensors(source / WEIGHTS), source / WEIGHTS)
    return model.to(dtype).eval()


def load_weights(model: LagrangianModel, tensors: dict[str, torch.Tensor], where: Path) -> None:
    """Load ``tensors`` into ``model``; names and shapes must match exactly."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise ModelConfigError(
            f"{where} does not match the configuration: missing {missing[:3]}, "
            f"unexpected {unexpected[:3]}"
        )
    for name, tensor in tensors.items():
        if tensor.shape != expected[name].shape:
            raise ModelConfigError(
                f"{where}: {name} has shape {tuple(tensor.shape)}, the configuration needs "
                f"{tuple(expected[name].shape)}"
            )
        if not torch.all(torch.isfinite(tensor)):
            raise ModelConfigError(f"{where}: {name} contains NaN or inf")
    model.load_state_dict(tensors)
