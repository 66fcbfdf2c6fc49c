"""Symmetry augmentation of FEM samples is exact: checked against the FEM itself."""

import numpy as np
import pytest

from parmslab import ArrayGeometry
from parmslab.fem import solve_sheet
from parmslab.models.data import augment_symmetry

G = ArrayGeometry(rows=2, cols=2, margin=1.5)
V0 = np.array([[0.45, -0.2], [0.1, 0.3]])      # asymmetric, large rotations, one branch


@pytest.fixture(scope="module")
def solved():
    base = solve_sheet(V0, geometry=G, stability=False).grid(8)
    Va, Ua = augment_symmetry(V0[None], base[None], "d4")
    return Va, Ua


def test_augmented_samples_are_fem_equilibria(solved):
    Va, Ua = solved
    assert Va.shape == (8, 2, 2) and Ua.shape == (8, 8, 8, 3)
    scale = np.abs(Ua[0]).max()
    assert scale > 1.0                                     # a genuinely nonlinear shape
    for k in (1, 2, 4, 7):                                 # x-mirror, y-mirror, transpose, transpose of both
        direct = solve_sheet(Va[k], geometry=G, stability=False).grid(8)
        assert np.abs(direct - Ua[k]).max() < 1e-4 * scale, k


def test_augmentation_counts_and_errors():
    V = np.zeros((3, 2, 3))
    U = np.zeros((3, 5, 5))
    assert augment_symmetry(V, U, "d4")[0].shape[0] == 12      # not square: mirrors only
    assert augment_symmetry(V, U, "none")[0].shape[0] == 3
    with pytest.raises(ValueError, match="group must be"):
        augment_symmetry(V, U, "c8")
    with pytest.raises(ValueError, match="same N"):
        augment_symmetry(V, U[:2])


def test_taylor_pseudo_samples_are_second_order_accurate_against_the_fem(tmp_path):
    from parmslab.dataset import generate
    from parmslab.fem import solve_sheet
    from parmslab.models.data import augmented_split, load_fem_data, taylor_augment

    g = ArrayGeometry(rows=2, cols=2, margin=1.5)
    generate(2, seed=4, out=tmp_path / "ds", chunk=2, geometry=g, progress=False)
    d = load_fem_data(tmp_path / "ds", jacobians=True)
    assert d.J.shape == (2, 400, 4) and d.provenance["with_jacobian"] == 2
    assert load_fem_data(tmp_path / "ds").J is None
    err = {}
    for r in (0.02, 0.01):        # this 2 x 2 sample is soft (stability ~4e-6 N/mm): 0.1 V is 40 % off
        Vt, Zt = taylor_augment(d.V[:1], d.surface("z")[:1], d.J[:1], k=2, radius=r, seed=1)
        assert Vt.shape == (2, 2, 2) and np.all(np.abs(Vt - d.V[0]) <= r + 1e-12) and np.all(np.abs(Vt) <= 1)
        fem = np.stack([solve_sheet(v, geometry=g, stability=False).grid(20)[..., 2] for v in Vt])
        change = np.abs(fem - d.surface("z")[0]).max()
        err[r] = np.abs(Zt - fem).max()
        assert err[r] < 0.15 * change        # first order captures the change...
    assert err[0.01] < 0.4 * err[0.02]       # ...and the rest is second order (ratio ~4)
    Vf, Sf, Vv, Sv = augmented_split(d.V, d.surface("z"), 0.5, 0, "mirror", J=d.J, taylor=3)
    assert Vf.shape[0] == 4 * (1 + 3) and Vv.shape[0] == 4          # validation: no pseudo-samples
    with pytest.raises(ValueError, match="Jacobians"):
        augmented_split(d.V, d.surface("z"), 0.5, 0, "mirror", taylor=3)
    with pytest.raises(ValueError, match="radius"):
        taylor_augment(d.V, d.surface("z"), d.J, radius=0.0)


