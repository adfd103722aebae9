"""Processor-in-the-loop control: the plant in Python, the torque on the simulated board.

At each control period the state goes over the simulated UART (USART1 of QEMU's
netduinoplus2, an STM32F405, connected to a Unix socket) to the firmware, which computes
the feedforward torque with the generated C and sends it back with the SysTick ticks the
call took. QEMU runs with ``-icount shift=ICOUNT_SHIFT``: each instruction is 2^shift ns
of virtual time, so the ticks of the 168 MHz SysTick count instructions
(``TICKS_PER_INSTRUCTION``); cycles are estimated from them with the ratio of cycles to
instructions of ``measure`` (the core's timings over the instruction classes of one
torque). STM32F4 only for now.
"""

from __future__ import annotations

import socket
import struct
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from penndyn.control import model_dynamics, true_dynamics
from penndyn.embedded._api import check_fits, generate
from penndyn.embedded._host import ToolchainError, run_tool, write_sources
from penndyn.embedded._measure import (
    CROSS_FLAGS,
    START_HEADERS,
    _linker_script,
    _support,
    measure,
)
from penndyn.embedded._targets import TargetError, get_target
from penndyn.errors import PenndynError
from penndyn.robots import Robot
from penndyn.sim import Gains, SampledRun, random_trajectories, simulate_sampled

PIL_TARGETS = ("stm32f4",)
ICOUNT_SHIFT = 3
SYSTICK_HZ = 168e6  # QEMU's netduinoplus2 clocks the SysTick from the 168 MHz SYSCLK
TICKS_PER_INSTRUCTION = SYSTICK_HZ * 2**ICOUNT_SHIFT * 1e-9
CHANNEL = ("USART1 of QEMU's netduinoplus2 on a Unix socket, binary float32 frames "
           f"(3 n in, n + one uint32 out); qemu -icount shift={ICOUNT_SHIFT}")


