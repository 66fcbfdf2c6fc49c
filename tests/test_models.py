"""Tests of parmslab.models: metrics, MLP fitting, shapes, save/load, checkpoints."""

from __future__ import annotations

import contextlib
import io
import json
import re

import numpy as np
import pytest
import torch

from parmslab import ArrayGeometry
from parmslab.models import (FORMAT_VERSION, ForwardMLP, InverseMLP, TrainConfig, load_model, mse,
                             r2_score)

torch.set_num_threads(1)

G = ArrayGeometry()


def smooth_map(V: np.ndarray, n: int = 20, sigma: float = 9.0) -> np.ndarray:
    """A known smooth nonlinear voltage -> surface map (Gaussian blur, then tanh), mm."""
    X, Y = G.sampling_grid(n)
    xc, yc = G.pixel_centres()
    W = np.exp(-((X[..., None, None] - xc) ** 2 + (Y[..., None, None] - yc) ** 2) / (2 * sigma ** 2))
    return 5.0 * np.tanh(np.einsum("xyij,bij->bxy", W, V) / 3.0)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    V = rng.uniform(-1, 1, (1800, 6, 6))
    return V, smooth_map(V)


@pytest.fixture(scope="module")
def trained(data):
    V, Z = data
    return ForwardMLP(hidden=(128, 128), max_epochs=60, patience=30, seed=1).fit(V[:1500], Z[:1500], progress=False)


# ---------------------------------------------------------------- metrics
def test_r2_matches_independent_formula():
    rng = np.random.default_rng(3)
    y = rng.normal(size=(50, 7)) * np.arange(1, 8)
    p = y + rng.normal(scale=0.3, size=y.shape)
    per = [1 - np.sum((y[:, k] - p[:, k]) ** 2) / np.sum((y[:, k] - y[:, k].mean()) ** 2) for k in range(7)]
    assert r2_score(y, p) == pytest.approx(np.mean(per), rel=1e-12)
    assert np.allclose(r2_score(y, p, multioutput="raw_values"), per)
    var = y.var(axis=0)
    assert r2_score(y, p, multioutput="variance_weighted") == pytest.approx(np.average(per, weights=var))
    assert mse(y, p) == pytest.approx(np.mean((y - p) ** 2))
    # constant outputs: exact prediction scores 1, anything else 0 (scikit-learn's convention)
    c = np.ones((5, 2))
    assert r2_score(c, c) == 1.0
    assert r2_score(c, c + np.array([0.0, 0.1])) == 0.5
    with pytest.raises(ValueError, match="same shape"):
        r2_score(y, p[:, :3])
    with pytest.raises(ValueError, match="NaN"):
        r2_score(y, np.full_like(y, np.nan))


# ------------------------------------------------------------- learning
def test_forward_learns_smooth_map(trained, data):
    V, Z = data
    assert trained.score(V[1500:], Z[1500:]) > 0.99
    # score is R2 of predict, uniformly averaged (independent computation)
    P = trained.predict(V[1500:]).reshape(300, -1)
    Y = Z[1500:].reshape(300, -1)
    per = 1 - ((Y - P) ** 2).sum(0) / ((Y - Y.mean(0)) ** 2).sum(0)
    assert trained.score(V[1500:], Z[1500:]) == pytest.approx(per.mean(), rel=1e-9)
    h = trained.history
    assert h.epochs == len(h.val_loss) == len(h.lr) and h.n_train + h.n_val == 1500
    assert h.val_loss[h.best_epoch] == min(h.val_loss)


def test_inverse_learns_inverse_of_smooth_map(data):
    V, _ = data
    Z = smooth_map(V, sigma=4.0)       # a well-conditioned (invertible) blur
    inv = InverseMLP(hidden=(128, 128), max_epochs=60, patience=30).fit(Z[:1500], V[:1500], progress=False)
    assert inv.score(Z[1500:], V[1500:]) > 0.98
    P = inv.predict(Z[1500:])
    assert P.shape == (300, 6, 6) and P.min() >= -1 and P.max() <= 1


def test_shapes_single_flat_batch_and_displacement(trained, data):
    V, _ = data
    assert trained.predict(V[0]).shape == (20, 20)
    assert np.allclose(trained.predict(V[0].ravel()), trained.predict(V[:1])[0])
    assert trained.predict(V[:3].reshape(3, 36)).shape == (3, 20, 20)
    torch_in = torch.as_tensor(V[:2])
    assert trained.predict(torch_in).shape == (2, 20, 20)
    U = np.stack([0.1 * smooth_map(V[:200]), -0.1 * smooth_map(V[:200]), smooth_map(V[:200])], axis=-1)
    fd = ForwardMLP(field="displacement", hidden=(16,)).fit(V[:200], U, epochs=2, lr=1e-3, progress=False)
    assert fd.history.epochs == 2
    assert fd.predict(V[:4]).shape == (4, 20, 20, 3) and fd.predict(V[0]).shape == (20, 20, 3)
    idisp = InverseMLP(field="displacement", hidden=(16,), max_epochs=2).fit(U, V[:200], progress=False)
    assert idisp.predict(U[0]).shape == (6, 6) and idisp.predict(U[:5].reshape(5, -1)).shape == (5, 6, 6)
    g3 = ArrayGeometry(rows=3, cols=4)
    f3 = ForwardMLP(geometry=g3, n=8, hidden=(8,))
    assert f3.predict(np.zeros((3, 4))).shape == (8, 8)


def test_bad_input_errors(trained, data):
    V, Z = data
    with pytest.raises(ValueError, match=r"shape \(6, 6\)"):
        trained.predict(np.zeros((5, 5)))
    with pytest.raises(ValueError, match="NaN"):
        trained.predict(np.full((6, 6), np.nan))
    with pytest.raises(ValueError, match=r"voltage window \[-1.0, 1.0\] V"):
        trained.predict(np.full((6, 6), 2.0))
    with pytest.raises(TypeError):
        trained.predict("volts")
    for complex_input in (np.zeros((6, 6)) + 1j, torch.zeros(6, 6, dtype=torch.complex64)):
        with pytest.raises(TypeError, match="must be real numbers, got complex values"):
            trained.predict(complex_input)
    with pytest.raises(ValueError, match="same number of samples"):
        ForwardMLP(hidden=(8,)).fit(V[:10], Z[:9], progress=False)
    with pytest.raises(ValueError, match="field"):
        ForwardMLP(field="xyz")
    with pytest.raises(ValueError, match="n must be"):
        InverseMLP(n=1)
    with pytest.raises(ValueError, match="patience"):
        TrainConfig(patience=0)
    with pytest.raises(ValueError, match="lr"):
        ForwardMLP(lr=-1.0)


def test_paper_architectures():
    f, i = ForwardMLP.paper(), InverseMLP.paper()
    assert f.hidden == (73, 300, 580, 880, 1200) and i.hidden == (901, 700, 550, 300, 180)
    lin = [m for m in f.module.net if isinstance(m, torch.nn.Linear)]
    assert [m.in_features for m in lin] == [36, 73, 300, 580, 880, 1200] and lin[-1].out_features == 400
    lin = [m for m in i.module.net if isinstance(m, torch.nn.Linear)]
    assert lin[0].in_features == 400 and lin[-1].out_features == 36
    assert ForwardMLP().hidden != f.hidden  # our defaults differ
    assert ForwardMLP(device="cpu").device.type == "cpu"
    if not torch.cuda.is_available():
        assert ForwardMLP().device.type == "cpu"


def test_early_stopping_restores_best(data):
    rng = np.random.default_rng(5)
    V = rng.uniform(-1, 1, (120, 6, 6))
    noise = rng.normal(size=(120, 20, 20))           # nothing to learn: validation cannot improve long
    m = ForwardMLP(hidden=(64,), max_epochs=500, patience=8, lr=5e-3)
    m.fit(V[:100], noise[:100], X_val=V[100:], Y_val=noise[100:], progress=False)
    h = m.history
    assert h.stopped_early and h.epochs < 500 and h.epochs == h.best_epoch + 1 + 8
    # the kept weights are those of the best validation epoch
    mod = m.module
    xv = (torch.as_tensor(V[100:].reshape(20, -1), dtype=torch.float32) - mod.x_mean) / mod.x_std
    yv = (torch.as_tensor(noise[100:].reshape(20, -1), dtype=torch.float32) - mod.y_mean) / mod.y_std
    with torch.no_grad():
        assert float(torch.mean((mod.normalised(xv) - yv) ** 2)) == pytest.approx(h.best_val_loss, rel=1e-5)


