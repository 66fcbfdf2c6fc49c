"""Distillation: one fast forward network trained to reproduce a slower, more accurate model.

The most accurate forward surrogate here is an ensemble averaged over the sheet's mirror
group (:class:`~parmslab.models.mlp.SymmetrisedModule`): 8 images x k members per
prediction, over the 0.5 ms single-sample budget of issue 5. A single network (the
*student*) is trained on

* the FEM fit samples (with their mirror images) and their FEM surfaces, and
* ``n_synthetic`` fresh voltage patterns from the dataset's own sampler, with another seed,
  labelled by the *teacher*,

with early stopping on the FEM validation samples only (never on teacher labels): the
student is selected by how well it matches the FEM. Measured (shipped teacher: ensemble of 2,
d4; 60 000 synthetic patterns; the 483 held-out FEM samples): a single network reaches forward
R2 0.864, against 0.856 for the bare teacher and 0.869 for the symmetrised teacher, at half the
bare teacher's cost per prediction. With ``sobolev=1`` and the teacher's Jacobians at 10 000 of the
synthetic patterns (the shipped forward model, 2026-12-17): R2 0.870, forward-model surface RMSE of
the inverse's voltages 1.37 mm (1.44 on values alone), and its Jacobian within 10 % of its own d4
average's (29 % on values alone), so an optimiser can use it bare.

The teacher may be a convolutional network (``ForwardMLP(trunk=CONV_TRUNK, hidden=CONV_HEAD)``,
``train --forward-arch conv``): more accurate than the MLP ensemble but about 10 x the cost per
prediction (and its Jacobians go through ``torch.func``, ~0.3 s per d4-averaged pattern here), so it
is only ever used through a student; the default student is then a plain MLP of the default widths.
Measured on the 4000-sample set (2026-12-17; teacher R2 0.896 bare, 0.913 d4; 40 000 synthetic
patterns labelled by the d4 teacher): the student reaches only R2 0.868 (0.865 for the shipped
one): it fits the labels (normalised training loss 0.017) but not the FEM validation samples
(0.142), i.e. 40 000 patterns do not pin down the teacher's function in 36 dimensions. A large pool
of which each epoch draws a fresh part (``per_epoch``) closes most of that gap. Measured 2026-12-19 on
4370 samples (3642 training, 728 held out by the dataset's test flag; 1 thread beside the dataset
generator): conv teacher R2 0.892 bare, 0.911 d4 (631 s, best epoch 13); students (3 x 512, patience
20) from a pool of 300 000 bare-teacher labels, 60 000 per epoch: R2 0.8845 (577 s, best epoch 74);
from 240 000 d4-teacher labels (400 patterns/s to label), 60 000 per epoch: **R2 0.8913** (1535 s,
best epoch 96 of 117; 0.22 ms per single prediction), against 0.864 for the shipped student on the
same 728 samples. On the complete dataset (5000 training, 1000 held out; ``train --forward-arch conv``,
2 threads, 2026-12-19) the conv teacher reaches R2 0.897 bare and 0.918 d4 (464 s, best epoch 15 of
31), the former shipped student 0.865 on those 1000 samples. Students of that d4 teacher from 240 000
labels, 60 000 per epoch (patience 20, 2 threads): on values alone R2 0.8925 bare, 0.908 d4
(221 s, best epoch 62 of 82); with ``sobolev=1`` and the teacher's Jacobians at 4000 of the patterns
(the shipped forward model since 2026-12-20) **R2 0.8957** bare, 0.909 d4 (538 s, best epoch 113 of
133; surface RMSE 1.65 mm; 0.22 ms per single prediction bare, 0.40 ms d4). Averaged with the
reversal V -> -V as well (2026-12-20; exact for the FEM, and it makes the prediction at V = 0
exactly flat, where the bare network is 6.7 mm off): ``symmetry="sign"`` R2 0.9074 (0.39 ms),
``"mirror+sign"`` 0.9129 (0.49 ms), ``"d4+sign"`` 0.9137 (0.70 ms); the shipped model predicts with
``"sign"``, the largest group inside the 0.5 ms single-prediction budget.

``sobolev`` is a per-sample weight (:class:`~parmslab.models.training.TrainConfig`): the derivative
term of a batch weighs the fraction of its rows that carry a Jacobian. The shipped student was
trained under the former weighting, in which it weighed as much as all of the batch's values: with
10 000 of its 77 400 rows carrying one, that is about ``sobolev=7.7`` now. Under that former weighting
a conv teacher's 1000 Jacobians among 66 700 rows (an effective weight of ~67) gave a student of R2
0.822 against 0.868 on values alone.
"""

