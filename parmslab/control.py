"""Inverse control: target surface -> pixel voltages (issue 5); closed loop later (issue 6).

``inverse(target, method="mlp")`` evaluates the inverse MLP; ``method="optimise"``
minimises the surface error through the differentiable forward MLP under the
device constraints, warm-started from the inverse MLP:

    minimise   mean_w (f(V) - target)^2         f = forward surrogate, z in mm
    subject to vmin <= V_ij <= vmax              (V; default [-1, 1])
               |V_a - V_b| <= neighbour_limit - margin   for edge-adjacent pixels a, b

(the paper's neighbour limit is a strict ``|V_a - V_b| < 1 V``; the default margin of
1 mV makes it hold strictly). The solver is SciPy's SLSQP with the gradient from
torch autograd (float64); the objective is the mean squared error so the residual
RMSE is its square root. Targets no voltage can make (letters, steps) are fine: the
result is the best the surrogate can reach, with its residual.

Sections: constraints (``neighbour_pairs``, ``check_constraints``,
``project_voltages``), models (``default_models``), inverse (``inverse``).
"""

from __future__ import annotations

import functools
import math
import os
import time
import warnings
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from .geometry import ArrayGeometry

__all__ = [
    "inverse", "InverseResult", "InverseVoltages", "ConstraintReport", "check_constraints",
    "project_voltages", "neighbour_pairs", "default_models", "MODELS_DIR",
]

Array = NDArray[np.float64]
Voltages = NDArray[np.float64]

#: Where the shipped models live (override with the environment variable PARMSLAB_MODELS).
MODELS_DIR = Path(os.environ.get("PARMSLAB_MODELS", Path(__file__).resolve().parent.parent / "data" / "models"))

_METHODS = {"mlp": "mlp", "optimise": "optimise", "optimize": "optimise"}


# =================================================================== constraints
def neighbour_pairs(shape: tuple[int, int]) -> NDArray[np.int64]:
    """Flat index pairs ``(a, b)`` of edge-adjacent pixels (row-major), shape (P, 2)."""
    rows, cols = shape
    k = np.arange(rows * cols).reshape(rows, cols)
    h = np.stack([k[:, :-1].ravel(), k[:, 1:].ravel()], axis=1)
    v = np.stack([k[:-1, :].ravel(), k[1:, :].ravel()], axis=1)
    return np.concatenate([h, v], axis=0).astype(np.int64)


@dataclass(frozen=True)
class ConstraintReport:
    """How a voltage array sits against the device constraints.

    Attributes: window ``vmin``/``vmax`` (V), ``neighbour_limit`` (V, or None),
    the array's ``v_min``/``v_max`` (V), the largest step between edge-adjacent
    pixels ``max_neighbour_step`` (V), ``n_violations`` (bound or neighbour
    violations beyond ``tol``) and ``satisfied``.

    Examples
    --------
    >>> import numpy as np
    >>> rep = check_constraints(np.array([[0.0, 0.6], [0.9, -0.2]]))
    >>> rep.satisfied, round(rep.max_neighbour_step, 2)
    (False, 1.1)
    """

    vmin: float
    vmax: float
    neighbour_limit: float | None
    v_min: float
    v_max: float
    max_neighbour_step: float
    n_violations: int
    satisfied: bool
    tol: float = 1e-9

    def __str__(self) -> str:
        lim = "none" if self.neighbour_limit is None else f"< {self.neighbour_limit:g} V"
        return (f"V in [{self.v_min:+.3f}, {self.v_max:+.3f}] V (window [{self.vmin:g}, {self.vmax:g}]), "
                f"max neighbour step {self.max_neighbour_step:.3f} V (limit {lim}): "
                f"{'OK' if self.satisfied else f'{self.n_violations} violation(s)'}")


def check_constraints(V: ArrayLike, vmin: float = -1.0, vmax: float = 1.0,
                      neighbour_limit: float | None = 1.0, tol: float = 1e-9) -> ConstraintReport:
    """Report bounds and the neighbour limit (strict ``<``) for one ``(rows, cols)`` array, V."""
    a = np.asarray(V, dtype=float)
    if a.ndim != 2:
        raise ValueError(f"V must be a (rows, cols) array of volts, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("V contains NaN or inf")
    steps = np.abs(a.ravel()[neighbour_pairs(a.shape)].dot([1.0, -1.0])) if a.size > 1 else np.zeros(1)
    nb = int(np.sum(a < vmin - tol) + np.sum(a > vmax + tol))
    nn = 0 if neighbour_limit is None else int(np.sum(steps >= neighbour_limit))
    return ConstraintReport(float(vmin), float(vmax), None if neighbour_limit is None else float(neighbour_limit),
                            float(a.min()), float(a.max()), float(steps.max()) if steps.size else 0.0,
                            nb + nn, nb + nn == 0, tol)


def _pair_sets(shape: tuple[int, int]) -> list[NDArray[np.int64]]:
    """Neighbour pairs split into 4 sets of disjoint pairs (even/odd, rows/columns)."""
    rows, cols = shape
    k = np.arange(rows * cols).reshape(rows, cols)
    sets = []
    for start in (0, 1):
        a = k[:, start:cols - 1:2]
        sets.append(np.stack([a.ravel(), k[:, start + 1::2][:, :a.shape[1]].ravel()], axis=1))
        b = k[start:rows - 1:2, :]
        sets.append(np.stack([b.ravel(), k[start + 1::2, :][:b.shape[0]].ravel()], axis=1))
    return [s for s in sets if s.size]


def project_voltages(V: ArrayLike, vmin: float = -1.0, vmax: float = 1.0,
                     neighbour_limit: float | None = 1.0, margin: float = 1e-3,
                     max_iter: int = 2000, tol: float = 1e-10) -> Voltages:
    """Euclidean projection of ``V`` (V, (rows, cols) or (B, rows, cols)) onto the constraints.

    The feasible set is the box ``[vmin, vmax]`` intersected with
    ``|V_a - V_b| <= neighbour_limit - margin`` for edge-adjacent pixels. It is the
    intersection of five sets with closed-form projections (the box, and four sets
    of disjoint neighbour pairs). Each infeasible row is solved exactly as a least-distance
    problem (non-negative least squares); Dykstra's algorithm over the five sets is the
    fallback for a row the exact solve leaves infeasible by round-off.
    """
    a = np.array(V, dtype=float)
    if a.ndim not in (2, 3) or not np.all(np.isfinite(a)):
        raise ValueError(f"V must be a finite (rows, cols) or (B, rows, cols) array of volts, got shape {a.shape}")
    single = a.ndim == 2
    x = a.reshape((1,) + a.shape) if single else a
    shape = x.shape[1:]
    x = x.reshape(x.shape[0], -1)
    if neighbour_limit is None:
        out = np.clip(x, vmin, vmax)
        return out.reshape(a.shape)
    L = float(neighbour_limit) - float(margin)
    if L <= 0:
        raise ValueError(f"neighbour_limit - margin must be > 0 V, got {neighbour_limit} - {margin}")
    all_pairs = neighbour_pairs(shape)
    if (x.min() >= vmin and x.max() <= vmax
            and np.abs(x[:, all_pairs[:, 0]] - x[:, all_pairs[:, 1]]).max(initial=0.0) <= L):
        return x.reshape(a.shape)                    # feasible: its own projection
    # exact: each infeasible row is a least-distance problem, solved by non-negative least
    # squares (:func:`_ldp_qp`; 0.1-0.3 ms for 6 x 6 against 1-4 ms for Dykstra's iteration
    # to 1e-10); a row it leaves infeasible beyond ``tol`` (round-off) goes on to Dykstra below
    A = _constraint_matrix(shape, True)
    h = np.concatenate([np.full(x.shape[1], vmax), np.full(x.shape[1], -vmin),
                        np.full(len(all_pairs), L), np.full(len(all_pairs), L)])
    x = x.copy()
    todo = []
    I = np.eye(x.shape[1])
    for i, row in enumerate(x):
        slack = h - A @ row
        if slack.min() >= 0.0:
            continue
        # constraint generation: the projection onto the violated constraints alone, then onto
        # those and any its answer violates, ...; once an answer satisfies all it is the projection
        rows = slack < 0
        cand = None
        for _ in range(8):
            d = _ldp_qp(I, np.zeros(row.size), A[rows], slack[rows])
            new = slack - A @ d < -tol
            if not np.any(new & ~rows):
                cand = np.clip(row + d, vmin, vmax)
                break
            rows |= new
        if cand is not None and np.max(A @ cand - h) <= tol:
            x[i] = cand
        else:
            todo.append(i)
    if not todo:
        return x.reshape(a.shape)
    done = np.setdiff1d(np.arange(x.shape[0]), todo)
    x_done = x[done]
    x = x[todo]
    sets = _pair_sets(shape)

    def proj_pairs(y, pairs):
        y = y.copy()
        d = y[:, pairs[:, 0]] - y[:, pairs[:, 1]]
        excess = np.sign(d) * np.maximum(np.abs(d) - L, 0.0) / 2
        y[:, pairs[:, 0]] -= excess
        y[:, pairs[:, 1]] += excess
        return y

    projs = [lambda y: np.clip(y, vmin, vmax)] + [functools.partial(proj_pairs, pairs=p) for p in sets]
    incr = [np.zeros_like(x) for _ in projs]
    for _ in range(max_iter):
        x_prev = x
        for k, P in enumerate(projs):
            y = x + incr[k]
            xn = P(y)
            incr[k] = y - xn
            x = xn
        steps = np.abs(x[:, all_pairs[:, 0]] - x[:, all_pairs[:, 1]])
        feasible = steps.max() <= L + tol and x.min() >= vmin - tol and x.max() <= vmax + tol
        if feasible and np.abs(x - x_prev).max() <= tol:
            break
    out = np.empty((len(done) + len(todo), x.shape[1]))
    out[done], out[todo] = x_done, np.clip(x, vmin, vmax)
    return out.reshape(a.shape)


# ======================================================================== models
@functools.lru_cache(maxsize=8)
def _cached(path: str, mtime: float):
    from .models import load_model
    return load_model(path, device="cpu")


def default_models(directory: str | os.PathLike | None = None, field: str = "z"):
    """The shipped ``(forward, inverse)`` models from ``data/models`` (inverse None if absent).

    ``field="z"`` loads ``forward.pt`` / ``inverse.pt``; another field loads
    ``forward_<field>.pt`` / ``inverse_<field>.pt``.
    """
    d = Path(directory) if directory is not None else MODELS_DIR
    suffix = "" if field == "z" else f"_{field}"
    fpath, ipath = d / f"forward{suffix}.pt", d / f"inverse{suffix}.pt"
    if not fpath.is_file():
        raise FileNotFoundError(f"no forward model at {fpath}; train one with "
                                "`python -m parmslab.models train` (see data/models/README.md)")
    fwd = _cached(str(fpath), fpath.stat().st_mtime)
    inv = _cached(str(ipath), ipath.stat().st_mtime) if ipath.is_file() else None
    return fwd, inv


# ======================================================================= inverse
@dataclass
class InverseResult:
    """Outcome of :func:`inverse`.

    Attributes
    ----------
    V : ndarray
        ``(rows, cols)`` pixel voltages, V.
    surface : ndarray
        The forward model's surface for ``V`` on the ``n x n`` grid, mm.
    target : ndarray
        The target actually fitted, mm (the z component for a displacement target).
    residual_rmse : float
        RMSE between ``surface`` (plus ``offset``) and ``target`` over the weighted
        points, mm.
    offset : float
        Constant height added to the surface before comparing (0 unless
        ``free_offset=True``), mm.
    constraints : ConstraintReport
        Bounds and neighbour limit of ``V``.
    method : str
        ``"mlp"`` or ``"optimise"``.
    warm_start_rmse : float
        Residual of the starting voltages (the projected MLP answer), mm.
    iterations : int
        Solver iterations (0 for ``"mlp"``).
    success : bool
        The solver's convergence flag (True for ``"mlp"``).
    message : str
        The solver's message.
    seconds : float
        Wall time, s.

    Examples
    --------
    >>> import numpy as np
    >>> from parmslab.models import ForwardMLP
    >>> fwd = ForwardMLP(hidden=(8,), device="cpu")          # untrained: any smooth map will do
    >>> r = inverse(fwd.predict(np.zeros((6, 6))), "optimise", forward=fwd, warm_start="zeros",
    ...             return_result=True)
    >>> r.V.shape, r.residual_rmse < 1e-6, r.constraints.satisfied
    ((6, 6), True, True)
    """

    V: Voltages
    surface: Array
    target: Array
    residual_rmse: float
    offset: float
    constraints: ConstraintReport
    method: str
    warm_start_rmse: float
    iterations: int = 0
    success: bool = True
    message: str = ""
    seconds: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self.V, dtype=dtype)


