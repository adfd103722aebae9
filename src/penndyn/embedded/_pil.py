"""Processor-in-the-loop control: the plant in Python, the torque on the simulated board.

At each control period the state (3 n float32: q, qd, qdd) goes to the firmware, which
computes the feedforward torque with the generated C and sends tau (n float32) back. How,
per board (``Target.pil_channel``):

* stm32f4: USART1 of QEMU's netduinoplus2 (an STM32F405) on a Unix socket. QEMU runs with
  ``-icount shift=ICOUNT_SHIFT``, each instruction 2^shift ns of virtual time, so the
  168 MHz SysTick ticks the firmware sends after tau count instructions
  (``Target.systick_hz``).
* mkr1000: the UART of QEMU's micro:bit (nRF51, Cortex-M0: the MKR1000's ARMv6-M
  instruction set) on a Unix socket.
* rpi-zero: fd 0 and fd 1 of the program in qemu-arm (Linux user mode, ARM1176).
* arduino-mega: memory shared with penndyn's simavr runner, which writes the state into the
  firmware's RAM, runs it through one torque and reads tau back, with the cycles between
  two marker stores (exact: simavr counts AVR cycles).

On mkr1000 and rpi-zero penndyn's QEMU plugin counts the instructions between two marker
functions around the call. On the ARM boards cycles are estimated from the instructions
with the ratio of cycles to instructions of ``measure`` (the core's timings over the
instruction classes of one torque).
"""

from __future__ import annotations

import socket
import struct
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from penndyn.control import model_dynamics, true_dynamics
from penndyn.embedded._api import check_fits, generate
from penndyn.embedded._host import ToolchainError
from penndyn.embedded._measure import measure
from penndyn.embedded._simulators import qemu_plugin, simulator, symbol
from penndyn.embedded._targets import ICOUNT_SHIFT, TARGETS, TargetError, get_target
from penndyn.errors import PenndynError
from penndyn.robots import Robot
from penndyn.sim import Gains, SampledRun, random_trajectories, simulate_sampled

#: The boards with a PIL firmware (``Target.pil_firmware``).
PIL_TARGETS = tuple(name for name, t in TARGETS.items() if t.pil_firmware)


def _check_pil_target(target: str) -> None:
    if target not in TARGETS or not TARGETS[target].pil_firmware:
        boards = [name for name, t in TARGETS.items() if t.pil_firmware]
        raise TargetError(f"processor-in-the-loop runs on {', '.join(boards)}; "
                          f"{target!r} is not one of them")


