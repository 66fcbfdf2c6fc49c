"""Tests of the convolutional trunk of ForwardMLP (``trunk=``, :class:`PixelConv`): locality,
learning, Jacobians, symmetry, save/load, the optimiser, distillation and the CLI."""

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
from parmslab.models.mlp import CONV_HEAD, CONV_TRUNK, FORMAT_VERSION, PixelConv

torch.set_num_threads(1)

G = ArrayGeometry()


def local_map(V: np.ndarray, n: int = 20) -> np.ndarray:
    """A nonlinear map in which each grid point sees the pixels near it (a blur of tanh(V)), mm."""
    X, Y = G.sampling_grid(n)
    xc, yc = G.pixel_centres()
    W = np.exp(-((X[..., None, None] - xc) ** 2 + (Y[..., None, None] - yc) ** 2) / (2 * 6.0 ** 2))
    return 4.0 * np.einsum("xyij,bij->bxy", W, np.tanh(1.5 * V))


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(5)
    V = rng.uniform(-1, 1, (700, 6, 6))
    return V, local_map(V)


@pytest.fixture(scope="module")
def conv(data):
    V, Z = data
    return ForwardMLP(trunk=(16, 16), hidden=(64,), max_epochs=40, patience=20, batch_size=64,
                      seed=2).fit(V[:600], Z[:600], progress=False)


def test_pixel_conv_is_local_and_keeps_the_grid():
    """One 3 x 3 layer: a feature at pixel (i, j) depends only on the 3 x 3 neighbourhood of (i, j)."""
    torch.manual_seed(0)
    pc = PixelConv(4, 5, (3,), "tanh").double()
    x = torch.randn(20, dtype=torch.float64)
    J = torch.func.jacfwd(lambda u: pc(u[None])[0])(x).reshape(3, 4, 5, 4, 5)
    dep = (J.abs().sum(0) > 0).numpy()                 # (i, j) output depends on (k, l) input
    for i in range(4):
        for j in range(5):
            for k in range(4):
                for m in range(5):
                    assert dep[i, j, k, m] == (abs(i - k) <= 1 and abs(j - m) <= 1)
    assert pc(torch.zeros(7, 20, dtype=torch.float64)).shape == (7, 3 * 20)
    # the coordinate channels: x along the columns, y along the rows, r^2
    c = pc.coords[0].numpy()
    assert np.allclose(c[0, 0], np.linspace(-1, 1, 5)) and np.allclose(c[1, :, 0], np.linspace(-1, 1, 4))
    assert np.allclose(c[2], c[0] ** 2 + c[1] ** 2)


def test_conv_forward_learns_a_local_map_better_than_a_dense_net_of_its_size(conv, data):
    V, Z = data
    r2 = conv.score(V[600:], Z[600:])
    assert r2 > 0.97
    dense = ForwardMLP(hidden=(64, 64), max_epochs=40, patience=20, batch_size=64, seed=2).fit(
        V[:600], Z[:600], progress=False)
    assert r2 > dense.score(V[600:], Z[600:])
    assert conv.predict(V[0]).shape == (20, 20) and conv.predict(V[:3]).shape == (3, 20, 20)
    assert "conv trunk (16, 16)" in repr(conv)


def test_conv_jacobian_matches_finite_differences_also_symmetrised(conv, data):
    V = data[0][3]
    for sym in ("none", "d4"):
        conv.symmetry = sym
        J = conv.jacobian(V)
        m = conv.torch_module(torch.float64)           # central differences in float64 (predict is float32)
        h = 1e-5
        fd = np.empty_like(J)
        with torch.no_grad():
            for k in range(36):
                e = torch.zeros(1, 36, dtype=torch.float64)
                e[0, k] = h
                x = torch.as_tensor(V.reshape(1, 36))
                fd[:, k] = ((m(x + e) - m(x - e))[0] / (2 * h)).numpy()
        assert np.abs(J - fd).max() < 1e-6 * np.abs(J).max()
    # d4: exactly equivariant, as the FEM is (a mirror image in x maps to the mirrored surface)
    assert np.allclose(conv.predict(V[:, ::-1]), conv.predict(V)[:, ::-1], atol=1e-5)
    conv.symmetry = "none"


def test_conv_save_load_round_trip_and_format_versions(conv, data, tmp_path):
    V = data[0][:5]
    p = conv.save(tmp_path / "conv.pt")
    blob = torch.load(p, weights_only=True)
    assert blob["format_version"] == FORMAT_VERSION == 3 and blob["trunk"] == [16, 16]
    back = load_model(p)
    assert back.trunk == (16, 16) and np.allclose(back.predict(V), conv.predict(V), atol=1e-6)
    # a plain MLP is still written as version 2 (readable by the releases before the trunk)
    plain = ForwardMLP(hidden=(8,), max_epochs=1).fit(V, local_map(V), progress=False)
    b2 = torch.load(plain.save(tmp_path / "plain.pt"), weights_only=True)
    assert b2["format_version"] == 2 and "trunk" not in b2 and load_model(tmp_path / "plain.pt").trunk == ()


