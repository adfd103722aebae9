"""The boards penndyn measures: cores, clocks, memories, compilers and simulators.

Cycle estimates from instruction counts use each core's published instruction timings
(ARM's technical reference manuals) with these assumptions, stated in every result:
zero flash wait states (the STM32F4's ART accelerator and the SAMD21 at one wait state
are not modelled), every branch taken (an upper bound: Cortex-M4 1 + P with P = 2,
Cortex-M0+ 2 cycles), loads not pipelined with their neighbours, no cache misses on the
ARM1176. AVR cycles are exact (simavr models the core cycle by cycle).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from penndyn.errors import PenndynError


class TargetError(PenndynError):
    """An unknown target, or a model that does not fit a target's memories."""


@dataclass(frozen=True)
class Target:
    name: str
    board: str
    core: str
    clock_hz: float
    flash_bytes: int
    sram_bytes: int
    toolchain: str  # "avr", "arm-none-eabi"
    cflags: tuple[str, ...]
    simulator: str  # "simavr", "qemu-system", "qemu-user"
    machine: str  # simavr MCU, QEMU machine or CPU
    # Memory map of the simulated machine (QEMU system emulation).
    flash_origin: int = 0
    ram_origin: int = 0x20000000
    sim_flash_bytes: int = 0
    sim_ram_bytes: int = 0
    cycles: dict[str, float] = field(default_factory=dict)  # per instruction class
    assumptions: str = ""
    # Processor in the loop: the firmware's main source (embedded/c), how a call's cost
    # is counted (``cycles``: the simavr runner's; ``systick``: SysTick ticks under QEMU's
    # -icount, at ``systick_hz``; ``plugin``: penndyn's QEMU plugin), and the channel in
    # words.
    pil_firmware: str = ""
    pil_counter: str = "plugin"
    systick_hz: float = 0.0
    pil_channel: str = ""
    # Deployable projects: PlatformIO's (platform, board), the Arduino core's
    # architecture, and whether the CMake project (STM32F4 start-up, USART1) is for it.
    platformio_board: tuple[str, str] | None = None
    arduino_arch: str | None = None
    cmake_project: bool = False
    #: the simulator counts cycles (simavr); else they are estimated from instructions
    cycles_exact: bool = False


#: QEMU's -icount shift for SysTick-counted processor-in-the-loop runs: each instruction
#: takes 2^shift ns of virtual time.
ICOUNT_SHIFT = 3
_FRAMES = "binary little-endian float32 frames (3 n in, n out"

_M0PLUS = {"alu": 1, "load": 2, "store": 2, "multiple_base": 1, "multiple_reg": 1,
           "branch": 2, "call": 3, "mul": 1, "div": 1, "fp": 1, "fdiv": 1}
_M4 = {"alu": 1, "load": 2, "store": 2, "multiple_base": 1, "multiple_reg": 1, "branch": 3,
       "call": 3, "mul": 1, "div": 12, "fp": 1, "fmac": 3, "fdiv": 14}
_ARM1176 = {"alu": 1, "load": 1, "store": 1, "multiple_base": 1, "multiple_reg": 0.5,
            "branch": 1, "call": 1, "mul": 2, "div": 1, "fp": 1, "fmac": 1, "fdiv": 15}