class FirmwareTorque:
    """The generated torque running in QEMU, called like an inverse dynamics:
    ``(q, qd, qdd) -> tau`` (float64 (n,)). Each call's instruction count is appended to
    ``instructions``. Use as a context manager (QEMU is stopped on exit)."""

    def __init__(self, sources, target: str = "stm32f4", timeout: float = 30.0):
        if target not in PIL_TARGETS:
            raise TargetError(f"processor-in-the-loop runs on {', '.join(PIL_TARGETS)}; "
                              f"{target!r} is not supported yet")
        self.target = get_target(target)
        check_fits(sources, target)
        self.dof = int(next(line.split()[-1] for line in
                            sources.files["penndyn_model.h"].splitlines()
                            if line.startswith("#define PENNDYN_DOF")))
        self.instructions: list[float] = []
        self._dir = tempfile.TemporaryDirectory(prefix="penndyn-pil-")
        folder = Path(self._dir.name)
        elf = _build(sources, self.target, folder)
        path = str(folder / "uart.sock")
        self._server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._server.bind(path)
        self._server.listen(1)
        self._server.settimeout(timeout)
        self._qemu = subprocess.Popen(
            ["qemu-system-arm", "-M", self.target.machine, "-nographic", "-monitor", "none",
             "-icount", f"shift={ICOUNT_SHIFT}", "-serial", f"unix:{path}", "-kernel",
             str(elf)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            self._sock, _ = self._server.accept()
        except TimeoutError:
            self.close()
            raise ToolchainError("QEMU did not connect to the UART socket") from None
        self._sock.settimeout(timeout)
        self._reply = 4 * self.dof + 4
        if self._receive(1) != b"R":  # the firmware's receiver is on
            self.close()
            raise ToolchainError("the PIL firmware did not report ready")

    def __call__(self, q, qd, qdd) -> np.ndarray:
        frame = np.concatenate([np.ravel(q), np.ravel(qd), np.ravel(qdd)]).astype("<f4")
        if frame.size != 3 * self.dof:
            raise PenndynError(f"the firmware takes one state of {self.dof} joints")
        self._sock.sendall(frame.tobytes())
        data = self._receive(self._reply)
        tau = np.frombuffer(data[:4 * self.dof], "<f4").astype(np.float64)
        (ticks,) = struct.unpack("<I", data[4 * self.dof:])
        self.instructions.append(ticks / TICKS_PER_INSTRUCTION)
        return tau

    def _receive(self, size: int) -> bytes:
        data = b""
        while len(data) < size:
            try:
                chunk = self._sock.recv(size - len(data))
            except TimeoutError:
                raise ToolchainError("the firmware did not answer within the timeout") from None
            if not chunk:
                raise ToolchainError("QEMU closed the UART (the firmware stopped)")
            data += chunk
        return data

    def close(self) -> None:
        for thing in ("_sock", "_server"):
            if hasattr(self, thing):
                getattr(self, thing).close()
        if getattr(self, "_qemu", None) is not None:
            self._qemu.kill()
            self._qemu.wait()
            self._qemu.stdout.close()
            self._qemu.stderr.close()
            self._qemu = None
        self._dir.cleanup()

    def __enter__(self) -> FirmwareTorque:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _build(sources, target, folder: Path) -> Path:
    write_sources(sources, folder)
    for name in ("pil_cortexm.c", *START_HEADERS):
        (folder / name).write_text(_support(name))
    (folder / "image.ld").write_text(_linker_script(target))
    elf = folder / "pil.elf"
    flags = [*CROSS_FLAGS, *target.cflags]
    run_tool(["arm-none-eabi-gcc", *flags, "-nostdlib", "-nostartfiles", "-T",
              str(folder / "image.ld"), "-o", str(elf), str(folder / "pil_cortexm.c"),
              str(folder / "penndyn_model.c"), "-lgcc"], "link of the PIL firmware",
             cwd=folder)
    return elf


@dataclass
class PILResult:
    """``report`` (JSON-able figures) and the three closed-loop ``runs``."""

    report: dict[str, Any]
    runs: dict[str, SampledRun]


def pil_control(model, robot: Robot, target: str = "stm32f4", int8: bool = False,
                calibration=None, rate: float = 200.0, seconds: float = 10.0,
                seed: int = 12345, gains: Gains | None = None,
                progress: bool = False) -> PILResult:
    """Track an unseen reference (sinusoids, ``seed``) with the firmware's torque in the
    loop at ``rate`` Hz, and with the Python float64 model and the true model in the
    same sampled loop; per step the firmware's instructions, estimated cycles and
    latency against the period; deadlines missed (``report["missed_deadlines"]``)."""
    gains = gains or Gains()
    if model.config.dof != robot.dof:
        raise PenndynError(f"the model has {model.config.dof} joints, {robot.name} has "
                           f"{robot.dof}")
    sources = generate(model, int8, calibration)
    t = get_target(target)
    cost = measure(sources, t, reps=2)  # cycles per instruction of this torque
    cycles_per_instruction = (1.0 if cost.instructions is None
                              else cost.cycles / cost.instructions)
    reference = random_trajectories(robot, 1, seconds, "sinusoid", seed=seed)[0]
    runs: dict[str, SampledRun] = {}
    with FirmwareTorque(sources, target) as firmware:
        runs["firmware"] = simulate_sampled(robot, reference, seconds, rate, firmware,
                                            gains, progress=progress)
        instructions = np.array(firmware.instructions[:len(runs["firmware"].t)])
    runs["python float model"] = simulate_sampled(robot, reference, seconds, rate,
                                                  model_dynamics(model), gains)
    runs["true model"] = simulate_sampled(robot, reference, seconds, rate,
                                          true_dynamics(robot), gains)
    cycles = instructions * cycles_per_instruction
    latency_ms = 1e3 * cycles / t.clock_hz
    period_ms = 1e3 / rate
    worst = int(np.argmax(latency_ms))
    return PILResult({
        "target": target, "board": t.board, "int8": int8, "rate_hz": rate,
        "period_ms": period_ms, "seconds": seconds, "steps": int(len(instructions)),
        "channel": CHANNEL,
        "tracking_rms_rad": {k: r.tracking_rms_rad for k, r in runs.items()},
        "tracking_rms_per_joint_rad": {k: r.tracking_rms_per_joint_rad
                                       for k, r in runs.items()},
        "tracking_ratio_firmware_over_python": (runs["firmware"].tracking_rms_rad
                                                / runs["python float model"].tracking_rms_rad),
        "instructions": {"min": float(instructions.min()),
                         "median": float(np.median(instructions)),
                         "max": float(instructions.max())},
        "cycles_estimated": {"median": float(np.median(cycles)), "max": float(cycles.max()),
                             "cycles_per_instruction": cycles_per_instruction,
                             "assumptions": t.assumptions},
        "latency_ms": {"median": float(np.median(latency_ms)), "max": float(latency_ms.max())},
        "worst_step": {"index": worst, "t_s": float(runs["firmware"].t[worst]),
                       "latency_ms": float(latency_ms[worst]), "period_ms": period_ms},
        "missed_deadlines": int(np.sum(latency_ms > period_ms)),
        "per_step": {"t_s": runs["firmware"].t.tolist(),
                     "instructions": instructions.tolist(),
                     "latency_ms": latency_ms.tolist()},
    }, runs)
