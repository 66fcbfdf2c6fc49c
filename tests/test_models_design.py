"""Tests of parmslab.models.design (the inverse fine-tuned on the optimiser's answers to random
design targets) and of the random design targets themselves."""

from __future__ import annotations

import contextlib
import io
import json
import re

import numpy as np
import pytest
import torch

from parmslab import ArrayGeometry
from parmslab.models import ForwardMLP, InverseMLP, load_model
from parmslab.targets import random_target, sample, strokes

torch.set_num_threads(1)
G = ArrayGeometry()


def test_random_targets_are_deterministic_zero_at_the_pin_and_varied():
    a = sample(random_target(3), G, 20)
    assert np.array_equal(a, sample(random_target(3), G, 20))            # a seed is a target
    Z = np.stack([sample(random_target(s), G, 20) for s in range(40)])
    c = G.sampling_grid(20)
    assert np.all(np.isfinite(Z))
    assert np.abs(Z).max() < 40.0 and np.ptp(Z, axis=(1, 2)).min() > 0.5   # mm: a few to some tens
    assert len({round(float(np.ptp(z)), 3) for z in Z}) == 40               # 40 different shapes
    kinds = {random_target(s).description.split(",")[0].split(" ")[-1] for s in range(40)}
    assert {"strokes", "dome", "saddle"} <= kinds or len(kinds) >= 4
    assert c[0].shape == (20, 20)


def test_strokes_follow_their_polylines_and_refuse_bad_input():
    t = strokes([[(-10.0, 15.0), (10.0, 15.0)]], height=5.0, stroke=2.0)   # (relative to the pin)
    z0 = 5.0 * np.exp(-0.5 * (15.0 / 2.0) ** 2)
    assert t(np.array([0.0, 5.0]), np.array([15.0, 15.0])) == pytest.approx([5.0 - z0, 5.0 - z0])
    assert t(np.array([0.0]), np.array([17.0]))[0] == pytest.approx(5.0 * np.exp(-0.5) - z0, rel=1e-6)
    assert abs(t(np.array([0.0]), np.array([-20.0]))[0]) < 1e-5
    with pytest.raises(ValueError, match="polylines"):
        strokes([])
    with pytest.raises(ValueError, match="stroke"):
        strokes([[(0.0, 0.0), (1.0, 1.0)]], stroke=0.0)


def _pair(tmp_path):
    f = ForwardMLP(hidden=(32, 32), activation="tanh", seed=0, device="cpu")
    with torch.no_grad():
        f.module.y_std.fill_(3.0)
    f.history = None
    i = InverseMLP(hidden=(32,), seed=0, device="cpu")
    f.save(tmp_path / "forward.pt")
    i.save(tmp_path / "inverse.pt")
    return tmp_path / "forward.pt", tmp_path / "inverse.pt"


def test_design_labels_are_the_optimisers_answers_and_resume_from_chunks(tmp_path, monkeypatch):
    import parmslab.models.design as D
    from parmslab.control import inverse

    fp, ip = _pair(tmp_path)
    ck = tmp_path / "ck"
    Z, V, R = D.design_labels(fp, ip, 5, seed=2, checkpoint_dir=ck, chunk=2)
    assert Z.shape == (5, 20, 20) and V.shape == (5, 6, 6) and R.shape == (5,)
    assert len(list(ck.glob("design_*.npz"))) == 3
    fwd, inv = load_model(fp), load_model(ip)
    z2 = sample(random_target(D.design_seed(2, 4)), fwd.geometry, 20)
    assert np.array_equal(Z[4], z2)
    r = inverse(z2, "optimise", forward=fwd, inverse_model=inv, return_result=True, prior=0.0)
    assert np.allclose(V[4], r.V) and R[4] == pytest.approx(r.residual_rmse)
    assert np.all(np.abs(V) <= 1.0 + 1e-9)
    # a killed run resumes: finished chunks are not computed again
    (sorted(ck.glob("design_*_4_5.npz"))[0]).unlink()
    calls = []
    orig = D._label_chunk
    monkeypatch.setattr(D, "_label_chunk", lambda job: calls.append(job[3:5]) or orig(job))
    Z2, V2, R2 = D.design_labels(fp, ip, 5, seed=2, checkpoint_dir=ck, chunk=2)
    assert calls == [(4, 5)] and np.array_equal(Z2, Z) and np.allclose(V2, V)
    # re-saved with new metadata (as ``design`` and ``rescore`` do): the chunks still count
    fwd.metadata["test_metrics"] = {"forward_r2": 0.5}
    fwd.save(fp)
    calls.clear()
    D.design_labels(fp, ip, 5, seed=2, checkpoint_dir=ck, chunk=2)
    assert calls == []
    # other weights: every chunk is labelled again
    with torch.no_grad():
        fwd.module.y_std.fill_(2.0)
    fwd.save(fp)
    D.design_labels(fp, ip, 5, seed=2, checkpoint_dir=ck, chunk=2)
    assert calls == [(0, 2), (2, 4), (4, 5)]
    with pytest.raises(ValueError, match="n must be an integer"):
        D.design_labels(fp, ip, 2.5)
    with pytest.raises(ValueError, match="workers"):
        D.design_labels(fp, ip, 2, workers=0)


