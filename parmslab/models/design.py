"""An inverse for design targets: the optimiser's answers to random targets as extra training data.

The inverse MLP is trained on FEM samples, i.e. on surfaces the sheet makes exactly. The
targets a user asks for (letters, strokes, domes higher than the sheet bends) are mostly not
such surfaces, and on them the FEM-trained inverse extrapolates badly (the shipped one put the
letter P 7.7 mm RMS off through the FEM, against 2.5-3.2 mm for the optimised voltages).

:func:`design_labels` draws random design targets (:func:`parmslab.targets.random_target`: strokes,
domes, saddles, ridges, waves and sums of two) and labels each with
``inverse(target, "optimise")`` through the shipped forward model (constraints included).
:func:`finetune_inverse` then trains the inverse on the FEM samples (with their exact Jacobians,
Sobolev loss, as the shipped inverse) *and* these labelled targets: amortised optimisation, the
network learns to answer an unreachable target as the optimiser would, in 0.6 ms instead of
40 ms. ``python -m parmslab.models design`` does both on a shipped pair.

Examples
--------
>>> from parmslab.models.design import design_seed
>>> design_seed(1, 0), design_seed(1, 1)
(1000000, 1000001)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

__all__ = ["design_seed", "design_labels", "finetune_inverse"]


#: The labeller's version, part of the checkpoint names: chunks labelled by an earlier optimiser
#: (other stopping rules give other voltages in the directions the sheet barely shows) are
#: recomputed, not mixed in. Bump it when ``inverse(method="optimise")`` changes its answers.
LABELLER = "gn-exact-atol-1"


def _weights_digest(model) -> str:
    """12 hex digits of a model's weights and buffers (not of its file: re-saving a model with new
    metadata, as ``design`` and ``rescore`` do, must not invalidate labels made with it)."""
    import hashlib
    h = hashlib.sha1()
    for name, t in sorted(model.module.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    h.update(str(getattr(model, "symmetry", "")).encode())
    return h.hexdigest()[:12]


def design_seed(seed: int, i: int) -> int:
    """The random-target seed of design target ``i`` of a set drawn with ``seed``."""
    return int(seed) * 1_000_000 + int(i)


def _label_chunk(job: tuple) -> tuple[Array, Array, Array]:
    forward_path, inverse_path, seed, lo, hi, geometry = job
    import torch

    from ..control import inverse
    from ..targets import random_target, sample
    from .mlp import load_model
    torch.set_num_threads(1)
    fwd, inv = load_model(forward_path, device="cpu"), load_model(inverse_path, device="cpu")
    Z, V, R = [], [], []
    for i in range(lo, hi):
        z = sample(random_target(design_seed(seed, i), geometry), geometry, fwd.n)
        # the surrogate's own optimum (no pull towards the warm start: the labels teach the network
        # what the optimiser finds, not its own guess back)
        r = inverse(z, "optimise", forward=fwd, inverse_model=inv, return_result=True, prior=0.0)
        Z.append(z)
        V.append(np.asarray(r.V, dtype=float))
        R.append(r.residual_rmse)
    return np.array(Z), np.array(V), np.array(R)


def design_labels(forward_path: str | os.PathLike, inverse_path: str | os.PathLike, n: int, seed: int = 1, *,
                  workers: int = 1, checkpoint_dir: str | os.PathLike | None = None, chunk: int = 250,
                  progress: bool = False) -> tuple[Array, Array, Array]:
    """``n`` random design targets and the optimiser's voltages for them.

    Parameters
    ----------
    forward_path, inverse_path : path
        The model files (the optimiser's surrogate and its warm start).
    n : int
        Number of targets, >= 1.
    seed : int
        Target ``i`` is ``random_target(design_seed(seed, i))``.
    workers : int
        Processes (each single-threaded), >= 1.
    checkpoint_dir : path, optional
        Finished chunks of ``chunk`` targets are saved there and not computed again (a killed
        run resumes); a chunk made with other model weights (or prediction symmetry) or by
        another labeller version (:data:`LABELLER`) is recomputed; new metadata alone keeps it.
    progress : bool
        Print a line per finished chunk.

    Returns
    -------
    (Z, V, rmse)
        Targets ``(n, m, m)`` mm on the model's sampling grid, voltages ``(n, rows, cols)`` V and the
        optimiser's residual through the surrogate, mm.
    """
    from ..checks import real
    from .mlp import load_model
    for name, v in (("n", n), ("workers", workers), ("chunk", chunk)):
        if real(name, v, "", 1, None) != int(v):
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    n, workers, chunk = int(n), int(workers), int(chunk)
    fwd = load_model(forward_path, device="cpu")
    geometry = fwd.geometry
    tag = f"{_weights_digest(fwd)}-{_weights_digest(load_model(inverse_path, device='cpu'))}-{LABELLER}-{int(seed)}"
    bounds = [(lo, min(n, lo + chunk)) for lo in range(0, n, chunk)]
    ck = None if checkpoint_dir is None else Path(checkpoint_dir)
    if ck is not None:
        ck.mkdir(parents=True, exist_ok=True)
    parts: dict[int, tuple] = {}
    todo = []
    for k, (lo, hi) in enumerate(bounds):
        f = None if ck is None else ck / f"design_{tag}_{lo}_{hi}.npz"
        if f is not None and f.is_file():
            d = np.load(f)
            parts[k] = (d["Z"], d["V"], d["R"])
        else:
            todo.append((k, (str(forward_path), str(inverse_path), int(seed), lo, hi, geometry)))

    def done(k, out):
        parts[k] = out
        if ck is not None:
            lo, hi = bounds[k]
            tmp = ck / f"design_{tag}_{lo}_{hi}.part.npz"
            np.savez(tmp, Z=out[0], V=out[1], R=out[2])
            os.replace(tmp, ck / f"design_{tag}_{lo}_{hi}.npz")
        if progress:
            print(f"design targets: {sum(len(p[0]) for p in parts.values())} of {n}", flush=True)

    if workers == 1 or len(todo) <= 1:
        for k, job in todo:
            done(k, _label_chunk(job))
    else:
        import multiprocessing as mp
        with mp.get_context("spawn").Pool(min(workers, len(todo))) as pool:
            for k, out in zip([k for k, _ in todo], pool.imap(_label_chunk, [j for _, j in todo])):
                done(k, out)
    Z, V, R = (np.concatenate([parts[k][i] for k in range(len(bounds))]) for i in range(3))
    return Z, V, R


def finetune_inverse(base, fem_V: Array, fem_S: Array, design_V: Array, design_Z: Array, *,
                     fem_J: Array | None = None, augment: str = "d4", sobolev: float = 1.0,
                     max_epochs: int = 40, lr: float = 3e-4, patience: int = 15, seed: int = 0,
                     fem_weight: int = 1, progress: bool = True, checkpoint: str | os.PathLike | None = None,
                     dataset: dict[str, Any] | None = None):
    """Train ``base`` (an :class:`~parmslab.models.InverseMLP`, modified in place and returned) on
    FEM samples and labelled design targets together.

    Both sets are split 90/10 for early stopping (``seed``) and augmented by the sheet's mirror
    group ``augment``; FEM rows that carry their Jacobian (``fem_J``, NaN rows: none) add the
    Sobolev loss with weight ``sobolev``. ``fem_weight`` (an integer >= 1) repeats the FEM
    training rows that many times in each epoch, so they weigh more against the design rows (the
    validation rows are not repeated). The network starts from ``base``'s weights; its
    prediction symmetry is kept.
    """
    if isinstance(fem_weight, bool) or int(fem_weight) != fem_weight or fem_weight < 1:
        raise ValueError(f"fem_weight must be an integer >= 1 (repeats of the FEM rows), got {fem_weight!r}")
    fem_weight = int(fem_weight)
    from .data import augmented_split
    from .training import JacobianRows
    sym = base.symmetry
    field = base.field
    if fem_J is not None and sobolev > 0:
        Vf, Sf, Jf, Vv, Sv = augmented_split(fem_V, fem_S, 0.1, seed, augment, J=fem_J, return_jacobians=True,
                                             field=field)
        if not isinstance(Jf, JacobianRows):
            Jf = JacobianRows.from_dense(Jf)
    else:
        Vf, Sf, Vv, Sv = augmented_split(fem_V, fem_S, 0.1, seed, augment, field=field)
        Jf = None
    Vd, Zd, Vdv, Zdv = augmented_split(design_V, design_Z, 0.1, seed, augment, field=field)
    X, Y = np.concatenate([Sf] * fem_weight + [Zd]), np.concatenate([Vf] * fem_weight + [Vd])
    Xv, Yv = np.concatenate([Sv, Zdv]), np.concatenate([Vv, Vdv])
    jac = None if Jf is None else JacobianRows(np.concatenate([Jf.rows] * fem_weight + [-np.ones(len(Zd), np.int64)]),
                                               Jf.J)
    base.fit(X, Y, X_val=Xv, Y_val=Yv, max_epochs=max_epochs, lr=lr, patience=patience, seed=seed,
             progress=progress, jacobians=jac, sobolev=sobolev if jac is not None else None,
             checkpoint=checkpoint, dataset=dataset)
    base.symmetry = sym
    return base
