"""Command line of :mod:`parmslab.fem.mkl_dispatch`: ``python -m parmslab.fem.mkl [--build]``.

Without arguments: whether the MKL dispatch library is active here and which MKL kernels
PARDISO runs on. ``--build`` compiles the library when this CPU wants it (non-Intel x86-64 with
AVX2 and FMA) and it is missing; ``make setup`` runs it.
"""

from __future__ import annotations

from ..checks import cli
from . import mkl_dispatch as md


@cli("python -m parmslab.fem.mkl")
def main(argv: list[str] | None = None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="python -m parmslab.fem.mkl",
                                description="MKL's kernel choice on non-Intel CPUs (parmslab.fem.mkl_dispatch).")
    p.add_argument("--build", action="store_true", help="compile the library if this CPU wants it and it is missing")
    p.add_argument("--force", action="store_true", help="with --build: compile even if present or not wanted here")
    a = p.parse_args(argv)
    if a.build:
        why = md.wanted()
        if a.force or (why is None and md.library_path() is None):
            try:
                print(f"built {md.build()}")
            except RuntimeError as e:
                print(f"mkl_dispatch: {e} (PARDISO keeps MKL's generic kernels)")
        elif why is not None:
            print(f"mkl_dispatch: not needed here ({why})")
        else:
            print(f"mkl_dispatch: present at {md.library_path()}")
        return 0
    from .linalg import solver_info
    solver_info()                                # loads MKL's kernels (PARDISO's first factorisation)
    s = md.status()
    print(f"MKL dispatch library: {s['reason']}" + (f" ({s['path']})" if s["path"] else "")
          + f"; MKL kernels loaded: {s['kernels']}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
