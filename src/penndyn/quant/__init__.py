"""Post-training int8 quantization of Lagrangian models.

>>> from penndyn.quant import quantize, int8_torque
>>> qm = quantize(model, data.q, data.qd)          # doctest: +SKIP
>>> tau = int8_torque(qm, q, qd, qdd)               # doctest: +SKIP

``int8_torque`` is the numpy reference of the integer arithmetic; the C that
``penndyn.embedded`` generates with ``int8=True`` matches it bit for bit.
"""

from penndyn.quant._int8 import (
    HiddenLayer,
    QuantizationError,
    QuantizedModel,
    QuantNet,
    fixed_point,
    int8_friction,
    int8_gravity,
    int8_torque,
    quantize,
    requantize,
)

__all__ = [
    "HiddenLayer",
    "QuantNet",
    "QuantizationError",
    "QuantizedModel",
    "fixed_point",
    "int8_friction",
    "int8_gravity",
    "int8_torque",
    "quantize",
    "requantize",
]
