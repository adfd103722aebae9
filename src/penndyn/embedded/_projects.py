"""Deployable projects around the generated C: an Arduino library, a PlatformIO library
and a CMake project for the STM32F4 (arm-none-eabi) that runs in QEMU's netduinoplus2.

``project_files(fmt, sources, target, info)`` returns the files (path -> text) of a format;
``export`` writes them into its output folder as one unit. Each has a README that says how
to build, flash and call it, with the measured latency and memory when the simulators
were there to measure them.
"""

from __future__ import annotations

import io
import json
import zipfile
from typing import Any

import numpy as np

from penndyn.embedded._codegen import Sources
from penndyn.embedded._simulators import START_HEADERS, support
from penndyn.embedded._targets import TARGETS
from penndyn.errors import PenndynError

FORMATS = ("files", "arduino", "platformio", "cmake")
LIBRARY = "penndyn_model"
#: Formats and the targets each is for: those whose ``Target`` names what the format needs.
FORMAT_TARGETS = {
    "arduino": tuple(n for n, t in TARGETS.items() if t.arduino_arch),
    "platformio": tuple(n for n, t in TARGETS.items() if t.platformio_board),
    "cmake": tuple(n for n, t in TARGETS.items() if t.cmake_project),
}


def check_format(fmt: str, target: str) -> None:
    if fmt not in FORMATS:
        raise PenndynError(f"unknown format {fmt!r}; use {', '.join(FORMATS)} (or onnx)")
    allowed = FORMAT_TARGETS.get(fmt)
    if allowed is not None and target not in allowed:
        raise PenndynError(f"--format {fmt} is for {', '.join(allowed)}, not {target}")


def project_files(fmt: str, sources: Sources, target: str, info: dict[str, Any]
                  ) -> dict[str, bytes]:
    """The files of ``fmt`` (relative path -> bytes)."""
    c_files = {name: text.encode() for name, text in sources.files.items()}
    if fmt == "files":
        return c_files
    if fmt == "arduino":
        return _arduino(c_files, info)
    if fmt == "platformio":
        return _platformio(c_files, target, info)
    return _cmake(c_files, info)


def _measured(info: dict[str, Any]) -> str:
    m = info.get("measured")
    if not m:
        why = info.get("measured_note", "the simulators were not installed")
        return f"Not measured at export ({why}); run `penndyn latency` to measure it."
    how = ("cycles counted exactly by simavr" if m["cycles_exact"] else
           "instructions counted in QEMU, cycles estimated from the core's timings")
    return (f"Measured at export on the simulated {m['target']}: {m['latency_ms']:.3f} ms per "
            f"torque ({m['cycles']:.0f} cycles, {how}); {m['flash_bytes']} bytes of flash and "
            f"{m['sram_bytes']} bytes of SRAM (buffers and stack) for the model.")


def _call_text(dof: int) -> str:
    return f"""```c
#include "penndyn_model.h"
float q[PENNDYN_DOF], qd[PENNDYN_DOF], qdd[PENNDYN_DOF], tau[PENNDYN_DOF];
/* rad, rad/s, rad/s^2 in; N m out */
penndyn_torque(q, qd, qdd, tau);   /* the whole torque (computed-torque feedforward) */
penndyn_gravity(q, tau);           /* g(q): gravity compensation */
penndyn_friction(qd, tau);         /* f(qd): the friction estimate (compensate with -f) */
```
PENNDYN_DOF is {dof}. The three functions share static buffers: call them from one
context at a time (not from an interrupt while the main loop is inside one)."""


def _summary(info: dict[str, Any]) -> str:
    return (f"{'int8' if info['int8'] else 'float32'} {info['model']['kind']} torque of "
            f"{info['dof']} joints for the {info['target']}: {info['macs']} multiply-"
            f"accumulates, {info['constant_bytes']} bytes of constants, "
            f"{info['buffer_bytes']} bytes of work buffers.")


