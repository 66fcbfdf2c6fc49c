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
