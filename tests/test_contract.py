"""The contract names of DESIGN.md are importable and behave as documented (shapes, units)."""
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_contract_names_import():
    from parmslab import ArrayGeometry, FAST  # noqa: F401
    from parmslab.fem import solve_sheet, solve_strip, FEMConvergenceError  # noqa: F401
    from parmslab.circuit import Crossbar  # noqa: F401
    from parmslab.scan import direct_passive, progressive, adaptive, compensate  # noqa: F401
    from parmslab.models import ForwardMLP, InverseMLP, load_model  # noqa: F401
    from parmslab.control import inverse, closed_loop  # noqa: F401
    from parmslab.align import read_cloud, clean, fit_plane, resample, compare, to_grid  # noqa: F401
    from parmslab.device import VirtualDevice, SerialDevice, DeviceError  # noqa: F401
    assert issubclass(FEMConvergenceError, Exception) and issubclass(DeviceError, Exception)


def test_sampling_grid_contract():
    from parmslab import ArrayGeometry
    X, Y = ArrayGeometry().sampling_grid(20)
    assert X.shape == Y.shape == (20, 20)
    np.testing.assert_allclose(X[0], np.linspace(-27, 27, 20))


def test_crossbar_progressive_contract():
    from parmslab import ArrayGeometry
    from parmslab.circuit import Crossbar
    from parmslab.scan import progressive
    g = ArrayGeometry()
    V = np.random.default_rng(3).uniform(-1, 1, (6, 6))
    trace = Crossbar(g, blockers=True).simulate(progressive(V, dwell=3.0))
    assert trace.final.shape == (6, 6)
    assert np.all(np.isfinite(trace.final)) and np.max(np.abs(trace.final)) <= 1.0 + 1e-6


def test_shipped_models_contract():
    from parmslab.models import load_model
    fwd = load_model(ROOT / "data" / "models" / "forward.pt")
    z = fwd.predict(np.zeros((3, 6, 6)))
    assert np.asarray(z).shape == (3, 20, 20)
    inv = load_model(ROOT / "data" / "models" / "inverse.pt")
    assert np.asarray(inv.predict(np.zeros((2, 20, 20)))).shape == (2, 6, 6)


def test_inverse_optimise_contract():
    from parmslab.control import inverse
    X, Y = np.meshgrid(np.linspace(-27, 27, 20), np.linspace(-27, 27, 20))
    target = 5.0 * (X**2 + Y**2) / 27**2
    V = np.asarray(inverse(target, method="optimise"))
    assert V.shape == (6, 6) and np.all(np.abs(V) <= 1.0 + 1e-9)
    assert np.all(np.abs(np.diff(V, axis=0)) < 1.0) and np.all(np.abs(np.diff(V, axis=1)) < 1.0)


def test_bad_voltages_rejected_before_solving():
    from parmslab.fem import solve_sheet
    with pytest.raises(ValueError):
        solve_sheet(np.full((6, 6), 1.5))
    with pytest.raises(ValueError):
        solve_sheet(np.full((6, 6), np.nan))