# -- Arduino ---------------------------------------------------------------------------------
def _sketch(dof: int) -> str:
    return f"""// Reads q, qd, qdd ({3 * dof} numbers, separated by spaces or commas) from the
// serial port, prints tau (N m) and the microseconds the torque took.
#include <penndyn_model.h>

static float q[PENNDYN_DOF], qd[PENNDYN_DOF], qdd[PENNDYN_DOF], tau[PENNDYN_DOF];

void setup() {{
  Serial.begin(115200);
  Serial.println("penndyn: send q, qd, qdd ({3 * dof} numbers)");
}}

void loop() {{
  if (Serial.available() <= 0) return;
  for (int i = 0; i < PENNDYN_DOF; ++i) q[i] = Serial.parseFloat();
  for (int i = 0; i < PENNDYN_DOF; ++i) qd[i] = Serial.parseFloat();
  for (int i = 0; i < PENNDYN_DOF; ++i) qdd[i] = Serial.parseFloat();
  unsigned long start = micros();
  penndyn_torque(q, qd, qdd, tau);
  unsigned long took = micros() - start;
  Serial.print("tau");
  for (int i = 0; i < PENNDYN_DOF; ++i) {{ Serial.print(' '); Serial.print(tau[i], 6); }}
  Serial.print("  us ");
  Serial.println(took);
}}
"""


def _arduino(c_files: dict[str, bytes], info: dict[str, Any]) -> dict[str, bytes]:
    dof = info["dof"]
    files = {f"src/{name}": data for name, data in c_files.items()}
    arch = TARGETS[info["target"]].arduino_arch
    files["library.properties"] = "\n".join([
        f"name={LIBRARY}", "version=1.0.0", "author=penndyn", "maintainer=penndyn",
        f"sentence=The learned Lagrangian torque of a {dof}-DoF arm (penndyn).",
        "paragraph=Generated C99, no malloc, no libc: penndyn_torque, penndyn_gravity, "
        "penndyn_friction.",
        "category=Device Control", "url=https://pypi.org/project/penndyn/",
        f"architectures={arch}", f"includes={LIBRARY}.h", ""]).encode()
    files[f"examples/{LIBRARY}_serial/{LIBRARY}_serial.ino"] = _sketch(dof).encode()
    files["README.md"] = f"""# {LIBRARY}: an Arduino library

{_summary(info)}

## Install
Arduino IDE: Sketch > Include Library > Add .ZIP Library..., and pick
`extras/{LIBRARY}.zip`; or copy this folder into your `Arduino/libraries/`. Arduino CLI:
`arduino-cli lib install --zip-path extras/{LIBRARY}.zip` (needs
`arduino-cli config set library.enable_unsafe_install true`).

## Build and flash the example
File > Examples > {LIBRARY} > {LIBRARY}_serial, then Upload; or
`arduino-cli compile --upload -b arduino:avr:mega -p PORT examples/{LIBRARY}_serial`. Open
the serial monitor at 115200 baud and send {3 * dof} numbers (q, qd, qdd).

## Call it
{_call_text(dof)}

## Latency and memory
{_measured(info)}

Tested by penndyn: the library's C compiles with avr-gcc and arm-none-eabi-gcc, and the
sketch with avr-g++ against a declaration-only stub of the Arduino API (not the core).
""".encode()
    files[f"extras/{LIBRARY}.zip"] = _zip({f"{LIBRARY}/{k}": v for k, v in files.items()})
    return files


def _zip(files: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as z:
        for name in sorted(files):
            entry = zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0))  # reproducible
            entry.external_attr = 0o644 << 16
            z.writestr(entry, files[name], zipfile.ZIP_DEFLATED)
    return buffer.getvalue()


# -- PlatformIO ------------------------------------------------------------------------------
def _platformio(c_files: dict[str, bytes], target: str, info: dict[str, Any]
                ) -> dict[str, bytes]:
    dof = info["dof"]
    platform, board = TARGETS[target].platformio_board
    files = {f"src/{name}": data for name, data in c_files.items()}
    files["library.json"] = (json.dumps({
        "name": LIBRARY, "version": "1.0.0",
        "description": f"The learned Lagrangian torque of a {dof}-DoF arm (penndyn)",
        "keywords": ["robotics", "dynamics", "control"], "frameworks": "*",
        "platforms": "*", "build": {"flags": ["-ffp-contract=off", "-fno-strict-aliasing"]},
        "examples": [{"name": "serial", "base": "examples/serial", "files": ["platformio.ini",
                                                                             "src/main.cpp"]}],
    }, indent=2) + "\n").encode()
    files["examples/serial/platformio.ini"] = "\n".join([
        f"[env:{board}]", f"platform = {platform}", f"board = {board}",
        "framework = arduino", "monitor_speed = 115200",
        "lib_extra_dirs = ../../..", f"lib_deps = {LIBRARY}", ""]).encode()
    files["examples/serial/src/main.cpp"] = ("#include <Arduino.h>\n"
                                             + _sketch(dof)).encode()
    files["README.md"] = f"""# {LIBRARY}: a PlatformIO library

{_summary(info)}

## Build and flash the example
`cd examples/serial && pio run -t upload && pio device monitor` (board `{board}` of
`{platform}`; change it in `platformio.ini`). In your own project, add this folder to
`lib_extra_dirs` or `lib_deps = file://PATH`.

## Call it
{_call_text(dof)}

## Latency and memory
{_measured(info)}

Tested by penndyn: the library's C compiles with the board's cross compiler; PlatformIO
itself is not installed in its tests.
""".encode()
    return files