from __future__ import annotations

import inspect
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .mlp import ForwardMLP

Array = NDArray[np.float64]


def teacher_jacobians(teacher: ForwardMLP, V: Array, batch: int = 256) -> NDArray[np.float32]:
    """``(B, n * n, rows * cols)`` Jacobians ``dz/dV`` of ``teacher`` as it predicts (its symmetry
    and members), float32: forward mode through the NumPy copy of its network (the group's images
    in one pass; 3 x faster than ``torch.func.jacfwd`` here), else ``torch.func`` batched."""
    import torch

    from ..control import _numpy_net

    if teacher.field != "z":
        raise ValueError(f"teacher Jacobians are dz/dV: the teacher must predict field 'z', got {teacher.field!r}")
    X = np.asarray(V, dtype=np.float64).reshape(-1, teacher.n_voltages)
    out = np.empty((len(X), teacher.n_surface, teacher.n_voltages), np.float32)
    net = _numpy_net(teacher)
    if net is not None:
        for i, x in enumerate(X):
            out[i] = net.jacobian(x)
        return out
    from torch.func import jacfwd, vmap
    m = teacher.torch_module(torch.float32)
    f = vmap(jacfwd(lambda v: m(v[None])[0]))
    with torch.no_grad():
        for s in range(0, len(X), int(batch)):
            out[s:s + batch] = f(torch.as_tensor(X[s:s + batch], dtype=torch.float32)).numpy()
    return out


