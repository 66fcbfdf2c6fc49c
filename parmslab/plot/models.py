"""Figures of the surrogate models: training study (Fig. 3B/C), histories, predictions, inverse."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_learning_curve", "plot_training_history", "plot_surface_comparison", "plot_inverse_result"]


def _fig(nrows=1, ncols=1, figsize=(6, 3.5)):
    import matplotlib.pyplot as plt
    return plt.subplots(nrows, ncols, figsize=figsize, constrained_layout=True, squeeze=False)


def plot_learning_curve(study, direction: str = "forward", axes=None, paper_points: bool = True):
    """Test R2 and MSE against training-set size for one direction (Fig. 3B/C analogue).

    Parameters
    ----------
    study : parmslab.models.study.StudyResult
    direction : {"forward", "inverse"}
    paper_points : bool
        Mark the paper's 5000-sample R2 (forward 0.880 / 0.873, inverse 0.822 / 0.855).
    """
    if axes is None:
        _, ax = _fig(1, 2, figsize=(9, 3.4))
        axes = ax[0]
    a_r2, a_mse = axes
    styles = {"z": "-", "total": "--", "displacement": ":"}
    colours = {"ours": "C0", "paper": "C3"}
    for d, fld, arch in study.curves:
        if d != direction:
            continue
        n, r2, m = study.curve(d, fld, arch)
        lab = f"{arch} MLP, {fld}"
        a_r2.plot(n, r2, styles.get(fld, "-"), marker="o", color=colours.get(arch, "C2"), label=lab)
        a_mse.plot(n, m, styles.get(fld, "-"), marker="o", color=colours.get(arch, "C2"), label=lab)
    if paper_points:
        ref = {"forward": (0.8800, 0.8728), "inverse": (0.8223, 0.8550)}[direction]
        a_r2.plot([5000], [ref[0]], "k*", ms=9, label="paper, z (5000)")
        a_r2.plot([5000], [ref[1]], "kx", ms=8, label="paper, total (5000)")
    target = 0.995 if direction == "forward" else 0.98
    a_r2.axhline(target, color="0.5", lw=0.8, ls=":", label=f"target {target}")
    for a in (a_r2, a_mse):
        a.set_xscale("log")
        a.set_xlabel("training samples")
    a_r2.set_ylabel("test R2")
    a_mse.set_ylabel("test MSE [V$^2$]" if direction == "inverse" else "test MSE [mm$^2$]")
    a_mse.set_yscale("log")
    a_r2.set_title(f"{direction} model")
    a_r2.legend(fontsize=7, loc="lower right")
    return axes


def plot_training_history(model, ax=None):
    """Training and validation loss (standardised MSE) per epoch, best epoch marked."""
    if ax is None:
        _, a = _fig()
        ax = a[0, 0]
    h = model.history
    ep = np.arange(1, h.epochs + 1)
    ax.semilogy(ep, h.train_loss, label="train")
    ax.semilogy(ep, h.val_loss, label="validation")
    ax.axvline(h.best_epoch + 1, color="0.5", ls="--", lw=0.8, label=f"best epoch {h.best_epoch + 1}")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (standardised MSE)")
    ax.set_title(f"{model.kind} {model.field}: {h.n_train} fit + {h.n_val} validation samples")
    ax.legend(fontsize=8)
    return ax


def _grid_extent(geometry):
    w, h = geometry.active_size
    return (-w / 2, w / 2, -h / 2, h / 2)


def plot_surface_comparison(reference, predicted, geometry=None, titles=("FEM", "MLP", "error"), axes=None):
    """Reference z, predicted z and their difference on the sampling grid (mm, origin lower)."""
    from ..geometry import ArrayGeometry
    g = geometry or ArrayGeometry()
    reference, predicted = np.asarray(reference, float), np.asarray(predicted, float)
    if reference.ndim != 2 or predicted.shape != reference.shape:
        raise ValueError(f"reference and predicted must be (n, n) z grids of one shape, got "
                         f"{reference.shape} and {predicted.shape}")
    both = np.concatenate([reference.ravel(), predicted.ravel()])
    if not np.isfinite(both).any():
        raise ValueError("reference and predicted have no finite heights to plot")
    if axes is None:
        _, a = _fig(1, 3, figsize=(10, 3.2))
        axes = a[0]
    ext = _grid_extent(g)
    lo, hi = float(np.nanmin(both)), float(np.nanmax(both))     # NaN: grid points without data
    for ax, z, t in zip(axes[:2], (reference, predicted), titles[:2]):
        im = ax.imshow(z, origin="lower", extent=ext, vmin=lo, vmax=hi, cmap="viridis")
        ax.set_title(t)
        ax.set_xlabel("x [mm]")
    axes[0].set_ylabel("y [mm]")
    ax.figure.colorbar(im, ax=list(axes[:2]), label="z [mm]", shrink=0.85)
    err = predicted - reference
    e = (float(np.nanmax(np.abs(err))) if np.isfinite(err).any() else 0.0) or 1.0
    im = axes[2].imshow(err, origin="lower", extent=ext, vmin=-e, vmax=e, cmap="RdBu_r")
    ok = np.isfinite(err)
    rmse = f"RMSE {np.sqrt(np.mean(err[ok] ** 2)):.3f} mm" if ok.any() else "no common data"
    axes[2].set_title(f"{titles[2]} ({rmse}" + (f", {int((~ok).sum())} points without data)" if (~ok).any() else ")"))
    axes[2].set_xlabel("x [mm]")
    axes[2].figure.colorbar(im, ax=axes[2], label="dz [mm]", shrink=0.85)
    return axes


def plot_inverse_result(result, geometry=None, axes=None):
    """Target, voltages and achieved surface of a :class:`parmslab.control.InverseResult`."""
    from ..geometry import ArrayGeometry
    g = geometry or ArrayGeometry(rows=result.V.shape[0], cols=result.V.shape[1])
    if axes is None:
        _, a = _fig(1, 4, figsize=(13, 3.2))
        axes = a[0]
    ext = _grid_extent(g)
    t, s = result.target, result.surface + result.offset
    lo, hi = float(min(t.min(), s.min())), float(max(t.max(), s.max()))
    axes[0].imshow(t, origin="lower", extent=ext, vmin=lo, vmax=hi)
    axes[0].set_title("target z [mm]")
    im = axes[1].imshow(result.V, origin="lower", extent=ext, vmin=-1, vmax=1, cmap="coolwarm")
    axes[1].set_title(f"voltages ({result.method})")
    axes[1].figure.colorbar(im, ax=axes[1], label="V", shrink=0.85)
    im = axes[2].imshow(s, origin="lower", extent=ext, vmin=lo, vmax=hi)
    axes[2].set_title("surrogate surface [mm]")
    axes[2].figure.colorbar(im, ax=axes[:3:2].tolist(), label="z [mm]", shrink=0.85)
    err = s - t
    e = float(np.abs(err).max()) or 1.0
    im = axes[3].imshow(err, origin="lower", extent=ext, vmin=-e, vmax=e, cmap="RdBu_r")
    axes[3].set_title(f"residual, RMSE {result.residual_rmse:.2f} mm")
    axes[3].figure.colorbar(im, ax=axes[3], label="dz [mm]", shrink=0.85)
    for ax in axes:
        ax.set_xlabel("x [mm]")
    return axes
