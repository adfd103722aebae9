"""The model folder: config.json, weights.safetensors, metrics.json, train_log.jsonl.

Weights are safetensors (no code runs on load); everything else is JSON. Every file is
written atomically.
"""

from __future__ import annotations

import hashlib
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
#: The checkpoint is one file (weights, best weights, optimizer state and the run's state
#: in its metadata) replaced by one rename, so a kill leaves the old one or the new one.
CHECKPOINT = "checkpoint.safetensors"
#: The four files of checkpoints written before it was one; removed when a run ends.
LEGACY_RUN_FILES = ("checkpoint.json", "checkpoint_best.safetensors",
                    "checkpoint_optimizer.safetensors")
RUN_FILES = (CHECKPOINT, *LEGACY_RUN_FILES)
_STATE_KEY, _DIGEST_KEY = "penndyn_checkpoint", "sha256"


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


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 over the tensors' names, dtypes, shapes and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def write_checkpoint(path: Path, parts: dict[str, dict[str, torch.Tensor]],
                     state: dict[str, Any]) -> None:
    """One file holding named groups of tensors and the run's ``state`` (JSON), with the
    SHA-256 of the tensors in its metadata; written atomically."""
    tensors = {f"{group}/{name}": value.detach().contiguous().cpu()
               for group, values in parts.items() for name, value in values.items()}
    metadata = {_STATE_KEY: json.dumps(state), _DIGEST_KEY: _digest(tensors)}
    atomic_write_bytes(path, save_tensors(tensors, metadata=metadata))


def safetensors_header(path: Path) -> dict[str, Any]:
    """The JSON header of a safetensors file (names, dtypes, shapes, metadata), read
    without loading a tensor."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
            size = int.from_bytes(head, "little") if len(head) == 8 else -1
            if not 0 < size <= min(100_000_000, path.stat().st_size - 8):
                raise ValueError("bad header length")
            header = json.loads(fh.read(size))
        if not isinstance(header, dict):
            raise ValueError("header is not a JSON object")
        return header
    except (ValueError, UnicodeDecodeError) as exc:
        raise ModelConfigError(f"{path} is corrupt or not safetensors ({exc})") from None


def read_checkpoint(path: Path) -> tuple[dict[str, dict[str, torch.Tensor]], dict[str, Any]]:
    """(groups of tensors, state) of a checkpoint that ``write_checkpoint`` wrote; a file
    that is not one, or whose tensors do not match their SHA-256, is a ModelConfigError."""
    if not path.is_file():
        raise ModelConfigError(f"missing checkpoint {path}")
    metadata = safetensors_header(path).get("__metadata__") or {}
    if _STATE_KEY not in metadata or _DIGEST_KEY not in metadata:
        raise ModelConfigError(
            f"{path} is not a checkpoint of this penndyn version (written by an older one, "
            "or not by penndyn): it cannot be resumed; train again with --force")
    try:
        state = json.loads(metadata[_STATE_KEY])
    except json.JSONDecodeError as exc:
        raise ModelConfigError(f"{path}: the run's state is not valid JSON ({exc})") from None
    tensors = read_tensors(path)
    if _digest(tensors) != metadata[_DIGEST_KEY]:
        raise ModelConfigError(f"{path}: the tensors do not match the checkpoint's SHA-256 "
                               "(changed or corrupted); it cannot be resumed")
    parts: dict[str, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        group, _, name = key.partition("/")
        parts.setdefault(group, {})[name] = value
    if not isinstance(state, dict):
        raise ModelConfigError(f"{path}: the run's state is not a JSON object")
    return parts, state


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
    config = ModelConfig.from_dict(meta["model"])
    check_header(config, source / WEIGHTS)  # before the model's memory is taken
    model = build(config)
    load_weights(model, read_tensors(source / WEIGHTS), source / WEIGHTS)
    return model.to(dtype).eval()


def expected_shapes(config: ModelConfig) -> dict[str, tuple[int, ...]]:
    """The shape of every tensor of ``config``'s model, found without allocating it."""
    with torch.device("meta"):
        return {k: tuple(v.shape) for k, v in build(config).state_dict().items()}


def check_header(config: ModelConfig, path: Path) -> None:
    """Compare the tensor names and shapes in ``path``'s safetensors header with what
    ``config`` needs, before anything is allocated (ModelConfigError if they differ)."""
    if not path.is_file():
        raise ModelConfigError(f"missing weights file {path}")
    header = safetensors_header(path)
    found = {k: tuple(v.get("shape", ())) for k, v in header.items()
             if k != "__metadata__" and isinstance(v, dict)}
    expected = expected_shapes(config)
    if set(found) != set(expected):
        missing = sorted(set(expected) - set(found))
        unexpected = sorted(set(found) - set(expected))
        raise ModelConfigError(f"{path} does not match the configuration: missing "
                               f"{missing[:3]}, unexpected {unexpected[:3]}")
    for name, shape in expected.items():
        if found[name] != shape:
            raise ModelConfigError(f"{path}: {name} has shape {found[name]}, the "
                                   f"configuration needs {shape}")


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