# ------------------------------------------------------------- save/load
def test_save_load_round_trip(trained, data, tmp_path):
    V, _ = data
    p = trained.save(tmp_path / "f.pt", note="unit test")
    m = load_model(p)
    assert isinstance(m, ForwardMLP) and m.hidden == trained.hidden and m.field == "z"
    assert np.array_equal(m.predict(V[:50]), trained.predict(V[:50]))
    assert m.metadata["note"] == "unit test" and m.metadata["n_train"] == 1500
    assert m.history.val_loss == trained.history.val_loss
    assert ForwardMLP.load(p, geometry=ArrayGeometry(), n=20).geometry == G
    blob = torch.load(p, weights_only=True)
    # a plain MLP is written in the oldest layout that describes it (version 3 adds conv trunks)
    assert blob["format_version"] == 2 < FORMAT_VERSION
    assert len(blob["normalisation"]["y_std"]) == 400
    assert blob["geometry"]["pixel"] == 7.5


def test_load_mismatches(trained, tmp_path):
    p = trained.save(tmp_path / "f.pt")
    with pytest.raises(ValueError, match=r"geometry mismatch.*pixel=7.5 mm.*pixel=8.0 mm"):
        load_model(p, geometry=ArrayGeometry(pixel=8.0))
    with pytest.raises(ValueError, match=r"geometry mismatch.*rows=6.*rows=8"):
        load_model(p, geometry=ArrayGeometry(rows=8))
    with pytest.raises(ValueError, match="n=20, requested n=30"):
        load_model(p, n=30)
    with pytest.raises(ValueError, match="'forward' model, not a 'inverse'"):
        InverseMLP.load(p)
    blob = torch.load(p, weights_only=True)
    blob["format_version"] = FORMAT_VERSION + 1
    torch.save(blob, tmp_path / "new.pt")
    with pytest.raises(ValueError, match=f"format version {FORMAT_VERSION + 1}.*newer"):
        load_model(tmp_path / "new.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a parmslab model"):
        load_model(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "missing.pt")


# ----------------------------------------------------------- checkpoints
class _Interrupt(Exception):
    pass


def test_interrupted_training_resumes_to_the_same_end(data, tmp_path):
    V, Z = data
    X, Y = V[:300], Z[:300]
    kw = dict(hidden=(32, 32), max_epochs=24, patience=1000, seed=7)
    ref = ForwardMLP(**kw).fit(X, Y, progress=False)

    ck = tmp_path / "run.ckpt"

    def stop_at_13(epoch, hist):
        if epoch == 13:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        ForwardMLP(**kw).fit(X, Y, progress=False, checkpoint=ck, checkpoint_every=5, callback=stop_at_13)
    assert ck.is_file()
    resumed = ForwardMLP(**kw).fit(X, Y, progress=False, checkpoint=ck, checkpoint_every=5)
    assert resumed.history.resumed_at == [10]
    assert resumed.history.val_loss == ref.history.val_loss
    for (k, a), b in zip(ref.module.state_dict().items(), resumed.module.state_dict().values()):
        assert torch.equal(a, b), k
    # a checkpoint of other data is refused, not silently mixed in
    with pytest.raises(ValueError, match="fingerprint mismatch"):
        ForwardMLP(**kw).fit(X, Y + 1.0, progress=False, checkpoint=ck)


def test_finish_checkpoint_ends_an_interrupted_fit_at_its_best_epoch(data, tmp_path):
    from parmslab.models.training import finish_checkpoint
    V, Z = data
    X, Y = V[:300], Z[:300]
    kw = dict(hidden=(32, 32), max_epochs=40, patience=1000, seed=3, lr=0.05)     # a noisy validation loss
    ck = tmp_path / "run.ckpt"
    seen = {}

    def stop_at_32(epoch, hist):
        seen[epoch] = (hist.best_epoch, hist.best_val_loss)
        if epoch == 32:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        ForwardMLP(**kw).fit(X, Y, progress=False, checkpoint=ck, checkpoint_every=5, callback=stop_at_32)
    r = finish_checkpoint(ck)
    assert r["epoch"] == 30 and not r["was_finished"] and r["best_epoch"] < 29      # the last epoch was not the best
    assert (r["best_epoch"], r["best_val_loss"]) == seen[30]
    calls = []
    m = ForwardMLP(**kw).fit(X, Y, progress=False, checkpoint=ck, callback=lambda e, h: calls.append(e))
    assert calls == [] and m.history.stopped_by_user and m.history.epochs == 30     # nothing retrained
    assert m.history.best_epoch == r["best_epoch"]
    st = torch.load(ck, weights_only=True)
    best = st["best_state"]                                 # the best epoch's weights, not the last epoch's
    assert any(not torch.equal(best[k], v) for k, v in st["module"].items())
    for k, v in m.module.state_dict().items():
        assert torch.equal(v, best[k]), k
    assert finish_checkpoint(ck)["was_finished"]
    with pytest.raises(FileNotFoundError, match="no training checkpoint"):
        finish_checkpoint(tmp_path / "none.ckpt")
    torch.save({"x": 1}, tmp_path / "other.ckpt")
    with pytest.raises(ValueError, match="not a parmslab training checkpoint"):
        finish_checkpoint(tmp_path / "other.ckpt")


