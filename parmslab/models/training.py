"""Training loop: standardisation, AdamW, plateau schedule, early stopping, checkpoints.

The loop is deterministic for a given seed and thread count: the validation split
comes from ``numpy.random.default_rng(seed)``, mini-batch shuffling from a
``torch.Generator`` whose state is checkpointed, so a run interrupted and resumed
from its last checkpoint ends exactly where an uninterrupted run ends.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

__all__ = ["JacobianRows", "TrainConfig", "TrainingHistory", "train_network", "finish_checkpoint"]

_CKPT_TAG = "parmslab.models.checkpoint"


class JacobianRows:
    """Jacobians of some of the rows of a training set, without a NaN block for the others.

    ``J[rows[i]]`` is row ``i``'s ``(n_z, n_V)`` Jacobian, ``rows[i] = -1`` where it has none.
    Accepted wherever :func:`train_network` and ``SurrogateMLP.fit`` take ``jacobians``: a set
    of 80 000 rows of which 10 000 carry a 400 x 36 Jacobian is 0.6 GB this way, 4.6 GB as a
    dense array of NaN rows.

    Examples
    --------
    >>> jr = JacobianRows(np.array([-1, 0, -1, 1]), np.ones((2, 3, 2), np.float32))
    >>> jr.shape, jr[np.array([1, 2])].rows.tolist()
    ((4, 3, 2), [0, -1])
    """

    def __init__(self, rows: NDArray[np.int64], J: NDArray[np.float32]) -> None:
        rows = np.asarray(rows, dtype=np.int64)
        J = np.asarray(J, dtype=np.float32)
        if rows.ndim != 1 or J.ndim != 3:
            raise ValueError(f"rows must be 1-D and J (M, n_z, n_V), got shapes {rows.shape} and {J.shape}")
        if rows.size and (rows.min() < -1 or rows.max() >= J.shape[0]):
            raise ValueError(f"rows must be -1 (no Jacobian) or in 0..{J.shape[0] - 1}, got {rows.min()}..{rows.max()}")
        self.rows, self.J = rows, J

    @classmethod
    def from_dense(cls, J: NDArray[np.float64]) -> "JacobianRows":
        """From an ``(N, n_z, n_V)`` array whose rows without a Jacobian are NaN."""
        J = np.asarray(J, dtype=np.float32)
        has = np.isfinite(J).all(axis=(1, 2))
        rows = np.full(J.shape[0], -1, np.int64)
        rows[has] = np.arange(int(has.sum()))
        return cls(rows, J[has])

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.rows.shape[0],) + tuple(self.J.shape[1:])

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    def __getitem__(self, idx) -> "JacobianRows":
        return JacobianRows(self.rows[idx], self.J)

    def dense(self) -> NDArray[np.float32]:
        """The ``(N, n_z, n_V)`` array with NaN rows (small sets only)."""
        out = np.full(self.shape, np.nan, np.float32)
        has = self.rows >= 0
        out[has] = self.J[self.rows[has]]
        return out


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser and stopping settings (losses are MSE in standardised units).

    Parameters
    ----------
    lr : float
        AdamW learning rate, > 0.
    weight_decay : float
        Decoupled weight decay, >= 0.
    batch_size : int
        Mini-batch size, >= 1.
    max_epochs : int
        Epoch limit, >= 1.
    patience : int
        Epochs without validation improvement before stopping, >= 1; the learning
        rate halves after ``max(2, patience // 4)`` such epochs.
    val_fraction : float
        Held-out fraction when no validation set is given, in (0, 0.5].
    seed : int
        Split and shuffling seed.
    min_lr : float
        Floor of the plateau schedule, >= 0.
    sobolev : float
        Weight, >= 0, of the directional-derivative loss when the training samples carry
        their exact Jacobians (:func:`train_network`'s ``jacobians``): per sample and step a
        random direction, the network's derivative along it (forward mode) against the
        FEM's, relative to the batch's mean square, weighted by the fraction of the batch that
        carries a Jacobian (so ``sobolev`` is a per-sample weight, whatever that fraction);
        0 trains on values only.

    Examples
    --------
    >>> TrainConfig(lr=1e-3).replace(patience=20).patience
    20
    """

    lr: float = 2e-3
    weight_decay: float = 1e-6
    batch_size: int = 64
    max_epochs: int = 2000
    patience: int = 100
    val_fraction: float = 0.1
    seed: int = 0
    min_lr: float = 1e-6
    sobolev: float = 1.0

    def __post_init__(self) -> None:
        def num(name, lo, lo_open, hi=None):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
                raise TypeError(f"{name} must be a finite number, got {v!r}")
            bad = (v <= lo) if lo_open else (v < lo)
            if bad or (hi is not None and v > hi):
                rng = f"{'(' if lo_open else '['}{lo}, {hi if hi is not None else 'inf'}{']' if hi is not None else ')'}"
                raise ValueError(f"{name} must be in {rng}, got {v!r}")
        num("lr", 0, True)
        num("weight_decay", 0, False)
        num("val_fraction", 0, True, 0.5)
        num("min_lr", 0, False)
        num("sobolev", 0, False)
        for name in ("batch_size", "max_epochs", "patience"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")

    def replace(self, **kw: Any) -> "TrainConfig":
        return dataclasses.replace(self, **kw)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class TrainingHistory:
    """What happened during training (losses are standardised MSE, dimensionless).

    Examples
    --------
    >>> h = TrainingHistory(train_loss=[1.0, 0.5], val_loss=[1.1, 0.6])
    >>> h.epochs, TrainingHistory.from_dict(h.as_dict()) == h
    (2, True)
    """

    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    lr: list[float] = field(default_factory=list)
    best_epoch: int = -1
    best_val_loss: float = float("inf")
    stopped_early: bool = False
    seconds: float = 0.0
    n_train: int = 0
    n_val: int = 0
    resumed_at: list[int] = field(default_factory=list)
    #: ended by :func:`finish_checkpoint` (early stopping decided by hand), not by patience or max_epochs
    stopped_by_user: bool = False

    @property
    def epochs(self) -> int:
        return len(self.train_loss)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainingHistory":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def finish_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Mark an interrupted fit's checkpoint as finished: resuming it ends at once with the
    weights of its best validation epoch so far (early stopping decided by hand).

    For a long fit whose validation loss has flattened out (e.g. creeping down by 0.01 % per
    epoch at the smallest learning rate): interrupt it, call this, and re-run the same
    command; nothing is retrained and ``TrainingHistory.stopped_by_user`` records it.

    Returns ``{"epoch", "best_epoch", "best_val_loss", "was_finished"}``.

    Raises
    ------
    FileNotFoundError
        No checkpoint at ``path``.
    ValueError
        The file is not a parmslab training checkpoint.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no training checkpoint")
    st = torch.load(p, map_location="cpu", weights_only=True)
    if not isinstance(st, dict) or st.get("format") != _CKPT_TAG:
        raise ValueError(f"{p}: not a parmslab training checkpoint")
    was = bool(st["finished"])
    if not was:
        st["finished"] = True
        st["history"] = {**st["history"], "stopped_by_user": True}
        tmp = p.with_name(p.name + ".tmp")
        torch.save(st, tmp)
        os.replace(tmp, p)
    h = st["history"]
    return {"epoch": int(st["epoch"]), "best_epoch": int(h.get("best_epoch", -1)),
            "best_val_loss": float(h.get("best_val_loss", float("inf"))), "was_finished": was}


def _stats(a: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    mu = a.mean(axis=0)
    sd = a.std(axis=0)
    scale = max(float(np.abs(a).max()), 1.0)
    sd = np.where(sd > 1e-9 * scale, sd, 1.0)   # constant outputs (e.g. the pinned centre)
    return mu, sd


def _fingerprint(*arrays: NDArray[np.float64], extra: dict[str, Any]) -> str:
    h = hashlib.sha1()
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        h.update(str(a.shape).encode())
    h.update(json.dumps(extra, sort_keys=True, default=str).encode())
    return h.hexdigest()


def _sobolev_loss(module, xb, yb, jt, jrow, in_scale, out_scale, mode: str, weight: float,
                  gen: torch.Generator) -> torch.Tensor:
    """Value MSE plus ``weight`` x the relative MSE of a random directional derivative (forward mode)."""
    from torch.func import jvp

    sel = jrow >= 0
    k = int(sel.sum())
    if k == 0:
        return torch.mean((module.normalised(xb) - yb) ** 2)
    rows = jrow[sel]
    dV = torch.randn(k, jt.shape[2], generator=gen).to(xb.device)
    dz = torch.einsum("bzv,bv->bz", jt[rows], dV)
    if mode == "forward":
        tin, tout = dV * in_scale, dz * out_scale
    else:
        tin, tout = dz * in_scale, dV * out_scale
    # forward mode only where there is a Jacobian; the rest of the batch by value alone
    y_j, dy = jvp(module.normalised, (xb[sel],), (tin,))
    sq = torch.sum((y_j - yb[sel]) ** 2)
    if k < xb.shape[0]:
        sq = sq + torch.sum((module.normalised(xb[~sel]) - yb[~sel]) ** 2)
    value = sq / yb.numel()
    deriv = torch.mean((dy - tout) ** 2) / torch.clamp(torch.mean(tout ** 2).detach(), min=1e-12)
    # per sample: the k rows of the batch that carry a Jacobian weigh k / B of it, as the value term
    # does (a batch with 4 such rows of 256 must not weigh their slopes like 256 samples' values)
    return value + weight * (k / xb.shape[0]) * deriv


def train_network(
    module: nn.Module,
    X: NDArray[np.float64],
    Y: NDArray[np.float64],
    val: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
    cfg: TrainConfig,
    *,
    device: torch.device | str = "cpu",
    progress: bool = True,
    desc: str = "training",
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int = 10,
    resume: bool = True,
    callback: Callable[[int, TrainingHistory], Any] | None = None,
    signature: dict[str, Any] | None = None,
    jacobians: NDArray[np.float64] | None = None,
    jacobian_mode: str = "forward",
    pool: tuple[int, int] | None = None,
) -> tuple[nn.Module, TrainingHistory]:
    """Fit a :class:`~parmslab.models.mlp.StandardisedMLP` on flat arrays.

    Parameters
    ----------
    module : StandardisedMLP
        Network whose buffers receive the normalisation of the training split.
    X, Y : ndarray
        ``(N, n_in)`` and ``(N, n_out)`` in physical units (V, mm).
    val : (ndarray, ndarray) or None
        Validation set; if None ``cfg.val_fraction`` of ``(X, Y)`` is held out.
    cfg : TrainConfig
    checkpoint : path, optional
        Training state file, written every ``checkpoint_every`` epochs and when done.
    jacobians : ndarray, optional
        ``(N, n_z, n_V)`` exact ``dz/dV`` of each sample of ``(X, Y)`` (NaN rows: none),
        for Sobolev training with weight ``cfg.sobolev``. ``jacobian_mode="forward"``
        (X = V, Y = z): the network's derivative along a random ``dV`` must be ``J dV``;
        ``"inverse"`` (X = z, Y = V): along the tangent ``J dV`` of the data it must be
        ``dV`` (exact on the set of reachable surfaces, where the inverse inverts).
    pool : (int, int), optional
        ``(start, per_epoch)``: the training rows from ``start`` on are a pool of which each epoch
        draws ``per_epoch`` afresh (seeded; the rows before ``start`` are in every epoch), e.g. a
        distillation's teacher-labelled patterns, so that epochs cost what ``per_epoch`` rows cost
        while the run sees the whole pool. Needs ``val`` (a random split would mix the pool in).

    Returns
    -------
    (module, history)
        The module holds the weights of the best validation epoch.
    """
    from tqdm.auto import tqdm

    if isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, (int, np.integer)) or checkpoint_every < 1:
        raise ValueError(f"checkpoint_every must be an integer >= 1 (epochs), got {checkpoint_every!r}")
    device = torch.device(device)
    t0 = time.perf_counter()
    if jacobian_mode not in ("forward", "inverse"):
        raise ValueError(f"jacobian_mode must be 'forward' or 'inverse', got {jacobian_mode!r}")
    Jt = None
    if jacobians is not None:
        jacobians = jacobians if isinstance(jacobians, JacobianRows) else JacobianRows.from_dense(jacobians)
        nz, nv = (Y.shape[1], X.shape[1]) if jacobian_mode == "forward" else (X.shape[1], Y.shape[1])
        if jacobians.shape != (X.shape[0], nz, nv):
            raise ValueError(f"jacobians must be (N, n_z, n_V) = {(X.shape[0], nz, nv)}, got {jacobians.shape}")
    if pool is not None:
        p0, pk = (int(pool[0]), int(pool[1])) if len(pool) == 2 else (-1, -1)
        if val is None:
            raise ValueError("pool needs an explicit validation set (val): a random split would mix the pool in")
        if not (0 <= p0 < X.shape[0] and 1 <= pk <= X.shape[0] - p0):
            raise ValueError(f"pool must be (start, per_epoch) with 0 <= start < {X.shape[0]} and "
                             f"1 <= per_epoch <= the pool's {X.shape[0] - max(p0, 0)} rows, got {pool!r}")
        pool = (p0, pk)
    if val is None:
        rng = np.random.default_rng(cfg.seed)
        perm = rng.permutation(X.shape[0])
        n_val = max(1, int(round(cfg.val_fraction * X.shape[0])))
        vi, ti = perm[:n_val], perm[n_val:]
        Xt, Yt, Xv, Yv = X[ti], Y[ti], X[vi], Y[vi]
        if jacobians is not None:
            Jt = jacobians[ti]
    else:
        Xt, Yt, (Xv, Yv) = X, Y, val
        Jt = jacobians
    xm, xs = _stats(Xt)
    ym, ys = _stats(Yt)
    with torch.no_grad():
        for name, v in (("x_mean", xm), ("x_std", xs), ("y_mean", ym), ("y_std", ys)):
            getattr(module, name).copy_(torch.as_tensor(v, dtype=torch.float32))
    module.to(device)

    def std(a, m, s):
        return torch.as_tensor((a - m) / s, dtype=torch.float32, device=device)

    xt, yt, xv, yv = std(Xt, xm, xs), std(Yt, ym, ys), std(Xv, xm, xs), std(Yv, ym, ys)
    opt = torch.optim.AdamW(module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
        opt, mode="min", factor=0.5, patience=max(2, cfg.patience // 4), min_lr=cfg.min_lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    hist = TrainingHistory(n_train=int(Xt.shape[0]), n_val=int(Xv.shape[0]))
    best_state = copy.deepcopy(module.state_dict())
    bad, start, finished = 0, 0, False
    use_jac = Jt is not None and cfg.sobolev > 0
    jextra: dict[str, Any] = {}
    if use_jac:
        has = Jt.rows >= 0
        use_jac = bool(has.any())
    if use_jac:
        jrow = np.full(Jt.shape[0], -1, np.int64)
        jrow[has] = np.arange(int(has.sum()))
        Jhas = np.ascontiguousarray(Jt.J[Jt.rows[has]], dtype=np.float32)
        jt = torch.as_tensor(Jhas, device=device)
        jrow_t = torch.as_tensor(jrow, device=device)
        # standardised tangents: forward dV / x_std -> J dV / y_std; inverse J dV / x_std -> dV / y_std
        in_scale = torch.as_tensor(1.0 / xs, dtype=torch.float32, device=device)
        out_scale = torch.as_tensor(1.0 / ys, dtype=torch.float32, device=device)
        jextra = {"jacobians": hashlib.sha1(Jhas.tobytes()).hexdigest(),
                  "mode": jacobian_mode, "rows": int(has.sum())}
    if pool is not None:
        jextra = {**jextra, "pool": list(pool)}
    fp = _fingerprint(Xt, Yt, Xv, Yv, extra={"cfg": cfg.as_dict(), "sig": signature or {}, **jextra})

    ckpt = Path(checkpoint) if checkpoint is not None else None
    if ckpt is not None and resume and ckpt.is_file():
        st = torch.load(ckpt, map_location=device, weights_only=True)
        if not isinstance(st, dict) or st.get("format") != _CKPT_TAG:
            raise ValueError(f"{ckpt}: not a parmslab training checkpoint")
        if st.get("fingerprint") != fp:
            raise ValueError(f"{ckpt}: checkpoint belongs to other data or settings (fingerprint mismatch); "
                             "delete it or pass resume=False to start over")
        module.load_state_dict(st["module"])
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        gen.set_state(st["generator"])
        best_state = st["best_state"]
        bad, start, finished = st["bad"], st["epoch"], st["finished"]
        hist = TrainingHistory.from_dict(st["history"])
        hist.resumed_at.append(start)

    def save_ckpt(epoch: int, done: bool) -> None:
        if ckpt is None:
            return
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        tmp = ckpt.with_name(ckpt.name + ".tmp")
        torch.save({"format": _CKPT_TAG, "fingerprint": fp, "epoch": epoch, "finished": done,
                    "module": module.state_dict(), "optimizer": opt.state_dict(),
                    "scheduler": sched.state_dict(), "generator": gen.get_state(),
                    "best_state": best_state, "bad": bad, "history": hist.as_dict()}, tmp)
        os.replace(tmp, ckpt)

    ntr = xt.shape[0]
    bs = min(cfg.batch_size, ntr)
    seconds0 = hist.seconds
    bar = tqdm(total=cfg.max_epochs, initial=start, desc=desc, disable=not progress, leave=False)
    try:
        epoch = start
        while not finished and epoch < cfg.max_epochs:
            module.train()
            if pool is None:
                perm = torch.randperm(ntr, generator=gen).to(device)
            else:
                pick = pool[0] + torch.randperm(ntr - pool[0], generator=gen)[:pool[1]]
                rows = torch.cat([torch.arange(pool[0]), pick])
                perm = rows[torch.randperm(rows.numel(), generator=gen)].to(device)
            nep = int(perm.numel())
            total = 0.0
            for s in range(0, nep, bs):
                idx = perm[s:s + bs]
                opt.zero_grad(set_to_none=True)
                if use_jac:
                    loss = _sobolev_loss(module, xt[idx], yt[idx], jt, jrow_t[idx], in_scale, out_scale,
                                         jacobian_mode, cfg.sobolev, gen)
                else:
                    loss = torch.mean((module.normalised(xt[idx]) - yt[idx]) ** 2)
                loss.backward()
                opt.step()
                total += float(loss.detach()) * idx.numel()
            module.eval()
            with torch.no_grad():
                vl = float(torch.mean((module.normalised(xv) - yv) ** 2))
            hist.train_loss.append(total / nep)
            hist.val_loss.append(vl)
            hist.lr.append(float(opt.param_groups[0]["lr"]))
            if vl < hist.best_val_loss * (1 - 1e-4):
                hist.best_val_loss, hist.best_epoch, bad = vl, epoch, 0
                best_state = copy.deepcopy(module.state_dict())
            else:
                bad += 1
            sched.step(vl)
            epoch += 1
            hist.seconds = seconds0 + time.perf_counter() - t0
            if bad >= cfg.patience:
                hist.stopped_early = True
                finished = True
            if epoch >= cfg.max_epochs:
                finished = True
            bar.update(1)
            bar.set_postfix(train=f"{hist.train_loss[-1]:.3g}", val=f"{vl:.3g}", best=hist.best_epoch)
            if finished or epoch % checkpoint_every == 0:
                save_ckpt(epoch, finished)
            if callback is not None:
                callback(epoch, hist)
    finally:
        bar.close()
    module.load_state_dict(best_state)
    module.eval()
    return module, hist