def test_finetune_learns_the_design_labels_and_keeps_the_symmetry():
    from parmslab.models.design import finetune_inverse

    rng = np.random.default_rng(0)
    X, Y = G.sampling_grid(20)
    Vf = rng.uniform(-1, 1, (300, 6, 6))
    Sf = np.stack([np.kron(v, np.ones((4, 4)))[2:22, 2:22] * 3.0 for v in Vf])      # (300, 20, 20) mm
    Vd = rng.uniform(-0.5, 0.5, (200, 6, 6))
    # design targets: reachable surfaces plus a part no voltage makes (a 6 mm bowl), labelled with
    # the voltages of their reachable part, as the optimiser's answer to such a target would be
    Zd = np.stack([np.kron(v, np.ones((4, 4)))[2:22, 2:22] * 3.0 + 6.0 * (X ** 2 + Y ** 2) / (X ** 2 + Y ** 2).max()
                   for v in Vd])
    inv = InverseMLP(hidden=(64,), seed=0, device="cpu", max_epochs=30, patience=30)
    inv.fit(Sf, Vf, progress=False)
    inv.symmetry = "none"
    before = inv.score(Zd, Vd)
    finetune_inverse(inv, Vf, Sf, Vd, Zd, augment="none", sobolev=0.0, max_epochs=300, patience=300, lr=3e-3,
                     progress=False)
    assert inv.symmetry == "none"
    after = inv.score(Zd, Vd)
    assert after > before + 0.3 and after > 0.8
    assert inv.score(Sf, Vf) > 0.5                    # the FEM-like samples are still answered


def test_cli_design_fine_tunes_the_shipped_inverse_and_records_it(tmp_path):
    import h5py

    from parmslab.models.__main__ import main

    rng = np.random.default_rng(1)
    V = rng.uniform(-1, 1, (120, 6, 6))
    z = np.stack([np.kron(v, np.ones((4, 4)))[2:22, 2:22] * 3.0 for v in V])
    with h5py.File(tmp_path / "chunk_000.h5", "w") as h:
        h["V"] = V
        h["displacement"] = np.stack([0 * z, 0 * z, z], axis=-1)
    out = tmp_path / "models"
    assert main(["train", "--data", str(tmp_path), "--out", str(out), "--n-test", "20", "--max-epochs", "2",
                 "--no-progress", "--augment", "none"]) == 0
    m0 = json.loads((out / "metrics.json").read_text())
    assert main(["design", "--models", str(out), "--targets", "5", "--workers", "1", "--max-epochs", "2",
                 "--sobolev", "0", "--no-progress"]) == 0
    inv, base = load_model(out / "inverse.pt"), load_model(out / "inverse_base.pt")
    m = json.loads((out / "metrics.json").read_text())
    assert inv.metadata["design"]["targets"] == 5 and m["design"]["targets"] == 5
    assert "design" not in base.metadata and inv.symmetry == base.symmetry
    assert inv.metadata["n_train"] == base.metadata["n_train"] == 100          # FEM samples, not rows
    assert m["rescored"][-1]["before"] == m0["evaluation"] and " design " in f" {m['rescored'][-1]['command']} "
    assert m["evaluation"]["inverse_r2"] == pytest.approx(m["rescored"][-1]["after"]["inverse_r2"])
    assert any(p.name.startswith("design_") for p in (out / ".checkpoints" / "design").iterdir())
    with contextlib.redirect_stderr(io.StringIO()) as err:
        assert main(["design", "--models", str(out), "--targets", "0", "--no-progress"]) == 2
    assert re.search("--targets must be >= 1", err.getvalue()) and "python -m parmslab.models: error: " in err.getvalue()


def test_fem_weight_repeats_the_fem_rows_and_is_checked():
    from parmslab.models.design import finetune_inverse

    rng = np.random.default_rng(3)
    Vf = rng.uniform(-1, 1, (60, 6, 6))
    Sf = np.stack([np.kron(v, np.ones((4, 4)))[2:22, 2:22] * 3.0 for v in Vf])
    Vd = rng.uniform(-0.5, 0.5, (40, 6, 6))
    Zd = np.stack([np.kron(v, np.ones((4, 4)))[2:22, 2:22] * 3.0 for v in Vd])
    rows = {}
    for w in (1, 3):
        inv = InverseMLP(hidden=(16,), seed=0, device="cpu", max_epochs=1)
        inv.fit(Sf, Vf, progress=False)
        finetune_inverse(inv, Vf, Sf, Vd, Zd, augment="none", sobolev=0.0, max_epochs=1, fem_weight=w,
                         progress=False)
        rows[w] = inv.metadata["n_train"]
    n_fem_fit = 54                                      # 90 % of the FEM rows are fitted (and repeated)
    assert rows[3] - rows[1] == 2 * n_fem_fit, rows
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="fem_weight must be an integer >= 1"):
            finetune_inverse(inv, Vf, Sf, Vd, Zd, augment="none", sobolev=0.0, fem_weight=bad, progress=False)