# ------------------------------------------------------------ data + CLI
def test_cli_trains_and_ships_from_hdf5(tmp_path, data):
    """The data pipeline end to end on an HDF5 file laid out like parmslab.dataset's."""
    import json

    import h5py

    from parmslab.models.__main__ import main
    from parmslab.models.data import load_fem_data, split_indices, surface_field

    V = data[0][:250]
    z = smooth_map(V)
    U = np.stack([0.05 * z, -0.05 * z, z], axis=-1)
    f = tmp_path / "chunk_000.h5"
    with h5py.File(f, "w") as h:
        h["V"] = V
        h["displacement"] = U
        h.attrs["solver"] = "synthetic (test)"
    d = load_fem_data(tmp_path)
    assert len(d) == 250 and d.n == 20 and np.array_equal(d.surface("z"), z)
    assert np.allclose(surface_field(U, "total"), np.sqrt((U ** 2).sum(-1)))
    assert d.provenance["files"][0]["attrs"]["solver"] == "synthetic (test)"
    tr, te = split_indices(250, 50, seed=0)
    assert len(np.intersect1d(tr, te)) == 0 and len(tr) + len(te) == 250
    out = tmp_path / "models"
    assert main(["train", "--data", str(tmp_path), "--out", str(out), "--n-test", "50",
                 "--max-epochs", "3", "--no-progress", "--augment", "none"]) == 0   # synthetic map: no symmetry
    fwd, inv = load_model(out / "forward.pt"), load_model(out / "inverse.pt")
    assert fwd.metadata["provisional"] is True and "PROVISIONAL: trained on 200" in fwd.metadata["note"]
    assert inv.kind == "inverse" and fwd.metadata["n_train"] == 200
    m = json.loads((out / "metrics.json").read_text())
    assert m["n_test"] == 50 and m["evaluation"]["n_test"] == 50
    assert m["evaluation"]["forward_r2"] == pytest.approx(fwd.score(d.V[te], d.surface("z")[te]), rel=1e-6)
    assert fwd.symmetry == "none" and inv.symmetry == "none"     # --augment none: no symmetry either
    assert m["symmetry"] == {"forward": "none", "inverse": "none"}
    # rescore: the shipped pair with another prediction symmetry, re-scored on its own split
    assert main(["rescore", "--models", str(out), "--forward", "d4", "--inverse", "mirror"]) == 0
    m2 = json.loads((out / "metrics.json").read_text())
    f2, i2 = load_model(out / "forward.pt"), load_model(out / "inverse.pt")
    assert (f2.symmetry, i2.symmetry) == ("d4", "mirror") and m2["symmetry"] == {"forward": "d4", "inverse": "mirror"}
    assert m2["rescored"][0]["before"] == m["evaluation"]
    assert m2["evaluation"]["forward_r2"] == pytest.approx(f2.score(d.V[te], d.surface("z")[te]), rel=1e-6)
    assert m2["evaluation"]["forward_r2"] != m["evaluation"]["forward_r2"]
    assert "rescore" in (out / "README.md").read_text() and "--max-files 1" in (out / "README.md").read_text()
    # distill: the forward ensemble -> one network; the teacher kept, the metrics re-scored
    assert main(["distill", "--models", str(out), "--synthetic", "100", "--no-progress"]) == 0
    st, m3 = load_model(out / "forward.pt"), json.loads((out / "metrics.json").read_text())
    assert (out / "forward_teacher.pt").is_file() and st.metadata["distilled"]["n_synthetic"] == 100
    assert m3["evaluation"]["forward_r2"] == pytest.approx(st.score(d.V[te], d.surface("z")[te]), rel=1e-6)
    assert m3["rescored"][-1]["before"] == m2["evaluation"] and "distill" in (out / "README.md").read_text()
    assert load_model(out / "forward_teacher.pt").symmetry == "d4"          # the teacher as it was shipped
    # a second distillation (with the teacher's slopes) replaces the first in the remake chain
    assert main(["distill", "--models", str(out), "--synthetic", "100", "--no-progress", "--sobolev", "1",
                 "--jacobian-samples", "50", "--max-epochs", "2", "--patience", "1"]) == 0
    m4 = json.loads((out / "metrics.json").read_text())
    assert 1 <= len(load_model(out / "forward.pt").history.val_loss) <= 2      # the student's epoch limit
    with contextlib.redirect_stderr(io.StringIO()) as err:
        assert main(["distill", "--models", str(out), "--synthetic", "100", "--no-progress", "--patience", "0"]) == 2
    assert re.search("--patience must be >= 1", err.getvalue()) and "python -m parmslab.models: error: " in err.getvalue()
    lines = [r["command"] for r in m4["rescored"]]
    assert sum(" distill " in f" {c} " for c in lines) == 1 and "--sobolev 1" in lines[-1]
    assert m4["superseded"][0]["command"].endswith("--synthetic 100 --no-progress")
    assert load_model(out / "forward.pt").metadata["distilled"]["n_jacobian"] == 50
    with pytest.raises(FileNotFoundError):
        load_fem_data(tmp_path / "nothing_here")
    # Sobolev training from the CLI: refused without stored Jacobians, used with them
    args = ["train", "--data", str(tmp_path), "--out", str(out), "--n-test", "50", "--max-epochs", "2",
            "--no-progress", "--augment", "none", "--members", "1", "--sobolev", "1", "--fresh",
            "--sobolev-models", "inverse"]
    with contextlib.redirect_stderr(io.StringIO()) as err:
        assert main(args) == 2
    assert re.search("Jacobian", err.getvalue()) and "python -m parmslab.models: error: " in err.getvalue()
    from parmslab.dataset import _quantise
    J = np.random.default_rng(0).normal(size=(250, 400, 36)).astype(np.float32)
    q, sc = _quantise(J)
    sc[:50] = np.nan                           # samples 0-49: written before the Jacobians were stored
    with h5py.File(f, "a") as h:
        h["dzdV"], h["dzdV_scale"] = q, sc
    dj = load_fem_data(tmp_path, jacobians=True)
    assert np.abs(dj.J[50:] - J[50:]).max() <= 0.5 * np.nanmax(sc) + 1e-6 and np.isnan(dj.J[:50]).all()
    assert dj.provenance["with_jacobian"] == 200
    with_j = int(np.sum(tr >= 50))
    assert main(args + ["--inverse-data", "jacobian"]) == 0
    fs, is_ = load_model(out / "forward.pt"), load_model(out / "inverse.pt")
    assert is_.config.sobolev == 1.0 and is_.metadata["dataset"]["sobolev"]["samples_with_jacobian"] == with_j
    assert fs.metadata["n_train"] == 200 and is_.metadata["n_train"] == with_j
    assert is_.metadata["dataset"]["sobolev"]["models"] == ["inverse"]
    # the conditioning bound beside the trained pair: written next to it and quoted in its README
    assert main(["identify", "--data", str(tmp_path), "--models", str(out), "--sigma", "0.1", "1",
                 "--out", str(out / "identifiability.json")]) == 0
    idf = json.loads((out / "identifiability.json").read_text())
    assert idf["jacobians_from"] == "all samples" and idf["samples"] == 200     # no test flag in this file
    assert idf["shipped_inverse"]["voltage_r2"] == pytest.approx(is_.score(dj.surface("z"), dj.V))
    assert "conditioning bound" in (out / "README.md").read_text()
    # --max-files: a fixed training set while a generation adds chunks
    import argparse

    from parmslab.models.__main__ import _load
    with h5py.File(tmp_path / "chunk_001.h5", "w") as h:
        h["V"], h["displacement"] = V[:20], U[:20]
    ns = argparse.Namespace(data=[str(tmp_path)], n_test=10, seed=0, threads=1, max_files=1)
    assert len(_load(ns)[0]) == 250
    ns.max_files = None
    assert len(_load(ns)[0]) == 270


def test_interrupted_study_resumes_to_the_same_points(data, tmp_path):
    """learning_curve(checkpoint=): a run killed after its second point resumes without retraining
    the scored points and ends with the points of an uninterrupted run; another study's
    checkpoint is refused; the CLI resumes from --out's .checkpoints and removes them when done."""
    from parmslab.models.study import learning_curve

    V, Z = data
    U = np.stack([0.05 * Z, -0.05 * Z, Z], axis=-1)
    kw = dict(sizes=[40, 80], fields=("z",), archs=("ours",), max_epochs=3,
              overrides={"hidden": (16,)}, progress=False)
    full = learning_curve(V[:120], U[:120], V[1500:1560], U[1500:1560], **kw)
    ck = tmp_path / "study.ckpt"
    seen = []

    def stop_after_two(p):
        seen.append(p)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        learning_curve(V[:120], U[:120], V[1500:1560], U[1500:1560], checkpoint=ck, on_point=stop_after_two, **kw)
    assert len(json.loads((ck / "points.json").read_text())["points"]) == 2
    # a snapshot (train=False) returns those two points, says it is partial, trains and deletes nothing
    snap = learning_curve(V[:120], U[:120], V[1500:1560], U[1500:1560], checkpoint=ck, train=False,
                          on_point=lambda p: pytest.fail("a snapshot trains nothing"), **kw)
    assert [p.r2 for p in snap.points] == [p.r2 for p in seen]
    assert snap.info["partial"]["points"] == 2 and snap.info["partial"]["of"] == len(full.points)
    assert len(snap.info["partial"]["missing"]) == len(full.points) - 2 and (ck / "points.json").is_file()
    with pytest.raises(ValueError, match="train=False needs the checkpoint"):
        learning_curve(V[:120], U[:120], V[1500:1560], U[1500:1560], train=False, **kw)
    new = []
    res = learning_curve(V[:120], U[:120], V[1500:1560], U[1500:1560], checkpoint=ck, on_point=new.append, **kw)
    assert len(new) == len(full.points) - 2                      # only the unscored ones were trained
    assert [(p.direction, p.n_train) for p in res.points] == [(p.direction, p.n_train) for p in full.points]
    assert [p.r2 for p in res.points] == pytest.approx([p.r2 for p in full.points], rel=1e-6)
    with pytest.raises(ValueError, match="another study"):
        learning_curve(V[:100], U[:100], V[1500:1560], U[1500:1560], checkpoint=ck, **kw)
    assert len(learning_curve(V[:100], U[:100], V[1500:1560], U[1500:1560], checkpoint=ck, resume=False,
                              **kw).points) == 4
    # the CLI: --patience checked, the checkpoint next to --out removed once the study is written
    from parmslab.models.__main__ import main
    with contextlib.redirect_stderr(io.StringIO()) as err:
        assert main(["study", "--patience", "0", "--data", str(_tiny_h5(tmp_path, V, Z)), "--out", str(tmp_path / "s.json")]) == 2
    assert re.search("--patience must be >= 1", err.getvalue()) and "python -m parmslab.models: error: " in err.getvalue()
    out = tmp_path / "s.json"
    assert main(["study", "--data", str(_tiny_h5(tmp_path, V, Z)), "--out", str(out), "--sizes", "20",
                 "--fields", "z", "--archs", "ours", "--max-epochs", "1", "--no-progress", "--n-test", "20"]) == 0
    assert len(json.loads(out.read_text())["points"]) == 2 and not out.with_suffix(".checkpoints").exists()
    # --snapshot of a killed CLI run: the record of its points so far, the checkpoint kept
    ckd = out.with_suffix(".checkpoints")
    ckd.mkdir()
    (ckd / "points.json").write_text(json.dumps({"fingerprint": "other", "points": []}))
    args = ["study", "--data", str(_tiny_h5(tmp_path, V, Z)), "--out", str(out), "--sizes", "20", "--fields", "z",
            "--archs", "ours", "--max-epochs", "1", "--no-progress", "--n-test", "20"]
    with contextlib.redirect_stderr(io.StringIO()) as err:
        assert main(args + ["--snapshot"]) == 2
    assert re.search("another study", err.getvalue()) and "python -m parmslab.models: error: " in err.getvalue()
    with contextlib.redirect_stderr(io.StringIO()) as err:
        assert main(args + ["--snapshot", "--fresh"]) == 2
    assert re.search("cannot be combined with --fresh", err.getvalue()) and "python -m parmslab.models: error: " in err.getvalue()
    import shutil
    shutil.rmtree(ckd)
    first = []
    from parmslab.models import study as study_mod
    orig = study_mod.learning_curve

    def killed(*a, **k):              # the CLI run killed after its first point
        def stop(p):
            first.append(p)
            raise KeyboardInterrupt
        return orig(*a, **{**k, "on_point": stop})
    study_mod.learning_curve = killed
    try:
        with pytest.raises(KeyboardInterrupt):
            main(args)
    finally:
        study_mod.learning_curve = orig
    assert main(args + ["--snapshot"]) == 0
    rec = json.loads(out.read_text())
    assert len(rec["points"]) == 1 and rec["info"]["partial"]["of"] == 2 and ckd.is_dir()
    assert "--snapshot" not in rec["info"]["command"] and rec["points"][0]["r2"] == pytest.approx(first[0].r2)
    md = out.with_suffix(".md").read_text()                  # the table beside the record
    assert "Partial record" in md and "| forward | z | ours | 20 |" in md