# -- CMake (STM32F4) -------------------------------------------------------------------------
CMAKE_LISTS = """cmake_minimum_required(VERSION 3.16)
set(CMAKE_TOOLCHAIN_FILE ${CMAKE_CURRENT_LIST_DIR}/arm-none-eabi.cmake CACHE FILEPATH "")
project(penndyn_demo C)
option(PENNDYN_QEMU "end with a semihosting exit (to run in QEMU's netduinoplus2)" OFF)
set(CPU -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16)
add_executable(penndyn_demo main.c startup.c src/penndyn_model.c)
target_include_directories(penndyn_demo PRIVATE src)
target_compile_options(penndyn_demo PRIVATE ${CPU} -O2 -std=gnu99 -ffp-contract=off
  -fno-strict-aliasing -fno-tree-loop-distribute-patterns -Wall -Wextra -Wno-unused-function)
if(PENNDYN_QEMU)
  target_compile_definitions(penndyn_demo PRIVATE PD_QEMU=1)
endif()
target_link_options(penndyn_demo PRIVATE ${CPU} -nostdlib -nostartfiles
  -T ${CMAKE_CURRENT_LIST_DIR}/stm32f4.ld -Wl,--gc-sections)
target_link_libraries(penndyn_demo PRIVATE gcc)
add_custom_command(TARGET penndyn_demo POST_BUILD
  COMMAND ${CMAKE_OBJCOPY} -O binary penndyn_demo penndyn_demo.bin
  COMMENT "penndyn_demo.bin for st-flash")
"""

TOOLCHAIN = """set(CMAKE_SYSTEM_NAME Generic)
set(CMAKE_SYSTEM_PROCESSOR arm)
set(CMAKE_C_COMPILER arm-none-eabi-gcc)
set(CMAKE_OBJCOPY arm-none-eabi-objcopy)
set(CMAKE_TRY_COMPILE_TARGET_TYPE STATIC_LIBRARY)
"""

LINKER = """/* STM32F407: 1 MB flash at 0x08000000, 112 + 16 KB SRAM at 0x20000000. */
MEMORY {
  FLASH (rx) : ORIGIN = 0x08000000, LENGTH = 1024K
  RAM (rwx) : ORIGIN = 0x20000000, LENGTH = 128K
}
_estack = ORIGIN(RAM) + LENGTH(RAM);
SECTIONS {
  .text : { KEEP(*(.vectors)) *(.text*) *(.rodata*) . = ALIGN(4); } > FLASH
  .ARM.exidx : { *(.ARM.exidx*) } > FLASH
  _sidata = LOADADDR(.data);
  .data : { _sdata = .; *(.data*) . = ALIGN(4); _edata = .; } > RAM AT > FLASH
  .bss (NOLOAD) : { _sbss = .; *(.bss*) *(COMMON) . = ALIGN(4); _ebss = .; } > RAM
}
"""

STARTUP = """/* STM32F4 start-up (cortexm_start.h: .data/.bss, FPU, vectors), then main(). */
#include "cortexm_start.h"
int main(void);

void pd_reset(void) {
    pd_start_memory();
    main();
    for (;;) {}
}
"""