class InverseVoltages(np.ndarray):
    """A ``(rows, cols)`` voltage array (V) that also carries its :class:`InverseResult`.

    Behaves as a plain ndarray; ``.result`` (and the shortcuts ``.surface``,
    ``.residual_rmse``, ``.constraints``) give the details. Arrays derived from it
    (slices, arithmetic) are plain ndarrays.

    Examples
    --------
    >>> import numpy as np
    >>> from parmslab.models import ForwardMLP
    >>> fwd = ForwardMLP(hidden=(8,), device="cpu")
    >>> V = inverse(np.zeros((20, 20)), "optimise", forward=fwd, warm_start="zeros")
    >>> V.shape, type(V + 0.0).__name__, V.residual_rmse >= 0
    ((6, 6), 'ndarray', True)
    """

    result: InverseResult

    def __new__(cls, result: InverseResult) -> "InverseVoltages":
        obj = np.asarray(result.V, dtype=float).copy().view(cls)
        obj.result = result
        return obj

    def __array_finalize__(self, obj) -> None:
        if obj is not None and not hasattr(self, "result"):
            self.result = None  # type: ignore[assignment]

    def __array_wrap__(self, arr, context=None, return_scalar=False):
        out = np.asarray(arr)
        return out[()] if return_scalar else out

    def __getitem__(self, key):
        return np.asarray(self)[key]

    @property
    def surface(self) -> Array:
        return self.result.surface

    @property
    def residual_rmse(self) -> float:
        return self.result.residual_rmse

    @property
    def constraints(self) -> ConstraintReport:
        return self.result.constraints

    def __reduce__(self):
        return (np.asarray, (np.asarray(self),))


