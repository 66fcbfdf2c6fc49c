"""Run the benchmarks and write docs/benchmarks.md.

    python benchmarks/run.py            # every benchmarks/bench_*.py
    python benchmarks/run.py fem circuit
    python benchmarks/run.py --assemble   # only rebuild docs/benchmarks.md from the sections

Each ``benchmarks/bench_<area>.py`` defines ``run() -> str`` returning a Markdown
section (a ``## <Area>`` heading, then tables). The section is kept in
``docs/benchmarks/<area>.md`` so that running one area keeps the others' last
figures; ``docs/benchmarks.md`` is assembled from all sections under a header that
states the machine.
"""

from __future__ import annotations

import datetime as _dt
import importlib.util
import os
import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SECTIONS = ROOT / "docs" / "benchmarks"


def machine() -> str:
    """One line naming the machine. The CPU's family, model and widest vector unit are part of it:
    a VM's model name alone ("AMD EPYC") does not say which generation ran the figures (measured
    2026-12-24: the same name covered a CPU with AVX2 and one with AVX-512 on which PARDISO and the
    element loops ran 1.5-2.7x faster)."""
    cpu = platform.processor() or platform.machine()
    info: dict[str, str] = {}
    try:
        for line in open("/proc/cpuinfo"):
            if ":" in line:
                k, v = (t.strip() for t in line.split(":", 1))
                info.setdefault(k, v)
            if not line.strip() and info:
                break
    except OSError:
        pass
    if "model name" in info:
        cpu = info["model name"]
        flags = set(info.get("flags", "").split())
        simd = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2"
        if "cpu family" in info:
            cpu += f" (family {info['cpu family']} model {info.get('model', '?')}, {simd})"
    mem = ""
    try:
        for line in open("/proc/meminfo"):
            if line.startswith("MemTotal"):
                mem = f"{int(line.split()[1]) / 2**20:.0f} GiB"
                break
    except OSError:
        pass
    import numpy
    try:
        import torch
        tv = torch.__version__
    except Exception:  # pragma: no cover
        tv = "n/a"
    return (f"{cpu}, {os.cpu_count()} cores, {mem} RAM; {platform.system()} {platform.release()}; "
            f"Python {platform.python_version()}, NumPy {numpy.__version__}, torch {tv}")


def write_section(name: str, text: str) -> Path:
    """Write ``docs/benchmarks/<name>.md``: ``text`` and the line saying when and on which machine."""
    stamp = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    path = SECTIONS / f"{name}.md"
    path.write_text(text.rstrip() + "\n" + f"\n_Run {stamp} on: {machine()}_\n")
    return path


def main(argv: list[str]) -> int:
    sys.path.insert(0, str(ROOT))
    SECTIONS.mkdir(parents=True, exist_ok=True)
    here = Path(__file__).resolve().parent
    assemble_only = argv == ["--assemble"]
    names = [] if assemble_only else (argv or sorted(p.stem[len("bench_"):] for p in here.glob("bench_*.py")))
    for name in names:
        path = here / f"bench_{name}.py"
        if not path.exists():
            print(f"no benchmark {path.name}", file=sys.stderr)
            return 2
        spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)  # type: ignore[union-attr]
        print(f"== {name}", flush=True)
        text = mod.run().rstrip() + "\n"
        write_section(name, text)
        print(text)
    parts = ["# Benchmarks\n",
             "Figures from `python benchmarks/run.py` (or `make bench`). Each section states when and on "
             "which machine it was last run. Speed goals live here, never in timed unit tests.\n",
             "Sections run on different machines are not comparable. The stamps name the CPU's family and "
             "vector unit since 2026-12-24; the earlier ones ('AMD EPYC', Linux 6.18) were a CPU with AVX2 "
             "on which the FEM ran 1.5-2.7x slower than on the AVX-512 one of the later stamps (`fem.md` was "
             "rerun on both: median 2.4 s against 1.6 s per sample, PARDISO 24 against 9 ms per "
             "factorisation).\n"]
    for p in sorted(SECTIONS.glob("*.md")):
        parts.append(p.read_text())
    (ROOT / "docs" / "benchmarks.md").write_text("\n".join(parts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
