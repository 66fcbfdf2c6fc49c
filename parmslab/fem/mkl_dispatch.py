"""MKL's kernel choice on non-Intel CPUs: let PARDISO use the CPU's vector instructions.

MKL (2026.2, the ``mkl`` wheel that ``pypardiso`` brings) runs its generic SSE2 kernels
(``libmkl_def``) on every x86-64 CPU whose vendor is not GenuineIntel, whatever the CPU
supports. On the AMD EPYC (Zen 3, AVX2 + FMA) benchmark machine this makes the numeric
PARDISO Cholesky of the default sheet Hessian (13 224 DOFs) take 64-68 ms on one thread,
against 43-48 ms with MKL's own AVX2 kernels (and 27-35 ms against 37-55 ms on two threads;
measured 2026-12-24, alternating runs). The factorisations are most of a sheet solve, so
the whole solve is about 1.3x faster (five random samples: 27.5-30.0 s against 20.9-21.9 s),
with the same equilibria (grid z equal to 1e-12 mm).

How MKL decides: ``__detect_real_cpu`` calls the function returned by
``mkl_serv_get_cpu_true()``; when it answers 0 (not Intel) MKL stops there and loads
``libmkl_def``; otherwise it reads the CPU's feature bits (CPUID) and loads the kernels they
allow (``libmkl_avx2`` on Zen 3, ``libmkl_avx512`` on a CPU with AVX-512). The call goes
through the dynamic linker, so a small library that defines ``mkl_serv_get_cpu_true`` and is
loaded into the global symbol scope *before* MKL is resolved first. This is the widely used
workaround for MKL on AMD (the older ``MKL_DEBUG_CPU_TYPE=5`` switch no longer exists; it was
tried here and changes nothing). MKL still picks the instruction set from the CPU's own
feature bits, so it never runs an instruction the CPU lacks.

:func:`enable` (called by :mod:`parmslab.fem.linalg` before MKL is loaded) does this only on
Linux x86-64, on a CPU whose vendor is not GenuineIntel and which reports ``avx2`` and ``fma``,
and only when the library has been built (``make setup`` builds it, or
``python -m parmslab.fem.mkl --build``; it needs a C compiler). Without it
everything works as before, on the generic kernels. It is used only with the MKL releases it
was checked against (``TESTED_MKL``; ``PARMSLAB_MKL_DISPATCH=1`` forces it with another one);
``PARMSLAB_MKL_DISPATCH=0`` turns it off (MKL's own choice). :func:`kernels` says which kernel
library MKL loaded.

Examples
--------
>>> status()["reason"] in REASONS
True
"""

from __future__ import annotations

import ctypes
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

#: the library's source: a function MKL calls to ask "is this an Intel CPU?", answering yes
SOURCE = """\
/* parmslab: let MKL choose its kernels from the CPU's feature bits on non-Intel CPUs.
   Built by `python -m parmslab.fem.mkl --build`; see parmslab/fem/mkl_dispatch.py. */
static int parmslab_cpu_is_intel(void) { return 1; }
void *mkl_serv_get_cpu_true(void) { return (void *)parmslab_cpu_is_intel; }
"""
LIBNAME = "libparmslab_mkl_dispatch.so"
ENV = "PARMSLAB_MKL_DISPATCH"

REASONS = ("enabled", "disabled by PARMSLAB_MKL_DISPATCH=0", "not Linux x86-64", "Intel CPU (not needed)",
           "CPU without avx2/fma", "library not built", "MKL already loaded", "failed to load",
           "untested MKL version (PARMSLAB_MKL_DISPATCH=1 forces it)")
#: MKL releases whose dispatch this was checked against (``mkl_serv_get_cpu_true`` returns the
#: function ``__detect_real_cpu`` calls): 2026.2.2 (disassembled and measured, 2026-12-24)
TESTED_MKL = ("2026.",)

_state: dict = {"reason": None, "path": None}


def _cpuinfo() -> tuple[str, set[str]]:
    """(vendor_id, flags) of the first CPU in /proc/cpuinfo ("", empty set when unreadable)."""
    vendor, flags = "", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "vendor_id" and not vendor:
                    vendor = value.strip()
                elif key == "flags" and not flags:
                    flags = set(value.split())
                if vendor and flags:
                    break
    except OSError:
        pass
    return vendor, flags


