"""Figures of the FEM area: deformed sheets, strips, calibration, dataset samples and statistics."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_sheet", "plot_voltage_field", "plot_strip_calibration", "plot_strip_shapes",
           "plot_dataset_samples", "plot_dataset_stats", "plot_convergence"]


def _ax3d(ax=None):
    import matplotlib.pyplot as plt
    if ax is None:
        fig = plt.figure(figsize=(5, 4))
        ax = fig.add_subplot(projection="3d")
    return ax


def plot_sheet(sol, ax=None, n: int = 20, title: str | None = None):
    """Deformed sheet (mm) as a surface coloured by z, from a :class:`~parmslab.fem.SheetSolution`
    (its mesh nodes; ``n`` is not used and kept for compatibility)."""
    import matplotlib.pyplot as plt
    if not (hasattr(sol, "mesh") and hasattr(sol, "deformed")):
        raise TypeError(f"sol must be a SheetSolution (solve_sheet's result), got {type(sol).__name__}; "
                        "for a (n, n) grid of heights use plot_heights")
    ax = _ax3d(ax)
    m = sol.mesh
    nx, ny = len(m.xs), len(m.ys)
    P = sol.deformed.reshape(ny, nx, 3)
    z = P[..., 2]
    norm = plt.Normalize(z.min(), z.max())
    ax.plot_surface(P[..., 0], P[..., 1], z, facecolors=plt.cm.viridis(norm(z)), rstride=1, cstride=1,
                    linewidth=0, antialiased=False, shade=False)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]")
    ax.set_title(title or f"height range {sol.height_range():.1f} mm, {sol.branch}")
    return ax


def plot_voltage_field(geometry, V, blockers: bool = True, ax=None):
    """The conduction-solve voltage field (V) over the sheet."""
    import matplotlib.pyplot as plt

    from ..fem.field import pixel_field
    X, Y, phi = pixel_field(geometry, V, blockers=blockers)
    if ax is None:
        _, ax = plt.subplots(figsize=(4.5, 4))
    im = ax.pcolormesh(X, Y, phi, cmap="coolwarm", vmin=-1, vmax=1, shading="auto")
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_title("voltage field" + (" (blockers)" if blockers else " (no blockers)"))
    plt.colorbar(im, ax=ax, label="V")
    return ax


def plot_strip_calibration(cal, ax=None):
    """Fig. S9 analogue: measured sweep, FEM fit and analytic fit (mm vs V)."""
    import matplotlib.pyplot as plt
    from ..actuator import load_strip_sweep
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(cal.voltage, cal.measured, "ko", label="strip data")
    ax.plot(cal.voltage, cal.predicted, "C0-", label=f"FEM, beta={cal.beta:.4g}/V, R2={cal.r2:.4f}")
    sweep = load_strip_sweep()
    s = sweep.strip
    k = s.curvature(cal.voltage, cal.analytic.params)
    y = s.trajectory_length(k) if cal.quantity == "trajectory_length" else s.tip_displacement(k)
    ax.plot(cal.voltage, y, "C1--", label=f"arc model, beta={cal.analytic.params:.4g}/V, R2={cal.analytic.r2:.4f}")
    ax.set_xlabel("voltage [V]")
    ax.set_ylabel(cal.quantity.replace("_", " ") + " [mm]")
    ax.legend(fontsize=8)
    return ax


def plot_strip_shapes(strips, ax=None):
    """Deformed mid-lines (x, z in mm) of several StripSolutions."""
    import matplotlib.pyplot as plt
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 3.5))
    for s in strips:
        c = s.centreline()
        ax.plot(c[:, 0], c[:, 1], label=f"k={s.curvature:.3g}/mm")
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("z [mm]")
    ax.legend(fontsize=8)
    return ax


def plot_dataset_samples(ds, k: int = 4, geometry=None):
    """Fig. S10 analogue: voltages and z maps (mm) of the first k converged samples."""
    import matplotlib.pyplot as plt
    idx = np.nonzero(ds.converged)[0][:k]
    fig, axs = plt.subplots(2, len(idx), figsize=(3 * len(idx), 5.5), squeeze=False)
    for c, i in enumerate(idx):
        a = axs[0, c].imshow(ds.V[i], origin="lower", cmap="coolwarm", vmin=-1, vmax=1)
        axs[0, c].set_title(f"sample {ds.index[i]}: V")
        b = axs[1, c].imshow(ds.z[i], origin="lower", cmap="viridis")
        axs[1, c].set_title(f"z, range {np.ptp(ds.z[i]):.1f} mm")
        fig.colorbar(a, ax=axs[0, c], shrink=0.7)
        fig.colorbar(b, ax=axs[1, c], shrink=0.7)
    fig.tight_layout()
    return fig


def plot_dataset_stats(ds):
    """Histograms of height range (mm), per-sample time (s) and stability (N/mm)."""
    import matplotlib.pyplot as plt
    ok = ds.converged
    z = ds.z[ok].reshape(int(ok.sum()), -1)
    fig, axs = plt.subplots(1, 3, figsize=(11, 3))
    axs[0].hist(np.ptp(z, axis=1), bins=20)
    axs[0].set_xlabel("height range [mm]")
    axs[1].hist(ds.seconds, bins=20)
    axs[1].set_xlabel("solve time [s]")
    axs[2].hist(ds.stability[ok], bins=20)
    axs[2].set_xlabel("smallest Hessian eigenvalue [N/mm]")
    fig.tight_layout()
    return fig


def plot_convergence(h, values, ax=None, label: str = "height range [mm]"):
    """A quantity against element size h (mm), log-log of its change."""
    import matplotlib.pyplot as plt
    if ax is None:
        _, ax = plt.subplots(figsize=(4, 3))
    ax.plot(h, values, "o-")
    ax.set_xlabel("element size h [mm]")
    ax.set_ylabel(label)
    ax.invert_xaxis()
    return ax