def test_study_with_mirror_images_trains_on_them(data, tmp_path):
    """learning_curve(augment="d4"): each network is fitted on 8 x the mirror images of its 90 %
    fit part and early-stopped on the others' images; size still counts FEM samples; the setting
    is part of the checkpoint's identity and of the result; a bad group is refused."""
    from parmslab.models.study import learning_curve

    V, Z = data
    U = np.stack([0.05 * Z, -0.05 * Z, Z], axis=-1)
    kw = dict(sizes=[40], fields=("z",), archs=("ours",), max_epochs=2, overrides={"hidden": (16,)},
              progress=False, directions=("forward",))
    ck = tmp_path / "ck"
    res = learning_curve(V[:60], U[:60], V[1500:1540], U[1500:1540], augment="d4", checkpoint=ck, **kw)
    (p,) = res.points
    assert p.n_train == 40 and res.info["augment"] == "d4"
    plain = learning_curve(V[:60], U[:60], V[1500:1540], U[1500:1540], **kw)
    assert plain.info["augment"] == "none" and plain.points[0].r2 != p.r2
    with pytest.raises(ValueError, match="another study"):       # the checkpoint knows its augmentation
        learning_curve(V[:60], U[:60], V[1500:1540], U[1500:1540], augment="mirror", checkpoint=ck, **kw)
    with pytest.raises(ValueError, match="augment must be one of"):
        learning_curve(V[:60], U[:60], V[1500:1540], U[1500:1540], augment="c4", **kw)
    from parmslab.models import ForwardMLP as F
    seen = {}
    orig = F.fit

    def spy(self, X, Y, *a, **k):
        seen["rows"], seen["val"] = len(X), len(k.get("X_val", ()))
        return orig(self, X, Y, *a, **k)

    F.fit = spy
    try:
        learning_curve(V[:60], U[:60], V[1500:1540], U[1500:1540], augment="d4", **kw)
    finally:
        F.fit = orig
    assert seen == {"rows": 8 * 36, "val": 8 * 4}


def _tiny_h5(tmp_path, V, Z, n=80):
    """A small dataset file in the generator's format (only the fields training reads)."""
    import h5py
    p = tmp_path / "tiny.h5"
    if not p.exists():
        with h5py.File(p, "w") as f:
            f["V"] = V[:n]
            f["displacement"] = np.stack([0 * Z[:n], 0 * Z[:n], Z[:n]], axis=-1)
    return p


def test_learning_curve_and_evaluation(data):
    from parmslab.models.study import StudyResult, evaluate, fem_resimulation, learning_curve

    V, Z = data
    U = np.stack([0.05 * Z, -0.05 * Z, Z], axis=-1)
    res = learning_curve(V[:120], U[:120], V[1500:1560], U[1500:1560], sizes=[40, 80, 5000],
                         fields=("z", "total"), max_epochs=2, overrides={"hidden": (16,)}, progress=False)
    assert res.info["sizes"] == [40, 80, 120]              # 5000 clipped to what exists
    assert len(res.points) == 2 * 2 * 2 * 3
    n, r2, m = res.curve("forward", "total", "paper")
    assert list(n) == [40, 80, 120] and np.all(np.isfinite(r2)) and np.all(m > 0)
    assert StudyResult.from_dict(res.as_dict()).points == res.points
    assert "| forward | z | ours | 40 |" in res.to_markdown()
    # evaluate() agrees with direct metric calls
    f = ForwardMLP(hidden=(16,), max_epochs=2).fit(V[:200], Z[:200], progress=False)
    inv = InverseMLP(hidden=(16,), max_epochs=2).fit(Z[:200], V[:200], progress=False)
    ev = evaluate(f, V[1500:1560], U[1500:1560], inv)
    assert ev.forward_r2 == pytest.approx(r2_score(Z[1500:1560], f.predict(V[1500:1560])))
    assert ev.inverse_r2 == pytest.approx(r2_score(V[1500:1560], inv.predict(Z[1500:1560])))

    class AnalyticSheet:                      # an exact "solver": the smooth map itself
        def __init__(self, V):
            self.z = smooth_map(np.asarray(V)[None])[0]
            self.converged = True

        def grid(self, n):
            return np.stack([0 * self.z, 0 * self.z, self.z], axis=-1)

    rm = fem_resimulation(Z[:3], {"exact": V[:3], "zero": np.zeros((3, 6, 6))},
                          solver=lambda V, geometry: AnalyticSheet(V))
    assert np.allclose(rm["exact"], 0.0) and np.allclose(rm["zero"], np.sqrt((Z[:3] ** 2).mean(axis=(1, 2))))


# ------------------------------------------------------- shipped models
def test_shipped_models_load_and_reproduce_their_metrics():
    """data/models/forward.pt and inverse.pt: loadable, checked, and their stated metrics reproducible."""
    import json
    from pathlib import Path

    from parmslab.control import inverse
    from parmslab.models.data import load_fem_data
    from parmslab.models.study import evaluate

    d = Path(__file__).resolve().parent.parent / "data" / "models"
    fwd = load_model(d / "forward.pt", geometry=G, n=20)
    inv = load_model(d / "inverse.pt", geometry=G, n=20)
    assert fwd.predict(np.zeros((6, 6))).shape == (20, 20) and inv.predict(np.zeros((3, 20, 20))).shape == (3, 6, 6)
    m = json.loads((d / "metrics.json").read_text())
    assert fwd.metadata["provisional"] == (m["n_train"] < 5000) == m["provisional"]
    assert fwd.metadata["n_train"] == m["n_train"]
    # the stated held-out metrics are what these files give on the stated split
    from parmslab.models.data import _digest

    root = d.parent.parent
    files = [root / f["file"] for f in m["dataset"]["files"]]
    # exact reproduction while the training files are those the models were made from
    if all(p.is_file() and _digest(p) == f["sha1"] for p, f in zip(files, m["dataset"]["files"])):
        data = load_fem_data(files)
        assert len(data) == m["dataset"]["samples"]
        te = np.array(m["test_indices"])
        assert len(te) == m["n_test"]
        ev = evaluate(fwd, data.V[te], data.U[te], inv)
        assert ev.forward_r2 == pytest.approx(m["evaluation"]["forward_r2"], abs=1e-6)
        assert ev.inverse_r2 == pytest.approx(m["evaluation"]["inverse_r2"], abs=1e-6)
    V = inverse(fwd.predict(np.zeros((6, 6))), "optimise")       # the shipped pair through control
    assert V.shape == (6, 6) and V.constraints.satisfied


