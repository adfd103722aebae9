"""The embedded workflow: generate, export, measure, fit latency models."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import torch

from penndyn import _folders
from penndyn._seeding import keeps_global_rng
from penndyn.control import model_dynamics
from penndyn.embedded._codegen import Sources, generate_float, generate_int8
from penndyn.embedded._host import HostDynamics, HostTorque, ToolchainError
from penndyn.embedded._latency import (
    LatencyModel,
    architecture_cost,
    fit_latency,
    load_latency_models,
)
from penndyn.embedded._measure import Measurement, measure, measure_reps
from penndyn.embedded._projects import check_format, project_files
from penndyn.embedded._simulators import toolchain
from penndyn.embedded._targets import TARGETS, TargetError, get_target
from penndyn.errors import PenndynError
from penndyn.models import ModelConfig, build
from penndyn.progress import Progress, Task
from penndyn.quant import QuantizationError, quantize

HOST = "host"


def generate(model, int8: bool = False, calibration=None) -> Sources:
    """C sources of ``model``'s torque; ``int8`` needs calibration states (q, qd)."""
    for name, tensor in model.state_dict().items():
        if not torch.all(torch.isfinite(tensor)):
            raise QuantizationError(f"the model's {name} contains NaN or inf; it cannot be "
                                    "exported")
    if not int8:
        return generate_float(model)
    if calibration is None:
        raise QuantizationError("int8 export needs calibration data (the training set's q "
                                "and qd): pass --data DATA.npz")
    q, qd = calibration
    return generate_int8(quantize(model, q, qd))


def host_dynamics(model, int8: bool = False, calibration=None) -> HostDynamics:
    """The model's generated C built for this machine (``HostTorque(..., fast=True)``) as a
    controller's inverse dynamics: (q, qd, qdd) -> tau_m, float64 arrays, for
    ``control.compare_tracking(..., dynamics=host_dynamics)``; needs gcc."""
    return HostDynamics(HostTorque(generate(model, int8, calibration), model.config.dof,
                                   fast=True))


def controller_dynamics(model) -> tuple[object, str]:
    """(inverse dynamics, backend name) a controller in Python runs ``model`` through:
    the network mass model as ``control.model_dynamics`` (a float64 numpy snapshot,
    ``"numpy"``); the chain mass model, which has no numpy path, through its generated C
    built for this machine (``host_dynamics``, ``"c"``), or, where gcc is missing,
    ``control.model_dynamics``'s float64 torch (``"torch"``)."""
    if model.config.mass_model == "network":
        return model_dynamics(model), "numpy"
    if shutil.which("gcc") is None:
        return model_dynamics(model), "torch"
    return host_dynamics(model), "c"


def check_fits(sources: Sources, target: str) -> None:
    """Refuse a model whose constants or buffers exceed the target's memories."""
    if target == HOST:
        return
    t = get_target(target)
    if sources.constant_bytes > t.flash_bytes or sources.buffer_bytes > t.sram_bytes:
        raise TargetError(
            f"the model does not fit the {t.board}: {sources.constant_bytes} bytes of "
            f"constants for {t.flash_bytes} of flash, {sources.buffer_bytes} bytes of buffers "
            f"for {t.sram_bytes} of SRAM; choose smaller layers or --int8")
    tools = toolchain(t)
    if tools.max_array_bytes is not None and sources.largest_array_bytes > tools.max_array_bytes:
        raise TargetError(
            f"the model does not fit the {t.board}: a weight array of "
            f"{sources.largest_array_bytes} bytes exceeds {tools.cc}'s "
            f"{tools.max_array_bytes // 1024 + 1} KB object limit; choose smaller layers or "
            "--int8")


def export(model, target: str, out: str | os.PathLike[str], int8: bool = False,
           calibration=None, force: bool = False, fmt: str = "files") -> dict:
    """Write the C sources for ``target`` into the folder ``out`` (whole or not at all).

    fmt: ``files`` (the three C files), ``arduino`` (a library folder with an example
    sketch and a .zip), ``platformio`` (library.json and an example project) or ``cmake``
    (an STM32F4 project that builds with cmake and arm-none-eabi-gcc and runs in QEMU);
    the projects carry a README with the latency and memory measured in the simulators
    (when installed)."""
    if target != HOST:
        get_target(target)
    check_format(fmt, target)
    out = Path(out)
    if _folders.ownership(out, "export") == "ours" and not force:
        raise PenndynError(f"{out} exists; use --force to replace it")
    sources = generate(model, int8, calibration)
    check_fits(sources, target)
    info = {
        "target": target, "int8": int8, "dof": model.config.dof,
        "model": model.config.to_dict(), "macs": sources.macs,
        "constant_bytes": sources.constant_bytes, "buffer_bytes": sources.buffer_bytes,
        "entry_point": "void penndyn_torque(const float *q, const float *qd, "
                       "const float *qdd, float *tau)",
        "build_flags": "-O2 -ffp-contract=off -fno-strict-aliasing "
                       "-fno-tree-loop-distribute-patterns"
                       + (f" {' '.join(TARGETS[target].cflags)}" if target in TARGETS else ""),
        "format": fmt,
        "other_entry_points": ["void penndyn_gravity(const float *q, float *g)",
                               "void penndyn_friction(const float *qd, float *f)"],
    }
    if fmt != "files":  # the README says what the board will take
        try:
            info["measured"] = measure(sources, get_target(target), reps=2).to_dict()
        except ToolchainError as exc:
            info["measured_note"] = str(exc).split(";")[0]
    files = project_files(fmt, sources, target, info)
    with _folders.writing(out, "export", force=force,
                          exists=f"{out} exists; use --force to replace it") as written:
        for name, data in files.items():
            (written.path / name).parent.mkdir(parents=True, exist_ok=True)
            (written.path / name).write_bytes(data)
        (written.path / "export.json").write_text(json.dumps(info, indent=2) + "\n")
        written.settings = {"target": target, "int8": int8, "format": fmt}
    return info


