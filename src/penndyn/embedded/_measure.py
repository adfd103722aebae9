"""Cross builds and simulator runs: cycles (simavr) and instruction counts (QEMU plugin).

One inference costs ``(count(N) - count(1)) / (N - 1)`` with builds that run the torque
once and N times, so start-up and the harness cancel.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from penndyn.embedded._codegen import Sources
from penndyn.embedded._host import ToolchainError, run_tool, write_sources
from penndyn.embedded._targets import Target, TargetError, estimate_cycles, instruction_class

CROSS_FLAGS = ("-O2", "-ffp-contract=off", "-fno-strict-aliasing",
               "-fno-tree-loop-distribute-patterns", "-std=gnu99",
               "-fstack-usage")
AVR_FLASH_WINDOW = 60 * 1024  # __flash reaches the first 64 KB; beyond, __memx
#: Headers the firmware sources include (start-up, the STM32F4's USART1).
START_HEADERS = ("cortexm_start.h", "stm32f4_usart1.h")


def cache_dir() -> Path:
    root = Path(os.environ.get("PENNDYN_CACHE", Path.home() / ".cache" / "penndyn"))
    root.mkdir(parents=True, exist_ok=True)
    return root


def _support(name: str) -> str:
    return resources.files("penndyn.embedded").joinpath(f"c/{name}").read_text()


def _host_tool(source_name: str, output: str, extra: list[str], what: str) -> Path:
    """Build (once, cached by source hash) a host helper: the plugin or the simavr runner."""
    text = _support(source_name)
    digest = hashlib.sha256((text + " ".join(extra)).encode()).hexdigest()[:12]
    out = cache_dir() / f"{digest}-{output}"
    if out.exists():
        return out
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / source_name
        src.write_text(text)
        built = Path(tmp) / output
        run_tool(["gcc", "-O2", "-o", str(built), str(src), *extra], what)
        shutil.move(str(built), out)
    return out


def qemu_plugin() -> Path:
    """The instruction-counting TCG plugin, built against the installed qemu-plugin.h."""
    include = os.environ.get("QEMU_PLUGIN_INCLUDE", "/usr/local/include")
    if not (Path(include) / "qemu-plugin.h").exists():
        raise ToolchainError(f"qemu-plugin.h not found in {include}; run "
                             "scripts/install-toolchains.sh (it fetches the header of the "
                             "installed QEMU) or set QEMU_PLUGIN_INCLUDE")
    return _host_tool("insn_count_plugin.c", "libpenndyn_insn.so",
                      ["-shared", "-fPIC", f"-I{include}"], "build of the QEMU plugin")


def simavr_runner() -> Path:
    return _host_tool("simavr_cycles.c", "penndyn-simavr-cycles", ["-lsimavr", "-lelf"],
                      "build of the simavr runner (needs libsimavr-dev, libelf-dev)")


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


def _compiler(target: Target) -> str:
    return "avr-gcc" if target.toolchain == "avr" else "arm-none-eabi-gcc"


def _size_tool(target: Target) -> str:
    return "avr-size" if target.toolchain == "avr" else "arm-none-eabi-size"


def _linker_script(target: Target) -> str:
    return f"""MEMORY {{
  FLASH (rx) : ORIGIN = {target.flash_origin:#x}, LENGTH = {target.sim_flash_bytes}
  RAM (rwx) : ORIGIN = {target.ram_origin:#x}, LENGTH = {target.sim_ram_bytes}
}}
_estack = ORIGIN(RAM) + LENGTH(RAM);
SECTIONS {{
  .text : {{ KEEP(*(.vectors)) *(.text*) *(.rodata*) . = ALIGN(4); }} > FLASH
  .ARM.exidx : {{ *(.ARM.exidx*) }} > FLASH
  _sidata = LOADADDR(.data);
  .data : {{ _sdata = .; *(.data*) . = ALIGN(4); _edata = .; }} > RAM AT > FLASH
  .bss (NOLOAD) : {{ _sbss = .; *(.bss*) *(COMMON) . = ALIGN(4); _ebss = .; }} > RAM
}}
"""


def bench_inputs(dof: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (q, qd, qdd) the measurement harness evaluates, float32 (n,) each."""
    rng = np.random.default_rng(7)
    values = np.concatenate([rng.uniform(-1, 1, dof), rng.uniform(-1, 1, dof),
                             rng.uniform(-2, 2, dof)])
    values = np.array([float(f"{v:.6f}") for v in values], np.float32)
    return values[:dof], values[dof:2 * dof], values[2 * dof:]


def _inputs(dof: int) -> str:
    return ",".join(f"{float(v):.9g}f" for v in np.concatenate(bench_inputs(dof)))


def _parse_result(text: str, dof: int) -> np.ndarray | None:
    for line in reversed(text.splitlines()):
        line = line.strip()
        if len(line) == 8 * dof and all(c in "0123456789abcdef" for c in line):
            return np.frombuffer(bytes.fromhex(line), "<f4").copy()
    return None


def _model_memory(target: Target, obj: Path, su: Path) -> tuple[int, int]:
    """(flash, SRAM) bytes of the model object: code + constants; buffers + stack."""
    proc = run_tool([_size_tool(target), "-A", str(obj)], "size of the model object")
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


def compile_model(sources: Sources, target: Target, folder: Path) -> tuple[list[str], Path]:
    """Write the sources to ``folder`` and compile the model for ``target``: (the flags,
    the object)."""
    write_sources(sources, folder)
    cc = _compiler(target)
    flags = [*CROSS_FLAGS, *target.cflags]
    if target.toolchain == "avr" and sources.constant_bytes > AVR_FLASH_WINDOW:
        flags.append("-DPD_ROM_MEMX")
    obj = folder / "penndyn_model.o"
    run_tool([cc, *flags, "-c", "-o", str(obj), str(folder / "penndyn_model.c")],
             f"{cc} build of the model for {target.name}", cwd=folder)
    return flags, obj


def build_firmware(sources: Sources, target: Target, reps: int, folder: Path) -> Path:
    """Compile and link the harness with the generated torque; returns the ELF."""
    flags, obj = compile_model(sources, target, folder)
    for name in ("bench_main.c", f"start_{_start_name(target)}.c", *START_HEADERS):
        (folder / name).write_text(_support(name))
    cc = _compiler(target)
    elf = folder / f"bench{reps}.elf"
    harness = [str(folder / "bench_main.c"), str(folder / f"start_{_start_name(target)}.c")]
    defs = [f"-DPD_REPS={reps}", f"-DPD_INPUTS={_inputs(_dof(sources))}"]
    if target.toolchain == "avr":
        link = [cc, *flags, *defs, "-o", str(elf), *harness, str(obj)]
    elif target.simulator == "qemu-system":
        script = folder / "image.ld"
        script.write_text(_linker_script(target))
        link = [cc, *flags, *defs, "-nostdlib", "-nostartfiles", "-T", str(script),
                "-o", str(elf), *harness, str(obj), "-lgcc"]
    else:
        link = [cc, *flags, *defs, "-nostdlib", "-nostartfiles", "-static", "-o", str(elf),
                *harness, str(obj), "-lgcc"]
    run_tool(link, f"link of the {target.name} firmware", cwd=folder)
    return elf


def _start_name(target: Target) -> str:
    return {"simavr": "avr", "qemu-system": "cortexm", "qemu-user": "linux_arm"}[
        target.simulator]


def _dof(sources: Sources) -> int:
    for line in sources.files["penndyn_model.h"].splitlines():
        if line.startswith("#define PENNDYN_DOF"):
            return int(line.split()[-1])
    raise ValueError("no PENNDYN_DOF")


def _avr_result_address(elf: Path) -> int:
    proc = run_tool(["avr-nm", str(elf)], "avr-nm of the firmware")
    for line in proc.stdout.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[2] == "pd_result":
            return int(parts[0], 16) - 0x800000  # AVR data addresses in the ELF
    raise ToolchainError("the firmware has no pd_result symbol")


def run_firmware(elf: Path, target: Target, dof: int, timeout: float = 600
                 ) -> tuple[dict[str, float], np.ndarray | None]:
    """Counts of one simulator run ({"cycles": ...} on AVR, else instruction classes)
    and the torque the firmware computed (float32, read back from the simulator)."""
    if target.simulator == "simavr":
        proc = run_tool([str(simavr_runner()), target.machine, str(int(target.clock_hz)),
                         str(elf), str(_avr_result_address(elf)), str(4 * dof)],
                        f"simavr run on {target.name}", timeout=timeout)
        # simavr may log its own lines ("Loaded ..."): ours are the last two
        lines = proc.stdout.split("\n")
        lines = [x.strip() for x in lines if x.strip()]
        return {"cycles": float(lines[-2])}, _parse_result(lines[-1], dof)
    plugin = qemu_plugin()
    counts_file = elf.with_suffix(".counts.tsv")
    plug = f"{plugin},outfile={counts_file}"
    if target.simulator == "qemu-system":
        cmd = ["qemu-system-arm", "-M", target.machine, "-nographic", "-monitor", "none",
               "-serial", "none", "-semihosting-config", "enable=on,target=native",
               "-kernel", str(elf), "-plugin", plug]
    else:
        cmd = ["qemu-arm", "-cpu", target.machine, "-plugin", plug, str(elf)]
    proc = run_tool(cmd, f"QEMU run on {target.name}", timeout=timeout)
    if not counts_file.exists():
        raise ToolchainError(f"the QEMU plugin wrote no counts for {target.name}")
    classes: dict[str, float] = {}
    for line in counts_file.read_text().splitlines():
        count_text, _, rest = line.partition("\t")
        disassembly = rest.partition("\t")[2]
        count = float(count_text)
        name, registers = instruction_class(disassembly)
        classes[name] = classes.get(name, 0.0) + count
        if registers:
            classes["multiple_reg"] = classes.get("multiple_reg", 0.0) + count * registers
        classes["instructions"] = classes.get("instructions", 0.0) + count
    return classes, _parse_result(proc.stdout + proc.stderr, dof)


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