def _target_z(target: ArrayLike, n: int) -> Array:
    from .checks import real_array
    t = real_array("target", target, "mm")
    if t.shape == (n, n, 3):
        t = t[..., 2]
    elif t.shape == (n * n,):
        t = t.reshape(n, n)
    if t.shape != (n, n):
        raise ValueError(f"target must be a ({n}, {n}) z map in mm (or ({n}, {n}, 3) displacement) "
                         f"for this model's {n} x {n} sampling grid, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("target contains NaN or inf (mm); mask such points with weights=0 and fill them")
    return t


def _weights(weights, n: int) -> Array:
    if weights is None:
        return np.ones((n, n))
    w = np.asarray(weights, dtype=float)
    if w.shape != (n, n) or not np.all(np.isfinite(w)) or w.min() < 0 or w.sum() <= 0:
        raise ValueError(f"weights must be a finite non-negative ({n}, {n}) array with a positive sum, "
                         f"got shape {w.shape}")
    return w / w.mean()


class _Objective:
    """Weighted MSE through the forward model, with value and gradient from one pass."""

    def __init__(self, module, target: Array, w: Array, free_offset: bool) -> None:
        self.m = module
        # the dtype of x_mean (of the inner module when wrapped in a SymmetrisedModule)
        self.dtype = next(b for b in module.buffers() if b.is_floating_point()).dtype
        self.t = torch.as_tensor(target.ravel(), dtype=self.dtype)
        self.w = torch.as_tensor(w.ravel(), dtype=self.dtype)
        self.free = free_offset
        self._x = None
        self.calls = 0

    def residual(self, v: torch.Tensor):
        r = self.m(v.reshape(1, -1))[0] - self.t
        c = -(self.w * r).sum() / self.w.sum() if self.free else torch.zeros((), dtype=r.dtype)
        return r + c, c

    def _eval(self, x: Array) -> None:
        if self._x is not None and np.array_equal(x, self._x):
            return
        self.calls += 1
        v = torch.tensor(x, dtype=self.dtype, requires_grad=True)
        r, _ = self.residual(v)
        f = (self.w * r * r).mean()
        (g,) = torch.autograd.grad(f, v)
        self._x, self._f, self._g = x.copy(), float(f.detach()), g.numpy().astype(np.float64)

    def fun(self, x: Array) -> float:
        self._eval(x)
        return self._f

    def jac(self, x: Array) -> Array:
        self._eval(x)
        return self._g

    def resid(self, x: Array) -> Array:
        """The weighted problem's residual (free offset removed), float64."""
        self.calls += 1
        with torch.no_grad():
            r, _ = self.residual(torch.as_tensor(x, dtype=self.dtype))
        return r.numpy().astype(np.float64)

    def rjac(self, x: Array) -> Array:
        """d residual / d x (n_out, n_in), the free offset's projection included."""
        return self._centre(_jacobian(self.m, np.asarray(x, float)))

    def _centre(self, J: Array) -> Array:
        if not self.free:
            return J
        w = np.asarray(self.w, float)
        return J - (w @ J) / w.sum()

    def evaluate(self, x: Array) -> tuple[Array, float, float]:
        with torch.no_grad():
            v = torch.as_tensor(x, dtype=self.dtype)
            r, c = self.residual(v)
            s = self.m(v.reshape(1, -1))[0]
            rmse = float(torch.sqrt((self.w * r * r).mean()))
        return s.numpy().astype(np.float64), rmse, float(c)


def _activate(kind: str, z: Array, second: bool = False):
    """An activation's value and first derivative at ``z`` (and with ``second`` its second
    derivative; None where it vanishes)."""
    d2 = None
    if kind == "SiLU":
        sg = 1.0 / (1.0 + np.exp(-z))
        a = z * sg
        d1 = sg * (1.0 + z * (1.0 - sg))
        if second:
            d2 = sg * (1.0 - sg) * (2.0 + z * (1.0 - 2.0 * sg))
    elif kind == "ReLU":
        a = np.maximum(z, 0.0)
        d1 = (z > 0).astype(z.dtype)
    else:
        a = np.tanh(z)
        d1 = 1.0 - a * a
        if second:
            d2 = -2.0 * a * d1
    return a, d1, d2


class _Tape(list):
    """A forward pass's activation derivatives (the list, in layer order), with the activations'
    inputs in ``z``: :meth:`_NumpyMLP.group_pass` at the same input reuses them instead of
    repeating the value pass."""

    def __init__(self) -> None:
        super().__init__()
        self.z: list = []


class _NumpyMLP:
    """A StandardisedMLP's weights as NumPy arrays: value, gradient and Jacobian
    without torch's per-call overhead (a single 36-voltage sample is dominated by it).
    ``build`` returns None for networks with other layers (the torch path is used)."""

    _ACTS = ("SiLU", "ReLU", "Tanh")

    def __init__(self, layers, xm, xs, ym, ys) -> None:
        self.layers, self.xm, self.xs, self.ym, self.ys = layers, xm, xs, ym, ys

    @classmethod
    def build(cls, module):
        inner = getattr(module, "inner", None)
        if inner is not None and hasattr(module, "in_idx"):   # a SymmetrisedModule: its group average
            net = cls.build(inner)
            return None if net is None else _NumpySymmetric(net, module)
        members = getattr(module, "members", None)
        if members is not None:         # an EnsembleModule: the mean of its members
            nets = [cls.build(m) for m in members]
            return None if any(n is None for n in nets) else _NumpyEnsemble(nets)
        net = getattr(module, "net", None)
        if net is None or not hasattr(module, "x_mean"):
            return None
        layers = []
        for layer in net:
            if isinstance(layer, torch.nn.Linear):
                # float32 weights: the matrix-vector products are memory bound (the 3 x 512
                # network's float64 weights do not fit in the cache); float32 is twice as fast
                # and its round-off (1e-7) is far below the surrogate's own error
                layers.append(("lin", layer.weight.detach().float().numpy().copy(),
                               layer.bias.detach().float().numpy().copy()))
            elif type(layer).__name__ in cls._ACTS:
                layers.append((type(layer).__name__, None, None))
            else:
                return None
        f = lambda t: t.detach().double().numpy().copy()  # noqa: E731
        return cls(layers, f(module.x_mean), f(module.x_std), f(module.y_mean), f(module.y_std))

    def forward(self, x: Array, keep: bool = False):
        """Output for one input (n_in,) or a batch (B, n_in)."""
        a = ((x - self.xm) / self.xs).astype(np.float32)
        tape = _Tape()
        for kind, W, b in self.layers:
            if kind == "lin":
                if a.ndim == 1:
                    a = W @ a + b
                elif a.shape[0] <= 4:
                    # a few rows (a symmetry group's images): matrix-vector products are about
                    # twice as fast as one small matrix-matrix product here (memory bound)
                    a = np.stack([W @ row for row in a]) + b
                else:
                    a = a @ W.T + b
            else:
                if keep:
                    tape.z.append(a)
                a, d, _ = _activate(kind, a)
                if keep:
                    tape.append(d)
        return a.astype(np.float64) * self.ys + self.ym, tape

    def vjp(self, tape, gy: Array) -> Array:
        """Gradient in x of gy . y(x) from a ``forward(..., keep=True)`` tape (batched as it was)."""
        ga = (gy * self.ys).astype(np.float32)
        k = len(tape)
        for kind, W, _ in reversed(self.layers):
            if kind == "lin":
                ga = ga @ W
            else:
                k -= 1
                ga = ga * tape[k]
        return ga.astype(np.float64) / self.xs

    def jacobian(self, x: Array, tape: list | None = None) -> Array:
        """d y / d x, (n_out, n_in); ``tape``: a ``forward(x, keep=True)`` tape at this ``x`` (reused)."""
        if tape is None:
            _, tape = self.forward(x, keep=True)
        T = np.diag(1.0 / self.xs).astype(np.float32)
        k = 0
        for kind, W, _ in self.layers:
            if kind == "lin":
                T = W @ T
            else:
                T = tape[k][:, None] * T
                k += 1
        return self.ys[:, None] * T.astype(np.float64)

    def _tangent_pass(self, X: Array, second: bool = False) -> tuple[Array, list]:
        """The Jacobians ``(G, n_out, n_in)`` at a batch of inputs ``X`` (G, n_in) in one forward-mode
        pass ((width, G * n_in) products instead of G (width, n_in) ones), and per activation
        ``(T, s', s'')``: the tangents of its input and its derivatives there (with ``second``)."""
        G, k = X.shape
        a = ((X - self.xm) / self.xs).astype(np.float32)               # (G, n_in)
        T = None                                                        # (width, G, k)
        saved = []
        for kind, W, b in self.layers:
            if kind == "lin":
                a = a @ W.T + b
                if T is None:
                    T = np.repeat((W / self.xs.astype(np.float32)[None, :])[:, None, :], G, axis=1)
                else:
                    T = (W @ T.reshape(T.shape[0], -1)).reshape(W.shape[0], G, k)
            else:
                a, d1, d2 = _activate(kind, a, second=second)
                saved.append((T, d1, d2))
                T = d1.T[:, :, None] * T
        return np.transpose(T, (1, 0, 2)).astype(np.float64) * self.ys[None, :, None], saved

    def jac_curv_batch(self, X: Array, C: Array) -> tuple[Array, Array]:
        """Jacobians and output-weighted Hessians at a batch of inputs.

        For each row ``X[g]`` (n_in,) and output weights ``C[g]`` (n_out,): ``J[g] = dy/dx``
        (n_out, n_in) and ``H[g] = d^2 (C[g] . y) / dx^2`` (n_in, n_in). Linear layers have no
        second derivative, so for an MLP ``H = sum_l T_l^T diag(s''(z_l) * adj_l) T_l`` over
        its activations, with ``T_l = dz_l/dx`` (the forward-mode tangents the Jacobian
        needs anyway) and ``adj_l`` the adjoint of ``C . y`` at the activation's output: the
        exact Hessian costs one backward pass and a few (n_in x width) products more than J.
        """
        X = np.atleast_2d(np.asarray(X, float))
        J, saved = self._tangent_pass(X, second=True)
        return J, self._curvature(saved, np.asarray(C, float), per_image=True)

    def _curvature(self, saved: list, C: Array, per_image: bool) -> Array:
        """``sum_l T_l^T diag(s''(z_l) * adj_l) T_l`` from a tangent pass's ``saved`` activations
        (``(T, s', s'')``, tangents ``T`` (width, G, n_in)) and the output weights ``C`` (G, n_out):
        per image ``(G, n_in, n_in)`` or summed over the images ``(n_in, n_in)``."""
        adj = (C * self.ys).astype(np.float32)                                         # (G, n_out)
        G = adj.shape[0]
        k = saved[0][0].shape[2] if saved else self.xs.size
        H = np.zeros((G, k, k)) if per_image else np.zeros((k, k))
        li = len(saved)
        for kind, W, _ in reversed(self.layers):
            if kind == "lin":
                adj = adj @ W
            else:
                li -= 1
                Tl, d1, d2 = saved[li]
                if d2 is not None:
                    if per_image:
                        Tg = np.ascontiguousarray(np.transpose(Tl, (1, 0, 2)))          # (G, width, k)
                        H += np.matmul(np.transpose(Tg, (0, 2, 1)), (d2 * adj)[:, :, None] * Tg)
                    else:
                        T2 = Tl.reshape(-1, k)                                         # (width * G, k)
                        H += T2.T @ ((d2 * adj).T.reshape(-1, 1) * T2)
                adj = adj * d1
        return H

    def jac_curv(self, x: Array, c: Array, tape: list | None = None) -> tuple[Array, Array]:
        """``(dy/dx, d^2 (c . y)/dx^2)`` at one input (see :meth:`jac_curv_batch`; ``tape``: a
        ``forward(x, keep=True)`` tape at this ``x``, reused)."""
        if self.plain:
            act = getattr(self, "_identity", None)
            if act is None:
                act = self._identity = _GroupAction.identity(self.xs.size, self.ys.size)
            return self.group_pass(x, act, c, tape=tape)
        J, H = self.jac_curv_batch(np.asarray(x, float)[None], np.asarray(c, float)[None])
        return J[0], H[0]

    @property
    def plain(self) -> bool:
        """Linear layers first and last (the form :meth:`group_pass` takes)."""
        return bool(self.layers) and self.layers[0][0] == "lin" and self.layers[-1][0] == "lin"

    def group_pass(self, x: Array, act: "_GroupAction", c: Array | None = None,
                   tape: "_Tape | None" = None) -> tuple[Array, Array | None]:
        """The group average ``f_s(x) = mean_g g^-1 f(g x)``'s Jacobian (n_out, n_in) at ``x``
        and, with output weights ``c`` (n_out,), ``H = d^2 (c . f_s)/dx^2`` (else None), in one
        forward-mode pass over the G images.

        The same quantities as :meth:`jac_curv_batch` followed by the group's permutations,
        computed in the order that costs least: the first layer's tangents are taken in ``x``'s
        own coordinates (``W diag(1/x_std) A_g``, cached per group), so every later tangent is
        ``d z_l(g x)/dx`` and needs no permutation back; the curvature of all images and
        layers is one ``(n_in, width * G) x (width * G, n_in)`` product per activation; and
        when the group acts on the outputs by one sign per element (the reversal ``V -> -V``)
        the images' tangents are summed *before* the output layer, which then costs one
        ``(n_out, width) x (width, n_in)`` product instead of G. ``tape``: a
        ``forward(g x, keep=True)`` tape of these images (the group's, in its order), whose
        activation inputs replace the value pass. Measured on the shipped forward model
        (3 x 512 SiLU, ``sign`` group, one BLAS thread): 2.5 -> 1.6 ms with ``c``.
        """
        G, k = act.isg.shape
        zs = None if tape is None else getattr(tape, "z", None)
        if zs is not None:
            zs = [np.atleast_2d(z) for z in zs]
            if len(zs) != sum(kind != "lin" for kind, _, _ in self.layers) or zs[0].shape[0] != G:
                zs = None
        if zs is None:
            X = act.isg * np.asarray(x, float)[act.ii]                       # (G, n_in): g x
            a = ((X - self.xm) / self.xs).astype(np.float32)
        T = None                                                              # (width, G, n_in)
        saved = []
        for kind, W, b in self.layers[:-1]:
            if kind == "lin":
                if zs is None:
                    a = a @ W.T + b
                T = act.first_tangents(self, W) if T is None else \
                    (W @ T.reshape(T.shape[0], -1)).reshape(W.shape[0], G, k)
            else:
                if zs is not None:
                    a = zs[len(saved)]
                a, d1, d2 = _activate(kind, a, second=c is not None)
                saved.append((T, d1, d2))
                T = d1.T[:, :, None] * T
        Wl = self.layers[-1][1]                                               # the output layer
        if act.uniform:
            Ts = np.tensordot(act.out_scale.astype(np.float32), np.transpose(T, (1, 0, 2)), axes=1)   # (width, k)
            J = self.ys[:, None] * (Wl @ Ts).astype(np.float64)
        else:
            Jg = (Wl @ T.reshape(T.shape[0], -1)).reshape(Wl.shape[0], G, k).astype(np.float64)
            Jg *= self.ys[:, None, None]
            J = sum((act.osg[g][:, None] * Jg[:, g, :])[act.oi[g]] for g in range(G)) / G
        if c is None:
            return J, None
        C = act.osg * np.asarray(c, float)[act.oidx] / G                     # c . f_s = sum_g C[g] . f(g x)
        return J, self._curvature(saved, C, per_image=False)


class _GroupAction:
    """A symmetry group's signed permutations of the inputs and outputs, as :class:`_NumpyMLP.group_pass`
    uses them (the identity group: ``_GroupAction.identity(n_in, n_out)``)."""

    def __init__(self, ii, isg, oidx, osg) -> None:
        self.ii, self.isg = np.asarray(ii), np.asarray(isg, float)
        self.ji = np.argsort(self.ii, axis=1)
        self.oidx, self.osg = np.asarray(oidx), np.asarray(osg, float)
        self.oi = np.argsort(self.oidx, axis=1)
        G, n_out = self.osg.shape
        # every image maps the outputs to themselves with one sign: its Jacobian is that sign times the
        # network's, so the images can be summed before the output layer
        self.uniform = bool(np.all(self.oidx == np.arange(n_out)) and np.all(self.osg == self.osg[:, :1]))
        self.out_scale = self.osg[:, 0] / G
        self._first = None

    @classmethod
    def identity(cls, n_in: int, n_out: int) -> "_GroupAction":
        return cls(np.arange(n_in)[None], np.ones((1, n_in)), np.arange(n_out)[None], np.ones((1, n_out)))

    def first_tangents(self, net: "_NumpyMLP", W: Array) -> Array:
        """``d z_1(g x)/dx`` of the first linear layer (width, G, n_in), cached for the last weight array."""
        if self._first is not None and self._first[0] is W:
            return self._first[1]
        W1 = W / net.xs.astype(np.float32)[None, :]                          # d z_1 / d(g x)
        T = np.ascontiguousarray(np.stack([(W1 * self.isg[g].astype(np.float32)[None, :])[:, self.ji[g]]
                                           for g in range(self.isg.shape[0])], axis=1))
        self._first = (W, T)
        return T


class _NumpyEnsemble(_NumpyMLP):
    """The mean of several :class:`_NumpyMLP` (an ensemble's members): same interface."""

    def __init__(self, nets: list) -> None:
        self.nets = nets

    def forward(self, x: Array, keep: bool = False):
        outs = [m.forward(x, keep) for m in self.nets]
        return sum(o[0] for o in outs) / len(outs), [o[1] for o in outs]

    def vjp(self, tape, gy: Array) -> Array:
        return sum(m.vjp(t, gy) for m, t in zip(self.nets, tape)) / len(self.nets)

    def jacobian(self, x: Array, tape: list | None = None) -> Array:
        return sum(m.jacobian(x) for m in self.nets) / len(self.nets)

    def jac_curv(self, x: Array, c: Array, tape: list | None = None) -> tuple[Array, Array]:
        out = [m.jac_curv(x, c) for m in self.nets]
        return sum(o[0] for o in out) / len(out), sum(o[1] for o in out) / len(out)


class _NumpySymmetric(_NumpyMLP):
    """A :class:`~parmslab.models.SymmetrisedModule` in NumPy: the group average of an inner
    :class:`_NumpyMLP` (or ensemble), the G transformed inputs evaluated as one batch."""

    def __init__(self, net: _NumpyMLP, module) -> None:
        self.net = net
        self.sym = module
        act = self.act = _GroupAction(module.in_idx.numpy(), module.in_sign.double().numpy(),
                                      module.out_idx.numpy(), module.out_sign.double().numpy())
        self.ii, self.isg, self.ji = act.ii, act.isg, act.ji
        self.oi, self.osg, self.oidx = act.oi, act.osg, act.oidx

    def forward(self, x: Array, keep: bool = False):
        X = self.isg * np.asarray(x, float)[self.ii]                 # (G, n_in): g x
        Y, tape = self.net.forward(X, keep)
        y = np.take_along_axis(Y * self.osg, self.oi, axis=1).mean(axis=0)
        return y, tape

    def vjp(self, tape, gy: Array) -> Array:
        Gy = self.osg * np.asarray(gy, float)[self.oidx]             # A_g^T gy
        Gx = self.net.vjp(tape, Gy) * self.isg                      # (G, n_in)
        return np.take_along_axis(Gx, self.ji, axis=1).sum(axis=0) / len(self.ii)

    @property
    def _fast(self) -> bool:
        return type(self.net) is _NumpyMLP and self.net.plain

    def jacobian(self, x: Array, tape: list | None = None) -> Array:
        """d y / d x, (n_out, n_in); ``tape``: a ``forward(x, keep=True)`` tape at this ``x`` (reused)."""
        net = self.net
        if not self._fast:
            return self.sym.jacobian(net.jacobian, x)
        return net.group_pass(x, self.act, tape=tape)[0]

    def jac_curv(self, x: Array, c: Array, tape: list | None = None) -> tuple[Array, Array]:
        """The group average's Jacobian and ``d^2 (c . y)/dx^2`` (the images in one pass,
        :meth:`_NumpyMLP.group_pass`; ``tape`` as in :meth:`jacobian`)."""
        if self._fast:
            return self.net.group_pass(x, self.act, c, tape=tape)
        return self.jac_curv_images(x, c)

    def jac_curv_images(self, x: Array, c: Array) -> tuple[Array, Array]:
        """As :meth:`jac_curv`, image by image in the images' coordinates, then the group's
        permutations (the reference form; the path of ensembles)."""
        G = len(self.ii)
        X = self.isg * np.asarray(x, float)[self.ii]                 # (G, n_in): g x
        C = self.osg * np.asarray(c, float)[self.oidx] / G           # c . y = sum_g C[g] . f(g x)
        if type(self.net) is _NumpyMLP:
            M, Hg = self.net.jac_curv_batch(X, C)
        else:
            out = [self.net.jac_curv(X[g], C[g]) for g in range(G)]
            M, Hg = np.stack([o[0] for o in out]), np.stack([o[1] for o in out])
        H = 0.0
        for g in range(G):                                          # d(g x)/dx: signs, then a permutation
            Hp = self.isg[g][:, None] * Hg[g] * self.isg[g][None, :]
            H = H + Hp[self.ji[g]][:, self.ji[g]]
        return self.sym.average_jacobians(M), H


class _NumpyObjective(_Objective):
    """:class:`_Objective` in NumPy (same ``fun``/``jac``/``evaluate``), without torch's per-call overhead."""

    def __init__(self, net: _NumpyMLP, target: Array, w: Array, free_offset: bool) -> None:
        self.net = net
        self.t = np.asarray(target, float).ravel()
        self.w = np.asarray(w, float).ravel()
        self.free = free_offset
        self._x = None
        self.calls = 0

    def _residual(self, y: Array) -> tuple[Array, float]:
        r = y - self.t
        c = -float((self.w * r).sum() / self.w.sum()) if self.free else 0.0
        return r + c, c

    def _eval(self, x: Array) -> None:
        if self._x is not None and np.array_equal(x, self._x):
            return
        self.calls += 1
        y, tape = self.net.forward(np.asarray(x, float), keep=True)
        r, _ = self._residual(y)
        # with a free offset d(offset)/dy is orthogonal to w r, so df/dy = 2 w r / n either way
        self._x, self._f = np.array(x, float), float(np.mean(self.w * r * r))
        self._g = self.net.vjp(tape, 2.0 * self.w * r / r.size)

    def resid(self, x: Array) -> Array:
        self.calls += 1
        x = np.array(x, float)
        if type(self.net) in (_NumpyMLP, _NumpySymmetric):
            # keep the tape: the Jacobian at an accepted step reuses it
            y, tape = self.net.forward(x, keep=True)
            self._tape = (x, tape)
        else:
            y, _ = self.net.forward(x)
        return self._residual(y)[0]

    def _tape_at(self, x: Array):
        cached = getattr(self, "_tape", None)
        return cached[1] if cached is not None and np.array_equal(cached[0], x) else None

    def rjac(self, x: Array) -> Array:
        x = np.asarray(x, float)
        return self._centre(self.net.jacobian(x, tape=self._tape_at(x)))

    def rjac_curv(self, x: Array, r: Array) -> tuple[Array, Array]:
        """The residual's Jacobian (as :meth:`rjac`) and the residual-curvature term
        ``sum_i (2/n) w_i r_i d^2 r_i/dx^2`` of the objective's Hessian at ``x`` (``r`` = the
        residual there). With a free offset ``sum_i w_i r_i = 0``, so the offset's own second
        derivative drops out and the network's outputs' Hessians are all that is needed."""
        x = np.asarray(x, float)
        c = (2.0 / r.size) * self.w * np.asarray(r, float)
        J, H = self.net.jac_curv(x, c, tape=self._tape_at(x))
        return self._centre(J), 0.5 * (H + H.T)

    def evaluate(self, x: Array) -> tuple[Array, float, float]:
        y, _ = self.net.forward(np.asarray(x, float))
        r, c = self._residual(y)
        return y, float(np.sqrt(np.mean(self.w * r * r))), c


def _jacobian(module, x: Array) -> Array:
    """d surface / d V of a StandardisedMLP (or an ensemble's mean, or a SymmetrisedModule's group
    average) at ``x`` (forward-mode, float64), (n_out, n_in)."""
    inner = getattr(module, "inner", None)
    if inner is not None and callable(getattr(module, "jacobian", None)):
        return module.jacobian(lambda v: _jacobian(inner, v), x)
    members = getattr(module, "members", None)
    if members is not None:
        return sum(_jacobian(m, x) for m in members) / len(members)
    if any(not isinstance(layer, torch.nn.Linear) and any(True for _ in layer.parameters()) for layer in module.net):
        # a layer with weights that is not Linear (the convolutional trunk): forward mode by torch.func
        from torch.func import jacfwd
        v = torch.as_tensor(x, dtype=module.x_mean.dtype)
        with torch.no_grad():
            return jacfwd(lambda u: module(u[None])[0])(v).numpy().astype(np.float64)
    with torch.no_grad():
        v = torch.as_tensor(x, dtype=module.x_mean.dtype)
        a = ((v - module.x_mean) / module.x_std).reshape(1, -1)
        T = torch.diag(1.0 / module.x_std)               # (n_in, width): d a / d x
        for layer in module.net:
            if isinstance(layer, torch.nn.Linear):
                a = layer(a)
                T = T @ layer.weight.T
            else:
                h = a
                a = layer(h)
                if isinstance(layer, torch.nn.SiLU):
                    sg = torch.sigmoid(h)
                    d = sg * (1 + h * (1 - sg))
                elif isinstance(layer, torch.nn.ReLU):
                    d = (h > 0).to(h.dtype)
                elif isinstance(layer, torch.nn.Tanh):
                    d = 1 - a * a
                else:  # any other elementwise activation: its derivative by autograd
                    with torch.enable_grad():
                        hh = h.detach().requires_grad_(True)
                        (d,) = torch.autograd.grad(layer(hh).sum(), hh)
                T = T * d
        return (T * module.y_std).T.numpy().astype(np.float64)


@functools.lru_cache(maxsize=32)
def _difference_matrix(shape: tuple[int, int]) -> Array:
    """(P, rows*cols) matrix of V_a - V_b over the neighbour pairs."""
    P = neighbour_pairs(shape)
    A = np.zeros((len(P), shape[0] * shape[1]))
    A[np.arange(len(P)), P[:, 0]] = 1.0
    A[np.arange(len(P)), P[:, 1]] = -1.0
    A.setflags(write=False)
    return A


@functools.lru_cache(maxsize=32)
def _constraint_matrix(shape: tuple[int, int], neighbours: bool) -> Array:
    """Rows of ``C V <= d``: upper bounds, lower bounds, then +-(V_a - V_b)."""
    k = shape[0] * shape[1]
    rows = [np.eye(k), -np.eye(k)]
    if neighbours:
        A = _difference_matrix(shape)
        rows += [A, -A]
    C = np.vstack(rows)
    C.setflags(write=False)
    return C


_POOLS: list = []
#: "gn" uses the NumPy networks' exact residual curvature (NL2SOL's model switch); False:
#: the structured secant estimate of Dennis, Gay and Welsch (the solver before 2026-12-22)
_EXACT = True
#: ``_solve_gn`` also stops when one full step (the model's own minimiser, not shortened by the
#: trust region) lowered the RMSE by at most this many ``atol`` (0: off, the solver before
#: 2026-12-24). Measured on 86 targets through the shipped pair (40 held-out FEM surfaces, 20
#: random design targets, 10 reachable ones, the 6 library targets): 8.1 -> 6.7 Jacobians per
#: target, final surrogate RMSE +0.002 mm on average, +0.020 mm at most
_STEP_ATOL = 1.0
#: ``inverse(method="optimise")``'s default pull towards the inverse MLP's answer, mm^2 per V^2
#: (see ``prior`` there)
PRIOR = 0.3


def _blas_single_thread():
    """Context limiting BLAS to one thread (the solvers' small dense algebra slows down badly
    when OpenBLAS spreads it over busy cores); a no-op without threadpoolctl.

    The library scan is made once per process (``threadpool_limits`` rescans the loaded
    libraries on every call: 3.5 ms, as much as a whole Gauss-Newton solve of an easy
    target), after SciPy's linear algebra is loaded, so its OpenBLAS is among them."""
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover
        import contextlib
        return contextlib.nullcontext()
    if not _POOLS:
        import scipy.linalg  # noqa: F401 - load SciPy's BLAS before the scan
        import scipy.optimize  # noqa: F401
        _POOLS.append(ThreadpoolController())
    return _POOLS[0].limit(limits=1, user_api="blas")


def _slsqp_whitened(obj: "_Objective", module, x0: Array, w: Array, lo: float, hi: float,
                    neighbour_limit: float | None, margin: float, shape: tuple[int, int],
                    maxiter: int, ftol: float) -> tuple[Array, int, bool, str]:
    """SLSQP in whitened coordinates ``V = x0 + M u`` with ``M^T H M = I``.

    ``H`` is the Gauss-Newton Hessian of the objective at ``x0``, so SLSQP's BFGS
    model (started at the identity) is nearly exact from the first step and it
    converges in a few iterations instead of ~n_pixels.
    """
    from scipy.optimize import minimize

    k = x0.size
    J = module.jacobian(x0) if isinstance(module, _NumpyMLP) else _jacobian(module, x0)
    H = (2.0 / J.shape[0]) * (J.T * w.ravel()) @ J
    H += (1e-8 * np.trace(H) / k + 1e-12) * np.eye(k)
    L = np.linalg.cholesky(H)
    M = np.linalg.solve(L.T, np.eye(k))                 # L^-T
    rhs = [np.full(k, hi) - x0, x0 - np.full(k, lo)]
    if neighbour_limit is not None:
        Lm = neighbour_limit - margin
        Ax = _difference_matrix(shape) @ x0
        rhs += [Lm - Ax, Lm + Ax]
    C = _constraint_matrix(shape, neighbour_limit is not None) @ M   # C u <= d
    d = np.concatenate(rhs)
    cons = [{"type": "ineq", "fun": lambda u: d - C @ u, "jac": lambda u: -C}]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = minimize(lambda u: obj.fun(x0 + M @ u), np.zeros(k), jac=lambda u: M.T @ obj.jac(x0 + M @ u),
                       method="SLSQP", constraints=cons,
                       # the objective is evaluated in float32: no tolerance below its round-off
                       options={"maxiter": int(maxiter), "ftol": max(float(ftol), 2e-6 * obj.fun(x0))})
    return x0 + M @ res.x, int(res.nit), bool(res.success), str(res.message)


def _ldp_qp(H: Array, g: Array, A: Array, b: Array) -> Array:
    """``argmin 0.5 d^T H d + g^T d`` subject to ``A d <= b`` (the solver's steps have ``b >= 0``,
    ``d = 0`` feasible; :func:`project_voltages` passes violated rows, ``b < 0``). An infeasible
    set gives ``d = 0``.

    ``H`` symmetric positive definite. With ``H = L L^T`` and ``u = L^T d + L^-1 g`` it is the
    least-distance problem ``min |u|`` s.t. ``(-A L^-T) u >= -(b + A H^-1 g)``, solved by
    non-negative least squares (Lawson and Hanson, *Solving Least Squares Problems*, ch. 23).
    """
    from scipy.linalg import solve_triangular
    from scipy.optimize import nnls

    L = np.linalg.cholesky(H)
    Lg = solve_triangular(L, g, lower=True)
    AL = solve_triangular(L, A.T, lower=True).T                 # A L^-T
    Gm, h = -AL, -(b + AL @ Lg)
    n = Gm.shape[1]
    E = np.vstack([Gm.T, h[None]])
    f = np.zeros(n + 1)
    f[-1] = 1.0
    y, _ = nnls(E, f, maxiter=20 * E.shape[1])
    r = E @ y - f
    if abs(r[-1]) < 1e-12:                                       # numerically infeasible: stay
        return np.zeros(n)
    return solve_triangular(L.T, -r[:n] / r[-1] - Lg, lower=False)


def _solve_gn(resid, jac, x0: Array, w: Array, lo: float, hi: float, neighbour_limit: float | None,
              margin: float, shape: tuple[int, int], maxiter: int, ftol: float,
              rtol: float = 5e-4, window: tuple[int, float] = (3, 1e-2),
              curv=None, atol: float = 0.0, prior: tuple[float, Array] | None = None,
              deadline: float | None = None) -> tuple[Array, int, bool, str, int]:
    """Constrained Gauss-Newton with a trust region, for ``min mean(w r(x)^2)`` under the box
    and the neighbour limit.

    Each iteration solves the quadratic model ``J^T W J + S`` (``S`` a structured secant
    estimate of the residual-curvature term, Dennis, Gay and Welsch 1981, so large-residual
    targets converge faster than plain Gauss-Newton) under the linear constraints and an
    infinity-norm trust region (:func:`_ldp_qp`); only the constraints that a step inside the
    trust region can reach are passed. Stops when an accepted step that the trust region did
    not shorten lowers the objective by less than ``max(ftol, rtol * f)``, or when the last
    ``window[0]`` accepted steps together lowered it by less than the fraction ``window[1]``
    (the slow tail of a large-residual target: 1 % of the MSE is 0.5 % of the RMSE, far below
    the surrogate's own error), or when the weighted RMSE ``sqrt(f)`` is at most ``atol`` (a
    target made to that tolerance; also checked at ``x0``), or when those steps together lowered
    the RMSE by less than ``atol`` (measured 2026-12-23 on 40 held-out FEM surfaces through the
    shipped pair: 13.5 -> 9.0 Jacobians per target, final RMSE 0.210 -> 0.213 mm), or when a
    single full step (one the trust region did not shorten) lowered it by at most ``atol``
    (``_STEP_ATOL``; the steps of a converging Gauss-Newton iteration shrink, so what is left
    is of that order: the Jacobian that would confirm it is not computed).

    ``curv(x, r) -> (J, S)``, when given, returns the Jacobian together with the *exact*
    residual-curvature term ``S = sum_i (2/n) w_i r_i d^2 r_i/dx^2`` (the NumPy networks
    compute it for little more than J) and replaces the secant estimate. Each step uses
    either Gauss-Newton's model or the exact (Newton's, shifted to positive definite where it
    is not) one: whichever predicted the previous step's actual decrease better (the model
    switch of NL2SOL, Dennis, Gay and Welsch 1981), Gauss-Newton's first. Measured on the
    shipped model: on the saddle Gauss-Newton's model overestimated the decrease by a factor
    of about 2 even at 0.02 V steps, so its trust region stayed small and it crept (34
    iterations); the exact model predicts it to 1 % (12 iterations, a lower residual); on
    small-residual targets (the dome) the exact model alone overshoots and the switch keeps
    Gauss-Newton's.
    ``prior = (lam, xa)`` adds ``lam * mean((x - xa)^2)`` (mm^2 per V^2) to the objective: the
    stopping tests on the objective include it, ``atol`` compares the surface part alone.
    ``deadline``: a ``time.perf_counter()`` value after which no new iteration starts (the
    iterate is always the best point so far; the result is then not converged).
    Returns ``(x, iterations, converged, message, jacobians)``.
    """
    k = x0.size
    lam, xa = (0.0, None) if prior is None else (float(prior[0]), np.asarray(prior[1], float).ravel())

    def total(x, r):                                             # the objective and its surface part
        fs = float(np.mean(w * r * r))
        return (fs + lam * float(np.mean((x - xa) ** 2)) if lam else fs), fs
    D = _difference_matrix(shape) if neighbour_limit is not None else None
    lim = (neighbour_limit - margin) if neighbour_limit is not None else None
    I = np.eye(k)
    x = x0.copy()
    r = resid(x)
    n = r.size
    f, fs = total(x, r)
    delta, S, prev, J, H0 = 0.3, np.zeros((k, k)), None, None, None
    hist = [f]                                                   # objective after each accepted step
    use_full = False                                             # exact model (with ``curv``): start with GN's
    it = jacs = 0
    ok, msg = False, "iteration limit reached"
    atol2 = float(atol) ** 2
    if fs <= atol2:
        return x, 0, True, f"converged (RMSE at most atol = {atol:g} at the start)", 0
    while it < maxiter:
        if deadline is not None and it and time.perf_counter() > deadline:
            msg = "time budget reached (the best voltages so far)"
            break
        it += 1
        if J is None:
            if curv is not None:
                J, S = curv(x, r)
            else:
                J = jac(x)
            jacs += 1
            JW = J.T * w
            H0 = (2.0 / n) * JW @ J
            grad = (2.0 / n) * JW @ r
            if curv is None and prev is not None:                # structured secant update of S
                xo, go, Jo = prev
                st, yv = x - xo, grad - go
                ys = (2.0 / n) * ((J - Jo).T * w) @ r
                sy = float(st @ yv)
                if sy > 1e-12 * np.linalg.norm(st) * np.linalg.norm(yv):
                    Ss = S @ st
                    sSs = float(st @ Ss)
                    tau = min(1.0, abs(float(st @ ys)) / sSs) if sSs > 0 else 1.0
                    S, Ss = tau * S, tau * Ss
                    v = ys - Ss
                    S = S + (np.outer(v, yv) + np.outer(yv, v)) / sy - float(v @ st) * np.outer(yv, yv) / sy ** 2
            prev = (x.copy(), grad.copy(), J)
            if lam:                                              # the prior's exact gradient and Hessian
                grad = grad + (2.0 * lam / k) * (x - xa)
                H0 = H0 + (2.0 * lam / k) * I
            reg = 1e-6 * np.trace(H0) / k + 1e-12
        Hm = H0 + S if (curv is None or use_full) else H0
        try:
            np.linalg.cholesky(Hm + reg * I)
        except np.linalg.LinAlgError:                            # the curvature term made it indefinite
            if curv is None:
                Hm = H0
            else:                                                # shift to definite (Levenberg)
                lmin = float(np.linalg.eigvalsh(Hm)[0])
                Hm = Hm + (max(-lmin, 0.0) + 1e-3 * np.trace(H0) / k) * I
        rows, b = [I, -I], [np.minimum(hi - x, delta), np.minimum(x - lo, delta)]
        if D is not None:
            Ax = D @ x
            up, dn = lim - Ax <= 2 * delta, lim + Ax <= 2 * delta    # reachable within the region
            rows += [D[up], -D[dn]]
            b += [lim - Ax[up], lim + Ax[dn]]
        A, bb = np.vstack(rows), np.maximum(np.concatenate(b), 0.0)
        # the model's own minimiser when it satisfies every constraint (then it is the QP's answer)
        dx = -np.linalg.solve(Hm + reg * I, grad)
        if not np.all(A @ dx <= bb):
            dx = _ldp_qp(Hm + reg * I, grad, A, bb)
        pred = -float(grad @ dx + 0.5 * dx @ Hm @ dx)
        step = float(np.abs(dx).max()) if k else 0.0
        if step == 0.0 or pred <= max(ftol, 1e-7 * f):
            ok, msg = True, "no predicted decrease (stationary point)"
            break
        rn = resid(x + dx)
        fn, fsn = total(x + dx, rn)
        rho = (f - fn) / pred
        if curv is not None:
            # NL2SOL's model switch: the next step uses whichever model (Gauss-Newton's or the
            # exact one) predicted this step's actual decrease better
            lin = float(grad @ dx)
            p_gn = -(lin + 0.5 * float(dx @ H0 @ dx))
            p_full = -(lin + 0.5 * float(dx @ (H0 + S) @ dx))
            use_full = abs((f - fn) - p_full) < abs((f - fn) - p_gn)
        inside = step < 0.9 * delta                          # the model's own step, not the region's
        if rho < 0.25:
            delta = 0.25 * step
        elif rho > 0.75 and step > 0.9 * delta:
            delta = min(2.0 * delta, hi - lo)
        if fn < f:
            small = f - fn <= max(ftol, rtol * f) and inside
            tiny = _STEP_ATOL and inside and atol > 0 and math.sqrt(f) - math.sqrt(fn) <= _STEP_ATOL * atol
            x, r, f, fs, J = x + dx, rn, fn, fsn, None
            hist.append(f)
            if fs <= atol2:
                ok, msg = True, f"converged (RMSE at most atol = {atol:g})"
                break
            if small:
                ok, msg = True, "converged (relative decrease below rtol)"
                break
            if tiny:
                ok, msg = True, "converged (a full step lowered the RMSE by less than atol)"
                break
            m, wt = window
            if len(hist) > m and hist[-1 - m] - f <= wt * hist[-1 - m]:
                ok, msg = True, f"converged (less than {wt:.0%} decrease over the last {m} steps)"
                break
            if atol > 0 and len(hist) > m and math.sqrt(hist[-1 - m]) - math.sqrt(f) <= atol:
                ok, msg = True, f"converged (the RMSE fell by less than atol = {atol:g} over the last {m} steps)"
                break
        elif delta < 1e-5:
            ok, msg = True, "trust region collapsed (stationary point)"
            break
    return x, it, ok, msg, jacs


def _solve_slsqp(obj: "_Objective", module, x0: Array, w: Array, lo: float, hi: float,
                 neighbour_limit: float | None, margin: float, shape: tuple[int, int],
                 maxiter: int, ftol: float, inner: int = 6, atol: float = 0.0,
                 deadline: float | None = None) -> tuple[Array, int, bool, str]:
    """Whitened SLSQP restarted from its own result with a fresh Gauss-Newton whitening.

    Short inner runs (``inner`` iterations) re-linearise often, so a poor warm start
    far from the optimum costs a few cheap restarts instead of many BFGS updates. Stops
    between runs once the RMSE is at most ``atol``, or once ``time.perf_counter()`` is past
    ``deadline`` (the best voltages so far, not converged).
    """
    x, total, ok, msg = x0, 0, False, ""
    f = obj.fun(x0)
    while total < maxiter:
        if f <= atol ** 2:
            return x, total, True, f"converged (RMSE at most atol = {atol:g})"
        if deadline is not None and total and time.perf_counter() > deadline:
            return x, total, False, "time budget reached (the best voltages so far)"
        n = min(inner, maxiter - total)
        xn, it, ok, msg = _slsqp_whitened(obj, module, x, w, lo, hi, neighbour_limit, margin, shape, n, ftol)
        total += max(it, 1)
        fn = obj.fun(xn)
        if fn <= f:
            gain = f - fn
            x, f = xn, fn
        else:
            gain = 0.0
        converged = ok and it < n
        if converged or gain <= max(float(ftol), 2e-6 * f):
            return x, total, True, msg if ok else "no further decrease"
    return x, total, False, "iteration limit reached"


def inverse(
    target: ArrayLike,
    method: str = "mlp",
    *,
    forward=None,
    inverse_model=None,
    models_dir: str | os.PathLike | None = None,
    vmin: float = -1.0,
    vmax: float = 1.0,
    neighbour_limit: float | None = 1.0,
    margin: float = 1e-3,
    weights: ArrayLike | None = None,
    free_offset: bool = False,
    warm_start: ArrayLike | str = "mlp",
    maxiter: int = 100,
    ftol: float = 1e-8,
    return_result: bool = False,
    symmetry: str | None = None,
    solver: str = "gn",
    atol: float | None = None,
    prior: float | None = None,
    budget: float | None = None,
):
    """Pixel voltages that make a target surface.

    Parameters
    ----------
    target : array_like
        Target z on the model's ``n x n`` sampling grid, mm, shape ``(n, n)``
        (``(n, n, 3)`` displacement: its z component is used; flat ``n*n`` accepted).
        Need not be reachable (letters, steps): the best achievable is returned.
    method : {"mlp", "optimise"}
        ``"mlp"``: the inverse MLP's answer, projected onto the constraints.
        ``"optimise"`` (or ``"optimize"``): minimise the weighted MSE through the
        forward MLP with SLSQP under the constraints, warm-started from ``"mlp"``.
    forward, inverse_model : ForwardMLP, InverseMLP, optional
        Models to use; default the shipped ``data/models/forward.pt`` / ``inverse.pt``.
        The forward model must predict ``z`` and the inverse take ``z`` input. For
        ``"optimise"`` any model with ``predict``, ``n`` and ``geometry`` also works
        (e.g. ``feedback.PlateSurrogate`` or a device's own response
        ``feedback.DeviceResponse``), by constrained Gauss-Newton.
    models_dir : path, optional
        Directory of the shipped models (default ``parmslab.control.MODELS_DIR``).
    vmin, vmax : float
        Voltage bounds, V (default the paper's [-1, 1]).
    neighbour_limit : float or None
        The paper's strict limit on ``|V_a - V_b|`` for edge-adjacent pixels, V
        (default 1); None disables it.
    margin : float
        Safety margin under the neighbour limit, V (default 0.001 V, so ``<`` holds).
    weights : array_like, optional
        ``(n, n)`` non-negative weights of the grid points (0 masks a point).
    free_offset : bool
        Compare up to a constant height (for targets whose absolute level is arbitrary).
    warm_start : {"mlp", "zeros"} or array_like
        Starting voltages for ``"optimise"`` (V); ``"mlp"`` falls back to zeros when no
        inverse model is available.
    maxiter : int
        Solver iteration limit.
    ftol : float
        Absolute tolerance on the objective (mm^2); for ``"slsqp"`` at least 2e-6 of the
        starting objective (the float32 round-off of the surrogate).
    return_result : bool
        Return the :class:`InverseResult` dataclass instead of the voltage array.
    atol : float, optional
        Surface RMSE (weighted, mm) at which ``"optimise"`` stops: the target counts as made.
        Default: ``min(0.01 mm, 5e-4 x the target's height range)`` (0.01 mm for the 20 mm
        targets of the library: a tenth of the depth camera's noise on the 20 x 20 grid, a
        hundredth of the surrogate's own error against the FEM). Below it only the voltage
        combinations the sheet barely shows are left (singular values of dz/dV down to 0.24 mm/V on
        the grid: an RMSE of 0.01 mm along them is a change of about 1 V), and the solver crept
        there for 10-25 iterations on reachable targets (measured 2026-12-23 on 20 targets made by
        the shipped forward model: median 24.4 -> 16.6 ms, max 82 -> 57 ms). The solver also stops
        when its last 3 accepted steps together lowered the RMSE by less than ``atol`` (held-out
        FEM surfaces, which the surrogate cannot make exactly: 13.5 -> 9.0 Jacobians, final RMSE
        +0.003 mm on average), and since 2026-12-24 when one step that the trust region did not
        shorten lowered it by at most ``atol`` (86 targets: 8.1 -> 6.7 Jacobians, final RMSE
        +0.002 mm on average, +0.020 mm at most). 0: run to ``ftol``.
    prior : float, optional
        Weight of a pull towards the warm start, mm^2 per V^2: ``"optimise"`` minimises
        ``mean(w (surface - target)^2) + prior * mean((V - V_warm)^2)`` (``solver="gn"`` only).
        Default: 0.3 when the warm start is the inverse MLP's answer, else 0. The surrogate is
        about 1 mm RMS off the FEM, and an unregularised optimum fits its errors; the MLP, trained
        on the FEM, is the better guess in the directions the surrogate gets wrong. Measured
        2026-12-23 by FEM re-simulation (mean RMSE, mm, prior 0 -> 0.3), for about 0.01 mm more
        surrogate residual: 15 held-out FEM samples 0.70 -> 0.62 (3: 0.66) and 15 random design
        targets 2.22 -> 2.12 (3: 2.14) with one inverse; again with the shipped one on 15 other
        samples 0.74 -> 0.63 (better on 8 by more than 0.05 mm, worse on 1) and 15 other design
        targets 1.90 -> 2.05 (4 better, 4 worse: two FEM branch jumps); the 6 library targets 2.33
        -> 2.05 (``docs/benchmarks/resimulation.md``). 0: the surrogate's own optimum.
    symmetry : {None, "none", "mirror", "d4", "sign", "mirror+sign", "d4+sign"}
        The symmetry group the objective averages the forward model over
        (:class:`~parmslab.models.SymmetrisedModule`; "+sign": also the reversal V -> -V). None
        (default): the forward model's own ``symmetry`` (the shipped model's is "sign" since
        2026-12-20: a flat target then gives exactly 0 V, and the FEM re-simulation of the optimised
        voltages improved from 2.51 to 2.10 mm on the 6 library targets, 0.61 to 0.58 mm on 6 held-out
        samples, at 1.4 x the time: ``benchmarks/bench_resimulation.py``, ``docs/benchmarks/models.md``);
        when that is "none", the bare network if it is a student distilled with
        its symmetrised teacher's slopes (metadata ``distilled``: ``teacher_symmetry`` and
        ``sobolev > 0``; the shipped model since 2026-12-17: its Jacobian is within 10 % of its
        own d4 average's, against 29 % for the student distilled on values only), else the
        group its training data were augmented with (metadata ``augment``), because such a
        model is meant to be equivariant and the optimiser otherwise exploits its asymmetric
        errors. Measured by FEM re-simulation of the optimised voltages
        (``benchmarks/bench_resimulation.py``; 6 library targets / 6 held-out test samples, mean
        RMSE in mm; noisy: the FEM's branches move single targets by 1 mm between variants):
        the 2-member ensemble (now ``forward_teacher.pt``), SLSQP, bare 2.53 / 1.07, d4 1.73 /
        1.35; the value-distilled student, SLSQP, d4 1.80 / 0.99, bare 2.30 / 0.85, and with the
        Gauss-Newton solver d4 2.03 / 0.97; the slope-distilled student (shipped), Gauss-Newton,
        bare 2.07 / 0.97 (the default), d4 2.02 / 1.13. The group average costs G evaluations
        per objective (d4: 8, about 4 x the time of the bare network here).
    solver : {"gn", "slsqp"}
        ``"optimise"``'s algorithm. ``"gn"`` (default): constrained Gauss-Newton with a trust
        region (:func:`_solve_gn`), one exact Jacobian of the surrogate per accepted step; with
        the NumPy networks (MLPs) also the exact residual curvature, each step taking Gauss-Newton's
        or the exact model, whichever predicted the last step better (NL2SOL's switch; since
        2026-12-22: FEM re-simulation of the 6 library targets 2.10 -> 2.02 mm, letter P 3.19 ->
        2.48 mm, warm-started from the FEM-trained inverse, at 1.2-1.3 x the median time; the
        secant row of ``docs/benchmarks/models.md``); other networks use a structured secant term.
        It stops when a step lowers the MSE by less than 0.05 %.
        ``"slsqp"``: SciPy's SLSQP in Gauss-Newton-whitened coordinates, restarted every 6
        iterations (the former default). Measured in ``docs/benchmarks/models.md``.
    budget : float, optional
        Wall-time budget of ``"optimise"``, s, counted from the call (warm start included): no
        new solver iteration starts after it, and the best voltages so far are returned with
        ``success=False`` and the message "time budget reached". For interactive use (a drawn
        target under a slider); None (default): no budget. At least one iteration always runs.
        (The generic path of models without torch, e.g. the plate, runs its fixed iterations.)

    Returns
    -------
    InverseVoltages or InverseResult
        By default a ``(rows, cols)`` ndarray of volts that also carries ``.result``,
        ``.surface``, ``.residual_rmse`` and ``.constraints``.
    """
    if solver not in _SOLVERS:
        raise ValueError(f"solver must be one of {_SOLVERS}, got {solver!r}")
    if atol is not None and (isinstance(atol, bool) or not isinstance(atol, (int, float, np.integer, np.floating))
                             or not (np.isfinite(atol) and atol >= 0)):
        raise ValueError(f"atol must be a surface RMSE >= 0 (mm) or None, got {atol!r}")
    if prior is not None and (isinstance(prior, bool) or not isinstance(prior, (int, float, np.integer, np.floating))
                              or not (np.isfinite(prior) and prior >= 0)):
        raise ValueError(f"prior must be a weight >= 0 (mm^2 per V^2) or None, got {prior!r}")
    if prior and solver != "gn":
        raise ValueError(f"prior > 0 needs solver='gn', got solver={solver!r}")
    if budget is not None and (isinstance(budget, bool) or not isinstance(budget, (int, float, np.integer, np.floating))
                               or not (np.isfinite(budget) and budget > 0)):
        raise ValueError(f"budget must be a time > 0 (s) or None, got {budget!r}")
    with _blas_single_thread(), _torch_single_thread():
        return _inverse(target, method, forward, inverse_model, models_dir, vmin, vmax, neighbour_limit,
                        margin, weights, free_offset, warm_start, maxiter, ftol, return_result, symmetry, solver,
                        None if atol is None else float(atol), None if prior is None else float(prior),
                        None if budget is None else float(budget))


_SOLVERS = ("gn", "slsqp")


class _torch_single_thread:
    """Context running torch on one thread (a single small network evaluation is slower on
    two threads of a busy machine than on one), restoring the caller's setting."""

    def __enter__(self):
        self.n = torch.get_num_threads()
        if self.n != 1:
            torch.set_num_threads(1)
        return self

    def __exit__(self, *exc):
        if self.n != 1:
            torch.set_num_threads(self.n)
        return False


_NETS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


#: = parmslab.models.data.GROUPS (not imported here: parmslab.control loads the models lazily)
_SYMMETRIES = ("none", "mirror", "d4", "sign", "mirror+sign", "d4+sign")


def _objective_group(forward, symmetry: str | None) -> str:
    """The symmetry group the optimisation averages ``forward`` over (see :func:`inverse`)."""
    if symmetry is not None:
        if symmetry not in _SYMMETRIES:
            raise ValueError(f"symmetry must be None or one of {_SYMMETRIES}, got {symmetry!r}")
        return symmetry
    own = getattr(forward, "symmetry", "none")
    if own != "none":
        return own
    meta = getattr(forward, "metadata", None) or {}
    dist = meta.get("distilled") or {}
    if dist.get("teacher_symmetry") in ("mirror", "d4") and float(dist.get("sobolev") or 0) > 0:
        return "none"     # trained to the group average's values and slopes: it already is one, nearly
    aug = meta.get("augment") or (meta.get("dataset") or {}).get("augment")
    return aug if aug in ("mirror", "d4") else "none"


def _objective_module(forward, group: str = None):
    """``forward``'s frozen float32 network averaged over ``group`` (None: as the model predicts)."""
    module = forward.torch_module(torch.float32)
    if group is None or group == getattr(forward, "symmetry", "none"):
        return module
    from .models.mlp import SymmetrisedModule
    base = module.inner if isinstance(module, SymmetrisedModule) else module
    if group == "none":
        return base
    return SymmetrisedModule.build(base, "forward", forward.geometry.shape, forward.n, forward.field, group)


def _numpy_net(forward, group: str | None = None) -> "_NumpyMLP | None":
    """The NumPy copy of a forward model's network (averaged over ``group``; None: as the model
    predicts), rebuilt when its weights change."""
    module = _objective_module(forward, group)
    key = (group,) + tuple(int(p._version) for p in module.parameters()) + tuple(id(p) for p in module.parameters())
    hits = _NETS.get(forward)
    if hits is not None and key in hits:
        return hits[key]
    net = _NumpyMLP.build(module)
    try:
        _NETS[forward] = {key: net}          # one entry: the model's current weights and this group
    except TypeError:  # pragma: no cover - not weak-referenceable
        pass
    return net


def _inverse(target, method, forward, inverse_model, models_dir, vmin, vmax, neighbour_limit, margin,
             weights, free_offset, warm_start, maxiter, ftol, return_result, symmetry=None, solver="gn",
             atol=None, prior=None, budget=None):
    t0 = time.perf_counter()
    deadline = None if budget is None else t0 + budget
    if not isinstance(method, str) or method.lower() not in _METHODS:
        raise ValueError(f"method must be 'mlp' or 'optimise', got {method!r}")
    method = _METHODS[method.lower()]
    if isinstance(maxiter, bool) or not isinstance(maxiter, (int, np.integer)) or not 1 <= maxiter <= 100000:
        raise ValueError(f"maxiter must be an int in 1..100000 (optimiser iterations), got {maxiter!r}")
    if isinstance(ftol, bool) or not (isinstance(ftol, (int, float, np.integer, np.floating))
                                      and math.isfinite(ftol) and ftol >= 0):
        raise ValueError(f"ftol must be a finite tolerance >= 0, got {ftol!r}")
    for name, v in (("vmin", vmin), ("vmax", vmax)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise TypeError(f"{name} must be a number of volts, got {type(v).__name__} {v!r}")
    vmin, vmax = float(vmin), float(vmax)
    if not (np.isfinite(vmin) and np.isfinite(vmax) and vmin < vmax):
        raise ValueError(f"need finite vmin < vmax (V), got vmin={vmin!r}, vmax={vmax!r}")
    if neighbour_limit is not None and not (np.isfinite(neighbour_limit) and neighbour_limit > margin >= 0):
        raise ValueError(f"neighbour_limit must be > margin >= 0 (V) or None, got {neighbour_limit!r} (margin {margin!r})")
    if forward is None:
        fwd0, inv0 = default_models(models_dir)
        forward = fwd0
        if inverse_model is None:
            inverse_model = inv0
    mlo, mhi = float(getattr(forward, "vmin", -1.0)), float(getattr(forward, "vmax", 1.0))
    if vmin >= mhi or vmax <= mlo:
        raise ValueError(f"the voltage window [vmin, vmax] = [{vmin:g}, {vmax:g}] V does not overlap the forward "
                         f"model's input window [{mlo:g}, {mhi:g}] V")
    if method == "optimise" and not callable(getattr(forward, "torch_module", None)) \
            and callable(getattr(forward, "predict", None)) and hasattr(forward, "geometry"):
        return _inverse_generic(target, forward, vmin, vmax, neighbour_limit, margin, weights, return_result, t0)
    if getattr(forward, "kind", None) != "forward" or forward.field != "z":
        raise ValueError("forward must be a ForwardMLP with field='z'")
    if inverse_model is not None and (getattr(inverse_model, "kind", None) != "inverse" or inverse_model.field != "z"
                                      or inverse_model.n != forward.n
                                      or inverse_model.geometry.shape != forward.geometry.shape):
        raise ValueError("inverse_model must be an InverseMLP with field='z' on the forward model's grid and geometry")
    g: ArrayGeometry = forward.geometry
    n = forward.n
    t = _target_z(target, n)
    w = _weights(weights, n)
    if atol is None:                # a hundredth of a millimetre, tighter for a low target
        seen = t[w > 0]
        atol = min(0.01, 5e-4 * float(seen.max() - seen.min()))
    lo, hi = max(vmin, forward.vmin), min(vmax, forward.vmax)
    proj = functools.partial(project_voltages, vmin=lo, vmax=hi, neighbour_limit=neighbour_limit, margin=margin)

    # --- starting point
    from_mlp = False
    if method == "mlp":
        if inverse_model is None:
            raise ValueError("method='mlp' needs an inverse model (none given and none shipped)")
        V0 = inverse_model.predict(t)
    elif isinstance(warm_start, str):
        if warm_start not in ("mlp", "zeros"):
            raise ValueError(f"warm_start must be 'mlp', 'zeros' or a {g.shape} array (V), got {warm_start!r}")
        from_mlp = warm_start == "mlp" and inverse_model is not None
        V0 = inverse_model.predict(t) if from_mlp else np.zeros(g.shape)
    else:
        V0 = np.asarray(warm_start, dtype=float)
        if V0.shape != g.shape or not np.all(np.isfinite(V0)):
            raise ValueError(f"warm_start array must be finite with shape {g.shape} (V), got {V0.shape}")
    V0 = proj(V0)
    # the objective in float64 NumPy (weights cached per model); a network with other layers
    # goes through torch in float32 (twice as fast as float64, far below the surrogate's error)
    group = _objective_group(forward, symmetry)
    net = _numpy_net(forward, group)
    if net is not None:
        obj, module = _NumpyObjective(net, t, w, free_offset), net
    else:
        module = _objective_module(forward, group)
        obj = _Objective(module, t, w, free_offset)
    ev0 = obj.evaluate(V0.ravel())
    rmse0 = ev0[1]

    x, it, ok, msg = V0.ravel(), 0, True, "inverse MLP (projected onto the constraints)"
    info = {}
    if method == "optimise" and solver == "gn":
        if prior is None:
            prior = PRIOR if from_mlp else 0.0
        xs, it, ok, msg, nj = _solve_gn(obj.resid, obj.rjac, V0.ravel(), w.ravel(), lo, hi, neighbour_limit,
                                        margin, g.shape, maxiter, ftol,
                                        curv=getattr(obj, "rjac_curv", None) if _EXACT else None, atol=atol,
                                        prior=(prior, V0.ravel()) if prior else None, deadline=deadline)
        info["jacobians"] = nj
        info["prior"] = float(prior)
    elif method == "optimise":
        xs, it, ok, msg = _solve_slsqp(obj, module, V0.ravel(), w, lo, hi,
                                       neighbour_limit, margin, g.shape, maxiter, ftol, atol=atol,
                                       deadline=deadline)
    if method == "optimise":
        xs = np.clip(xs, lo, hi)               # remove round-off infeasibility
        if neighbour_limit is not None and np.abs(_difference_matrix(g.shape) @ xs).max(initial=0.0) \
                > neighbour_limit - margin + 1e-9:
            xs = proj(xs.reshape(g.shape)).ravel()
        ev = obj.evaluate(xs)
        if ev[1] <= rmse0:                     # the surface RMSE (the objective without the prior)
            x, ev0 = xs, ev
    V = x.reshape(g.shape)
    surf, rmse, off = ev0
    rep = check_constraints(V, lo, hi, neighbour_limit)
    result = InverseResult(V=V, surface=surf.reshape(n, n) + 0.0, target=t, residual_rmse=rmse, offset=off,
                           constraints=rep, method=method, warm_start_rmse=rmse0, iterations=it,
                           success=ok, message=msg, seconds=time.perf_counter() - t0,
                           info={"function_calls": obj.calls, "solver": solver if method == "optimise" else None,
                                 **info})
    return result if return_result else InverseVoltages(result)


def _inverse_generic(target, forward, vmin, vmax, neighbour_limit, margin, weights, return_result, t0):
    """``method="optimise"`` through any forward model with ``predict`` (and optionally
    ``jacobian``), e.g. :class:`parmslab.feedback.PlateSurrogate` or a device's own
    response (:class:`parmslab.feedback.DeviceResponse`): constrained Gauss-Newton
    (:func:`parmslab.feedback.open_loop`)."""
    from .feedback import open_loop
    g = forward.geometry
    n = int(forward.n)
    t = _target_z(target, n)
    w = _weights(weights, n)
    lo = max(vmin, float(getattr(forward, "vmin", vmin)))
    hi = min(vmax, float(getattr(forward, "vmax", vmax)))
    z0 = np.asarray(forward.predict(np.zeros((1,) + g.shape)), dtype=float)[0]
    rmse0 = float(np.sqrt(np.mean(w * (z0 - t) ** 2)))
    V = open_loop(t, forward, vmin=lo, vmax=hi, neighbour_limit=neighbour_limit, margin=margin, weights=w)
    surf = np.asarray(forward.predict(V[None]), dtype=float)[0]
    rmse = float(np.sqrt(np.mean(w * (surf - t) ** 2)))
    result = InverseResult(V=V, surface=surf, target=t, residual_rmse=rmse, offset=0.0,
                           constraints=check_constraints(V, lo, hi, neighbour_limit), method="optimise",
                           warm_start_rmse=rmse0, iterations=10, success=True,
                           message="constrained Gauss-Newton (model without torch)",
                           seconds=time.perf_counter() - t0, info={"model": type(forward).__name__})
    return result if return_result else InverseVoltages(result)


# The closed loop (measure -> compare -> correct through the forward model's Jacobian)
# lives in parmslab.feedback, which builds on the projections above; it is re-exported
# here lazily (feedback imports this module) so that `from parmslab.control import
# closed_loop` works as DESIGN.md describes.
_FEEDBACK_NAMES = ("closed_loop", "ClosedLoopResult", "open_loop")


def __getattr__(name: str):
    if name in _FEEDBACK_NAMES:
        from . import feedback
        return getattr(feedback, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
