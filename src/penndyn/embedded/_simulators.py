"""How each simulator builds, runs and talks to a board's firmware: the ``Simulator``
protocol and its three kinds (simavr, QEMU system emulation, QEMU Linux user mode), and
the cross toolchains (``TOOLCHAINS``).

A board (``Target``) names its simulator and toolchain; everything that differs between
boards beyond that is data on the ``Target`` (machine, memory map, the PIL firmware and
how it counts). ``measure`` and the processor-in-the-loop runner ask ``simulator(target)``
and never branch on board or simulator names, so a new board of a known simulator is a
``Target``, and a new simulator one class here.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from penndyn.embedded._codegen import Sources
from penndyn.embedded._host import ToolchainError, run_tool, write_sources
from penndyn.embedded._targets import ICOUNT_SHIFT, Target, instruction_class

CROSS_FLAGS = ("-O2", "-ffp-contract=off", "-fno-strict-aliasing",
               "-fno-tree-loop-distribute-patterns", "-std=gnu99",
               "-fstack-usage")
#: Headers the firmware sources include (start-up, the STM32F4's USART1).
START_HEADERS = ("cortexm_start.h", "stm32f4_usart1.h")


@dataclass(frozen=True)
class Toolchain:
    """A cross toolchain: compiler, size and symbol tools; ``data_offset``: where its
    ELF files put data addresses (AVR: 0x800000); ``flash_window``: constants beyond it
    need ``-DPD_ROM_MEMX`` (AVR's __flash reaches 64 KB); ``max_array_bytes``: its
    largest object (avr-gcc: 32 KB)."""

    cc: str
    size: str
    nm: str
    data_offset: int = 0
    flash_window: int | None = None
    max_array_bytes: int | None = None


TOOLCHAINS = {
    "avr": Toolchain("avr-gcc", "avr-size", "avr-nm", 0x800000, 60 * 1024, 32767),
    "arm-none-eabi": Toolchain("arm-none-eabi-gcc", "arm-none-eabi-size", "arm-none-eabi-nm"),
}


def toolchain(target: Target) -> Toolchain:
    return TOOLCHAINS[target.toolchain]


def cache_dir() -> Path:
    root = Path(os.environ.get("PENNDYN_CACHE", Path.home() / ".cache" / "penndyn"))
    root.mkdir(parents=True, exist_ok=True)
    return root


def support(name: str) -> str:
    """A C source or header shipped in ``embedded/c``."""
    return resources.files("penndyn.embedded").joinpath(f"c/{name}").read_text()


def host_tool(source_name: str, output: str, extra: list[str], what: str) -> Path:
    """Build (once, cached by source hash) a host helper: the plugin or the simavr runner."""
    text = support(source_name)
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
    return host_tool("insn_count_plugin.c", "libpenndyn_insn.so",
                     ["-shared", "-fPIC", f"-I{include}"], "build of the QEMU plugin")


def linker_script(target: Target) -> str:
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


def compile_model(sources: Sources, target: Target, folder: Path) -> tuple[list[str], Path]:
    """Write the sources to ``folder`` and compile the model for ``target``: (the flags,
    the object)."""
    write_sources(sources, folder)
    tools = toolchain(target)
    flags = [*CROSS_FLAGS, *target.cflags]
    if tools.flash_window is not None and sources.constant_bytes > tools.flash_window:
        flags.append("-DPD_ROM_MEMX")
    obj = folder / "penndyn_model.o"
    run_tool([tools.cc, *flags, "-c", "-o", str(obj), str(folder / "penndyn_model.c")],
             f"{tools.cc} build of the model for {target.name}", cwd=folder)
    return flags, obj


def symbol(elf: Path, name: str, target: Target) -> int:
    """The address of ``name`` in ``elf`` (data addresses without the toolchain's
    offset)."""
    tools = toolchain(target)
    for line in run_tool([tools.nm, str(elf)], f"{tools.nm} of the firmware").stdout.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[2] == name:
            return int(parts[0], 16)
    raise ToolchainError(f"the firmware has no {name} symbol")


def parse_result(text: str, dof: int) -> np.ndarray | None:
    """The torque a firmware printed as hex float32, from its last such line."""
    for line in reversed(text.splitlines()):
        line = line.strip()
        if len(line) == 8 * dof and all(c in "0123456789abcdef" for c in line):
            return np.frombuffer(bytes.fromhex(line), "<f4").copy()
    return None


class Channel(Protocol):
    """What a processor-in-the-loop runner offers a simulator to talk over."""

    def open_pipe(self, cmd: list[str]) -> None:
        """Run ``cmd`` with its fd 0 and fd 1 as the channel."""

    def open_socket(self, cmd: list[str], path: str) -> None:
        """Run ``cmd``, which connects to the Unix socket ``path``, as the channel."""

    def plugin(self, elf: Path, folder: Path) -> str:
        """The QEMU plugin argument that counts the instructions of each call."""


class Simulator(Protocol):
    """A simulator kind: how a benchmark harness is linked and run on it, and how the
    PIL firmware is built and started on it."""

    #: the harness's start-up source, ``start_<start>.c``
    start: str
    #: runs of the float model on it (the fewer, the slower it simulates)
    float_reps: int

    def link(self, target: Target, flags: list[str], elf: Path, inputs: list[str],
             folder: Path) -> list[str]:
        """The link command of a firmware from ``inputs`` (sources and objects)."""

    def run(self, elf: Path, target: Target, dof: int, timeout: float
            ) -> tuple[dict[str, float], np.ndarray | None]:
        """Counts of one run ({"cycles": ...} where exact, else instruction classes with
        their total under "instructions") and the torque the firmware computed."""

    def start_pil(self, channel: Channel, sources: Sources, target: Target, folder: Path,
                  dof: int) -> None:
        """Build the PIL firmware of ``target`` and open it on ``channel``."""


def _link_pil(sources: Sources, target: Target, folder: Path, extra: tuple[str, ...] = ()
              ) -> Path:
    """The PIL firmware: the model and ``target.pil_firmware`` (with its headers)."""
    flags, obj = compile_model(sources, target, folder)
    for name in (target.pil_firmware, "pil_markers.h", "nrf51_uart.h", *START_HEADERS):
        (folder / name).write_text(support(name))
    elf = folder / "pil.elf"
    sim = simulator(target)
    run_tool(sim.link(target, [*flags, *extra], elf, [str(folder / target.pil_firmware),
                                                       str(obj)], folder),
             "link of the PIL firmware", cwd=folder)
    return elf


def _counts(counts_file: Path, target: Target) -> dict[str, float]:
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
    return classes


class Simavr:
    """AVR boards in simavr: exact cycles, read back by penndyn's runners."""

    start = "avr"
    float_reps = 2

    def link(self, target, flags, elf, inputs, folder):
        return [toolchain(target).cc, *flags, "-o", str(elf), *inputs]

    def run(self, elf, target, dof, timeout):
        tools = toolchain(target)
        result = symbol(elf, "pd_result", target) - tools.data_offset
        proc = run_tool([str(simavr_runner()), target.machine, str(int(target.clock_hz)),
                         str(elf), str(result), str(4 * dof)],
                        f"simavr run on {target.name}", timeout=timeout)
        # simavr may log its own lines ("Loaded ..."): ours are the last two
        lines = [x.strip() for x in proc.stdout.split("\n") if x.strip()]
        return {"cycles": float(lines[-2])}, parse_result(lines[-1], dof)

    def start_pil(self, channel, sources, target, folder, dof):
        elf = _link_pil(sources, target, folder)
        offset = toolchain(target).data_offset
        mark = symbol(elf, "pd_pil_mark", target) - offset
        io = symbol(elf, "pd_pil_io", target) - offset
        channel.open_pipe([str(simavr_pil()), target.machine, str(int(target.clock_hz)),
                           str(elf), str(mark), str(io), str(dof)])


class QemuSystem:
    """Microcontrollers in QEMU's system emulation (semihosting for the benchmark, a
    UART on a Unix socket for the PIL); instructions counted by penndyn's plugin, or by
    the SysTick under -icount where the target counts so."""

    start = "cortexm"
    float_reps = 3

    def link(self, target, flags, elf, inputs, folder):
        script = folder / "image.ld"
        script.write_text(linker_script(target))
        return [toolchain(target).cc, *flags, "-nostdlib", "-nostartfiles", "-T", str(script),
                "-o", str(elf), *inputs, "-lgcc"]

    def run(self, elf, target, dof, timeout):
        counts_file = elf.with_suffix(".counts.tsv")
        cmd = ["qemu-system-arm", "-M", target.machine, "-nographic", "-monitor", "none",
               "-serial", "none", "-semihosting-config", "enable=on,target=native",
               "-kernel", str(elf), "-plugin", f"{qemu_plugin()},outfile={counts_file}"]
        proc = run_tool(cmd, f"QEMU run on {target.name}", timeout=timeout)
        return _counts(counts_file, target), parse_result(proc.stdout + proc.stderr, dof)

    def start_pil(self, channel, sources, target, folder, dof):
        elf = _link_pil(sources, target, folder)
        extra = (["-icount", f"shift={ICOUNT_SHIFT}"] if target.pil_counter == "systick"
                 else ["-plugin", channel.plugin(elf, folder)])
        path = str(folder / "uart.sock")
        channel.open_socket(["qemu-system-arm", "-M", target.machine, "-nographic",
                             "-monitor", "none", *extra, "-serial", f"unix:{path}",
                             "-kernel", str(elf)], path)


class QemuUser:
    """An ARM Linux board in qemu-arm (user mode), the program statically linked without
    an operating system's libraries; instructions counted by penndyn's plugin."""

    start = "linux_arm"
    float_reps = 3

    def link(self, target, flags, elf, inputs, folder):
        return [toolchain(target).cc, *flags, "-nostdlib", "-nostartfiles", "-static", "-o",
                str(elf), *inputs, "-lgcc"]

    def run(self, elf, target, dof, timeout):
        counts_file = elf.with_suffix(".counts.tsv")
        cmd = ["qemu-arm", "-cpu", target.machine, "-plugin",
               f"{qemu_plugin()},outfile={counts_file}", str(elf)]
        proc = run_tool(cmd, f"QEMU run on {target.name}", timeout=timeout)
        return _counts(counts_file, target), parse_result(proc.stdout + proc.stderr, dof)

    def start_pil(self, channel, sources, target, folder, dof):
        elf = _link_pil(sources, target, folder)
        channel.open_pipe(["qemu-arm", "-cpu", target.machine, "-plugin",
                           channel.plugin(elf, folder), str(elf)])


def simavr_runner() -> Path:
    return host_tool("simavr_cycles.c", "penndyn-simavr-cycles", ["-lsimavr", "-lelf"],
                     "build of the simavr runner (needs libsimavr-dev, libelf-dev)")


def simavr_pil() -> Path:
    return host_tool("simavr_pil.c", "penndyn-simavr-pil", ["-lsimavr", "-lelf"],
                     "build of the simavr PIL runner (needs libsimavr-dev, libelf-dev)")


#: Every simulator kind a ``Target.simulator`` may name.
SIMULATORS: dict[str, Any] = {"simavr": Simavr(), "qemu-system": QemuSystem(),
                              "qemu-user": QemuUser()}


def simulator(target: Target) -> Simulator:
    return SIMULATORS[target.simulator]