def test_ensemble_is_the_mean_of_its_members_saves_loads_and_resumes(tmp_path):
    """ForwardMLP(members=k): k seeds trained in turn, the mean predicted, saved and loaded
    as one file; a run killed after a member finished does not train that member again;
    the NumPy objective of control.inverse and both Jacobians agree with torch."""
    import torch
    from parmslab.control import _jacobian, _numpy_net
    from parmslab.feedback import model_jacobian
    from parmslab.models import EnsembleModule
    rng = np.random.default_rng(4)
    V = rng.uniform(-1, 1, (120, 6, 6))
    Y = np.tanh(V.reshape(120, -1) @ rng.normal(size=(36, 9)) / 4).reshape(120, 3, 3)
    m = ForwardMLP(n=3, hidden=(16,), members=3, max_epochs=8, patience=50, seed=5)
    ck = tmp_path / "f.ckpt"
    m.fit(V, Y, progress=False, checkpoint=ck)
    assert isinstance(m.module, EnsembleModule) and len(m.module.members) == 3
    assert [d["seed"] for d in m.metadata["members"]] == [5, 6, 7]
    x = torch.as_tensor(V[:4].reshape(4, -1), dtype=torch.float32)
    with torch.no_grad():
        mean = sum(mm(x) for mm in m.module.members).numpy() / 3
        one = m.module.members[0](x).numpy()
    P = m.predict(V[:4]).reshape(4, -1)
    assert np.allclose(P, mean, atol=1e-6) and not np.allclose(P, one, atol=1e-4)
    m.save(tmp_path / "e.pt")
    m2 = load_model(tmp_path / "e.pt")
    assert m2.members == 3 and np.array_equal(m2.predict(V[:4]), m.predict(V[:4]))
    net = _numpy_net(m)
    y, _ = net.forward(V[0].ravel())
    assert np.abs(y - P[0]).max() < 1e-5
    J = _jacobian(m.torch_module(torch.float64), V[0].ravel())
    assert np.abs(net.jacobian(V[0].ravel()) - J).max() < 1e-5 * max(1.0, np.abs(J).max())
    assert np.abs(model_jacobian(m, V[0]) - J).max() < 1e-9
    # resume: member 0 finished (its .done file), then the run died; it is loaded, not retrained
    m3 = ForwardMLP(n=3, hidden=(16,), members=2, max_epochs=5, patience=50, seed=1)
    calls = []
    m3.fit(V, Y, progress=False, checkpoint=tmp_path / "r.ckpt", callback=lambda e, h: calls.append(e))
    first = m3.module.members[0].net[0].weight.detach().clone()
    import shutil
    done = tmp_path / "r.ckpt.m0.done"
    assert not done.exists()                    # cleaned up after a complete fit
    m4 = ForwardMLP(n=3, hidden=(16,), members=2, max_epochs=5, patience=50, seed=1)
    n_before = len(calls)

    def die(e, h, state={"member": 0}):
        calls.append(e)
        if (tmp_path / "r2.ckpt.m0.done").exists():
            raise KeyboardInterrupt             # killed while training member 1
    with pytest.raises(KeyboardInterrupt):
        m4.fit(V, Y, progress=False, checkpoint=tmp_path / "r2.ckpt", callback=die)
    assert (tmp_path / "r2.ckpt.m0.done").exists()
    m5 = ForwardMLP(n=3, hidden=(16,), members=2, max_epochs=5, patience=50, seed=1)
    k = len(calls)
    m5.fit(V, Y, progress=False, checkpoint=tmp_path / "r2.ckpt", callback=lambda e, h: calls.append(e))
    assert len(calls) - k < 5 + 1               # only member 1 trained (at most its 5 epochs)
    assert torch.equal(m5.module.members[0].net[0].weight, first)
    shutil.rmtree(tmp_path, ignore_errors=True)
    with pytest.raises(ValueError, match="members"):
        ForwardMLP(members=0)


def _smooth_map(V, W):
    """z = sin(W v) with its exact Jacobian cos(W v) W (a stand-in with known slopes)."""
    a = np.einsum("zv,nv->nz", W, V.reshape(len(V), -1))
    return np.sin(a), np.cos(a)[:, :, None] * W[None]


def test_sobolev_training_uses_the_jacobians():
    g = ArrayGeometry(rows=2, cols=2, margin=0.0)
    rng = np.random.default_rng(3)
    W = rng.normal(0, 1.2, (16, 4))
    V = rng.uniform(-1, 1, (40, 2, 2))
    Vt = rng.uniform(-1, 1, (400, 2, 2))
    Z, J = _smooth_map(V, W)
    Zt, _ = _smooth_map(Vt, W)
    kw = dict(geometry=g, n=4, hidden=(64, 64), max_epochs=400, patience=400, seed=0)
    plain = ForwardMLP(**kw).fit(V, Z.reshape(-1, 4, 4), progress=False)
    sob = ForwardMLP(**kw).fit(V, Z.reshape(-1, 4, 4), jacobians=J, progress=False)
    wrong = ForwardMLP(**kw).fit(V, Z.reshape(-1, 4, 4), jacobians=-J, progress=False)
    r_plain, r_sob, r_wrong = (m.score(Vt, Zt.reshape(-1, 4, 4)) for m in (plain, sob, wrong))
    assert r_sob > r_plain + 0.2 and r_sob > 0.9, (r_plain, r_sob)   # measured 0.593 -> 0.939
    assert r_wrong < r_plain, (r_plain, r_wrong)       # the slopes are really learned
    # the inverse learns that a step J dV along the data maps back to dV
    inv_kw = dict(geometry=g, n=4, hidden=(64, 64), max_epochs=150, patience=150, seed=0)
    ip = InverseMLP(**inv_kw).fit(Z.reshape(-1, 4, 4), V, progress=False)
    isob = InverseMLP(**inv_kw).fit(Z.reshape(-1, 4, 4), V, jacobians=J, progress=False)
    assert isob.score(Zt.reshape(-1, 4, 4), Vt) > ip.score(Zt.reshape(-1, 4, 4), Vt)
    with pytest.raises(ValueError, match="jacobians must have shape"):
        ForwardMLP(**kw).fit(V, Z.reshape(-1, 4, 4), jacobians=J[:, :8], progress=False)
    with pytest.raises(ValueError, match="field 'z'"):
        ForwardMLP(geometry=g, n=4, field="total", hidden=(8,)).fit(
            V, np.abs(Z.reshape(-1, 4, 4)), jacobians=J, progress=False)


# ------------------------------------------------------------- symmetry
def _d4(a: np.ndarray, k: int) -> np.ndarray:
    """The k-th element of D4 on the last two axes (k in 0..7; 4-7 add the transpose)."""
    a = np.flip(a, -1) if k & 1 else a
    a = np.flip(a, -2) if k & 2 else a
    return np.swapaxes(a, -1, -2) if k & 4 else a


def test_symmetrised_prediction_is_equivariant_and_exact_for_equivariant_nets(data, tmp_path):
    """The group average is exactly D4-equivariant (as the FEM is), the forward Jacobian and the
    NumPy objective of control agree with it, it survives save/load, and on a map with that
    symmetry it scores at least as well as the bare network it averages."""
    from parmslab import control

    V, Z = data
    fwd = ForwardMLP(hidden=(64, 64), max_epochs=40, patience=20, seed=3).fit(V[:1200], Z[:1200], progress=False)
    bare = fwd.predict(V[1500:1600])
    with pytest.raises(ValueError, match="symmetry must be one of"):
        fwd.symmetry = "c4"
    fwd.symmetry = "d4"
    P = fwd.predict(V[1500:1600])
    for k in range(8):   # f(g V) = g f(V) for every symmetry of the square
        assert np.allclose(fwd.predict(np.ascontiguousarray(_d4(V[1500:1600], k))), _d4(P, k), atol=1e-4)
    # not a no-op: the bare network is not equivariant
    assert np.abs(bare - P).max() > 1e-3
    # the map is D4-symmetric (a symmetric blur of V), so averaging cannot hurt in expectation
    assert r2_score(Z[1500:1600].reshape(100, -1), P.reshape(100, -1)) >= \
        r2_score(Z[1500:1600].reshape(100, -1), bare.reshape(100, -1)) - 1e-3
    # Jacobian: forward mode through the average against central differences (float64 module)
    v = 0.8 * V[1700]
    J = fwd.jacobian(v)
    mod = fwd.torch_module(torch.float64)
    x = torch.as_tensor(v.ravel(), dtype=torch.float64)
    Jad = torch.autograd.functional.jacobian(lambda t: mod(t.reshape(1, -1))[0], x).numpy()
    assert J.shape == (400, 36) and np.allclose(J, Jad, atol=1e-8)
    # control's NumPy network: value, gradient and Jacobian of the same average
    net = control._numpy_net(fwd)
    y, tape = net.forward(v.ravel(), keep=True)
    assert np.allclose(y, fwd.predict(v).ravel(), atol=1e-4)
    gy = np.random.default_rng(0).normal(size=400)
    assert np.allclose(net.vjp(tape, gy), J.T @ gy, atol=1e-3 * np.abs(J.T @ gy).max())
    assert np.allclose(net.jacobian(v.ravel()), J, atol=1e-4 * np.abs(J).max())
    path = fwd.save(tmp_path / "f.pt")
    back = load_model(path)
    assert back.symmetry == "d4" and np.allclose(back.predict(V[1500:1510]), P[:10], atol=1e-5)
    assert "d4-symmetrised" in repr(back)


