"""Latency measured in the simulators: cycles (simavr) and instruction counts (QEMU plugin),
through each board's ``Simulator`` (``embedded._simulators``).

One inference costs ``(count(N) - count(1)) / (N - 1)`` with builds that run the torque
once and N times, so start-up and the harness cancel.
"""

from __future__ import annotations

import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from penndyn.embedded._codegen import Sources
from penndyn.embedded._host import ToolchainError, run_tool
from penndyn.embedded._simulators import (
    START_HEADERS,
    compile_model,
    simulator,
    support,
    toolchain,
)
from penndyn.embedded._targets import Target, TargetError, estimate_cycles


@dataclass(frozen=True)
class Measurement:
    """One torque evaluation on a target."""

    target: str
    int8: bool
    macs: int
    instructions: float | None  # per inference (QEMU), None on AVR
    cycles: float  # per inference: exact (AVR) or estimated from instruction classes
    cycles_exact: bool
    latency_ms: float
    flash_bytes: int  # the model's code and constants
    sram_bytes: int  # the model's static buffers plus its stack frames (upper bound)
    fits: bool
    classes: dict[str, float] | None
    assumptions: str
    result: list[float] | None = None  # tau_m the firmware computed on bench_inputs()

    def to_dict(self) -> dict:
        return asdict(self)


def bench_inputs(dof: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (q, qd, qdd) the measurement harness evaluates, float32 (n,) each."""
    rng = np.random.default_rng(7)
    values = np.concatenate([rng.uniform(-1, 1, dof), rng.uniform(-1, 1, dof),
                             rng.uniform(-2, 2, dof)])
    values = np.array([float(f"{v:.6f}") for v in values], np.float32)
    return values[:dof], values[dof:2 * dof], values[2 * dof:]


def _inputs(dof: int) -> str:
    return ",".join(f"{float(v):.9g}f" for v in np.concatenate(bench_inputs(dof)))


def _model_memory(target: Target, obj: Path, su: Path) -> tuple[int, int]:
    """(flash, SRAM) bytes of the model object: code + constants; buffers + stack."""
    proc = run_tool([toolchain(target).size, "-A", str(obj)], "size of the model object")
    flash = sram = 0
    for line in proc.stdout.splitlines():
        parts = line.split()
        if len(parts) < 2 or not parts[1].isdigit():
            continue
        name, size = parts[0], int(parts[1])
        if name.startswith((".text", ".rodata", ".progmem")):
            flash += size
        elif name.startswith(".data"):
            flash += size
            sram += size
        elif name.startswith((".bss", "COMMON")):
            sram += size
    stack = 0
    if su.exists():
        for line in su.read_text().splitlines():
            fields = line.split("\t")
            if len(fields) >= 2 and fields[1].strip().isdigit():
                stack += int(fields[1])
    return flash, sram + stack


def build_firmware(sources: Sources, target: Target, reps: int, folder: Path) -> Path:
    """Compile and link the harness with the generated torque; returns the ELF."""
    flags, obj = compile_model(sources, target, folder)
    sim = simulator(target)
    start = f"start_{sim.start}.c"
    for name in ("bench_main.c", start, *START_HEADERS):
        (folder / name).write_text(support(name))
    elf = folder / f"bench{reps}.elf"
    defs = [f"-DPD_REPS={reps}", f"-DPD_INPUTS={_inputs(_dof(sources))}"]
    run_tool(sim.link(target, [*flags, *defs], elf,
                      [str(folder / "bench_main.c"), str(folder / start), str(obj)], folder),
             f"link of the {target.name} firmware", cwd=folder)
    return elf


def _dof(sources: Sources) -> int:
    for line in sources.files["penndyn_model.h"].splitlines():
        if line.startswith("#define PENNDYN_DOF"):
            return int(line.split()[-1])
    raise ValueError("no PENNDYN_DOF")


def run_firmware(elf: Path, target: Target, dof: int, timeout: float = 600
                 ) -> tuple[dict[str, float], np.ndarray | None]:
    """Counts of one simulator run ({"cycles": ...} on AVR, else instruction classes)
    and the torque the firmware computed (float32, read back from the simulator)."""
    return simulator(target).run(elf, target, dof, timeout)


def measure_reps(target: Target, int8: bool) -> int:
    """The runs ``measure`` differences on ``target``: 3, fewer for the float model
    where the simulator is slow (simavr: 2)."""
    return 3 if int8 else simulator(target).float_reps


def measure(sources: Sources, target: Target, reps: int = 3,
            workdir: Path | None = None) -> Measurement:
    """Build, run once and ``reps`` times, difference; check the memories."""
    if reps < 2:
        raise ValueError("reps must be >= 2 to difference out the start-up")
    with tempfile.TemporaryDirectory(prefix=f"penndyn-{target.name}-") as tmp:
        folder = Path(workdir or tmp)
        one = build_firmware(sources, target, 1, folder)
        flash, sram = _model_memory(target, folder / "penndyn_model.o",
                                    folder / "penndyn_model.su")
        fits = flash <= target.flash_bytes and sram <= target.sram_bytes
        if target.sim_ram_bytes and sram > target.sim_ram_bytes:
            raise TargetError(
                f"the model needs {sram} bytes of SRAM; the simulated {target.machine} has "
                f"{target.sim_ram_bytes} (the {target.board} has {target.sram_bytes})")
        many = build_firmware(sources, target, reps, folder)
        dof = _dof(sources)
        (c1, r1), (cn, rn) = run_firmware(one, target, dof), run_firmware(many, target, dof)
    if r1 is None or rn is None or not np.array_equal(r1, rn):
        raise ToolchainError(f"the {target.name} firmware did not report its torque")
    per = {k: (cn.get(k, 0.0) - c1.get(k, 0.0)) / (reps - 1) for k in set(c1) | set(cn)}
    if target.cycles_exact:
        cycles, instructions, classes = per["cycles"], None, None
    else:
        instructions = per.pop("instructions")
        classes = {k: v for k, v in sorted(per.items()) if v}
        cycles = estimate_cycles(target, classes)
    return Measurement(target.name, sources.int8, sources.macs, instructions, cycles,
                       target.cycles_exact, 1e3 * cycles / target.clock_hz, flash, sram, fits,
                       classes, target.assumptions, [float(v) for v in r1])