def test_mirrored_jacobians_are_the_fem_jacobians_of_the_mirrored_patterns():
    from parmslab.fem import sheet_sensitivity
    s0 = solve_sheet(V0, geometry=G, stability=False)
    J0 = sheet_sensitivity(s0, n=8)
    Va, Za, Ja = augment_symmetry(V0[None], s0.grid(8)[None, ..., 2], "d4", J=J0[None])
    assert Ja.shape == (8, 64, 4)
    scale = np.abs(J0).max()
    for k in (1, 2, 4, 7):
        Jk = sheet_sensitivity(solve_sheet(Va[k], geometry=G, stability=False), n=8)
        assert np.abs(Jk - Ja[k]).max() < 1e-4 * scale, k
    with pytest.raises(ValueError, match="J must be"):
        augment_symmetry(V0[None], s0.grid(8)[None], "d4", J=J0[None])


def test_reversal_images_are_fem_equilibria_and_transform_each_field():
    """The '+sign' groups add V -> -V: the FEM's equilibrium ramped from flat is reflected
    through the sheet's plane (z and uz change sign, the in-plane components and |u| do not)."""
    U0 = solve_sheet(V0, geometry=G, stability=False).grid(8)
    Va, Ua = augment_symmetry(V0[None], U0[None], "d4+sign")
    assert Va.shape == (16, 2, 2) and np.array_equal(Va[8:], -Va[:8])
    direct = solve_sheet(-V0, geometry=G, stability=False).grid(8)
    assert np.abs(direct - Ua[8]).max() < 1e-4 * np.abs(U0).max()
    assert np.array_equal(Ua[8][..., :2], U0[..., :2]) and np.array_equal(Ua[8][..., 2], -U0[..., 2])
    z = U0[None, ..., 2]
    tot = np.linalg.norm(U0, axis=-1)[None]
    J = np.arange(64 * 4, dtype=float).reshape(1, 64, 4)
    Vz, Zz, Jz = augment_symmetry(V0[None], z, "sign", J=J)
    assert Vz.shape[0] == 2 and np.array_equal(Zz[1], -z[0]) and np.array_equal(Jz[1], J[0])
    _, Tt = augment_symmetry(V0[None], tot, "mirror+sign", field="total")
    assert Tt.shape[0] == 8 and np.array_equal(Tt[4], tot[0])
    with pytest.raises(ValueError, match="field must be"):
        augment_symmetry(V0[None], z, "sign", field="height")


def test_sign_symmetrised_forward_model_is_odd_and_zero_at_zero_volts():
    import torch
    from parmslab.models import ForwardMLP
    from parmslab.models.mlp import SymmetrisedModule, StandardisedMLP
    inner = StandardisedMLP(4, 9, (8,), "silu")
    with torch.no_grad():                       # a generic, non-odd network
        for p in inner.parameters():
            p.add_(0.3 * torch.randn_like(p))
    m = SymmetrisedModule.build(inner, "forward", (2, 2), 3, "z", "mirror+sign")
    x = torch.randn(3, 4)
    assert m.n_group == 8
    assert torch.allclose(m(-x), -m(x), atol=1e-6) and torch.abs(m(torch.zeros(1, 4))).max() < 1e-6
    mt = SymmetrisedModule.build(inner, "forward", (2, 2), 3, "total", "sign")
    assert torch.allclose(mt(-x), mt(x), atol=1e-6)          # |u| is even in V
    f = ForwardMLP(geometry=G, n=3, hidden=(8,), symmetry="sign")
    assert f.symmetry == "sign" and np.abs(f.predict(np.zeros((1, 2, 2)))).max() < 1e-6
    with pytest.raises(ValueError, match="symmetry must be one of"):
        f.symmetry = "c4"


def test_predict_refuses_a_zero_batch_size():
    from parmslab.models import ForwardMLP
    f = ForwardMLP(geometry=G, n=3, hidden=(8,))
    with pytest.raises(ValueError, match="batch_size must be an int >= 1"):
        f.predict(np.zeros((1, 2, 2)), batch_size=0)


def test_the_symmetry_group_names_agree_everywhere():
    from parmslab import control
    from parmslab.models import mlp
    from parmslab.models.data import GROUPS
    assert mlp.SYMMETRIES == GROUPS == control._SYMMETRIES