def test_symmetrised_displacement_and_inverse_transform_as_vectors(data):
    """Displacement outputs flip / swap components under the mirror images; an inverse model's
    group average maps mirrored surfaces to mirrored voltages."""
    V, Z = data
    rng = np.random.default_rng(5)
    U = np.stack([rng.normal(size=Z.shape[:3]), rng.normal(size=Z.shape[:3]), Z], axis=-1)[:300]
    fwd = ForwardMLP(field="displacement", hidden=(16,), max_epochs=2, seed=0, symmetry="d4").fit(
        V[:300], U, progress=False)
    P = fwd.predict(V[:5])
    Q = fwd.predict(np.ascontiguousarray(np.flip(V[:5], -1)))          # x -> -x
    want = np.flip(P, -2).copy()
    want[..., 0] *= -1
    assert np.allclose(Q, want, atol=1e-4)
    Q = fwd.predict(np.ascontiguousarray(np.swapaxes(V[:5], -1, -2)))  # x <-> y
    want = np.swapaxes(P, 1, 2)[..., [1, 0, 2]]
    assert np.allclose(Q, want, atol=1e-4)
    inv = InverseMLP(hidden=(16,), max_epochs=2, seed=0, symmetry="mirror").fit(Z[:300], V[:300], progress=False)
    A = inv.predict(Z[:5])
    B = inv.predict(np.ascontiguousarray(np.flip(Z[:5], -2)))           # y -> -y
    assert np.allclose(B, np.flip(A, -2), atol=1e-5)


def test_distilled_student_learns_the_teacher_and_stops_on_fem_data(data):
    """distill_forward: FEM fit samples plus teacher-labelled synthetic patterns, early stopping on the
    FEM validation samples only; the student approaches the teacher's accuracy."""
    from parmslab.models.distill import distill_forward

    V, Z = data
    teacher = ForwardMLP(hidden=(64, 64), max_epochs=60, patience=30, seed=2, symmetry="d4").fit(
        V[:1000], Z[:1000], progress=False)
    with pytest.raises(TypeError, match="teacher must be a ForwardMLP"):
        distill_forward(object(), V[:10], Z[:10], V[10:20], Z[10:20])
    with pytest.raises(ValueError, match="n_synthetic"):
        distill_forward(teacher, V[:10], Z[:10], V[10:20], Z[10:20], n_synthetic=-1)
    student = ForwardMLP(hidden=(64, 64), max_epochs=60, patience=30, seed=5)
    st = distill_forward(teacher, V[:300], Z[:300], V[1000:1200], Z[1000:1200], n_synthetic=3000,
                         student=student)
    assert st.history.n_val == 200 and st.history.n_train == 3300
    assert st.metadata["distilled"]["n_synthetic"] == 3000 and st.metadata["distilled"]["teacher_symmetry"] == "d4"
    held = slice(1500, 1800)
    r_t, r_s = teacher.score(V[held], Z[held]), st.score(V[held], Z[held])
    alone = ForwardMLP(hidden=(64, 64), max_epochs=60, patience=30, seed=5).fit(
        V[:300], Z[:300], X_val=V[1000:1200], Y_val=Z[1000:1200], progress=False).score(V[held], Z[held])
    assert r_s > alone + 0.01 and r_s > r_t - 0.05          # the labels carry the teacher's knowledge
    # fresh draws from a labelled pool each epoch (per_epoch): still learns from the teacher
    sp = distill_forward(teacher, V[:300], Z[:300], V[1000:1200], Z[1000:1200], n_synthetic=3000, per_epoch=1000,
                         student=ForwardMLP(hidden=(64, 64), max_epochs=60, patience=30, seed=5))
    assert sp.metadata["distilled"]["per_epoch"] == 1000 and sp.score(V[held], Z[held]) > alone + 0.01
    with pytest.raises(ValueError, match="per_epoch"):
        distill_forward(teacher, V[:10], Z[:10], V[10:20], Z[10:20], n_synthetic=5, per_epoch=6)


def test_jacobian_rows_train_exactly_like_the_dense_nan_array():
    """JacobianRows (only the rows that have one) and the dense (N, n_z, n_V) array with NaN rows
    give the same Sobolev training, bit for bit; bad rows are refused."""
    from parmslab.models.training import JacobianRows

    rng = np.random.default_rng(4)
    V = rng.uniform(-1, 1, (120, 6, 6))
    Z = smooth_map(V)
    J = np.full((120, 400, 36), np.nan, np.float32)
    J[::3] = rng.normal(size=(40, 400, 36)).astype(np.float32)
    jr = JacobianRows.from_dense(J)
    assert jr.shape == J.shape and len(jr.J) == 40 and np.array_equal(jr.dense(), J, equal_nan=True)
    a = ForwardMLP(hidden=(16,), max_epochs=3, seed=0, sobolev=1.0).fit(V, Z, jacobians=J, progress=False)
    b = ForwardMLP(hidden=(16,), max_epochs=3, seed=0, sobolev=1.0).fit(V, Z, jacobians=jr, progress=False)
    for p, q in zip(a.module.parameters(), b.module.parameters()):
        assert torch.equal(p, q)
    c = ForwardMLP(hidden=(16,), max_epochs=3, seed=0, sobolev=1.0).fit(V, Z, progress=False)
    assert not all(torch.equal(p, q) for p, q in zip(a.module.parameters(), c.module.parameters()))
    with pytest.raises(ValueError, match="rows must be -1"):
        JacobianRows(np.array([0, 5]), np.zeros((2, 3, 2)))


def test_sobolev_distillation_gives_the_student_the_teachers_slopes(data):
    """distill_forward(sobolev > 0): matching the (symmetrised) teacher's directional derivatives on
    synthetic patterns brings the student's Jacobian closer to the teacher's than values alone."""
    from parmslab.control import _numpy_net
    from parmslab.models.distill import distill_forward, teacher_jacobians

    V, Z = data
    teacher = ForwardMLP(hidden=(64, 64), max_epochs=25, patience=20, seed=2, symmetry="d4").fit(
        V[:1000], Z[:1000], progress=False)
    x = V[1500:1510]
    Jt = teacher_jacobians(teacher, x)
    assert np.allclose(Jt[0], teacher.jacobian(x[0]), atol=1e-4 * np.abs(Jt[0]).max())
    with pytest.raises(ValueError, match="n_jacobian"):
        distill_forward(teacher, V[:10], Z[:10], V[10:20], Z[10:20], n_synthetic=5, n_jacobian=6, sobolev=1.0)
    errs = {}
    for w in (0.0, 1.0):
        st = distill_forward(teacher, V[:200], Z[:200], V[1000:1200], Z[1000:1200], n_synthetic=600,
                             sobolev=w, n_jacobian=600 if w else 0,
                             student=ForwardMLP(hidden=(64, 64), max_epochs=30, patience=30, seed=5))
        net = _numpy_net(st, "none")
        errs[w] = np.mean([np.linalg.norm(net.jacobian(v.ravel()) - j) / np.linalg.norm(j) for v, j in zip(x, Jt)])
        if w:
            assert st.metadata["distilled"]["sobolev"] == 1.0 and st.metadata["distilled"]["n_jacobian"] == 600
    assert errs[1.0] < 0.8 * errs[0.0], errs            # measured 0.092 against 0.138


