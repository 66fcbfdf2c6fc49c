"""The training study (Fig. 3B/C analogue) and the held-out evaluation of trained models.

:func:`learning_curve` trains forward and inverse MLPs on growing prefixes of a
training set (z or total displacement, the paper's architecture or ours) and scores
each on a fixed held-out test set: R2 (uniform average over outputs) and MSE.
:func:`evaluate` scores one trained pair on a test set. :func:`fem_resimulation`
re-solves the FEM for inverse voltages and reports the surface RMSE against the
targets; :func:`perturbation_spread` measures how far the FEM's own answer moves
under tiny voltage perturbations (the multistability bound of issue 5), and
:func:`identifiability_bound` the voltage R2 that any inverse can reach when the surface
is known only to within a given precision (the conditioning bound of issue 5).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from .data import surface_field
from .metrics import mse, r2_score
from .mlp import ForwardMLP, InverseMLP
from .training import _fingerprint

__all__ = ["StudyPoint", "StudyResult", "learning_curve", "evaluate", "Evaluation",
           "fem_resimulation", "perturbation_spread", "identifiability_bound", "IdentifiabilityBound"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class StudyPoint:
    """One trained model of the study: what it was and how it scored on the test set.

    ``r2`` and ``mse`` are on the model's output (mm^2 for surfaces, V^2 for voltages).

    Examples
    --------
    >>> StudyPoint("forward", "z", "ours", 250, 0.99, 0.1, 3.0, 40, 100).n_train
    250
    """

    direction: str
    field: str
    arch: str
    n_train: int
    r2: float
    mse: float
    seconds: float
    epochs: int
    n_test: int


@dataclass
class StudyResult:
    """All points of a :func:`learning_curve` run.

    Examples
    --------
    >>> s = StudyResult([StudyPoint("forward", "z", "ours", 250, 0.99, 0.1, 3.0, 40, 100)])
    >>> s.curves, s.curve("forward", "z", "ours")[1]
    ([('forward', 'z', 'ours')], array([0.99]))
    """

    points: list[StudyPoint] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)

    def curve(self, direction: str, field: str, arch: str) -> tuple[Array, Array, Array]:
        """(n_train, r2, mse) arrays of one curve, sorted by size."""
        pts = sorted((p for p in self.points if (p.direction, p.field, p.arch) == (direction, field, arch)),
                     key=lambda p: p.n_train)
        return (np.array([p.n_train for p in pts]), np.array([p.r2 for p in pts]),
                np.array([p.mse for p in pts]))

    @property
    def curves(self) -> list[tuple[str, str, str]]:
        seen: list[tuple[str, str, str]] = []
        for p in self.points:
            k = (p.direction, p.field, p.arch)
            if k not in seen:
                seen.append(k)
        return seen

    def to_markdown(self) -> str:
        lines = ["| direction | field | architecture | training samples | test R2 | test MSE | epochs | train time [s] |",
                 "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |"]
        for p in sorted(self.points, key=lambda p: (p.direction, p.field, p.arch, p.n_train)):
            unit = "V^2" if p.direction == "inverse" else "mm^2"
            lines.append(f"| {p.direction} | {p.field} | {p.arch} | {p.n_train} | {p.r2:.4f} | "
                         f"{p.mse:.4g} {unit} | {p.epochs} | {p.seconds:.1f} |")
        return "\n".join(lines)

    def as_dict(self) -> dict[str, Any]:
        return {"points": [asdict(p) for p in self.points], "info": self.info}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "StudyResult":
        return cls([StudyPoint(**p) for p in d["points"]], dict(d.get("info", {})))


def _make(direction: str, field: str, arch: str, geometry, n: int, overrides: dict[str, Any]):
    cls = ForwardMLP if direction == "forward" else InverseMLP
    kw = dict(geometry=geometry, n=n, field=field, **overrides)
    return cls.paper(**kw) if arch == "paper" else cls(**kw)


def learning_curve(
    V_train: Array, U_train: Array, V_test: Array, U_test: Array, *,
    sizes: Sequence[int] = (250, 500, 1000, 2000, 5000),
    directions: Sequence[str] = ("forward", "inverse"),
    fields: Sequence[str] = ("z", "total"),
    archs: Sequence[str] = ("ours", "paper"),
    geometry=None,
    max_epochs: int | None = None,
    overrides: dict[str, Any] | None = None,
    progress: bool = True,
    on_point: Callable[[StudyPoint], Any] | None = None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = True,
    augment: str = "none",
    train: bool = True,
) -> StudyResult:
    """Test R2 and MSE against training-set size (Fig. 3B/C analogue).

    Parameters
    ----------
    V_train, U_train : ndarray
        Training voltages ``(N, rows, cols)`` V and displacements ``(N, n, n, 3)`` mm;
        the first ``size`` samples form each training set (so the sets are nested).
    V_test, U_test : ndarray
        The fixed held-out test set (the issue asks for >= 1000 FEM samples).
    sizes : sequence of int
        Training-set sizes; sizes above ``N`` are replaced by ``N`` (once).
    directions, fields, archs : sequences
        ``"forward"``/``"inverse"``; ``"z"``/``"total"``/``"displacement"``;
        ``"ours"``/``"paper"``.
    max_epochs : int, optional
        Epoch limit for every model (FAST runs use a few).
    overrides : dict, optional
        Extra constructor arguments for every model (e.g. ``patience``).
    on_point : callable, optional
        Called with each new :class:`StudyPoint` as it is scored.
    checkpoint : path, optional
        Directory that makes the study resumable (it trains 40 networks at full size: hours):
        ``points.json`` holds the points scored so far (rewritten atomically after each), and
        the network in training keeps its own :meth:`~SurrogateMLP.fit` checkpoint there
        (deleted once its point is scored). With ``resume=True`` a killed run continues where it
        stopped (scored points are not retrained, the interrupted network resumes from its
        last checkpoint); a checkpoint of another study (other data, sizes, settings) is
        refused with a ``ValueError``. ``resume=False`` starts afresh.
    resume : bool
        Continue a checkpointed run (default).
    augment : {"none", "mirror", "d4"}
        Train every network as the shipped models are (``train --augment``): the early-stopping
        split is 10 % of the ``size`` samples (whole samples), then both parts get the sheet's
        exact mirror images (:func:`~parmslab.models.data.augmented_split`), so a network sees
        8 x ``size`` rows (d4); ``size`` counts FEM samples either way. Default "none": the
        paper's way (each fit's own random 10 % validation split).
    train : bool
        False: train nothing, return the points the ``checkpoint`` of this same study holds
        so far (a snapshot of a run still going or killed); ``info["partial"]`` then says how
        many of how many points it has. Needs ``checkpoint``.
    """
    from .data import augmented_split
    from .mlp import SYMMETRIES
    if augment not in SYMMETRIES:
        raise ValueError(f"augment must be one of {SYMMETRIES}, got {augment!r}")
    from ..geometry import ArrayGeometry

    g = geometry or ArrayGeometry(rows=V_train.shape[1], cols=V_train.shape[2])
    N, n = V_train.shape[0], U_train.shape[1]
    szs = sorted({min(int(s), N) for s in sizes if int(s) >= 8})
    if not szs:
        raise ValueError(f"sizes must contain values >= 8 samples, got {list(sizes)}")
    kw = dict(overrides or {})
    if max_epochs is not None:
        kw["max_epochs"] = int(max_epochs)
    res = StudyResult(info={"n_test": int(V_test.shape[0]), "n_available": int(N), "sizes": szs,
                            "augment": augment})
    ck = Path(checkpoint) if checkpoint is not None else None
    if not train and (ck is None or not (ck / "points.json").is_file()):
        raise ValueError("train=False needs the checkpoint directory of a study run (with its points.json), "
                         f"got {checkpoint!r}")
    done: dict[tuple[str, str, str, int], StudyPoint] = {}
    if ck is not None:
        fp = _fingerprint(V_train, U_train, V_test, U_test,
                          extra={"sizes": szs, "directions": list(directions), "fields": list(fields),
                                 "archs": list(archs), "kw": kw, "shape": list(g.shape),
                                 **({"augment": augment} if augment != "none" else {})})
        pfile = ck / "points.json"
        if not resume and ck.is_dir() and train:
            shutil.rmtree(ck)
        ck.mkdir(parents=True, exist_ok=True)
        if pfile.is_file():
            st = json.loads(pfile.read_text())
            if st.get("fingerprint") != fp:
                raise ValueError(f"{ck}: checkpoint belongs to another study (other data, sizes or settings); "
                                 "pass resume=False (CLI: --fresh) to start afresh")
            for d in st["points"]:
                p = StudyPoint(**d)
                done[(p.direction, p.field, p.arch, p.n_train)] = p
    missing: list[tuple[str, str, str, int]] = []
    for direction in directions:
        for fld in fields:
            S_tr, S_te = surface_field(U_train, fld), surface_field(U_test, fld)
            for arch in archs:
                for s in szs:
                    key = (direction, fld, arch, s)
                    if key in done:                       # scored by an earlier (interrupted) run
                        res.points.append(done[key])
                        continue
                    if not train:
                        missing.append(key)
                        continue
                    m = _make(direction, fld, arch, g, n, kw)
                    fk = {} if ck is None else {"checkpoint": ck / f"{direction}_{fld}_{arch}_{s}.ckpt",
                                                "resume": resume}
                    if augment != "none":           # whole-sample split, then the mirror images
                        Vf, Sf, Vv, Sv = augmented_split(V_train[:s], S_tr[:s], 0.1, 0, augment, field=fld)
                    else:                              # the fit's own random validation split
                        Vf, Sf, Vv, Sv = V_train[:s], S_tr[:s], None, None
                    fwd = direction == "forward"
                    X, T, Xv, Tv = (Vf, Sf, Vv, Sv) if fwd else (Sf, Vf, Sv, Vv)
                    vk = {} if Xv is None else {"X_val": Xv, "Y_val": Tv}
                    m.fit(X, T, progress=progress, **vk, **fk)
                    P, Y = (m.predict(V_test), S_te) if fwd else (m.predict(S_te), V_test)
                    pt = StudyPoint(direction, fld, arch, s, r2_score(Y, P), mse(Y, P),        # seconds: of the
                                    m.history.seconds, m.history.epochs, int(Y.shape[0]))  # fit, resumes included
                    res.points.append(pt)
                    if ck is not None:
                        tmp = ck / "points.json.tmp"
                        tmp.write_text(json.dumps({"fingerprint": fp, "points": [asdict(q) for q in res.points]
                                                   + [asdict(q) for k, q in done.items()
                                                      if q not in res.points]}, indent=1))
                        os.replace(tmp, ck / "points.json")
                        for f in ck.glob(f"{direction}_{fld}_{arch}_{s}.ckpt*"):
                            f.unlink(missing_ok=True)
                    if on_point is not None:
                        on_point(pt)
    if missing:
        res.info["partial"] = {"points": len(res.points), "of": len(res.points) + len(missing),
                               "missing": [" ".join(map(str, k)) for k in missing]}
    return res


@dataclass
class Evaluation:
    """Held-out scores of a forward/inverse pair (z field).

    ``forward_r2``/``forward_rmse`` (mm): surface prediction; ``inverse_r2`` /
    ``inverse_rmse`` (V): voltage recovery; ``inverse_surface_rmse`` (mm): the forward
    model's surface for the inverse's voltages against the true surfaces (a
    surrogate of the FEM re-simulation).

    Examples
    --------
    >>> Evaluation(1000, 0.996, 0.2).as_dict()["forward_r2"]
    0.996
    """

    n_test: int
    forward_r2: float
    forward_rmse: float
    inverse_r2: float | None = None
    inverse_rmse: float | None = None
    inverse_surface_rmse: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def evaluate(forward: ForwardMLP, V_test: Array, U_test: Array, inverse: InverseMLP | None = None) -> Evaluation:
    """Score trained models on held-out FEM samples ``V_test`` (V), ``U_test`` (mm)."""
    Sf = surface_field(U_test, forward.field)
    P = forward.predict(V_test)
    ev = Evaluation(int(V_test.shape[0]), r2_score(Sf, P), float(np.sqrt(mse(Sf, P))))
    if inverse is not None:
        Si = surface_field(U_test, inverse.field)
        Vp = inverse.predict(Si)
        ev.inverse_r2 = r2_score(V_test, Vp)
        ev.inverse_rmse = float(np.sqrt(mse(V_test, Vp)))
        if forward.field == "z" and inverse.field == "z":
            ev.inverse_surface_rmse = float(np.sqrt(mse(Sf, forward.predict(Vp))))
    return ev


def _fem_z(V: Array, solver: Callable | None, geometry, n: int) -> Array:
    if solver is None:
        from ..fem import solve_sheet as solver  # type: ignore[no-redef]
    sol = solver(V, geometry=geometry)
    if not getattr(sol, "converged", True):
        return np.full((n, n), np.nan)
    return np.asarray(sol.grid(n))[..., 2]


def fem_resimulation(targets: Array, voltages: dict[str, Array], *, geometry=None, n: int = 20,
                     solver: Callable | None = None) -> dict[str, Array]:
    """FEM surface RMSE (mm) of each method's voltages against its target.

    Parameters
    ----------
    targets : ndarray
        ``(T, n, n)`` target z, mm.
    voltages : dict
        Method name -> ``(T, rows, cols)`` voltages, V.
    solver : callable, optional
        ``solver(V, geometry=g)`` returning an object with ``grid(n)`` (default
        :func:`parmslab.fem.solve_sheet`, from flat).

    Returns
    -------
    dict
        Method name -> ``(T,)`` RMSE in mm (NaN where the FEM did not converge).
    """
    from ..geometry import ArrayGeometry

    g = geometry or ArrayGeometry()
    out = {}
    for name, Vs in voltages.items():
        out[name] = np.array([np.sqrt(np.mean((_fem_z(V, solver, g, n) - t) ** 2)) for V, t in zip(Vs, targets)])
    return out


def perturbation_spread(V: Array, *, eps: float = 0.01, count: int = 4, seed: int = 0, geometry=None,
                        n: int = 20, solver: Callable | None = None) -> dict[str, Any]:
    """How much the FEM surface moves when ``V`` (V) is perturbed by +-``eps`` V per pixel.

    Returns the reference surface, the perturbed ones and their RMSE from the
    reference (mm): near a bifurcation a tiny perturbation gives a different
    equilibrium, and no model of V -> z can be more accurate than this spread.
    """
    from ..geometry import ArrayGeometry

    g = geometry or ArrayGeometry()
    rng = np.random.default_rng(seed)
    z0 = _fem_z(V, solver, g, n)
    zs, rms = [], []
    for _ in range(count):
        Vp = np.clip(V + rng.choice([-eps, eps], size=V.shape), -1, 1)
        z = _fem_z(Vp, solver, g, n)
        zs.append(z)
        rms.append(float(np.sqrt(np.mean((z - z0) ** 2))))
    return {"z0": z0, "z": np.array(zs), "rmse": np.array(rms), "eps": eps}


@dataclass
class IdentifiabilityBound:
    """Voltage R2 reachable by an ideal inverse when the surface is known to ``sigma`` mm.

    ``sigma`` (mm, per grid point), ``r2`` the bound at each sigma (averaged over pixels,
    as :func:`~parmslab.models.metrics.r2_score`), ``r2_pixel`` ``(len(sigma), rows * cols)``
    per pixel, ``singular_values`` the median over samples of the singular values of
    dz/dV (mm/V, 2-norm over the n * n grid points), ``samples`` how many Jacobians.
    """

    sigma: NDArray[np.float64]
    r2: NDArray[np.float64]
    r2_pixel: NDArray[np.float64]
    singular_values: NDArray[np.float64]
    samples: int

    def as_dict(self) -> dict[str, Any]:
        return {"sigma_mm": self.sigma.tolist(), "r2": self.r2.tolist(),
                "r2_pixel": self.r2_pixel.tolist(), "singular_values_mm_per_V": self.singular_values.tolist(),
                "samples": self.samples}

    def sigma_for(self, r2: float) -> float:
        """The surface precision (mm per grid point) an inverse needs for voltage R2 ``r2``
        (log-linear interpolation between the sigmas evaluated; NaN outside them)."""
        order = np.argsort(self.sigma)
        s, r = np.log(self.sigma[order]), self.r2[order]
        if not (r.min() <= r2 <= r.max()):
            return float("nan")
        return float(np.exp(np.interp(-r2, -r, s)))     # r decreases with sigma


def identifiability_bound(J: Array, V_prior: Array, sigma: Sequence[float] | float = (0.01, 0.03, 0.1, 0.3, 1.0)
                          ) -> IdentifiabilityBound:
    """The voltage R2 an ideal inverse reaches when the surface is known to within ``sigma``.

    The FEM map V -> z is smooth but badly conditioned: the singular values of dz/dV at
    a random 6 x 6 pattern span more than two decades, so some voltage patterns change
    the surface by hundredths of a millimetre. An inverse that sees z to a precision
    ``sigma`` cannot recover those directions, whatever its architecture. This bound
    linearises the map at each sample (z = z0 + J dV), takes the voltages' own
    distribution as a Gaussian prior (covariance of ``V_prior``) and the surface error
    as white noise of standard deviation ``sigma``; the Bayes posterior covariance
    ``(C^-1 + J^T J / sigma^2)^-1`` is the smallest mean squared voltage error of any
    estimator in that model, so ``1 - diag(posterior) / diag(C)`` averaged over samples
    is the best per-pixel R2. Exact for a linear map with Gaussian voltages (tested by
    Monte Carlo); for the FEM it is a local (first-order) statement.

    Parameters
    ----------
    J : ndarray
        ``(S, n * n, rows * cols)`` dz/dV per sample, mm/V (``FEMData.J``; rows with NaN
        are skipped).
    V_prior : ndarray
        ``(N, rows, cols)`` or ``(N, rows * cols)`` voltages whose covariance is the prior
        (e.g. the training set), V.
    sigma : float or sequence of float
        Surface precision, mm per grid point (> 0).

    Returns
    -------
    IdentifiabilityBound

    Examples
    --------
    >>> J = np.tile(np.eye(4), (3, 1, 1)) * 2.0            # z = 2 V on four independent pixels
    >>> V = np.random.default_rng(0).normal(size=(20000, 4))
    >>> b = identifiability_bound(J, V, sigma=[2.0])        # signal variance 4, noise 4
    >>> round(float(b.r2[0]), 2)
    0.5
    """
    J = np.asarray(J, dtype=np.float64)
    if J.ndim != 3:
        raise ValueError(f"J must be (samples, n*n, rows*cols), got shape {J.shape}")
    k = J.shape[2]
    V = np.asarray(V_prior, dtype=np.float64).reshape(len(V_prior), -1)
    if V.shape[1] != k:
        raise ValueError(f"V_prior has {V.shape[1]} pixels per sample, J has {k} columns")
    if V.shape[0] < 2 or not np.isfinite(V).all():
        raise ValueError("V_prior must hold at least 2 finite samples")
    sig = np.atleast_1d(np.asarray(sigma, dtype=np.float64))
    if sig.ndim != 1 or not (np.isfinite(sig) & (sig > 0)).all():
        raise ValueError(f"sigma must be > 0 mm, got {sigma!r}")
    J = J[np.isfinite(J).all(axis=(1, 2))]
    if len(J) == 0:
        raise ValueError("J has no sample without NaN")
    C = np.atleast_2d(np.cov(V.T))
    var = np.diag(C)
    if (var <= 0).any():
        raise ValueError("V_prior has a pixel with zero variance: its R2 is undefined")
    Ci = np.linalg.inv(C)
    JtJ = np.einsum("sij,sik->sjk", J, J)
    r2p = np.empty((len(sig), k))
    for a, s in enumerate(sig):
        post = np.linalg.inv(Ci[None] + JtJ / s ** 2)          # (S, k, k)
        r2p[a] = 1.0 - np.diagonal(post, axis1=1, axis2=2).mean(0) / var
    sv = np.median(np.linalg.svd(J, compute_uv=False), axis=0)
    return IdentifiabilityBound(sig, r2p.mean(1), r2p, sv, int(len(J)))