def distill_forward(teacher: ForwardMLP, V_fit: Array, S_fit: Array, V_val: Array, S_val: Array, *,
                    n_synthetic: int = 60_000, seed: int = 1000, sampler: str = "paper",
                    student: ForwardMLP | None = None, progress: bool = False, checkpoint=None,
                    dataset: dict[str, Any] | None = None, sobolev: float = 0.0, n_jacobian: int = 0,
                    per_epoch: int | None = None, **fit_kw: Any) -> ForwardMLP:
    """Train ``student`` on FEM samples plus teacher-labelled synthetic patterns.

    Parameters
    ----------
    teacher : ForwardMLP
        The model to reproduce, as it predicts (set its ``symmetry`` first).
    V_fit, S_fit, V_val, S_val : ndarray
        FEM voltages (V) and surfaces (mm, the teacher's field) to fit and to stop on, e.g.
        from :func:`~parmslab.models.data.augmented_split`.
    n_synthetic : int
        Teacher-labelled patterns from :func:`parmslab.dataset.sample_voltages`, >= 0.
    seed : int
        Their sampler seed (the shipped dataset uses 0; use another).
    student : ForwardMLP, optional
        Default: one network of the teacher's architecture and field (batch 256, patience 15,
        at most 80 epochs: each epoch holds the synthetic patterns too).
    sobolev : float
        Weight of the derivative loss (``TrainConfig.sobolev``, >= 0): the student's derivative
        along a random direction matched to the teacher's on the first ``n_jacobian``
        synthetic patterns. 0 (default): values only. The point: the student's slopes then
        follow the (symmetrised) teacher's, so the bare student can stand in for the group
        average inside an optimiser, which uses its Jacobian.
    n_jacobian : int
        Synthetic patterns (0..n_synthetic) that carry the teacher's Jacobian
        (:func:`teacher_jacobians`); used only with ``sobolev > 0``.
    per_epoch : int, optional
        Synthetic patterns drawn afresh from the ``n_synthetic`` each epoch (1..n_synthetic; the FEM
        samples are in every epoch): a large labelled pool (e.g. 500 000 from a bare teacher at
        ~1000 patterns/s) at the cost per epoch of ``per_epoch`` rows, so that the student meets
        new teacher labels every epoch instead of fitting a fixed set. Default: all, every epoch.
    fit_kw
        Passed to :meth:`ForwardMLP.fit` (e.g. ``max_epochs``).

    Returns
    -------
    ForwardMLP
        The student; ``metadata["distilled"]`` records the teacher, the counts and the seed.
    """
    from ..dataset import sample_voltages

    if not isinstance(teacher, ForwardMLP):
        raise TypeError(f"teacher must be a ForwardMLP, got {type(teacher).__name__}")
    if isinstance(n_synthetic, bool) or not isinstance(n_synthetic, (int, np.integer)) or n_synthetic < 0:
        raise ValueError(f"n_synthetic must be an integer >= 0, got {n_synthetic!r}")
    if student is None:
        # the teacher's MLP layers; a convolutional teacher (``trunk``) gets a plain MLP of the default widths
        hidden = teacher.hidden if not getattr(teacher, "trunk", ()) else \
            inspect.signature(ForwardMLP.__init__).parameters["hidden"].default
        student = ForwardMLP(geometry=teacher.geometry, n=teacher.n, field=teacher.field, hidden=hidden,
                             activation=teacher.activation, seed=teacher.seed, batch_size=256, patience=15,
                             max_epochs=80, device="cpu")
    if (student.field, student.n, student.geometry.shape) != (teacher.field, teacher.n, teacher.geometry.shape):
        raise ValueError("student and teacher must share the field, the grid and the geometry")
    if not (isinstance(sobolev, (int, float)) and not isinstance(sobolev, bool) and np.isfinite(sobolev)
            and sobolev >= 0):
        raise ValueError(f"sobolev must be a finite weight >= 0, got {sobolev!r}")
    if isinstance(n_jacobian, bool) or not isinstance(n_jacobian, (int, np.integer)) \
            or not 0 <= n_jacobian <= n_synthetic:
        raise ValueError(f"n_jacobian must be an integer in 0..n_synthetic ({n_synthetic}), got {n_jacobian!r}")
    if sobolev > 0 and (n_jacobian == 0 or teacher.field != "z"):
        raise ValueError("sobolev > 0 needs n_jacobian > 0 synthetic patterns and a teacher of field 'z'")
    if per_epoch is not None and (isinstance(per_epoch, bool) or not isinstance(per_epoch, (int, np.integer))
                                  or not 1 <= per_epoch <= n_synthetic):
        raise ValueError(f"per_epoch must be an integer in 1..n_synthetic ({n_synthetic}), got {per_epoch!r}")
    k = teacher.n_voltages
    Vs = sample_voltages(int(n_synthetic), sampler, int(seed), teacher.geometry).reshape(-1, k)
    Ys = teacher.predict(Vs).reshape(len(Vs), -1) if len(Vs) else np.zeros((0, teacher.n_surface))
    X = np.concatenate([np.asarray(V_fit, float).reshape(len(V_fit), k), Vs])
    Y = np.concatenate([np.asarray(S_fit, float).reshape(len(S_fit), -1), Ys])
    info = {"teacher": repr(teacher), "teacher_file": teacher.metadata.get("file"),
            "teacher_symmetry": teacher.symmetry, "n_synthetic": int(n_synthetic), "sampler": sampler,
            "seed": int(seed), "n_fem_fit": int(len(V_fit)), "n_fem_val": int(len(V_val)),
            "early_stopping": "on the FEM validation samples only"}
    if per_epoch is not None:
        info["per_epoch"] = int(per_epoch)
    jac_kw: dict[str, Any] = {}
    if sobolev > 0:
        from .training import JacobianRows
        rows = np.full(len(X), -1, np.int64)
        rows[len(V_fit):len(V_fit) + n_jacobian] = np.arange(int(n_jacobian))
        jac_kw = {"jacobians": JacobianRows(rows, teacher_jacobians(teacher, Vs[:n_jacobian])),
                  "sobolev": float(sobolev)}
        info.update({"sobolev": float(sobolev), "n_jacobian": int(n_jacobian),
                     "jacobians": "the teacher's, as it predicts (forward mode)"})
    prov = {**dict(dataset or {}), "distilled": info}
    pool = None if per_epoch is None else (int(len(V_fit)), int(per_epoch))
    student.fit(X, Y, X_val=V_val, Y_val=S_val, progress=progress, checkpoint=checkpoint, dataset=prov,
                pool=pool, **jac_kw, **fit_kw)
    student.metadata["distilled"] = info
    return student
