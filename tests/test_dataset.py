"""Dataset sampling, resumable chunked generation, storage and loading."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from parmslab import ArrayGeometry
from parmslab.dataset import PAPER_LEVELS, complete_chunks, generate, load, main, sample_voltages

G = ArrayGeometry(rows=2, cols=2, margin=1.5)


def test_samplers_are_deterministic_per_index_and_in_range():
    a = sample_voltages(10, "paper", seed=3)
    b = sample_voltages(4, "paper", seed=3, start=6)
    assert np.array_equal(a[6:], b)
    assert np.all(np.isin(np.round(a, 2), PAPER_LEVELS))
    u = sample_voltages(50, "uniform", seed=1)
    assert u.shape == (50, 6, 6) and u.min() >= -1 and u.max() <= 1 and len(np.unique(u)) == u.size
    s = sample_voltages(8, "sobol", seed=2)
    s2 = sample_voltages(4, "sobol", seed=2, start=4)
    assert np.allclose(s[4:], s2) and np.all(np.abs(s) <= 1)
    with pytest.raises(ValueError, match="sampler"):
        sample_voltages(3, "gauss")


def test_generate_resumes_without_loss_or_repeat(tmp_path):
    out = tmp_path / "ds"
    # a "killed" run: only the first chunk is finished, the second left half-written
    generate(6, seed=5, out=out, chunk=2, geometry=G, max_chunks=1, progress=False)
    (out / "chunk_00001.h5.part").write_bytes(b"partial")
    assert complete_chunks(out) == [0]
    generate(6, seed=5, out=out, chunk=2, geometry=G, progress=False)
    d = load(out)
    assert list(d.index) == list(range(6))
    assert np.allclose(d.V, sample_voltages(6, "paper", 5, G))
    assert d.disp.shape == (6, 20, 20, 3) and d.converged.all()
    assert np.all(np.isfinite(d.stability))
    assert list(d.test) == [i % 6 == 5 for i in range(6)]
    assert len(d.split("train")) == 5 and len(d.split("test")) == 1
    # stored displacement is the FEM's
    from parmslab.fem import solve_sheet
    s = solve_sheet(d.V[3], geometry=G, stability=False)
    assert np.allclose(s.grid(20), d.disp[3], atol=1e-6)
    man = json.loads((out / "manifest.json").read_text())
    assert man["spec"]["seed"] == 5 and man["spec"]["geometry"]["rows"] == 2 and len(man["runs"]) == 2
    with h5py.File(out / "chunk_00000.h5") as f:
        assert json.loads(f.attrs["spec"])["sampler"] == "paper" and "git_commit" in json.loads(f.attrs["run"])
    with pytest.raises(ValueError, match="seed"):
        generate(6, seed=6, out=out, chunk=2, geometry=G, progress=False)


def test_parallel_workers_give_the_serial_result(tmp_path):
    """Two spawned worker processes (one FEM thread each) make the same samples as one process."""
    generate(4, seed=7, out=tmp_path / "a", chunk=2, geometry=G, progress=False)
    generate(4, seed=7, out=tmp_path / "b", chunk=2, geometry=G, workers=2, progress=False)
    a, b = load(tmp_path / "a"), load(tmp_path / "b")
    assert list(b.index) == [0, 1, 2, 3]
    assert np.allclose(a.disp, b.disp, atol=1e-9) and np.array_equal(a.V, b.V)


def test_cli_info(tmp_path, capsys):
    out = tmp_path / "ds"
    generate(2, seed=1, out=out, chunk=2, geometry=G, progress=False)
    assert main(["info", str(out)]) == 0
    assert "2 samples" in capsys.readouterr().out


def test_dask_missing_is_a_clear_error(tmp_path):
    try:
        import dask.distributed  # noqa: F401
        pytest.skip("dask is installed here")
    except ImportError:
        pass
    with pytest.raises(ImportError, match="dask"):
        generate(2, out=tmp_path / "d", chunk=2, geometry=G, scheduler="tcp://127.0.0.1:1", progress=False)


def test_bad_arguments():
    with pytest.raises(ValueError, match="n_samples"):
        generate(0)
    with pytest.raises(ValueError, match="workers"):
        generate(2, workers=0)


@pytest.mark.parametrize("kw,err,msg", [
    (dict(seed="a"), ValueError, "seed must be an integer >= 0"), (dict(seed=-1), ValueError, "seed must be"),
    (dict(beta=float("nan")), ValueError, r"beta must be in \[0, 1\] 1/V"), (dict(h=-1.0), ValueError, "h must be > 0 mm"),
    (dict(max_chunks=-1), ValueError, "max_chunks must be an integer >= 0"),
    (dict(geometry="6x6"), TypeError, "geometry must be an ArrayGeometry"),
    (dict(element="quad"), ValueError, "element must be"), (dict(membrane="x"), ValueError, "membrane must be"),
    (dict(gap_elements=0), ValueError, "gap_elements must be an integer >= 1"),
    (dict(gap_elements=1.5), ValueError, "gap_elements must be an integer")])
def test_a_bad_argument_is_refused_before_anything_is_written(tmp_path, kw, err, msg):
    """A refused call leaves no directory or manifest behind (a later good call must not find one)."""
    out = tmp_path / "ds"
    with pytest.raises(err, match=msg):
        generate(2, out=out, progress=False, **{"geometry": G, **kw})
    assert not out.exists()


def test_stored_jacobian_matches_fem_differences_and_old_chunks_load_as_nan(tmp_path):
    out = tmp_path / "ds"
    generate(4, seed=2, out=out, chunk=2, geometry=G, progress=False)
    # a chunk written before the Jacobians were stored: drop its dzdV
    with h5py.File(out / "chunk_00001.h5", "a") as f:
        del f["dzdV"], f["dzdV_scale"]
    d = load(out, jacobians=True)
    assert d.dzdV.shape == (4, 400, 4) and d.dzdV.dtype == np.float32
    assert list(d.has_jacobian) == [True, True, False, False]
    assert load(out).dzdV is None and not load(out).has_jacobian.any()
    assert d.split("train").dzdV.shape[0] == 4 - int(d.test.sum())
    from parmslab.fem import solve_sheet
    V, eps = d.V[1], 1e-3
    for p in (0, 3):
        dV = np.zeros(4)
        dV[p] = eps
        zp = solve_sheet(V + dV.reshape(2, 2), geometry=G, stability=False).grid(20)[..., 2]
        zm = solve_sheet(V - dV.reshape(2, 2), geometry=G, stability=False).grid(20)[..., 2]
        fd = ((zp - zm) / (2 * eps)).ravel()
        # int8 storage: 0.4 % of the column's largest entry
        assert np.max(np.abs(d.dzdV[1][:, p] - fd)) < 8e-3 * np.max(np.abs(fd)) + 1e-6


def test_a_spline_dataset_records_its_element_and_stores_its_fem(tmp_path):
    out = tmp_path / "sp"
    generate(2, seed=4, out=out, chunk=2, geometry=G, progress=False, element="spline")
    d = load(out, jacobians=True)
    assert d.spec["element"] == "spline" and d.spec["gap_elements"] == 1
    from parmslab.fem import sheet_sensitivity, solve_sheet
    s = solve_sheet(d.V[1], geometry=G, element="spline")
    assert np.allclose(s.grid(20), d.disp[1], atol=1e-6)
    assert d.has_jacobian.all()
    J = sheet_sensitivity(s, 20)
    assert np.abs(d.dzdV[1] - J).max() <= 0.005 * np.abs(J).max()      # int8-quantised storage
    with pytest.raises(ValueError, match="element='spline'; asked element='triangle'"):
        generate(2, seed=4, out=out, chunk=2, geometry=G, progress=False)
    # a manifest written before the key existed is the triangle shell's
    man = json.loads((out / "manifest.json").read_text())
    man["spec"].pop("element")
    (out / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ValueError, match="element='triangle'; asked element='spline'"):
        generate(2, seed=4, out=out, chunk=2, geometry=G, progress=False, element="spline")


def test_a_dataset_records_its_membrane_and_an_old_manifest_means_cst(tmp_path):
    out = tmp_path / "pm"
    generate(2, seed=5, out=out, chunk=2, geometry=G, progress=False, membrane="patch")
    d = load(out)
    assert d.spec["membrane"] == "patch"
    from parmslab.fem import solve_sheet
    s = solve_sheet(d.V[0], geometry=G, membrane="patch")
    assert np.allclose(s.grid(20), d.disp[0], atol=1e-6)
    assert not np.allclose(solve_sheet(d.V[0], geometry=G, membrane="cst").grid(20), d.disp[0], atol=1e-3)
    with pytest.raises(ValueError, match="membrane='patch'; asked membrane='cst'"):
        generate(2, seed=5, out=out, chunk=2, geometry=G, progress=False, membrane="cst")
    # data/dataset's manifest predates the key: its samples are the cst membrane's
    man = json.loads((out / "manifest.json").read_text())
    man["spec"].pop("membrane")
    (out / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ValueError, match="membrane='cst'; asked membrane='patch'"):
        generate(2, seed=5, out=out, chunk=2, geometry=G, progress=False, membrane="patch")
    with pytest.raises(ValueError, match="membrane"):
        generate(2, out=tmp_path / "bad", geometry=G, progress=False, membrane="linear")


def test_a_dataset_records_its_load_steps_and_an_old_manifest_means_v1(tmp_path):
    """The load-stepping schedule is part of what a dataset is (on a sample that passes a limit point
    the load levels can decide the branch): recorded, checked on resume, "v1" for a manifest from
    before the key (data/dataset)."""
    from parmslab.fem import solve_sheet
    out = tmp_path / "ls"
    generate(2, seed=7, out=out, chunk=1, geometry=G, progress=False, load_steps="v1", max_chunks=1)
    d = load(out)
    assert d.spec["load_steps"] == "v1"
    assert np.allclose(solve_sheet(d.V[0], geometry=G, load_steps="v1").grid(20), d.disp[0], atol=1e-9)
    with pytest.raises(ValueError, match="load_steps='v1'; asked load_steps='v3'"):
        generate(2, seed=7, out=out, chunk=1, geometry=G, progress=False)
    generate(2, seed=7, out=out, chunk=1, geometry=G, progress=False, load_steps="v1")      # the resume
    assert len(load(out)) == 2
    man = json.loads((out / "manifest.json").read_text())
    man["spec"].pop("load_steps")
    (out / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ValueError, match="load_steps='v1'; asked load_steps='v2'"):
        generate(3, seed=7, out=out, chunk=1, geometry=G, progress=False, load_steps="v2")
    assert json.loads((Path(__file__).parent.parent / "data/dataset/manifest.json").read_text())["spec"].get("load_steps", "v1") == "v1"
    with pytest.raises(ValueError, match="load_steps must be one of"):
        generate(1, out=tmp_path / "bad", geometry=G, progress=False, load_steps="fast")
    assert not (tmp_path / "bad").exists()
    with pytest.raises(SystemExit) as e:
        main(["generate", "--n", "1", "--out", str(tmp_path / "c"), "--load-steps", "v9"])
    assert e.value.code == 2


def test_a_dataset_records_its_gap_elements_and_resuming_with_another_mesh_is_refused(tmp_path):
    """data/dataset was made with 2 elements per half gap, the default is now 1: a resume with the
    default must not append samples of the other mesh (the spec's check names the key)."""
    from parmslab.fem import solve_sheet
    from parmslab.fem.mesh import DEFAULT_GAP_ELEMENTS
    assert DEFAULT_GAP_ELEMENTS == 1
    out = tmp_path / "g2"
    generate(2, seed=6, out=out, chunk=1, geometry=G, progress=False, gap_elements=2, max_chunks=1)
    d = load(out)
    assert d.spec["gap_elements"] == 2 and len(d) == 1
    assert np.allclose(solve_sheet(d.V[0], geometry=G, gap_elements=2).grid(20), d.disp[0], atol=1e-6)
    with pytest.raises(ValueError, match="gap_elements=2; asked gap_elements=1"):
        generate(2, seed=6, out=out, chunk=1, geometry=G, progress=False)
    generate(2, seed=6, out=out, chunk=1, geometry=G, progress=False, gap_elements=2)     # the resume
    assert len(load(out)) == 2
    # a manifest from before the key: the solver's default then, 2 for the triangle shell
    man = json.loads((out / "manifest.json").read_text())
    man["spec"].pop("gap_elements")
    (out / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ValueError, match="gap_elements=2; asked gap_elements=1"):
        generate(3, seed=6, out=out, chunk=1, geometry=G, progress=False)
    # the CLI passes it through and checks it
    with pytest.raises(SystemExit) as e:
        main(["generate", "--n", "1", "--out", str(tmp_path / "c"), "--gap-elements", "0"])
    assert e.value.code == 2
