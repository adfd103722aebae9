"""Embedded deployment: C generation, builds for microcontrollers, measured latency."""

from penndyn.embedded._codegen import Sources, generate_float, generate_int8
from penndyn.embedded._host import HostTorque, ToolchainError

__all__ = ["HostTorque", "Sources", "ToolchainError", "generate_float", "generate_int8"]
