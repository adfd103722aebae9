"""ONNX export of a model's whole torque, for PCs, Jetsons and ROS nodes.

The graph is the model's own three passes (forward, tangent along qd, the hand-written
reverse pass for dT/dq) traced by ``torch.onnx.export`` (the dynamo exporter): plain
operators (Gemm, Tanh, Mul, ReduceSum, ...), no autograd. Inputs ``q``, ``qd``, ``qdd``
(B, n) float32 in rad, rad/s, rad/s^2; output ``tau`` (B, n) in N m. The file is
checked against the torch model with onnxruntime before it is moved into place.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from penndyn._io import atomic_write_bytes
from penndyn.errors import PenndynError
from penndyn.models import LagrangianModel

#: Largest relative error (max |onnx - torch| over max |torch|) accepted on the check.
TOLERANCE = 1e-5
OPSET = 18
INPUTS = ("q", "qd", "qdd")


class _Torque(torch.nn.Module):
    def __init__(self, model: LagrangianModel):
        super().__init__()
        self.model = model

    def forward(self, q, qd, qdd):
        return self.model.torque(q, qd, qdd)


def export_onnx(model: LagrangianModel, path: str | os.PathLike[str], states: int = 1000,
                seed: int = 0, force: bool = False) -> dict[str, Any]:
    """Write ``model``'s torque as an ONNX graph to ``path`` (atomically), after checking
    it with onnxruntime on ``states`` random states (within the data's scale: q, qd, qdd
    standard normal). Returns the check's figures and the graph's size."""
    try:
        import onnx  # noqa: PLC0415
        import onnxruntime  # noqa: PLC0415
    except ImportError:
        raise PenndynError("ONNX export needs onnx and onnxruntime: pip install "
                           "'penndyn[onnx]'") from None
    target = Path(path)
    if target.suffix != ".onnx":
        raise PenndynError(f"an ONNX file is named *.onnx, got {target.name}")
    if target.is_dir():
        raise PenndynError(f"{target} is a folder; give the path of the .onnx file")
    if target.exists():
        if not _ours(target):
            raise PenndynError(f"{target} exists and is not an ONNX file penndyn wrote (or "
                               "it was changed since); penndyn never replaces it: choose "
                               "another --out")
        if not force:
            raise PenndynError(f"{target} exists; use --force (force=True) to replace it")
    n = model.config.dof
    graph = _Torque(model.float().eval())
    example = tuple(torch.zeros(2, n) for _ in INPUTS)
    batch = torch.export.Dim("batch", min=1)
    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # its notes on absent torchvision operators, say
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                graph, example, None, input_names=list(INPUTS), output_names=["tau"],
                dynamic_shapes={name: {0: batch} for name in INPUTS}, opset_version=OPSET,
                dynamo=True, verbose=False)
        data = program.model_proto.SerializeToString()
    except Exception as exc:  # noqa: BLE001 (the exporter's errors are many and internal)
        first = (str(exc).splitlines() or [""])[0][:200]
        raise PenndynError(f"this model configuration cannot be exported to ONNX "
                           f"({type(exc).__name__}: {first})") from None
    finally:
        quiet.setLevel(level)
    proto = onnx.load_from_string(data)
    _sign(proto)
    data = proto.SerializeToString()
    onnx.checker.check_model(proto)
    session = onnxruntime.InferenceSession(data, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    x = [rng.standard_normal((states, n)).astype(np.float32) for _ in INPUTS]
    got = session.run(None, dict(zip(INPUTS, x, strict=True)))[0]
    with torch.no_grad():
        want = graph(*(torch.from_numpy(a) for a in x)).numpy()
    error = float(np.max(np.abs(got - want)) / max(float(np.max(np.abs(want))), 1e-30))
    if not error <= TOLERANCE:
        raise PenndynError(f"the ONNX graph's torque differs from the model's by {error:.2e} "
                           f"(relative, > {TOLERANCE:g}); nothing written")
    atomic_write_bytes(target, data)
    return {"path": str(target), "bytes": len(data), "opset": OPSET,
            "nodes": len(proto.graph.node),
            "operators": sorted({node.op_type for node in proto.graph.node}),
            "checked_states": states, "max_relative_error": error,
            "inputs": {name: ["batch", n] for name in INPUTS}, "output": {"tau": ["batch", n]}}


#: The key of the graph's SHA-256 in the file's metadata: the mark of a file penndyn
#: wrote and nobody changed, the only kind of file ``force`` replaces.
SIGNATURE = "penndyn.graph_sha256"


def _graph_digest(proto) -> str:
    import hashlib  # noqa: PLC0415

    return hashlib.sha256(proto.graph.SerializeToString()).hexdigest()


def _sign(proto) -> None:
    from penndyn import __version__  # noqa: PLC0415

    proto.producer_name, proto.producer_version = "penndyn", __version__
    entry = proto.metadata_props.add()
    entry.key, entry.value = SIGNATURE, _graph_digest(proto)


def _ours(path: Path) -> bool:
    """An ONNX file that penndyn wrote, its graph unchanged since."""
    import onnx  # noqa: PLC0415

    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception:  # noqa: BLE001 (not ONNX at all, or damaged: not ours)
        return False
    marks = {p.key: p.value for p in proto.metadata_props}
    return proto.producer_name == "penndyn" and marks.get(SIGNATURE) == _graph_digest(proto)