def test_sobolev_weight_is_per_sample():
    """The derivative term of a batch weighs the fraction of its rows that carry a Jacobian: a
    linear network whose Jacobian is twice the target has relative derivative error exactly 1,
    so the loss grows by sobolev x k / B when k of B rows carry it."""
    from parmslab.models.training import _sobolev_loss

    class Lin(torch.nn.Module):
        def __init__(self, A):
            super().__init__()
            self.A = torch.nn.Parameter(torch.as_tensor(A, dtype=torch.float32))

        def normalised(self, x):
            return x @ self.A.T

    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 3))
    m = Lin(A)
    xb = torch.as_tensor(rng.normal(size=(8, 3)), dtype=torch.float32)
    yb = m.normalised(xb).detach() + 0.1
    jt = torch.as_tensor(np.stack([A / 2] * 8), dtype=torch.float32)                 # the target slopes: half the network's
    one = torch.ones(1, dtype=xb.dtype)
    for k in (1, 4, 8):
        jrow = torch.as_tensor(np.r_[np.arange(k), -np.ones(8 - k)].astype(np.int64))
        base = float(_sobolev_loss(m, xb, yb, jt, jrow, one, one, "forward", 0.0, torch.Generator().manual_seed(0)))
        with_j = float(_sobolev_loss(m, xb, yb, jt, jrow, one, one, "forward", 2.0, torch.Generator().manual_seed(0)))
        assert base == pytest.approx(0.01, rel=1e-5)
        assert with_j - base == pytest.approx(2.0 * k / 8, rel=1e-5), k


def test_pool_draws_fresh_rows_each_epoch_and_resumes(data, tmp_path):
    """``fit(pool=(start, per_epoch))``: the rows before ``start`` are in every epoch, ``per_epoch`` of the
    pool's are drawn afresh (seeded), so an epoch costs start + per_epoch rows; a killed run resumes to the
    same end; bad pools are refused with one line."""
    V, Z = data
    X, Y, Xv, Yv = V[:200], Z[:200], V[300:340], Z[300:340]
    kw = dict(hidden=(16,), max_epochs=12, patience=1000, seed=3, batch_size=10)
    seen: list = []
    m = ForwardMLP(**kw)
    orig = m.module.normalised

    def spy(x):
        seen.append(int(x.shape[0]))
        return orig(x)

    m.module.normalised = spy
    m.fit(X, Y, X_val=Xv, Y_val=Yv, progress=False, pool=(50, 30))
    # 12 epochs of (50 + 30) rows in batches of 10, plus one validation pass (40 rows) per epoch
    assert seen.count(10) == 12 * 8 and seen.count(40) == 12
    ref = ForwardMLP(**kw).fit(X, Y, X_val=Xv, Y_val=Yv, progress=False, pool=(50, 30))
    full = ForwardMLP(**kw).fit(X, Y, X_val=Xv, Y_val=Yv, progress=False)
    assert ref.history.val_loss != full.history.val_loss
    ck = tmp_path / "p.ckpt"

    def stop(epoch, hist):
        if epoch == 7:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        ForwardMLP(**kw).fit(X, Y, X_val=Xv, Y_val=Yv, progress=False, pool=(50, 30), checkpoint=ck,
                             checkpoint_every=5, callback=stop)
    res = ForwardMLP(**kw).fit(X, Y, X_val=Xv, Y_val=Yv, progress=False, pool=(50, 30), checkpoint=ck)
    assert res.history.resumed_at == [5] and res.history.val_loss == ref.history.val_loss
    with pytest.raises(ValueError, match="fingerprint"):            # another pool is other settings
        ForwardMLP(**kw).fit(X, Y, X_val=Xv, Y_val=Yv, progress=False, pool=(50, 20), checkpoint=ck)
    with pytest.raises(ValueError, match="validation set"):
        ForwardMLP(**kw).fit(X, Y, progress=False, pool=(50, 30))
    with pytest.raises(ValueError, match="per_epoch"):
        ForwardMLP(**kw).fit(X, Y, X_val=Xv, Y_val=Yv, progress=False, pool=(50, 151))
    with pytest.raises(ValueError, match="two integers"):
        ForwardMLP(**kw).fit(X, Y, X_val=Xv, Y_val=Yv, progress=False, pool=(50.0, 30))


# ---- the conditioning bound on the inverse (identifiability_bound) ----

def test_identifiability_bound_matches_monte_carlo_bayes_estimator():
    """For a linear map with Gaussian voltages the bound is the Bayes estimator's R2: checked by sampling."""
    from parmslab.models.study import identifiability_bound
    rng = np.random.default_rng(3)
    k, m, S = 5, 12, 4
    A = rng.normal(size=(k, k))
    C = A @ A.T + 0.2 * np.eye(k)                       # correlated prior
    Js = rng.normal(size=(S, m, k)) * np.array([3.0, 1.0, 0.3, 0.1, 0.03])   # ill-conditioned columns
    V = rng.multivariate_normal(np.zeros(k), C, size=40000)
    sig = 0.2
    b = identifiability_bound(Js, V, sigma=[sig])
    Ce = np.cov(V.T)
    errs = []
    for J in Js:                                         # Monte Carlo: z = J v + noise, v_hat = E[v | z]
        Vt = rng.multivariate_normal(np.zeros(k), C, size=20000)
        Z = Vt @ J.T + sig * rng.normal(size=(20000, m))
        G = Ce @ J.T @ np.linalg.inv(J @ Ce @ J.T + sig ** 2 * np.eye(m))
        errs.append(((Vt - Z @ G.T) ** 2).mean(0))
    r2_mc = 1 - np.mean(errs, 0) / np.diag(Ce)
    np.testing.assert_allclose(b.r2_pixel[0], r2_mc, atol=0.02)
    assert abs(b.r2[0] - r2_mc.mean()) < 0.01
    assert b.samples == S and b.singular_values.shape == (k,)
    assert np.all(np.diff(b.singular_values) <= 0)


def test_identifiability_bound_limits_and_monotone():
    from parmslab.models.study import identifiability_bound
    rng = np.random.default_rng(0)
    J = np.zeros((2, 6, 3)); J[:, :3, :2] = np.eye(3)[:, :2] * 5.0      # pixel 2 moves nothing
    J[1, 0, 0] = np.nan                                                  # a sample without a Jacobian: skipped
    V = rng.normal(size=(5000, 3))
    b = identifiability_bound(J, V, sigma=[1e-3, 0.1, 1.0, 100.0])
    assert b.samples == 1
    assert abs(b.r2_pixel[0, 2]) < 0.05                    # invisible pixel: nothing to recover (independent prior)
    assert b.r2_pixel[0, 0] > 0.999                        # a precise surface recovers a visible pixel
    assert b.r2_pixel[-1, 0] < 0.01                        # a useless surface recovers nothing
    assert np.all(np.diff(b.r2) < 0)                       # coarser precision, lower bound
    s = b.sigma_for(float(b.r2[1]))
    assert abs(s - 0.1) < 1e-9 and np.isnan(b.sigma_for(1.5))
    assert set(b.as_dict()) >= {"sigma_mm", "r2", "r2_pixel", "singular_values_mm_per_V", "samples"}


@pytest.mark.parametrize("kw, msg", [
    (dict(J=np.ones((2, 4))), "J must be"),
    (dict(V_prior=np.ones((10, 5))), "pixels per sample"),
    (dict(sigma=[0.1, -1.0]), "sigma must be > 0"),
    (dict(sigma=[np.nan]), "sigma must be > 0"),
    (dict(J=np.full((2, 4, 3), np.nan)), "no sample without NaN"),
    (dict(V_prior=np.ones((10, 3))), "zero variance"),
])
def test_identifiability_bound_bad_input(kw, msg):
    from parmslab.models.study import identifiability_bound
    args = dict(J=np.ones((2, 4, 3)), V_prior=np.random.default_rng(0).normal(size=(10, 3)), sigma=[0.1])
    args.update(kw)
    with pytest.raises(ValueError, match=msg):
        identifiability_bound(**args)


