"""Host build of generated C (the system's gcc) and a ctypes binding to it."""

from __future__ import annotations

import ctypes
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from penndyn.embedded._codegen import ENTRY, Sources
from penndyn.errors import PenndynError

HOST_FLAGS = ("-std=c99", "-O2", "-ffp-contract=off", "-fno-strict-aliasing",
               "-fno-tree-loop-distribute-patterns", "-Wall",
              "-Wextra", "-Wno-unused-function", "-Werror")


class ToolchainError(PenndynError):
    """A compiler or simulator is missing, or a build or simulation failed."""


def run_tool(cmd: list[str], what: str, timeout: float = 600, **kw) -> subprocess.CompletedProcess:
    """Run a toolchain command; a missing tool or a failure becomes a ToolchainError."""
    if shutil.which(cmd[0]) is None:
        raise ToolchainError(f"{cmd[0]} not found ({what}); install the toolchains with "
                             "scripts/install-toolchains.sh")
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)
    except subprocess.TimeoutExpired:
        raise ToolchainError(f"{what} took more than {timeout:g} s: {' '.join(cmd)}") from None
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-12:]
        raise ToolchainError(f"{what} failed (exit {proc.returncode}): {' | '.join(tail)}")
    return proc


def write_sources(sources: Sources, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in sources.files.items():
        (folder / name).write_text(text)


class HostTorque:
    """The generated torque, built with gcc for this machine and called through ctypes.

    ``HostTorque(sources)(q, qd, qdd)`` takes (n,) or (B, n) arrays and returns float32
    tau_m (N m). The shared library lives in a private temporary folder.
    """

    def __init__(self, sources: Sources, dof: int):
        self.dof = dof
        self._dir = tempfile.TemporaryDirectory(prefix="penndyn-host-")
        folder = Path(self._dir.name)
        write_sources(sources, folder)
        lib = folder / "libpenndyn_model.so"
        run_tool(["gcc", *HOST_FLAGS, "-shared", "-fPIC", "-o", str(lib),
                  str(folder / "penndyn_model.c")], "host build of the generated C")
        self._lib = ctypes.CDLL(str(lib))
        fn = getattr(self._lib, ENTRY)
        ptr = ctypes.POINTER(ctypes.c_float)
        fn.argtypes = [ptr, ptr, ptr, ptr]
        fn.restype = None
        self._fn = fn

    def __call__(self, q, qd, qdd) -> np.ndarray:
        arrays = [np.ascontiguousarray(np.atleast_2d(v), dtype=np.float32) for v in (q, qd, qdd)]
        if any(a.shape[1] != self.dof for a in arrays):
            raise PenndynError(f"the generated torque takes {self.dof} joints")
        out = np.zeros_like(arrays[0])
        ptr = ctypes.POINTER(ctypes.c_float)
        for b in range(len(out)):
            self._fn(*(a[b].ctypes.data_as(ptr) for a in arrays), out[b].ctypes.data_as(ptr))
        return out if np.ndim(q) == 2 else out[0]