MAIN = """/* The torque of one test state, printed over USART1 (stm32f4_usart1.h: PA9,
   115200 baud at the reset clock, HSI 16 MHz) and timed with the DWT cycle counter.
   QEMU models no DWT: there the count reads 0. */
#include <stdint.h>
#include "penndyn_model.h"

#include "stm32f4_usart1.h"
#define DEMCR PD_REG(0xE000EDFCu)
#define DWT_CTRL PD_REG(0xE0001000u)
#define DWT_CYCCNT PD_REG(0xE0001004u)

static const float q[PENNDYN_DOF] = {@Q@};
static const float qd[PENNDYN_DOF] = {@QD@};
static const float qdd[PENNDYN_DOF] = {@QDD@};
static float tau[PENNDYN_DOF];

static void put(char c) { pd_usart1_put((uint8_t)c); }

static void puts_(const char *s) { while (*s) put(*s++); }

static void put_hex(uint32_t v) {
    for (int i = 7; i >= 0; --i) put("0123456789abcdef"[(v >> (4 * i)) & 0xFu]);
}

static void put_uint(uint32_t v) {
    char digits[10];
    int n = 0;
    do { digits[n++] = (char)('0' + v % 10u); v /= 10u; } while (v);
    while (n) put(digits[--n]);
}

static void put_float(float x) { /* sign, 6 decimals: enough to read; the hex is exact */
    if (x < 0) { put('-'); x = -x; }
    uint32_t whole = (uint32_t)x;
    put_uint(whole);
    put('.');
    uint32_t frac = (uint32_t)((x - (float)whole) * 1e6f + 0.5f);
    if (frac >= 1000000u) frac = 999999u;
    for (uint32_t d = 100000u; d; d /= 10u) put((char)('0' + frac / d % 10u));
}

#ifdef PD_QEMU
static void pd_exit(void) { /* semihosting SYS_EXIT, ADP_Stopped_ApplicationExit */
    __asm__ volatile("movs r0, #0x18\\n\\tldr r1, =0x20026\\n\\tbkpt 0xab" ::: "r0", "r1");
}
#endif

int main(void) {
    pd_usart1_init();
    DEMCR |= 1u << 24;   /* TRCENA */
    DWT_CYCCNT = 0;
    DWT_CTRL |= 1u;      /* CYCCNTENA */
    uint32_t start = DWT_CYCCNT;
    penndyn_torque(q, qd, qdd, tau);
    uint32_t cycles = DWT_CYCCNT - start;
    for (int i = 0; i < PENNDYN_DOF; ++i) {
        union { float f; uint32_t u; } bits = {tau[i]};
        puts_("tau ");
        put_uint((uint32_t)i);
        puts_(" 0x");
        put_hex(bits.u);
        puts_(" ");
        put_float(tau[i]);
        puts_("\\r\\n");
    }
    puts_("cycles ");
    put_uint(cycles);
    puts_("\\r\\n");
#ifdef PD_QEMU
    pd_exit();
#endif
    return 0;
}
"""


def test_state(dof: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (q, qd, qdd) the CMake project's main evaluates, float32 (n,) each."""
    rng = np.random.default_rng(11)
    values = np.round(np.concatenate([rng.uniform(-1, 1, dof), rng.uniform(-1, 1, dof),
                                      rng.uniform(-2, 2, dof)]), 4).astype(np.float32)
    return values[:dof], values[dof:2 * dof], values[2 * dof:]


def _cmake(c_files: dict[str, bytes], info: dict[str, Any]) -> dict[str, bytes]:
    dof = info["dof"]
    q, qd, qdd = test_state(dof)
    main = MAIN
    for key, values in (("@Q@", q), ("@QD@", qd), ("@QDD@", qdd)):
        main = main.replace(key, ", ".join(f"{float(v):.9g}f" for v in values))
    files = {f"src/{name}": data for name, data in c_files.items()}
    files.update({"CMakeLists.txt": CMAKE_LISTS.encode(), "arm-none-eabi.cmake":
                  TOOLCHAIN.encode(), "stm32f4.ld": LINKER.encode(),
                  "startup.c": STARTUP.encode(), "main.c": main.encode(),
                  **{name: support(name).encode() for name in START_HEADERS}})
    files["README.md"] = f"""# penndyn_demo: the model on an STM32F4 (CMake, arm-none-eabi)

{_summary(info)}

## Build
```
cmake -S . -B build && cmake --build build
```
needs `cmake` and `arm-none-eabi-gcc` (the toolchain file is `arm-none-eabi.cmake`).
`main.c` computes the torque of one test state, prints it over USART1 (PA9, 115200 baud)
as hex (exact) and decimal, and the DWT cycle count of the call.

## Run in QEMU
```
cmake -S . -B build-qemu -DPENNDYN_QEMU=ON && cmake --build build-qemu
qemu-system-arm -M netduinoplus2 -nographic -monitor none -serial stdio \\
  -semihosting-config enable=on,target=native -kernel build-qemu/penndyn_demo
```
QEMU models no DWT counter: the cycle count reads 0 there (on the board it is the
latency in cycles at the clock you configure; the reset clock is HSI 16 MHz).

## Flash
`st-flash write build/penndyn_demo.bin 0x08000000` (or `openocd -f board/stm32f4discovery.cfg
-c "program build/penndyn_demo verify reset exit"`).

## Call it
{_call_text(dof)}

## Latency and memory
{_measured(info)}
""".encode()
    return files
