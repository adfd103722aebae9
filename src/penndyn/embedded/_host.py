"""Host build of generated C (the system's gcc) and a ctypes binding to it."""

from __future__ import annotations

import ctypes
import math
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from penndyn.embedded._codegen import ENTRY, FRICTION_ENTRY, GRAVITY_ENTRY, Sources
from penndyn.errors import PenndynError

HOST_FLAGS = ("-std=c99", "-O2", "-ffp-contract=off", "-fno-strict-aliasing",
               "-fno-tree-loop-distribute-patterns", "-Wall",
              "-Wextra", "-Wno-unused-function", "-Werror")
#: The fast host build (``fast=True``): this machine's vector instructions, and sums that
#: may be reassociated so that the dot products vectorize; no finite-math assumption, so
#: NaN still propagates. Not bit-exact with the firmware's float32, within 1e-6 of it.
HOST_FAST_FLAGS = ("-std=c99", "-O3", "-march=native", "-fassociative-math",
                   "-fno-signed-zeros", "-fno-trapping-math", "-fno-strict-aliasing", "-Wall",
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

    ``HostTorque(sources, dof)(q, qd, qdd)`` takes (n,) or (B, n) arrays and returns
    float32 tau_m (N m). ``fast``: built with ``HOST_FAST_FLAGS`` (a controller's
    backend, see ``host_dynamics``) instead of the bit-exact ``HOST_FLAGS``. The shared
    library lives in a private temporary folder.
    """

    def __init__(self, sources: Sources, dof: int, fast: bool = False):
        self.dof = dof
        self._dir = tempfile.TemporaryDirectory(prefix="penndyn-host-")
        folder = Path(self._dir.name)
        write_sources(sources, folder)
        lib = folder / "libpenndyn_model.so"
        run_tool(["gcc", *(HOST_FAST_FLAGS if fast else HOST_FLAGS), "-shared", "-fPIC",
                  "-o", str(lib), str(folder / "penndyn_model.c")],
                 "host build of the generated C")
        self._lib = ctypes.CDLL(str(lib))
        fn = getattr(self._lib, ENTRY)
        ptr = ctypes.POINTER(ctypes.c_float)
        fn.argtypes = [ptr, ptr, ptr, ptr]
        fn.restype = None
        self._fn = fn
        self._latent = {}
        for name in (GRAVITY_ENTRY, FRICTION_ENTRY):
            entry = getattr(self._lib, name)
            entry.argtypes = [ptr, ptr]
            entry.restype = None
            self._latent[name] = entry
        # one state's buffers, bound once: a controller step copies into them and calls
        self._one = [np.zeros(dof, np.float32) for _ in range(4)]
        self._one_ptrs = [a.ctypes.data_as(ptr) for a in self._one]

    def one(self, q, qd, qdd) -> np.ndarray:
        """tau_m (n,) float64 of one state (each of size n): the controller's fast path."""
        a, b, c, out = self._one
        try:
            a[:] = np.ravel(q)
            b[:] = np.ravel(qd)
            c[:] = np.ravel(qdd)
        except ValueError:
            raise PenndynError(f"the generated torque takes one state of {self.dof} joints"
                               ) from None
        self._fn(*self._one_ptrs)
        return out.astype(np.float64)

    def gravity(self, q) -> np.ndarray:
        """``penndyn_gravity``: g(q) (N m), float32, (n,) or (B, n) as q."""
        return self._rows(GRAVITY_ENTRY, q)

    def friction(self, qd) -> np.ndarray:
        """``penndyn_friction``: the friction estimate f(qd) (N m), float32."""
        return self._rows(FRICTION_ENTRY, qd)

    def _rows(self, entry: str, x) -> np.ndarray:
        a = np.ascontiguousarray(np.atleast_2d(x), dtype=np.float32)
        if a.shape[1] != self.dof:
            raise PenndynError(f"the generated {entry} takes {self.dof} joints")
        out = np.zeros_like(a)
        ptr = ctypes.POINTER(ctypes.c_float)
        fn = self._latent[entry]
        for b in range(len(out)):
            fn(a[b].ctypes.data_as(ptr), out[b].ctypes.data_as(ptr))
        return out if np.ndim(x) == 2 else out[0]

    def __call__(self, q, qd, qdd) -> np.ndarray:
        arrays = [np.ascontiguousarray(np.atleast_2d(v), dtype=np.float32) for v in (q, qd, qdd)]
        if any(a.shape[1] != self.dof for a in arrays):
            raise PenndynError(f"the generated torque takes {self.dof} joints")
        out = np.zeros_like(arrays[0])
        ptr = ctypes.POINTER(ctypes.c_float)
        for b in range(len(out)):
            self._fn(*(a[b].ctypes.data_as(ptr) for a in arrays), out[b].ctypes.data_as(ptr))
        return out if np.ndim(q) == 2 else out[0]


class HostDynamics:
    """A controller's inverse dynamics (q, qd, qdd) -> tau_m (float64, same shape) through
    the fast host build. One state of shape (1, n), what the controller passes, is
    copied into float32 buffers bound to the C once (no pointer made per call); other
    shapes go through ``HostTorque``. A NaN or inf result is refused (one sum)."""

    def __init__(self, host: HostTorque):
        self.host = host
        self.dof = host.dof
        self._one = [np.zeros((1, host.dof), np.float32) for _ in range(4)]
        ptr = ctypes.POINTER(ctypes.c_float)
        self._ptrs = [a.ctypes.data_as(ptr) for a in self._one]

    def __call__(self, q, qd, qdd) -> np.ndarray:
        a, b, c, out = self._one
        shape = a.shape
        if (getattr(q, "shape", None) == shape and getattr(qd, "shape", None) == shape
                and getattr(qdd, "shape", None) == shape):
            np.copyto(a, q, casting="same_kind")
            np.copyto(b, qd, casting="same_kind")
            np.copyto(c, qdd, casting="same_kind")
            self.host._fn(*self._ptrs)
            tau = out.astype(np.float64)
        elif np.size(q) == self.dof:
            tau = self.host.one(q, qd, qdd).reshape(np.shape(q))
        else:
            tau = self.host(q, qd, qdd).astype(np.float64)
        if not math.isfinite(tau.sum()):
            raise PenndynError("the generated torque is NaN or inf for this state (a NaN "
                               "input, or a state far outside the model's range)")
        return tau