class FirmwareTorque:
    """The generated torque running on a simulated board (``PIL_TARGETS``), called like an
    inverse dynamics: ``(q, qd, qdd) -> tau`` (float64 (n,)). Each call's count is appended
    to ``instructions`` (QEMU boards) or ``cycles`` (AVR, exact). Use as a context manager
    (the simulator is stopped on exit)."""

    def __init__(self, sources, target: str = "stm32f4", timeout: float = 30.0):
        _check_pil_target(target)
        self.target = get_target(target)
        check_fits(sources, target)
        self.dof = int(next(line.split()[-1] for line in
                            sources.files["penndyn_model.h"].splitlines()
                            if line.startswith("#define PENNDYN_DOF")))
        self.channel = self.target.pil_channel
        self.instructions: list[float] = []
        self.cycles: list[float] = []
        self._timeout = timeout
        self._proc: subprocess.Popen | None = None
        self._steps = None
        self._dir = tempfile.TemporaryDirectory(prefix="penndyn-pil-")
        try:
            self._start(sources, Path(self._dir.name))
        except BaseException:
            self.close()
            raise

    def _start(self, sources, folder: Path) -> None:
        t = self.target
        # bytes after tau in the reply, and how a call's count is read
        self._tail, self._count = {"systick": (4, self._count_systick),
                                   "cycles": (8, self._count_cycles),
                                   "plugin": (0, self._count_plugin)}[t.pil_counter]
        simulator(t).start_pil(self, sources, t, folder, self.dof)

    # -- the channel a simulator opens (``embedded._simulators.Channel``) -----------------
    def open_pipe(self, cmd: list[str]) -> None:
        """Run ``cmd`` with fd 0 and fd 1 on one end of a socket pair (a timeout on reads)."""
        ours, theirs = socket.socketpair()
        try:
            self._proc = subprocess.Popen(cmd, stdin=theirs.fileno(), stdout=theirs.fileno(),
                                          stderr=subprocess.PIPE)
        except FileNotFoundError:
            ours.close()
            raise ToolchainError(f"{cmd[0]} not found (processor in the loop on "
                                 f"{self.target.name})") from None
        finally:
            theirs.close()
        self._sock = ours
        self._sock.settimeout(self._timeout)

    def open_socket(self, cmd: list[str], path: str) -> None:
        """Run ``cmd``, which connects to the Unix socket ``path`` (a board's UART), and
        wait for the firmware's ready byte."""
        server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            server.bind(path)
            server.listen(1)
            server.settimeout(self._timeout)
            self._proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.PIPE)
            try:
                self._sock, _ = server.accept()
            except TimeoutError:
                raise ToolchainError("QEMU did not connect to the UART socket") from None
        finally:
            server.close()
        self._sock.settimeout(self._timeout)
        if self._receive(1) != b"R":  # the firmware's receiver is on
            raise ToolchainError("the PIL firmware did not report ready")

    def plugin(self, elf: Path, folder: Path) -> str:
        """The plugin argument counting each call between the firmware's two markers."""
        start, stop = (symbol(elf, name, self.target) & ~1
                       for name in ("pd_pil_start", "pd_pil_stop"))
        steps = folder / "steps.txt"
        steps.touch()
        self._steps = steps.open()
        return f"{qemu_plugin()},start={start:#x},stop={stop:#x},steps={steps}"

    def __call__(self, q, qd, qdd) -> np.ndarray:
        frame = np.concatenate([np.ravel(q), np.ravel(qd), np.ravel(qdd)]).astype("<f4")
        if frame.size != 3 * self.dof:
            raise PenndynError(f"the firmware takes one state of {self.dof} joints")
        self._sock.sendall(frame.tobytes())
        data = self._receive(4 * self.dof + self._tail)
        tau = np.frombuffer(data[:4 * self.dof], "<f4").astype(np.float64)
        self._count(data[4 * self.dof:])
        return tau

    def _count_systick(self, tail: bytes) -> None:
        """The SysTick ticks the firmware sent (stm32f4); under -icount, instructions."""
        ticks_per_instruction = self.target.systick_hz * 2**ICOUNT_SHIFT * 1e-9
        self.instructions.append(struct.unpack("<I", tail)[0] / ticks_per_instruction)

    def _count_cycles(self, tail: bytes) -> None:
        """The exact cycles the simavr runner sent (arduino-mega)."""
        self.cycles.append(float(struct.unpack("<Q", tail)[0]))

    def _count_plugin(self, tail: bytes) -> None:
        """The plugin's line for the call just made (written before the reply was sent)."""
        deadline = time.monotonic() + self._timeout
        line = ""
        while not line.endswith("\n"):
            line += self._steps.readline()
            if not line.endswith("\n"):
                if time.monotonic() > deadline:
                    raise ToolchainError("the QEMU plugin wrote no count for the call")
                time.sleep(1e-4)
        self.instructions.append(float(line))

    def _receive(self, size: int) -> bytes:
        data = b""
        while len(data) < size:
            try:
                chunk = self._sock.recv(size - len(data))
            except TimeoutError:
                raise ToolchainError("the firmware did not answer within the timeout") from None
            if not chunk:
                raise ToolchainError(f"the {self.target.name} simulator closed the channel "
                                     "(the firmware stopped)")
            data += chunk
        return data

    def close(self) -> None:
        if getattr(self, "_sock", None) is not None:
            self._sock.close()
            self._sock = None
        if getattr(self, "_proc", None) is not None:
            self._proc.kill()
            self._proc.wait()
            if self._proc.stderr is not None:
                self._proc.stderr.close()
            self._proc = None
        if getattr(self, "_steps", None) is not None:
            self._steps.close()
            self._steps = None
        self._dir.cleanup()

    def __enter__(self) -> FirmwareTorque:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class PILResult:
    """``report`` (JSON-able figures) and the three closed-loop ``runs``."""

    report: dict[str, Any]
    runs: dict[str, SampledRun]


class DeadlineError(TargetError):
    """A board whose torque takes longer than the control period."""


