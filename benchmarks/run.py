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
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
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
             "which machine it was last run. Speed goals live here, never in timed unit tests.\n"]
    for p in sorted(SECTIONS.glob("*.md")):
        parts.append(p.read_text())
    (ROOT / "docs" / "benchmarks.md").write_text("\n".join(parts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
