"""The two ways to install the kit list the same packages."""
import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONDA_NAMES = {"pytorch": "torch"}


def _name(spec: str) -> str:
    return re.split(r"[<>=!~\[ ;]", spec.strip(), maxsplit=1)[0].lower().replace("_", "-")


def _pyproject() -> set[str]:
    d = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {_name(s) for s in d["dependencies"]}
    for extra in d.get("optional-dependencies", {}).values():
        names |= {_name(s) for s in extra}
    return names


def _environment() -> set[str]:
    names: set[str] = set()
    for line in (ROOT / "environment.yml").read_text().splitlines():
        m = re.match(r"^\s*-\s+(.+?)\s*(#.*)?$", line)
        if not m or m.group(1).endswith(":") or m.group(1).startswith("-e"):
            continue
        n = _name(m.group(1))
        if n in ("python", "pip", "conda-forge"):
            continue
        names.add(CONDA_NAMES.get(n, n))
    return names


def test_environment_yml_matches_pyproject():
    assert _environment() == _pyproject()


def test_design_card_packages_present():
    need = {"jupyterlab", "ipywidgets", "numpy", "scipy", "torch", "matplotlib", "pyvista", "open3d", "pyserial"}
    assert need <= _pyproject()


def test_torch_pin_admits_the_cpu_build():
    text = (ROOT / "pyproject.toml").read_text()
    assert re.search(r'"torch[^"]*<=2\.13\.0"', text), "torch must be capped so torch==2.13.0 (CPU) satisfies it"
    assert "torch==2.13.0" in (ROOT / "Makefile").read_text()
