"""Embedded deployment: C generation, builds for microcontrollers, measured latency.

>>> from penndyn.embedded import export, measure_latency
>>> export(model, "stm32f4", "out/", int8=True, calibration=(data.q, data.qd))  # doctest: +SKIP
>>> measure_latency(model, "stm32f4", int8=True, calibration=(q, qd)).latency_ms  # doctest: +SKIP
"""

from penndyn.embedded._api import (
    FIT_WIDTHS,
    HOST,
    check_fits,
    controller_dynamics,
    export,
    fit_latency_models,
    generate,
    host_dynamics,
    measure_latency,
    measure_targets,
    random_model,
)
from penndyn.embedded._codegen import (
    ConstantRangeError,
    Sources,
    generate_float,
    generate_int8,
)
from penndyn.embedded._host import HostDynamics, HostTorque, ToolchainError
from penndyn.embedded._latency import (
    LatencyModel,
    architecture_cost,
    eq16_seconds,
    fit_latency,
    load_latency_models,
)
from penndyn.embedded._measure import Measurement, measure, measure_reps
from penndyn.embedded._onnx import export_onnx
from penndyn.embedded._pil import PIL_TARGETS, FirmwareTorque, PILResult, pil_control
from penndyn.embedded._targets import TARGETS, Target, TargetError, get_target

__all__ = [
    "FIT_WIDTHS",
    "ConstantRangeError",
    "FirmwareTorque",
    "HOST",
    "HostDynamics",
    "HostTorque",
    "LatencyModel",
    "Measurement",
    "PILResult",
    "PIL_TARGETS",
    "Sources",
    "TARGETS",
    "Target",
    "TargetError",
    "ToolchainError",
    "architecture_cost",
    "check_fits",
    "eq16_seconds",
    "export",
    "export_onnx",
    "fit_latency",
    "fit_latency_models",
    "generate",
    "generate_float",
    "generate_int8",
    "get_target",
    "controller_dynamics",
    "host_dynamics",
    "load_latency_models",
    "measure",
    "measure_reps",
    "measure_latency",
    "measure_targets",
    "pil_control",
    "random_model",
]