def test_conv_bad_input():
    with pytest.raises(ValueError, match="trunk .* forward models"):
        InverseMLP(trunk=(8,))
    with pytest.raises(ValueError, match="trunk must be a sequence of channel widths"):
        ForwardMLP(trunk=(0, 8))
    with pytest.raises(ValueError, match="trunk must be"):
        ForwardMLP(trunk=("a",))


def test_optimiser_and_distillation_with_a_conv_forward(conv, data):
    from parmslab.control import inverse
    from parmslab.models.distill import distill_forward, teacher_jacobians

    V, Z = data
    target = conv.predict(V[650] * 0.5)
    Vo = np.asarray(inverse(target, method="optimise", forward=conv, neighbour_limit=None))
    assert Vo.shape == (6, 6)
    assert np.sqrt(np.mean((conv.predict(Vo) - target) ** 2)) < 0.05 * np.ptp(target)
    J = teacher_jacobians(conv, V[:2])
    assert J.shape == (2, 400, 36) and np.allclose(J[0], conv.jacobian(V[0]), atol=1e-4 * np.abs(J).max())
    st = distill_forward(conv, V[:100], Z[:100], V[100:150], Z[100:150], n_synthetic=50, max_epochs=1)
    assert st.trunk == () and st.hidden == (512, 512, 512)        # the student is a plain MLP
    assert st.metadata["distilled"]["n_synthetic"] == 50


def test_cli_trains_a_conv_forward(tmp_path, data):
    import h5py

    from parmslab.models.__main__ import main

    V = data[0][:120]
    z = local_map(V)
    with h5py.File(tmp_path / "chunk_000.h5", "w") as h:
        h["V"] = V
        h["displacement"] = np.stack([0 * z, 0 * z, z], axis=-1)
    out = tmp_path / "models"
    assert main(["train", "--data", str(tmp_path), "--out", str(out), "--n-test", "20", "--max-epochs", "2",
                 "--no-progress", "--augment", "none", "--members", "2", "--forward-members", "1",
                 "--forward-arch", "conv"]) == 0
    fwd = load_model(out / "forward.pt")
    assert fwd.trunk == CONV_TRUNK and fwd.hidden == CONV_HEAD
    assert fwd.members == 1 and load_model(out / "inverse.pt").members == 2
    assert fwd.metadata["dataset"]["forward_arch"] == "conv"
    assert "conv 3 x 3" in (out / "README.md").read_text()
    assert json.loads((out / "metrics.json").read_text())["evaluation"]["n_test"] == 20
    # distil the conv forward into an MLP; a new training then drops the stale teacher
    assert main(["distill", "--models", str(out), "--synthetic", "40", "--no-progress"]) == 0
    assert load_model(out / "forward.pt").trunk == () and load_model(out / "forward_teacher.pt").trunk == CONV_TRUNK
    # retrain only the inverse: the student and its teacher stay, the run joins the remake chain
    w0 = {k: v.clone() for k, v in load_model(out / "forward.pt").module.state_dict().items()}
    i0 = load_model(out / "inverse.pt")
    args = ["train", "--data", str(tmp_path), "--out", str(out), "--n-test", "20", "--no-progress",
            "--augment", "none", "--only", "inverse", "--members", "1", "--max-epochs", "3"]
    assert main(args) == 0
    st = load_model(out / "forward.pt")
    assert "distilled" in st.metadata and all(torch.equal(w0[k], v) for k, v in st.module.state_dict().items())
    assert load_model(out / "forward_teacher.pt").trunk == CONV_TRUNK
    i1 = load_model(out / "inverse.pt")
    assert i0.members == 2 and i1.members == 1 and i1.history.epochs == 3
    res = json.loads((out / "metrics.json").read_text())
    assert [r["command"].split()[3] for r in res["rescored"]] == ["distill", "train"]
    assert res["evaluation"] == i1.metadata["test_metrics"] == st.metadata["test_metrics"]
    assert "--only inverse" in (out / "README.md").read_text()
    assert main(args) == 0                                   # a second one replaces the first in the chain
    assert len(json.loads((out / "metrics.json").read_text())["rescored"]) == 2
    with contextlib.redirect_stderr(io.StringIO()) as err:
        assert main([a if a != "20" else "30" for a in args]) == 2
    assert re.search("held-out split", err.getvalue()) and "python -m parmslab.models: error: " in err.getvalue()
    assert main(["train", "--data", str(tmp_path), "--out", str(out), "--n-test", "20", "--max-epochs", "1",
                 "--no-progress", "--augment", "none", "--members", "1", "--fresh"]) == 0
    assert not (out / "forward_teacher.pt").exists()