def test_identify_cli_reads_the_datasets_jacobians(tmp_path):
    import h5py

    from parmslab.dataset import _quantise
    from parmslab.models.__main__ import main
    from parmslab.models.study import identifiability_bound
    rng = np.random.default_rng(1)
    N = 60
    A = rng.normal(size=(400, 36)) * np.geomspace(3, 0.01, 36)      # a linear sheet with weak directions
    V = rng.uniform(-1, 1, size=(N, 6, 6))
    Z = (V.reshape(N, 36) @ A.T).reshape(N, 20, 20)
    q, sc = _quantise(np.repeat(A[None], N, 0).astype(np.float32))
    with h5py.File(tmp_path / "chunk_00000.h5", "w") as f:
        f["V"], f["displacement"] = V, np.stack([0 * Z, 0 * Z, Z], axis=-1)
        f["dzdV"], f["dzdV_scale"] = q, sc
    out = tmp_path / "ident.json"
    assert main(["identify", "--data", str(tmp_path), "--sigma", "0.3", "0.01", "--models", "",
                 "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["sigma_mm"] == [0.01, 0.3] and r["samples"] == N and "shipped_inverse" not in r
    b = identifiability_bound(np.repeat(A[None], 2, 0), V, sigma=[0.01, 0.3])
    np.testing.assert_allclose(r["r2"], b.r2, atol=2e-3)                # int8 storage of J
    assert r["r2"][0] > r["r2"][1] and r["command"].startswith("python -m parmslab.models identify")
    with contextlib.redirect_stderr(io.StringIO()) as err:
        assert main(["identify", "--data", str(tmp_path), "--sigma", "0", "--models", "", "--out", ""]) == 2
    assert re.search("--sigma must be > 0", err.getvalue()) and "python -m parmslab.models: error: " in err.getvalue()


def test_train_finish_flag(data, tmp_path, capsys):
    from parmslab.models.__main__ import main
    V, Z = data
    src = str(_tiny_h5(tmp_path, V, Z))
    args = ["train", "--data", src, "--out", str(tmp_path / "m"), "--n-test", "20", "--max-epochs", "1",
            "--no-progress", "--augment", "none", "--members", "1"]
    with contextlib.redirect_stderr(io.StringIO()) as err:
        assert main(args + ["--finish", "--fresh"]) == 2
    assert re.search("cannot go with --fresh", err.getvalue()) and "python -m parmslab.models: error: " in err.getvalue()
    assert main(args + ["--finish"]) == 0                  # nothing interrupted: trains as usual
    assert "no interrupted network" in capsys.readouterr().out
    assert "--finish" in (tmp_path / "m" / "README.md").read_text()
    # a dataset of many chunks is one line in the README (the digests stay in metrics.json)
    from parmslab.models.__main__ import _write_readme
    m = tmp_path / "m"
    res = json.loads((m / "metrics.json").read_text())
    f0 = res["dataset"]["files"][0]
    res["dataset"]["files"] = [{**f0, "file": f"chunk_{i:05d}.h5", "samples": 10} for i in range(600)]
    _write_readme(m, res, load_model(m / "forward.pt"), load_model(m / "inverse.pt"), "")
    text = (m / "README.md").read_text()
    assert "600 files, `chunk_00000.h5` ... `chunk_00599.h5` (6000 samples" in text and f0["sha1"] not in text


def test_merge_grows_the_shipped_inverse_into_an_ensemble(data, tmp_path):
    import shutil

    from parmslab.models.__main__ import main
    from parmslab.models.data import load_fem_data
    import h5py
    V, Z = data

    def flagged(path, V, Z, n=90):             # the generator's own test flag: the split does not depend on --seed
        with h5py.File(path, "w") as f:
            f["V"], f["displacement"] = V[:n], np.stack([0 * Z[:n], 0 * Z[:n], Z[:n]], axis=-1)
            f["test"] = np.arange(n) % 6 == 5
        return str(path)

    src = flagged(tmp_path / "flagged.h5", V, Z)
    m, m2 = tmp_path / "m", tmp_path / "m2"
    base = ["train", "--data", src, "--max-epochs", "2", "--no-progress", "--augment", "none",
            "--members", "1", "--symmetry", "none"]
    assert main(base + ["--out", str(m)]) == 0
    shutil.copytree(m, m2)
    assert main(base + ["--out", str(m2), "--only", "inverse", "--seed", "1", "--no-readme"]) == 0
    a, b = load_model(m / "inverse.pt"), load_model(m2 / "inverse.pt")
    assert main(["merge", "--models", str(m), "--add", str(m2 / "inverse.pt")]) == 0
    e = load_model(m / "inverse.pt")
    d = load_fem_data(src)
    S = d.surface("z")[:5]
    assert e.members == 2 and len(e.metadata["members"]) == 2
    pa, pb, pe = a.predict(S), b.predict(S), e.predict(S)
    inside = (np.abs(pa) < 0.999) & (np.abs(pb) < 0.999)     # predictions are clipped to the voltage window
    assert inside.mean() > 0.8
    np.testing.assert_allclose(pe[inside], ((pa + pb) / 2)[inside], atol=1e-5)
    res = json.loads((m / "metrics.json").read_text())
    te = np.asarray(res["test_indices"])
    assert res["evaluation"]["inverse_r2"] == pytest.approx(e.score(d.surface("z")[te], d.V[te]))
    text = (m / "README.md").read_text()
    assert "--only inverse --seed 1" in text and "# run in a copy of this directory" in text and " merge " in text
    # a network trained on other data (its training set could hold the held-out samples) is refused
    other = tmp_path / "o"
    other.mkdir()
    src2 = flagged(other / "other.h5", V[100:], Z[100:])
    assert main(base[:2] + [src2] + base[3:] + ["--out", str(other / "m"), "--no-readme"]) == 0
    with contextlib.redirect_stderr(io.StringIO()) as err:
        assert main(["merge", "--models", str(m), "--add", str(other / "m" / "inverse.pt")]) == 2
    assert re.search("not trained on this pair's dataset and split", err.getvalue()) and "python -m parmslab.models: error: " in err.getvalue()
    # --replace: the added network takes the shipped one's place, and the merge leaves the remake chain
    assert main(["merge", "--models", str(m), "--add", str(m2 / "inverse.pt"), "--replace"]) == 0
    r = load_model(m / "inverse.pt")
    assert r.members == 1 and np.allclose(r.predict(S), b.predict(S))
    res = json.loads((m / "metrics.json").read_text())
    assert [x["command"].split()[3] for x in res["rescored"]] == ["train", "merge"]     # made by, taken over by
    assert res["rescored"][-1]["command"].endswith("--replace")
    assert res["evaluation"]["inverse_r2"] == pytest.approx(r.score(d.surface("z")[te], d.V[te]))
    # a later inverse-only run supersedes the merged members in the remake chain
    assert main(base + ["--out", str(m), "--only", "inverse", "--no-readme"]) == 0
    res = json.loads((m / "metrics.json").read_text())
    assert not any(r.get("merged_inverse") for r in res["rescored"])
    assert load_model(m / "inverse.pt").members == 1


def test_merge_models_refuses_other_architectures(data):
    from parmslab.models import merge_models
    V, Z = data
    a = ForwardMLP(hidden=(8,), max_epochs=1).fit(V[:64], Z[:64], progress=False)
    b = ForwardMLP(hidden=(16,), max_epochs=1).fit(V[:64], Z[:64], progress=False)
    with pytest.raises(ValueError, match=r"models\[1\].hidden = \(16,\) differs"):
        merge_models([a, b])
    with pytest.raises(ValueError, match="at least 2"):
        merge_models([a])
    with pytest.raises(ValueError, match="untrained"):
        merge_models([a, ForwardMLP(hidden=(8,))])
    a1, a2 = (ForwardMLP(hidden=(8,), max_epochs=1, seed=k).fit(V[:64], Z[:64], progress=False) for k in (1, 2))
    c = merge_models([a, merge_models([a1, a2])])            # ensembles are flattened
    assert c.members == 3 and c.n_parameters == 3 * a.n_parameters
    with pytest.raises(ValueError, match=r"models\[1\] network 0 is the same network as models\[0\] network 0"):
        merge_models([a, a])
    import copy
    with pytest.raises(ValueError, match=r"models\[1\] network 1 is the same network as models\[0\] network 1"):
        a3 = ForwardMLP(hidden=(8,), max_epochs=1, seed=3).fit(V[:64], Z[:64], progress=False)
        merge_models([c, merge_models([a3, copy.deepcopy(a1)])])   # a copy of a network already merged in