TARGETS: dict[str, Target] = {
    "arduino-mega": Target(
        "arduino-mega", "Arduino Mega 2560", "ATmega2560 (AVR8)", 16e6, 256 * 1024, 8 * 1024,
        "avr", ("-mmcu=atmega2560", "-Werror=addr-space-convert"), "simavr", "atmega2560",
        assumptions="exact cycles from simavr", cycles_exact=True, pil_firmware="pil_avr.c",
        pil_counter="cycles",
        pil_channel=("memory shared with penndyn's simavr runner (state written into the "
                     "firmware's RAM, tau read back); exact cycles between two marker stores"),
        platformio_board=("atmelavr", "megaatmega2560"), arduino_arch="avr"),
    "mkr1000": Target(
        "mkr1000", "Arduino MKR1000", "SAMD21 (Cortex-M0+)", 48e6, 256 * 1024, 32 * 1024,
        "arm-none-eabi", ("-mcpu=cortex-m0plus", "-mthumb", "-mfloat-abi=soft"),
        "qemu-system", "microbit", 0x0, 0x20000000, 256 * 1024, 16 * 1024, _M0PLUS,
        "Cortex-M0+ timings (single-cycle multiplier), zero wait states, branches taken; "
        "run on QEMU's micro:bit (Cortex-M0, ARMv6-M: the same instruction set)",
        pil_firmware="pil_nrf51.c",
        pil_channel=(f"the UART of QEMU's micro:bit (nRF51, Cortex-M0) on a Unix socket, "
                     f"{_FRAMES}); instructions counted by penndyn's QEMU plugin between "
                     "two markers"),
        platformio_board=("atmelsam", "mkr1000USB"), arduino_arch="samd"),
    "stm32f4": Target(
        "stm32f4", "STM32F4 (STM32F407)", "Cortex-M4F", 168e6, 1024 * 1024, 128 * 1024,
        "arm-none-eabi",
        ("-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16"),
        "qemu-system", "netduinoplus2", 0x08000000, 0x20000000, 1024 * 1024, 128 * 1024, _M4,
        "Cortex-M4 timings, zero flash wait states, branches taken (1 + P, P = 2), loads "
        "not pipelined; run on QEMU's netduinoplus2 (STM32F405)",
        pil_firmware="pil_cortexm.c", pil_counter="systick",
        systick_hz=168e6,  # QEMU's netduinoplus2 clocks the SysTick from the 168 MHz SYSCLK
        pil_channel=(f"USART1 of QEMU's netduinoplus2 on a Unix socket, {_FRAMES} and one "
                     f"uint32 of SysTick ticks); qemu -icount shift={ICOUNT_SHIFT}, "
                     "instructions from the ticks"),
        platformio_board=("ststm32", "disco_f407vg"), arduino_arch="stm32",
        cmake_project=True),
    "rpi-zero": Target(
        "rpi-zero", "Raspberry Pi Zero", "ARM1176JZF-S", 1e9, 512 * 1024 * 1024,
        512 * 1024 * 1024, "arm-none-eabi",
        ("-mcpu=arm1176jzf-s", "-marm", "-mfloat-abi=hard", "-mfpu=vfp"), "qemu-user",
        "arm1176", cycles=_ARM1176,
        assumptions="ARM1176 timings, single issue, branches predicted, no cache misses "
        "(bare-metal code, no operating system); run in qemu-arm -cpu arm1176",
        pil_firmware="pil_linux_arm.c",
        pil_channel=(f"fd 0 / fd 1 of the program in qemu-arm -cpu arm1176, {_FRAMES}); "
                     "instructions counted by penndyn's QEMU plugin between two markers")),
}


def get_target(name: str) -> Target:
    try:
        return TARGETS[name]
    except KeyError:
        raise TargetError(f"unknown target {name!r}; known targets: "
                          + ", ".join(TARGETS)) from None


_BRANCH = re.compile(r"b(l|lx|x)?(eq|ne|cs|hs|cc|lo|mi|pl|vs|vc|hi|ls|ge|lt|gt|le|al)?")


def instruction_class(disassembly: str) -> tuple[str, int]:
    """(class, registers moved) of one ARM/Thumb instruction from its disassembly."""
    parts = disassembly.strip().split(None, 1)
    if not parts:
        return "alu", 0
    mnemonic = parts[0].lower().split(".")[0]
    operands = parts[1] if len(parts) > 1 else ""
    if mnemonic in ("push", "pop") or mnemonic.startswith(("ldm", "stm", "vpush", "vpop",
                                                           "vldm", "vstm")):
        inside = operands[operands.find("{") + 1:operands.find("}")] if "{" in operands else ""
        count = 0
        for item in filter(None, (s.strip() for s in inside.split(","))):
            if "-" in item:
                lo, hi = (int(re.sub(r"\D", "", x) or 0) for x in item.split("-"))
                count += hi - lo + 1
            else:
                count += 1
        return "multiple", count
    if mnemonic.startswith(("vdiv", "vsqrt")):
        return "fdiv", 0
    if mnemonic.startswith(("vmla", "vmls", "vnmla", "vnmls", "vfma", "vfms")):
        return "fmac", 0
    if mnemonic.startswith("vldr"):
        return "load", 0
    if mnemonic.startswith("vstr"):
        return "store", 0
    if mnemonic.startswith("v"):
        return "fp", 0
    if mnemonic.startswith("ldr"):
        return "load", 0
    if mnemonic.startswith("str"):
        return "store", 0
    if mnemonic in ("cbz", "cbnz") or _BRANCH.fullmatch(mnemonic):
        return ("call" if mnemonic.startswith("bl") else "branch"), 0
    if mnemonic.startswith(("mul", "mla", "mls", "smla", "smul", "umul", "umla", "smmul",
                            "smmla", "smuad", "smusd", "smlsd", "umaal")):
        return "mul", 0
    if mnemonic in ("sdiv", "udiv"):
        return "div", 0
    return "alu", 0


def estimate_cycles(target: Target, classes: dict[str, float]) -> float:
    """Cycles from instruction-class counts (``multiple_reg``: registers moved)."""
    c = target.cycles
    total = 0.0
    for name, count in classes.items():
        if name == "multiple":
            total += count * c["multiple_base"]
        elif name == "multiple_reg":
            total += count * c["multiple_reg"]
        else:
            total += count * c.get(name, c["fp"] if name == "fmac" else 1)
    return total