def candidates() -> list[Path]:
    """Where the library is looked for, in order: next to the environment's MKL
    (``sys.prefix/lib``), then the user cache (``$XDG_CACHE_HOME/parmslab`` or ``~/.cache/parmslab``)."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "parmslab"
    return [Path(sys.prefix) / "lib" / LIBNAME, cache / LIBNAME]


def library_path() -> Path | None:
    """The built library, or None."""
    for p in candidates():
        if p.is_file():
            return p
    return None


def _mkl_loaded() -> bool:
    try:
        with open("/proc/self/maps") as f:
            return any("libmkl_core" in line for line in f)
    except OSError:  # pragma: no cover - not Linux
        return False


def mkl_version() -> str | None:
    """The installed ``mkl`` distribution's version (pip metadata; None when unknown), read
    without loading MKL."""
    try:
        from importlib.metadata import PackageNotFoundError, version
        return version("mkl")
    except (ImportError, PackageNotFoundError, ValueError):
        return None


def wanted() -> str | None:
    """None when this CPU and setting want the library, else the reason not to (one of ``REASONS``).

    ``PARMSLAB_MKL_DISPATCH`` unset: only with an MKL release listed in ``TESTED_MKL``;
    ``=1``: with any MKL; ``=0``: never.
    """
    setting = os.environ.get(ENV, "").strip()
    if setting == "0":
        return REASONS[1]
    if sys.platform != "linux" or platform.machine() not in ("x86_64", "AMD64"):
        return REASONS[2]
    vendor, flags = _cpuinfo()
    if vendor == "GenuineIntel":
        return REASONS[3]
    if not {"avx2", "fma"} <= flags:
        return REASONS[4]
    if setting != "1" and not (mkl_version() or "").startswith(TESTED_MKL):
        return REASONS[8]
    return None


def enable() -> bool:
    """Load the library into the global symbol scope if this machine wants it (see the module
    docstring). Call before MKL is loaded; idempotent. Returns whether it is active."""
    if _state["reason"] is not None:
        return _state["reason"] == REASONS[0]
    reason = wanted()
    path = None
    if reason is None:
        path = library_path()
        if path is None:
            reason = REASONS[5]
        elif _mkl_loaded():
            reason = REASONS[6]
        else:
            try:
                ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
                reason = REASONS[0]
            except OSError:
                reason = REASONS[7]
    _state.update(reason=reason, path=str(path) if path else None)
    return reason == REASONS[0]


def kernels() -> str | None:
    """The MKL kernel set this process loaded ("def", "avx2", "avx512", "mc3", "avx10"), or None
    before MKL's first computation (and without MKL)."""
    try:
        with open("/proc/self/maps") as f:
            names = {line.rsplit("/", 1)[-1].strip() for line in f if "libmkl_" in line}
    except OSError:  # pragma: no cover - not Linux
        return None
    for k in ("avx10", "avx512", "avx2", "mc3", "def"):
        if any(n.startswith(f"libmkl_{k}.so") for n in names):
            return k
    return None


def status() -> dict:
    """Whether the library is active and why ("reason", one of ``REASONS``; None before
    :func:`enable` ran), its path, and the MKL kernels loaded so far."""
    return {"reason": _state["reason"], "active": _state["reason"] == REASONS[0], "path": _state["path"],
            "kernels": kernels()}


def build(dest: Path | str | None = None, cc: str | None = None) -> Path:
    """Compile the library (a C compiler is needed) to ``dest`` (default: the first writable of
    :func:`candidates`) and return its path. Raises RuntimeError when there is no compiler."""
    cc = cc or os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise RuntimeError("no C compiler (cc or gcc) found: install gcc to build the MKL dispatch library")
    targets = [Path(dest)] if dest is not None else candidates()
    last = None
    for target in targets:
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory() as tmp:
                src = Path(tmp) / "mkl_dispatch.c"
                src.write_text(SOURCE)
                out = Path(tmp) / LIBNAME
                subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(out), str(src)], check=True,
                               capture_output=True, text=True)
                shutil.copyfile(out, target)
            return target
        except (OSError, subprocess.CalledProcessError) as e:
            last = e
    raise RuntimeError(f"could not build {LIBNAME}: {getattr(last, 'stderr', None) or last}")