def pil_control(model, robot: Robot, target: str = "stm32f4", int8: bool = False,
                calibration=None, rate: float = 200.0, seconds: float = 10.0,
                seed: int = 12345, gains: Gains | None = None,
                progress: bool = False, allow_missed: bool = False) -> PILResult:
    """Track an unseen reference (sinusoids, ``seed``) with the firmware's torque in the
    loop at ``rate`` Hz, and with the Python float64 model and the true model in the
    same sampled loop; per step the firmware's cycles (AVR: exact; ARM: estimated from the
    instructions counted), latency against the period, and the deadlines missed
    (``report["missed_deadlines"]``). A board whose measured torque takes longer than the
    period is refused (``DeadlineError``) before the loop runs, unless ``allow_missed``."""
    gains = gains or Gains()
    if model.config.dof != robot.dof:
        raise PenndynError(f"the model has {model.config.dof} joints, {robot.name} has "
                           f"{robot.dof}")
    _check_pil_target(target)
    sources = generate(model, int8, calibration)
    t = get_target(target)
    check_fits(sources, target)
    cost = measure(sources, t, reps=2)  # the latency, and cycles per instruction (ARM)
    period_ms = 1e3 / rate
    if cost.latency_ms > period_ms and not allow_missed:
        raise DeadlineError(
            f"the {t.board} takes {cost.latency_ms:.3g} ms per torque "
            f"({cost.cycles:.0f} cycles at {t.clock_hz / 1e6:g} MHz), more than the "
            f"{period_ms:.3g} ms period at {rate:g} Hz; lower --rate or choose a smaller model")
    cycles_per_instruction = (None if cost.instructions is None
                              else cost.cycles / cost.instructions)
    reference = random_trajectories(robot, 1, seconds, "sinusoid", seed=seed)[0]
    runs: dict[str, SampledRun] = {}
    with FirmwareTorque(sources, target) as firmware:
        runs["firmware"] = simulate_sampled(robot, reference, seconds, rate, firmware,
                                            gains, progress=progress)
        steps = len(runs["firmware"].t)
        instructions = np.array(firmware.instructions[:steps])
        exact = np.array(firmware.cycles[:steps])
    runs["python float model"] = simulate_sampled(robot, reference, seconds, rate,
                                                  model_dynamics(model), gains)
    runs["true model"] = simulate_sampled(robot, reference, seconds, rate,
                                          true_dynamics(robot), gains)
    cycles = exact if cycles_per_instruction is None else instructions * cycles_per_instruction
    latency_ms = 1e3 * cycles / t.clock_hz
    worst = int(np.argmax(latency_ms))
    counted = {"min": float(instructions.min()), "median": float(np.median(instructions)),
               "max": float(instructions.max())} if instructions.size else None
    return PILResult({
        "target": target, "board": t.board, "int8": int8, "rate_hz": rate,
        "period_ms": period_ms, "seconds": seconds, "steps": steps,
        "channel": get_target(target).pil_channel,
        "tracking_rms_rad": {k: r.tracking_rms_rad for k, r in runs.items()},
        "tracking_rms_per_joint_rad": {k: r.tracking_rms_per_joint_rad
                                       for k, r in runs.items()},
        "tracking_ratio_firmware_over_python": (runs["firmware"].tracking_rms_rad
                                                / runs["python float model"].tracking_rms_rad),
        "instructions": counted,
        "cycles": {"exact": cycles_per_instruction is None,
                   "min": float(cycles.min()), "median": float(np.median(cycles)),
                   "max": float(cycles.max()),
                   "cycles_per_instruction": cycles_per_instruction,
                   "assumptions": t.assumptions},
        "latency_ms": {"median": float(np.median(latency_ms)), "max": float(latency_ms.max())},
        "worst_step": {"index": worst, "t_s": float(runs["firmware"].t[worst]),
                       "latency_ms": float(latency_ms[worst]), "period_ms": period_ms},
        "missed_deadlines": int(np.sum(latency_ms > period_ms)),
        "per_step": {"t_s": runs["firmware"].t.tolist(),
                     **({"instructions": instructions.tolist()} if instructions.size else {}),
                     "cycles": cycles.tolist(),
                     "latency_ms": latency_ms.tolist()},
    }, runs)
