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


def test_readme_quick_start_is_two_make_commands():
    text = (ROOT / "README.md").read_text()
    block = text.split("## Quick start", 1)[1].split("```sh", 1)[1].split("```", 1)[0]
    cmds = [ln.split("#")[0].strip() for ln in block.strip().splitlines() if ln.strip()]
    assert cmds == ["make lab", "make test"]
    mk = (ROOT / "Makefile").read_text()
    assert re.search(r"^lab:", mk, re.M) and re.search(r"^test:", mk, re.M)
    assert "make test" in (ROOT / ".ci" / "run").read_text()


def test_notebooks_committed_without_outputs():
    import json
    for p in sorted((ROOT / "notebooks").glob("*.ipynb")):
        nb = json.loads(p.read_text())
        for c in nb["cells"]:
            if c["cell_type"] == "code":
                assert not c.get("outputs"), f"{p.name} has stored outputs"
                assert c.get("execution_count") is None, f"{p.name} has execution counts"
        first = nb["cells"][0]
        assert first["cell_type"] == "markdown", f"{p.name}: the first cell must say the goal"
        src = "".join(first["source"])
        assert "parmslab" in src, f"{p.name}: the first cell must name the modules it uses"
        assert any("parmslab.FAST" in "".join(c["source"]) for c in nb["cells"]), f"{p.name} must read parmslab.FAST"