def measure_latency(model, target: str, int8: bool = True, calibration=None,
                    reps: int = 3) -> Measurement:
    """Measured cost of one torque of ``model`` on ``target`` (see ``Measurement``)."""
    t = get_target(target)
    sources = generate(model, int8, calibration)
    check_fits(sources, target)
    return measure(sources, t, reps=reps)


def measure_targets(model, targets, int8: bool = True, calibration=None, reps: int = 3,
                    progress: bool | Progress = False) -> list[dict]:
    """One torque of ``model`` measured on each of ``targets`` (the C generated once): per
    target the ``Measurement``'s figures and ``eq16_ms``, the fitted latency model's
    estimate (None without one, or for the chain mass model). ``progress`` (see
    ``penndyn.progress``): task ``latency``, in targets; ``info`` has the target's
    ``row``."""
    fitted = load_latency_models()
    sources = generate(model, int8, calibration)
    rows = []
    with Task(progress, "latency", len(targets), "target") as task:
        for name in targets:
            check_fits(sources, name)
            m = measure(sources, get_target(name), reps=reps)
            # eq. 16 counts the networks' MACs: no estimate for the chain mass model
            lm = fitted.get((name, int8)) if model.config.mass_model == "network" else None
            rows.append({**m.to_dict(),
                         "eq16_ms": None if lm is None else 1e3 * lm.eq16(model.config)})
            task.step(len(rows), row=rows[-1])
    return rows


#: Architectures measured to fit the latency models (mass-network widths of a PENN).
FIT_WIDTHS = ((16,), (32, 32), (64,), (64, 64), (32, 32, 32, 32), (64, 64, 64, 64),
              (128, 128), (128, 64, 32))


def _fit_point(target: str, int8: bool, dof: int, hidden, friction_hidden) -> dict | None:
    """A random PENN of these widths measured on ``target``: its row (with its
    ``config``), or None when it does not fit the target's memory."""
    config = ModelConfig("penn", dof, hidden, friction_hidden=friction_hidden, alpha=400.0)
    model, calib = random_model(config)
    sources = generate(model, int8, calib)
    try:
        check_fits(sources, target)
    except TargetError:
        return None
    t = get_target(target)
    m = measure(sources, t, reps=measure_reps(t, int8))
    macs, neurons = architecture_cost(config)
    return {"target": target, "int8": int8, "dof": dof, "hidden": list(hidden),
            "macs": macs, "neurons": neurons, "cycles": m.cycles, "latency_ms": m.latency_ms,
            "flash_bytes": m.flash_bytes, "sram_bytes": m.sram_bytes, "config": config}


@keeps_global_rng
def random_model(config: ModelConfig, seed: int = 0):
    """A freshly initialised model and random calibration states (for latency only)."""
    torch.manual_seed(seed)
    model = build(config).eval()
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (512, config.dof))
    qd = rng.uniform(-2, 2, (512, config.dof))
    return model, (q, qd)


def fit_latency_models(targets=tuple(TARGETS), modes=(True, False), dofs=(3, 5, 7),
                       widths=FIT_WIDTHS, friction_hidden=(16, 16),
                       progress: bool | Progress = False
                       ) -> tuple[list[LatencyModel], list[dict]]:
    """Measure PENNs over ``widths`` x ``dofs`` on each target and mode; fit the models.
    ``progress`` (see ``penndyn.progress``): task ``latency fit``, in architectures
    tried; ``info`` has the measured ``row`` (None where it does not fit the target)."""
    models, rows = [], []
    grid = [(t, int8, dof, hidden) for t in targets for int8 in modes for dof in dofs
            for hidden in widths]
    with Task(progress, "latency fit", len(grid), "architecture") as task:
        for target in targets:
            for int8 in modes:
                configs, cycles = [], []
                for dof in dofs:
                    for hidden in widths:
                        row = _fit_point(target, int8, dof, hidden, friction_hidden)
                        if row is not None:
                            configs.append(row.pop("config"))
                            cycles.append(row["cycles"])
                            rows.append(row)
                        task.step(task.done + 1, row=row)
                if len(configs) >= 3:
                    models.append(fit_latency(target, int8, configs, cycles))
    return models, rows
