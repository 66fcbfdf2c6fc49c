"""Forward and inverse MLP surrogates of the PARMS sheet (PyTorch).

* :class:`ForwardMLP`: pixel voltages ``(B, rows, cols)`` V -> surface on the
  ``n x n`` sampling grid: ``z`` ``(B, n, n)`` mm, the total displacement
  ``|u|`` ``(B, n, n)`` mm, or the full displacement ``(B, n, n, 3)`` mm.
* :class:`InverseMLP`: surface (``z``, ``|u|`` or ``(n, n, 3)`` displacement, mm)
  -> pixel voltages ``(B, rows, cols)`` V.

Input and output standardisation live inside the network (buffers of the torch
module), so ``model.module(x)`` maps physical units to physical units and is
differentiable end to end (the optimisation inverse of :mod:`parmslab.control`
uses that). Files written by :meth:`save` carry the geometry, the sampling grid,
the field, the normalisation, the training history, the dataset provenance and a
format version; :func:`load_model` checks all of them.
"""

from __future__ import annotations

import copy
import datetime as _dt
import functools
import json
import math
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn

from ..geometry import ArrayGeometry
from .data import GROUPS
from .metrics import r2_score
from .training import TrainConfig, TrainingHistory, train_network

__all__ = [
    "ForwardMLP", "InverseMLP", "load_model", "SurrogateMLP", "FORMAT_VERSION", "FIELDS",
    "PAPER_FORWARD_HIDDEN", "PAPER_INVERSE_HIDDEN", "SymmetrisedModule", "SYMMETRIES", "PixelConv",
    "CONV_TRUNK", "CONV_HEAD", "merge_models",
]

Array = NDArray[np.float64]

#: Version of the file layout written by :meth:`SurrogateMLP.save` (3: a convolutional trunk,
#: ``"trunk"``; files without one are still written as version 2, which older releases read).
FORMAT_VERSION = 3
_FORMAT_TAG = "parmslab.models"

#: Surface representations: z (n, n), total displacement |u| (n, n), displacement (n, n, 3).
FIELDS = ("z", "total", "displacement")

#: Symmetry groups a model can be averaged over (:class:`SymmetrisedModule`).
SYMMETRIES = GROUPS          # the groups of models.data.augment_symmetry

#: Hidden sizes of the paper's MLPs (main text, "Machine learning based model-free control").
PAPER_FORWARD_HIDDEN = (73, 300, 580, 880, 1200)
PAPER_INVERSE_HIDDEN = (901, 700, 550, 300, 180)

#: Channels of the convolutional trunk of ``ForwardMLP(trunk=CONV_TRUNK, hidden=CONV_HEAD)`` (the
#: ``train --forward-arch conv`` teacher): five 3 x 3 layers of 96 channels on the pixel grid, then a
#: 512-wide layer. Measured (2026-12-17, the 2417 training samples x d4 of the shipped models, one
#: network, 27 epochs, 12 min on one thread): held-out FEM R2 0.882 (RMSE 1.74 mm), against 0.856 for the
#: shipped ensemble of two 3 x 512 MLPs and 0.870 for the distilled student. On the 4000-sample set
#: (3334 training samples x d4, 30 epochs with the best at 15, 741 s on two threads; the 666 held-out
#: samples): R2 0.896 bare, 0.913 d4-averaged (RMSE 1.63 / 1.49 mm), against 0.865 for the shipped
#: student. It is not shipped: bare it costs ~5 ms per prediction and ~7 s per optimised inverse, and
#: a 3 x 512 student distilled from it on 40 000 synthetic patterns reached only R2 0.868 (it fits the
#: teacher's labels, normalised loss 0.017, but not the FEM validation samples, 0.142).
CONV_TRUNK = (96, 96, 96, 96, 96)
CONV_HEAD = (512,)

_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU, "silu": nn.SiLU, "tanh": nn.Tanh, "gelu": nn.GELU, "elu": nn.ELU,
}
_GEOM_FIELDS = ("rows", "cols", "pixel", "gap", "margin", "pin")


class PixelConv(nn.Module):
    """Convolutional trunk on the pixel grid: ``(B, rows * cols)`` -> ``(B, channels[-1] * rows * cols)``.

    The (standardised) voltages are laid out on the ``rows x cols`` pixel grid with three
    coordinate channels (x and y in [-1, 1], and x^2 + y^2: the response of a pixel depends on
    where it sits relative to the centre pin), then 3 x 3 convolutions (zero padding, so the grid
    keeps its size; the sheet's edges are free) with the activation after each. The weights are
    shared over the pixels: a pixel's local response to its own and its neighbours' voltages is
    learned once, not 36 times, which is what a dense first layer cannot exploit with a few
    thousand samples. A fully connected head (the model's ``hidden`` layers) does the rest
    (the global integration of the slopes from the pin to the grid points).

    Examples
    --------
    >>> import torch
    >>> PixelConv(6, 6, (8, 8), "silu")(torch.zeros(2, 36)).shape
    torch.Size([2, 288])
    """

    def __init__(self, rows: int, cols: int, channels: Sequence[int], activation: str) -> None:
        super().__init__()
        self.rows, self.cols = int(rows), int(cols)
        act = _ACTIVATIONS[activation]
        yy, xx = np.meshgrid(np.linspace(-1.0, 1.0, self.rows) if self.rows > 1 else np.zeros(1),
                             np.linspace(-1.0, 1.0, self.cols) if self.cols > 1 else np.zeros(1), indexing="ij")
        self.register_buffer("coords", torch.tensor(np.stack([xx, yy, xx * xx + yy * yy])[None],
                                                    dtype=torch.float32))
        layers: list[nn.Module] = []
        prev = 4
        for c in channels:
            layers += [nn.Conv2d(prev, int(c), 3, padding=1), act()]
            prev = int(c)
        self.body = nn.Sequential(*layers)
        self.n_out = prev * self.rows * self.cols

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        b = x.shape[0]
        v = x.reshape(b, 1, self.rows, self.cols)
        h = torch.cat([v, self.coords.to(x.dtype).expand(b, -1, -1, -1)], 1)
        return self.body(h).flatten(1)


class StandardisedMLP(nn.Module):
    """Fully connected network wrapped in input/output standardisation.

    ``forward(x) = net((x - x_mean) / x_std) * y_std + y_mean``: physical units in
    and out (V and mm). The four statistics are buffers, saved with the weights.
    With ``trunk`` (channel widths) and ``grid`` (rows, cols) the network starts with a
    :class:`PixelConv` on the input pixel grid (forward models).

    Examples
    --------
    >>> import torch
    >>> m = StandardisedMLP(36, 400, (16,), "silu")
    >>> m(torch.zeros(2, 36)).shape
    torch.Size([2, 400])
    """

    def __init__(self, n_in: int, n_out: int, hidden: Sequence[int], activation: str,
                 trunk: Sequence[int] = (), grid: tuple[int, int] | None = None) -> None:
        super().__init__()
        act = _ACTIVATIONS[activation]
        layers: list[nn.Module] = []
        prev = n_in
        if trunk:
            if grid is None or int(grid[0]) * int(grid[1]) != n_in:
                raise ValueError(f"a convolutional trunk needs the input grid (rows, cols) with rows * cols = {n_in}, "
                                 f"got {grid!r}")
            conv = PixelConv(grid[0], grid[1], trunk, activation)
            layers.append(conv)
            prev = conv.n_out
        for h in hidden:
            layers += [nn.Linear(prev, int(h)), act()]
            prev = int(h)
        layers.append(nn.Linear(prev, n_out))
        self.net = nn.Sequential(*layers)
        self.register_buffer("x_mean", torch.zeros(n_in))
        self.register_buffer("x_std", torch.ones(n_in))
        self.register_buffer("y_mean", torch.zeros(n_out))
        self.register_buffer("y_std", torch.ones(n_out))

    def normalised(self, xs: torch.Tensor) -> torch.Tensor:
        """The bare network on standardised input, standardised output."""
        return self.net(xs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        return self.net((x - self.x_mean) / self.x_std) * self.y_std + self.y_mean


class EnsembleModule(nn.Module):
    """The mean of several :class:`StandardisedMLP` members (physical units in and out).

    Members of the same architecture trained from different seeds (a deep ensemble):
    their errors are partly independent, so the mean is more accurate than any one of
    them when the data, not the architecture, limits the model.

    Examples
    --------
    >>> import torch
    >>> m = EnsembleModule([StandardisedMLP(36, 400, (16,), "silu") for _ in range(3)])
    >>> m(torch.zeros(2, 36)).shape, len(m.members)
    (torch.Size([2, 400]), 3)
    """

    def __init__(self, members: Sequence[StandardisedMLP]) -> None:
        super().__init__()
        if len(members) < 1:
            raise ValueError("an ensemble needs at least one member")
        self.members = nn.ModuleList(members)

    # the members share the data's standardisation; these are the first member's
    @property
    def x_mean(self) -> torch.Tensor:
        return self.members[0].x_mean

    @property
    def x_std(self) -> torch.Tensor:
        return self.members[0].x_std

    @property
    def y_mean(self) -> torch.Tensor:
        return self.members[0].y_mean

    @property
    def y_std(self) -> torch.Tensor:
        return self.members[0].y_std

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        out = self.members[0](x)
        for m in self.members[1:]:
            out = out + m(x)
        return out / len(self.members)


class SymmetrisedModule(nn.Module):
    """The group average of a network over the sheet's mirror symmetries (exact physics).

    The sheet, its centre pin and the sampling grid are symmetric under x -> -x, y -> -y
    (and x <-> y when square), so the true forward map is equivariant:
    ``f(g V) = g f(V)`` for every symmetry ``g`` (the FEM tests check this). A network
    trained on mirror-augmented data is only approximately so; its group average
    ``f_s(x) = mean_g g^-1 f(g x)`` is exactly equivariant and, because the truth is,
    has an expected squared error no larger than the network's own (the average of
    the transformed errors). Measured on the shipped models (483 held-out FEM samples):
    forward R2 0.856 -> 0.869, inverse 0.910 -> 0.917.

    Each ``g`` is a signed permutation of the flat inputs and outputs:
    ``(g x)[i] = in_sign[g, i] * x[in_idx[g, i]]`` (likewise for outputs); the
    displacement field changes sign / swaps components as vectors do. Build it with
    :meth:`for_model`. Differentiable; one call evaluates the network on ``G x B`` rows.

    Examples
    --------
    >>> import torch
    >>> inner = StandardisedMLP(4, 9, (8,), "silu")
    >>> m = SymmetrisedModule.build(inner, "forward", (2, 2), 3, "z", "d4")
    >>> x = torch.randn(1, 4)
    >>> gx = x.reshape(1, 2, 2).flip(-1).reshape(1, 4)
    >>> bool(torch.allclose(m(gx), m(x).reshape(1, 3, 3).flip(-1).reshape(1, 9), atol=1e-6))
    True
    """

    def __init__(self, inner: nn.Module, in_idx, in_sign, out_idx, out_sign, group: str) -> None:
        super().__init__()
        self.inner = inner
        self.group = group
        in_idx = torch.as_tensor(np.asarray(in_idx), dtype=torch.long)
        out_idx = torch.as_tensor(np.asarray(out_idx), dtype=torch.long)
        self.register_buffer("in_idx", in_idx)
        self.register_buffer("in_inv", torch.argsort(in_idx, dim=1))
        self.register_buffer("in_sign", torch.as_tensor(np.asarray(in_sign), dtype=torch.float32))
        self.register_buffer("out_idx", out_idx)
        self.register_buffer("out_inv", torch.argsort(out_idx, dim=1))
        self.register_buffer("out_sign", torch.as_tensor(np.asarray(out_sign), dtype=torch.float32))

    @staticmethod
    @functools.lru_cache(maxsize=16)
    def signed_permutations(rows: int, cols: int, n: int, field: str, group: str):
        """``(v_idx, v_sign, s_idx, s_sign)``: the group's action on flat voltages
        (rows * cols) and flat surfaces (n * n, or n * n * 3 for the displacement), in the
        order of :func:`~parmslab.models.data.augment_symmetry` (the identity first)."""
        from .data import augment_symmetry
        Venc = (np.arange(rows * cols, dtype=float) + 1).reshape(1, rows, cols)
        shape = (1, n, n, 3) if field == "displacement" else (1, n, n)
        Senc = (np.arange(int(np.prod(shape)), dtype=float) + 1).reshape(shape)
        Va, Sa = augment_symmetry(Venc, Senc, group, field=field)
        Va, Sa = Va.reshape(Va.shape[0], -1), Sa.reshape(Sa.shape[0], -1)
        return (np.abs(Va).astype(np.int64) - 1, np.sign(Va), np.abs(Sa).astype(np.int64) - 1, np.sign(Sa))

    @classmethod
    def build(cls, inner: nn.Module, kind: str, shape: tuple[int, int], n: int, field: str,
              group: str) -> "SymmetrisedModule":
        """Wrap ``inner`` (a forward ``kind`` maps voltages to surfaces, an inverse the reverse)."""
        vi, vs, si, ss = cls.signed_permutations(int(shape[0]), int(shape[1]), int(n), field, group)
        if kind == "forward":
            return cls(inner, vi, vs, si, ss, group)
        return cls(inner, si, ss, vi, vs, group)

    @property
    def n_group(self) -> int:
        return int(self.in_idx.shape[0])

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        B, G = x.shape[0], self.n_group
        xs = x[:, self.in_idx] * self.in_sign.to(x.dtype)                 # (B, G, n_in): g x
        y = self.inner(xs.reshape(B * G, -1)).reshape(B, G, -1)
        y = y * self.out_sign.to(y.dtype)
        y = torch.gather(y, 2, self.out_inv.unsqueeze(0).expand(B, -1, -1))  # g^-1 f(g x)
        return y.mean(dim=1)

    def jacobian(self, inner_jacobian: Callable[[Array], Array], x: Array) -> Array:
        """d f_s / d x (n_out, n_in) at a flat ``x`` from the inner network's Jacobian function."""
        ii, isg = self.in_idx.numpy(), self.in_sign.double().numpy()
        x = np.asarray(x, dtype=float)
        return self.average_jacobians([inner_jacobian(isg[g] * x[ii[g]]) for g in range(self.n_group)])

    def average_jacobians(self, M) -> Array:
        """d f_s / d x from the inner network's Jacobians ``M[g]`` (n_out, n_in) at the images
        ``g x`` (in the group's order): ``mean_g g^-1 M[g] g``."""
        isg, ji = self.in_sign.double().numpy(), self.in_inv.numpy()
        oi, osg = self.out_inv.numpy(), self.out_sign.double().numpy()
        J = 0.0
        for g in range(self.n_group):
            Mg = (osg[g][:, None] * np.asarray(M[g], dtype=float))[oi[g], :]   # rows: g^-1 on the outputs
            J = J + (Mg * isg[g][None, :])[:, ji[g]]                           # columns: d (g x) / d x
        return J / self.n_group


def _check_hidden(hidden) -> tuple[int, ...]:
    try:
        h = tuple(int(v) for v in hidden)
    except (TypeError, ValueError):
        raise TypeError(f"hidden must be a sequence of positive integers, got {hidden!r}") from None
    if any(v < 1 for v in h) or any(float(a) != float(b) for a, b in zip(h, hidden)):
        raise ValueError(f"hidden sizes must be integers >= 1, got {hidden!r}")
    return h


def _geom_dict(g: ArrayGeometry) -> dict[str, float]:
    return {k: getattr(g, k) for k in _GEOM_FIELDS}


def _pick_device(device: str | torch.device | None) -> torch.device:
    if device is None or str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


class SurrogateMLP:
    """Common machinery of :class:`ForwardMLP` and :class:`InverseMLP` (not used directly).

    Parameters
    ----------
    geometry : ArrayGeometry
        The device (rows x cols pixels, sizes in mm).
    n : int
        Points per side of the sampling grid (``geometry.sampling_grid(n)``), >= 2.
    field : {"z", "total", "displacement"}
        Surface representation: z displacement (n, n) mm, total displacement
        ``sqrt(ux^2 + uy^2 + uz^2)`` (n, n) mm, or the displacement (n, n, 3) mm.
    hidden : sequence of int
        Hidden layer widths.
    activation : {"silu", "relu", "tanh", "gelu", "elu"}
    lr : float
        Adam(W) learning rate (standardised units), > 0.
    weight_decay : float
        AdamW decoupled weight decay, >= 0.
    batch_size : int
        Mini-batch size, >= 1.
    max_epochs : int
        Upper limit on epochs, >= 1.
    patience : int
        Early stopping: epochs without a validation improvement before stopping, >= 1.
    val_fraction : float
        Fraction of the training data held out for early stopping, in (0, 0.5].
    vmin, vmax : float
        Voltage window of the data, V.
    seed : int
        Seeds weight initialisation, the validation split and the shuffling.
    device : str, optional
        ``"cpu"``, ``"cuda"``, or ``"auto"`` (a GPU when present, else the CPU).
    output : str, optional
        Alias of ``field``.
    members : int
        Ensemble size, 1..32: ``members`` networks of this architecture trained from seeds
        ``seed, seed + 1, ...`` (each with its own early stopping) and averaged
        (:class:`EnsembleModule`); 1 is a single network.
    symmetry : {"none", "mirror", "d4", "sign", "mirror+sign", "d4+sign"}
        Predict with the group average over the sheet's mirror symmetries
        (:class:`SymmetrisedModule`; ``"+sign"``: also the reversal V -> -V, which reflects
        the sheet through its plane, so a forward model then gives exactly 0 at V = 0): exactly equivariant, as the FEM is, and more
        accurate than the bare network when that was trained on mirror-augmented FEM
        data (``parmslab.models train`` sets it to its ``--augment`` group). Training is
        unaffected; it applies to :meth:`predict`, :meth:`torch_module` and
        :meth:`jacobian`, and can be changed after training (``model.symmetry = "d4"``).
        "none" (the default) for data without that symmetry.
    trunk : sequence of int
        Forward models only: channel widths of a convolutional trunk on the pixel grid
        (:class:`PixelConv`) before the ``hidden`` layers; empty (the default) for a plain MLP.
        ``trunk=CONV_TRUNK, hidden=CONV_HEAD`` is the more accurate but slower network that
        ``python -m parmslab.models train --forward-arch conv`` trains as the teacher of a
        distilled MLP (its torch path is used for Jacobians, not the NumPy fast path).

    Examples
    --------
    >>> issubclass(ForwardMLP, SurrogateMLP), ForwardMLP(hidden=(8,)).n_voltages
    (True, 36)
    """

    kind: str = ""
    _arch = "ours"

    @classmethod
    def _paper(cls, default_hidden: Sequence[int], **kwargs: Any):
        """A model with the paper's hidden sizes and our assumed Table S2 settings
        (ReLU, Adam lr 1e-3, batch 200, no weight decay); kwargs override them."""
        kw = dict(hidden=default_hidden, activation="relu", lr=1e-3, weight_decay=0.0, batch_size=200)
        kw.update(kwargs)
        m = cls(**kw)
        m._arch = "paper"
        return m

    def __init__(
        self,
        geometry: ArrayGeometry | None = None,
        n: int = 20,
        field: str = "z",
        hidden: Sequence[int] = (512, 512, 512),
        activation: str = "silu",
        lr: float = 2e-3,
        weight_decay: float = 1e-6,
        batch_size: int = 64,
        max_epochs: int = 2000,
        patience: int = 100,
        val_fraction: float = 0.1,
        vmin: float = -1.0,
        vmax: float = 1.0,
        seed: int = 0,
        device: str | None = "auto",
        output: str | None = None,
        members: int = 1,
        sobolev: float = 1.0,
        symmetry: str = "none",
        trunk: Sequence[int] = (),
    ) -> None:
        if output is not None:          # alias: ForwardMLP(output="displacement")
            field = output
        if geometry is None:
            geometry = ArrayGeometry()
        if not isinstance(geometry, ArrayGeometry):
            raise TypeError(f"geometry must be an ArrayGeometry, got {type(geometry).__name__}")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
            raise ValueError(f"n must be an integer >= 2 (grid points per side), got {n!r}")
        if field not in FIELDS:
            raise ValueError(f"field must be one of {FIELDS}, got {field!r}")
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {tuple(_ACTIVATIONS)}, got {activation!r}")
        if not (float(vmin) < float(vmax)):
            raise ValueError(f"vmin must be < vmax (V), got vmin={vmin!r}, vmax={vmax!r}")
        self.geometry = geometry
        self.n = int(n)
        self.field = field
        self.hidden = _check_hidden(hidden)
        try:
            self.trunk = _check_hidden(trunk) if len(tuple(trunk)) else ()
        except (TypeError, ValueError):
            raise ValueError(f"trunk must be a sequence of channel widths >= 1 (empty: no trunk), got {trunk!r}") from None
        if self.trunk and self.kind != "forward":
            raise ValueError(f"trunk (a convolution on the pixel grid) is for forward models, whose input is the "
                             f"pixel grid; got trunk={tuple(trunk)!r} for a {self.kind or 'generic'} model")
        self.activation = activation
        self.config = TrainConfig(lr=lr, weight_decay=weight_decay, batch_size=batch_size,
                                  max_epochs=max_epochs, patience=patience,
                                  val_fraction=val_fraction, seed=seed, sobolev=sobolev)
        self.vmin, self.vmax = float(vmin), float(vmax)
        self.seed = int(seed)
        self.device = _pick_device(device)
        if isinstance(members, bool) or not isinstance(members, (int, np.integer)) or not 1 <= members <= 32:
            raise ValueError(f"members must be an integer in 1..32 (ensemble size), got {members!r}")
        self.members = int(members)
        torch.manual_seed(self.seed)
        if self.members == 1:
            self.module = StandardisedMLP(self._in_dim, self._out_dim, self.hidden, activation, self.trunk,
                                          geometry.shape)
        else:
            ms = []
            for i in range(self.members):
                torch.manual_seed(self.seed + i)
                ms.append(StandardisedMLP(self._in_dim, self._out_dim, self.hidden, activation, self.trunk,
                                          geometry.shape))
            self.module = EnsembleModule(ms)
        self.history: TrainingHistory | None = None
        self.metadata: dict[str, Any] = {}
        self._copies: dict[torch.dtype, nn.Module] = {}
        self._symmetry = "none"
        self.symmetry = symmetry

    # ------------------------------------------------------------- symmetry
    @property
    def symmetry(self) -> str:
        """The symmetry group predictions are averaged over: "none", "mirror" or "d4"."""
        return self._symmetry

    @symmetry.setter
    def symmetry(self, value: str) -> None:
        if value not in SYMMETRIES:
            raise ValueError(f"symmetry must be one of {SYMMETRIES}, got {value!r}")
        self._symmetry = value
        self._copies = {}

    def _wrap(self, module: nn.Module) -> nn.Module:
        """``module`` averaged over :attr:`symmetry` (itself for "none"); the wrapper of
        ``self.module`` is cached (predict is called per sample by interactive code)."""
        if self._symmetry == "none":
            return module
        key = (id(module), self._symmetry, module.x_mean.device)
        hit = getattr(self, "_wrapped", None)
        if hit is not None and hit[0] == key and hit[1].inner is module:
            return hit[1]
        w = SymmetrisedModule.build(module, self.kind, self.geometry.shape, self.n, self.field,
                                    self._symmetry).to(module.x_mean.device)
        if module is self.module:
            self._wrapped = (key, w)
        return w

    # ---------------------------------------------------------------- sizes
    @property
    def n_voltages(self) -> int:
        return self.geometry.rows * self.geometry.cols

    @property
    def surface_shape(self) -> tuple[int, ...]:
        """Shape of one surface sample: (n, n) or (n, n, 3)."""
        return (self.n, self.n, 3) if self.field == "displacement" else (self.n, self.n)

    @property
    def n_surface(self) -> int:
        return int(np.prod(self.surface_shape))

    @property
    def trained(self) -> bool:
        return self.history is not None

    @property
    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.module.parameters())

    # ------------------------------------------------------- input checking
    def _flatten(self, X: ArrayLike, sample_shape: tuple[int, ...], what: str) -> tuple[Array, bool]:
        """Validate and flatten one sample or a batch; return (B, k) and single flag."""
        if isinstance(X, torch.Tensor):
            X = X.detach().cpu().numpy()
        from ..checks import real_array
        a = real_array(what, X)
        k = int(np.prod(sample_shape))
        if a.shape == sample_shape or a.shape == (k,):
            single, a = True, a.reshape(1, k)
        elif a.ndim >= 2 and (a.shape[1:] == sample_shape or a.shape[1:] == (k,)):
            single, a = False, a.reshape(a.shape[0], k)
        else:
            raise ValueError(
                f"{what} must have shape {sample_shape} or (B, {', '.join(map(str, sample_shape))}) "
                f"(or flat {k} / (B, {k})) for this model's geometry, got {a.shape}")
        if a.shape[0] == 0:
            raise ValueError(f"{what} is an empty batch (shape {a.shape})")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{what} contains NaN or inf")
        return a, single

    def _check_volts(self, a: Array, what: str = "V") -> None:
        lo, hi = float(a.min()), float(a.max())
        tol = 1e-6
        if lo < self.vmin - tol or hi > self.vmax + tol:
            raise ValueError(f"{what} must lie in the model's voltage window [{self.vmin}, {self.vmax}] V, "
                             f"got values in [{lo:.4g}, {hi:.4g}]")

    def _inputs(self, X: ArrayLike) -> tuple[Array, bool]:
        raise NotImplementedError

    def _targets(self, Y: ArrayLike) -> tuple[Array, bool]:
        raise NotImplementedError

    def _shape_out(self, y: Array, single: bool) -> Array:
        raise NotImplementedError

    @property
    def _in_dim(self) -> int:
        raise NotImplementedError

    @property
    def _out_dim(self) -> int:
        raise NotImplementedError

    # -------------------------------------------------------------- training
    def fit(
        self,
        X: ArrayLike,
        Y: ArrayLike,
        *,
        X_val: ArrayLike | None = None,
        Y_val: ArrayLike | None = None,
        max_epochs: int | None = None,
        epochs: int | None = None,
        lr: float | None = None,
        batch_size: int | None = None,
        patience: int | None = None,
        val_fraction: float | None = None,
        seed: int | None = None,
        progress: bool = True,
        verbose: bool | None = None,
        validation_split: float | None = None,
        checkpoint: str | os.PathLike | None = None,
        checkpoint_every: int = 10,
        resume: bool = True,
        callback: Callable[[int, TrainingHistory], Any] | None = None,
        dataset: dict[str, Any] | None = None,
        jacobians: ArrayLike | None = None,
        sobolev: float | None = None,
        pool: tuple[int, int] | None = None,
    ) -> "SurrogateMLP":
        """Train on ``(X, Y)`` with Adam(W), early stopping and optional checkpoints.

        Parameters
        ----------
        X, Y : array_like
            Inputs and targets, batches in this model's units (see the class).
        X_val, Y_val : array_like, optional
            Validation set for early stopping; by default ``val_fraction`` of
            ``(X, Y)`` is held out (seeded).
        max_epochs, epochs : int, optional
            Override the configured epoch limit for this call (``epochs`` is an alias).
        lr, batch_size, patience, val_fraction, seed : optional
            Override the configured values for this call (see the class).
        progress : bool
            Show a ``tqdm.auto`` bar (notebook widget or terminal); ``verbose`` is an alias.
        validation_split : float, optional
            Alias of ``val_fraction``.
        checkpoint : path, optional
            File to save the training state to every ``checkpoint_every`` epochs (and
            on interruption); with ``resume=True`` an existing checkpoint for the same
            data and configuration is continued; one for other data is refused.
        callback : callable, optional
            ``callback(epoch, history)`` after each epoch (e.g. to stop a run: raise).
        dataset : dict, optional
            Provenance recorded in the metadata (file names, sample count, solver...).
        jacobians : array_like or JacobianRows, optional
            ``(N, n * n, rows * cols)`` exact ``dz/dV`` of each training sample, mm/V (NaN
            rows, or :class:`~parmslab.models.training.JacobianRows` without a row: none; field "z" only), for Sobolev training (``TrainConfig.sobolev``): the
            forward model learns the FEM's slopes, the inverse that a step ``J dV`` along the
            data's tangent maps back to ``dV``.
        sobolev : float, optional
            Override the weight of that loss for this call (see :class:`TrainConfig`).
        pool : (int, int), optional
            ``(start, per_epoch)``: samples ``start:`` of ``(X, Y)`` are a pool from which each epoch
            draws ``per_epoch`` afresh (the ones before ``start`` are in every epoch); needs
            ``X_val`` / ``Y_val`` (see :func:`~parmslab.models.training.train_network`).

        Returns
        -------
        self
        """
        if pool is not None and not (isinstance(pool, (tuple, list)) and len(pool) == 2 and all(
                isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in pool)):
            raise ValueError(f"pool must be (start, per_epoch), two integers, got {pool!r}")
        Xf, _ = self._inputs(X)
        Yf, _ = self._targets(Y)
        if Xf.shape[0] != Yf.shape[0]:
            raise ValueError(f"X and Y must have the same number of samples, got {Xf.shape[0]} and {Yf.shape[0]}")
        Jf = None
        if jacobians is not None:
            if self.field != "z":
                raise ValueError(f"jacobians are dz/dV: Sobolev training needs field 'z', this model has {self.field!r}")
            from .training import JacobianRows
            Jf = jacobians if isinstance(jacobians, JacobianRows) else np.asarray(jacobians, dtype=np.float32)
            want = (Xf.shape[0], self.n * self.n, self.n_voltages)
            if Jf.shape != want:
                raise ValueError(f"jacobians must have shape {want} (samples, grid points, pixels), got {Jf.shape}")
        val = None
        if (X_val is None) != (Y_val is None):
            raise ValueError("give both X_val and Y_val, or neither")
        if X_val is not None:
            Xv, _ = self._inputs(X_val)
            Yv, _ = self._targets(Y_val)
            if Xv.shape[0] != Yv.shape[0]:
                raise ValueError(f"X_val and Y_val must have the same number of samples, got {Xv.shape[0]} and {Yv.shape[0]}")
            val = (Xv, Yv)
        elif Xf.shape[0] < 4:
            raise ValueError(f"need at least 4 training samples for a validation split, got {Xf.shape[0]}")
        if verbose is not None:
            progress = bool(verbose)
        if validation_split is not None:
            val_fraction = validation_split
        if max_epochs is not None and epochs is not None and max_epochs != epochs:
            raise ValueError(f"give max_epochs or epochs, not both ({max_epochs} != {epochs})")
        over = {k: v for k, v in dict(max_epochs=max_epochs if max_epochs is not None else epochs, lr=lr,
                                      batch_size=batch_size, patience=patience, val_fraction=val_fraction,
                                      seed=seed, sobolev=sobolev).items() if v is not None}
        cfg = self.config.replace(**over) if over else self.config
        self.config = cfg               # the saved metadata describes the run that was made
        desc = f"{self.kind} {self.field}"
        if self.members == 1:
            self.module, self.history = train_network(
                self.module, Xf, Yf, val, cfg, device=self.device, progress=progress, desc=desc,
                checkpoint=checkpoint, checkpoint_every=checkpoint_every, resume=resume,
                callback=callback, signature=self._signature(), jacobians=Jf, jacobian_mode=self.kind, pool=pool)
        else:
            self._fit_members(Xf, Yf, val, cfg, progress, desc, checkpoint, checkpoint_every, resume, callback, Jf,
                              pool)
        self._copies = {}
        self.metadata.update({
            "dataset": dict(dataset or {}),
            # samples given for training (the study's "training-set size"), of which
            # n_fit were fitted and n_val held out for early stopping
            "n_train": int(Xf.shape[0] + (0 if val is None else val[0].shape[0])),
            "n_fit": int(self.history.n_train),
            "n_val": int(self.history.n_val),
            "trained": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        })
        return self

    def _fit_members(self, Xf, Yf, val, cfg, progress, desc, checkpoint, checkpoint_every, resume, callback,
                     Jf=None, pool=None):
        """Train each ensemble member in turn (seed + i). With a checkpoint, a finished member
        is saved to ``<checkpoint>.m<i>.done`` and not trained again on resume; the member in
        training checkpoints to ``<checkpoint>.m<i>``."""
        hists = []
        members = list(self.module.members)
        for i in range(self.members):
            ck = None if checkpoint is None else Path(f"{checkpoint}.m{i}")
            done = None if ck is None else Path(f"{ck}.done")
            sig = {**self._signature(), "member": i, "seed": cfg.seed + i,
                   **({"sobolev": cfg.sobolev} if Jf is not None else {}),
                   **({"pool": [int(pool[0]), int(pool[1])]} if pool is not None else {})}
            if done is not None and resume and done.is_file():
                st = torch.load(done, map_location="cpu", weights_only=True)
                if st.get("signature") == json.loads(json.dumps(sig)) and st.get("n") == int(Xf.shape[0]):
                    members[i].load_state_dict(st["state_dict"])
                    hists.append(TrainingHistory.from_dict(st["history"]))
                    continue
            m, h = train_network(members[i], Xf, Yf, val, cfg.replace(seed=cfg.seed + i), device=self.device,
                                 progress=progress, desc=f"{desc} [{i + 1}/{self.members}]", checkpoint=ck,
                                 checkpoint_every=checkpoint_every, resume=resume, callback=callback,
                                 signature=sig, jacobians=Jf, jacobian_mode=self.kind, pool=pool)
            members[i] = m
            hists.append(h)
            if done is not None:
                tmp = Path(f"{done}.tmp")
                torch.save({"signature": json.loads(json.dumps(sig)), "n": int(Xf.shape[0]),
                            "state_dict": {k: v.detach().cpu().clone() for k, v in m.state_dict().items()},
                            "history": h.as_dict()}, tmp)
                os.replace(tmp, done)
        self.module = EnsembleModule(members)
        self.history = hists[0]
        self.metadata["members"] = [{"seed": cfg.seed + i, "best_epoch": h.best_epoch,
                                     "best_val_loss": h.best_val_loss, "epochs": len(h.val_loss),
                                     "seconds": float(h.seconds), "stopped_by_user": bool(h.stopped_by_user)}
                                    for i, h in enumerate(hists)]
        if checkpoint is not None:          # all members are in the model now
            for i in range(self.members):
                Path(f"{checkpoint}.m{i}.done").unlink(missing_ok=True)

    def _signature(self) -> dict[str, Any]:
        sig = {"kind": self.kind, "field": self.field, "n": self.n, "hidden": list(self.hidden),
               "activation": self.activation, "geometry": _geom_dict(self.geometry)}
        if self.trunk:          # only then: the checkpoints of plain MLPs keep their fingerprint
            sig["trunk"] = list(self.trunk)
        return sig

    # ------------------------------------------------------------ prediction
    def predict(self, X: ArrayLike, batch_size: int = 8192) -> Array:
        """Evaluate the model (no gradients), float64 out; see the class for shapes."""
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1 (rows per pass), got {batch_size!r}")
        a, single = self._inputs(X)
        m = self.module
        if m.training:
            m.eval()
        if m.x_mean.device != self.device:
            m.to(self.device)
        m = self._wrap(m)
        outs = []
        with torch.inference_mode():
            for s in range(0, a.shape[0], batch_size):
                xb = torch.as_tensor(a[s:s + batch_size], dtype=torch.float32, device=self.device)
                outs.append(m(xb).cpu().numpy().astype(np.float64))
        return self._shape_out(np.concatenate(outs, axis=0), single)

    def score(self, X: ArrayLike, Y: ArrayLike) -> float:
        """R2 of ``predict(X)`` against ``Y``, averaged uniformly over the outputs."""
        Yf, single = self._targets(Y)
        if single:
            raise ValueError("score needs a batch of at least 2 samples, got a single sample")
        P = self.predict(X)
        return r2_score(Yf, P.reshape(P.shape[0], -1))

    def torch_module(self, dtype: torch.dtype = torch.float64) -> nn.Module:
        """A frozen CPU copy of the network in ``dtype`` (cached), for autograd use: a
        :class:`StandardisedMLP`, an :class:`EnsembleModule`, or either wrapped in a
        :class:`SymmetrisedModule` (see ``symmetry``)."""
        m = self._copies.get(dtype)
        if m is None:
            m = self._wrap(copy.deepcopy(self.module).to("cpu", dtype).eval()).to("cpu", dtype)
            for p in m.parameters():
                p.requires_grad_(False)
            self._copies[dtype] = m
        return m

    def jacobian(self, X: ArrayLike) -> Array:
        """d output / d input of one sample, ``(n_out, n_in)`` (flat, row-major), float64.

        Forward-mode through the network (and the group average); for a forward model
        ``(n * n, rows * cols)`` mm/V, the Jacobian a closed loop or an optimiser needs.
        """
        a, single = self._inputs(X)
        if not single:
            raise ValueError(f"jacobian takes one sample, got a batch of {a.shape[0]}")
        from ..control import _jacobian
        return _jacobian(self.torch_module(torch.float64), a[0])

    # ------------------------------------------------------------- save/load
    def save(self, path: str | os.PathLike, **extra: Any) -> Path:
        """Write weights and metadata (format version, geometry, history, provenance).

        Extra keyword arguments (JSON-like values) are stored in the metadata.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = dict(self.metadata)
        meta.update(extra)
        state = {k: v.detach().cpu().float().clone() for k, v in self.module.state_dict().items()}
        blob = {
            "format": _FORMAT_TAG,
            # version 2: "members" (ensembles); version 3: "trunk" (written only for models that have
            # one, so plain MLPs stay readable by releases that know version 2); version-1 files load
            "format_version": FORMAT_VERSION if self.trunk else 2,
            "kind": self.kind,
            "arch": self._arch,
            "geometry": _geom_dict(self.geometry),
            "n": self.n,
            "field": self.field,
            "hidden": list(self.hidden),
            **({"trunk": list(self.trunk)} if self.trunk else {}),
            "activation": self.activation,
            "vmin": self.vmin,
            "vmax": self.vmax,
            "seed": self.seed,
            "config": self.config.as_dict(),
            "state_dict": state,
            "members": self.members,
            "symmetry": self._symmetry,
            "normalisation": {k: (state[k] if self.members == 1 else state[f"members.0.{k}"]).tolist()
                              for k in ("x_mean", "x_std", "y_mean", "y_std")},
            "history": self.history.as_dict() if self.history is not None else None,
            "metadata": meta,
            "saved": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "torch": str(torch.__version__),
        }
        tmp = path.with_name(path.name + ".tmp")
        torch.save(blob, tmp)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, geometry: ArrayGeometry | None = None,
             n: int | None = None, device: str | None = "auto") -> "SurrogateMLP":
        """Read a file written by :meth:`save`; check its format, kind and geometry.

        Parameters
        ----------
        path : path
            The ``.pt`` file.
        geometry : ArrayGeometry, optional
            The device the caller works with: a file for another geometry is refused
            with an error naming the differing field.
        n : int, optional
            Required sampling-grid size.
        """
        blob = _read_blob(path)
        kind = blob.get("kind")
        if cls is not SurrogateMLP and kind != cls.kind:
            raise ValueError(f"{path}: holds a {kind!r} model, not a {cls.kind!r} model (use load_model)")
        return _from_blob(blob, path, geometry, n, device)

    def __repr__(self) -> str:
        g = self.geometry
        state = f"trained on {self.metadata.get('n_train')} samples" if self.trained else "untrained"
        return (f"{type(self).__name__}({g.rows}x{g.cols} pixels -> {self.n}x{self.n} {self.field}, "
                + (f"conv trunk {self.trunk}, " if self.trunk else "")
                + f"hidden={self.hidden}, {self.activation}"
                + (f", ensemble of {self.members}" if self.members > 1 else "")
                + (f", {self._symmetry}-symmetrised" if self._symmetry != "none" else "") + f", {state})")


class ForwardMLP(SurrogateMLP):
    """Pixel voltages -> surface: ``(B, rows, cols)`` V -> ``(B, n, n)`` mm.

    Accepts one sample ``(rows, cols)`` (returns ``(n, n)``), a batch, or flat
    ``rows * cols`` vectors. With ``field="displacement"`` the output is
    ``(B, n, n, 3)`` mm (ux, uy, uz). All constructor parameters are those of
    :class:`SurrogateMLP`; the defaults (3 x 512 SiLU, AdamW) are ours,
    :meth:`paper` gives the paper's architecture.

    Examples
    --------
    >>> import numpy as np
    >>> fwd = ForwardMLP(hidden=(32,), max_epochs=3)
    >>> V = np.random.default_rng(0).uniform(-1, 1, (40, 6, 6))
    >>> Z = np.broadcast_to(V.mean(axis=(1, 2))[:, None, None], (40, 20, 20))
    >>> fwd.fit(V, Z, progress=False).predict(V[0]).shape
    (20, 20)
    """

    kind = "forward"

    @classmethod
    def paper(cls, **kwargs: Any) -> "ForwardMLP":
        """The paper's forward MLP: hidden (73, 300, 580, 880, 1200), ReLU, Adam lr 1e-3.

        Table S2 (the paper's training parameters) is not available: ReLU, Adam with
        learning rate 1e-3, batch 200 and no weight decay are our assumption (they are
        scikit-learn ``MLPRegressor``'s defaults, which the paper's hidden-size notation
        suggests). Keyword arguments override these.
        """
        return cls._paper(PAPER_FORWARD_HIDDEN, **kwargs)

    @property
    def _in_dim(self) -> int:
        return self.n_voltages

    @property
    def _out_dim(self) -> int:
        return self.n_surface

    def _inputs(self, X):
        a, single = self._flatten(X, self.geometry.shape, "V")
        self._check_volts(a)
        return a, single

    def _targets(self, Y):
        return self._flatten(Y, self.surface_shape, f"surface ({self.field})")

    def _shape_out(self, y, single):
        shp = self.surface_shape
        return y.reshape(shp) if single else y.reshape((y.shape[0],) + shp)


class InverseMLP(SurrogateMLP):
    """Surface -> pixel voltages: ``(B, n, n)`` mm (or ``(B, n, n, 3)``) -> ``(B, rows, cols)`` V.

    The predicted voltages are clipped to ``[vmin, vmax]``; the neighbour limit is
    applied by :func:`parmslab.control.inverse`. Defaults (3 x 512 SiLU) are ours;
    :meth:`paper` is the paper's architecture.

    Examples
    --------
    >>> import numpy as np
    >>> inv = InverseMLP(hidden=(32,), max_epochs=3)
    >>> Z = np.random.default_rng(0).normal(size=(40, 20, 20))
    >>> V = np.tanh(Z[:, 2::3, 2::3])
    >>> inv.fit(Z, V, progress=False).predict(Z[:2]).shape
    (2, 6, 6)
    """

    kind = "inverse"

    def __init__(self, *args: Any, hidden: Sequence[int] = (512, 512, 256), **kwargs: Any) -> None:
        super().__init__(*args, hidden=hidden, **kwargs)

    @classmethod
    def paper(cls, **kwargs: Any) -> "InverseMLP":
        """The paper's inverse MLP: hidden (901, 700, 550, 300, 180), ReLU, Adam lr 1e-3.

        As for :meth:`ForwardMLP.paper`, the activation and optimiser settings are our
        assumption (Table S2 is not available).
        """
        return cls._paper(PAPER_INVERSE_HIDDEN, **kwargs)

    @property
    def _in_dim(self) -> int:
        return self.n_surface

    @property
    def _out_dim(self) -> int:
        return self.n_voltages

    def _inputs(self, X):
        return self._flatten(X, self.surface_shape, f"surface ({self.field})")

    def _targets(self, Y):
        a, single = self._flatten(Y, self.geometry.shape, "V")
        self._check_volts(a)
        return a, single

    def _shape_out(self, y, single):
        y = np.clip(y, self.vmin, self.vmax)
        shp = self.geometry.shape
        return y.reshape(shp) if single else y.reshape((y.shape[0],) + shp)


# ------------------------------------------------------------------ loading
_KINDS: dict[str, type[SurrogateMLP]] = {"forward": ForwardMLP, "inverse": InverseMLP}


def _read_blob(path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"model file not found: {p}")
    try:
        blob = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # a foreign or corrupt file
        raise ValueError(f"{p}: not a parmslab model file ({type(exc).__name__}: {exc})") from None
    if not isinstance(blob, dict) or blob.get("format") != _FORMAT_TAG:
        raise ValueError(f"{p}: not a parmslab model file (format tag {blob.get('format') if isinstance(blob, dict) else None!r}, expected {_FORMAT_TAG!r})")
    ver = blob.get("format_version")
    if not isinstance(ver, int) or ver > FORMAT_VERSION or ver < 1:
        raise ValueError(f"{p}: format version {ver!r} is not supported: this parmslab reads versions 1 to "
                         f"{FORMAT_VERSION} (a newer file needs a newer parmslab)")
    if blob.get("kind") not in _KINDS:
        raise ValueError(f"{p}: unknown model kind {blob.get('kind')!r}, expected one of {tuple(_KINDS)}")
    return blob


def _from_blob(blob, path, geometry, n, device) -> SurrogateMLP:
    gfile = blob["geometry"]
    if geometry is not None:
        if not isinstance(geometry, ArrayGeometry):
            raise TypeError(f"geometry must be an ArrayGeometry, got {type(geometry).__name__}")
        for k in _GEOM_FIELDS:
            a, b = gfile[k], getattr(geometry, k)
            if not math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12):
                unit = "" if k in ("rows", "cols") else " mm"
                raise ValueError(f"{path}: geometry mismatch: the model was trained for {k}={a}{unit}, "
                                 f"the requested geometry has {k}={b}{unit}")
    if n is not None and int(n) != int(blob["n"]):
        raise ValueError(f"{path}: sampling grid mismatch: the model uses n={blob['n']}, requested n={n}")
    g = ArrayGeometry(**{k: (int(gfile[k]) if k in ("rows", "cols") else float(gfile[k])) for k in _GEOM_FIELDS})
    cls = _KINDS[blob["kind"]]
    cfg = dict(blob.get("config") or {})
    cfg.pop("extra", None)
    model = cls(geometry=g, n=int(blob["n"]), field=blob["field"], hidden=tuple(blob["hidden"]),
                activation=blob["activation"], vmin=blob["vmin"], vmax=blob["vmax"],
                seed=int(blob.get("seed", 0)), device=device, members=int(blob.get("members", 1)),
                symmetry=str(blob.get("symmetry", "none")), trunk=tuple(blob.get("trunk", ())),
                **{k: cfg[k] for k in ("lr", "weight_decay", "batch_size", "max_epochs", "patience",
                                       "val_fraction") if k in cfg})
    model._arch = blob.get("arch", "ours")
    model.module.load_state_dict(blob["state_dict"])
    model.module.eval()
    if blob.get("history") is not None:
        model.history = TrainingHistory.from_dict(blob["history"])
    model.metadata = dict(blob.get("metadata") or {})
    model.metadata.setdefault("file", str(path))
    return model


def load_model(path: str | os.PathLike, geometry: ArrayGeometry | None = None,
               n: int | None = None, device: str | None = "auto") -> SurrogateMLP:
    """Load a :class:`ForwardMLP` or :class:`InverseMLP` saved with ``save``.

    Parameters
    ----------
    path : path
        Model file (``.pt``), e.g. ``"data/models/forward.pt"``.
    geometry : ArrayGeometry, optional
        If given, the file must have been trained for this geometry (else ValueError
        naming the field that differs).
    n : int, optional
        If given, the sampling-grid size the file must use.
    device : str, optional
        ``"auto"`` (GPU when present), ``"cpu"`` or ``"cuda"``.
    """
    return _from_blob(_read_blob(path), path, geometry, n, device)


def _fingerprint(net) -> str:
    """SHA-1 of a network's weights and buffers (its standardisation too)."""
    import hashlib
    h = hashlib.sha1()
    for key, v in sorted(net.state_dict().items()):
        h.update(key.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def merge_models(models: Sequence[SurrogateMLP]) -> SurrogateMLP:
    """One ensemble of trained models of the same kind: the mean of all their networks.

    Each network keeps its own input/output standardisation, so models trained separately
    (other seeds, other validation splits, at other times: e.g. a second inverse trained
    later to grow a shipped one) combine exactly as an ensemble trained in one run would.
    Ensembles are flattened into their members. The first model gives the symmetry,
    configuration, training history and metadata; ``metadata["members"]`` lists every
    network (seed, epochs, best epoch, seconds, where it came from) and
    ``metadata["merged_from"]`` each model's command and training-set size.

    Raises
    ------
    ValueError
        Fewer than two models, an untrained one, one whose kind, field, grid, layers,
        trunk, activation, voltage window or geometry differs from the first's (named), or
        a network that is already in the ensemble (equal weights: a copy of a file).

    Examples
    --------
    >>> import numpy as np
    >>> X, Y = np.random.default_rng(0).uniform(-1, 1, (64, 6, 6)), np.zeros((64, 20, 20))
    >>> a = ForwardMLP(hidden=(8,), max_epochs=1, seed=0).fit(X, Y, progress=False)
    >>> b = ForwardMLP(hidden=(8,), max_epochs=1, seed=1).fit(X, Y, progress=False)
    >>> m = merge_models([a, b])
    >>> m.members, np.allclose(m.predict(X[:2]), (a.predict(X[:2]) + b.predict(X[:2])) / 2)
    (2, True)
    """
    models = list(models)
    if len(models) < 2:
        raise ValueError(f"merge_models needs at least 2 models, got {len(models)}")
    m0 = models[0]
    for k, m in enumerate(models):
        if not isinstance(m, SurrogateMLP):
            raise ValueError(f"models[{k}] is a {type(m).__name__}, not a ForwardMLP/InverseMLP")
        if not m.trained:
            raise ValueError(f"models[{k}] is untrained")
        for attr in ("kind", "field", "n", "hidden", "trunk", "activation", "vmin", "vmax"):
            if getattr(m, attr) != getattr(m0, attr):
                raise ValueError(f"models[{k}].{attr} = {getattr(m, attr)!r} differs from models[0].{attr} = "
                                 f"{getattr(m0, attr)!r}: only models of one architecture merge")
        if _geom_dict(m.geometry) != _geom_dict(m0.geometry):
            raise ValueError(f"models[{k}] was trained for another geometry than models[0]")
    nets, info, seen = [], [], {}
    for k, m in enumerate(models):
        mod = m.module
        mine = list(mod.members) if isinstance(mod, EnsembleModule) else [mod]
        for j, net in enumerate(mine):
            fp = _fingerprint(net)
            if fp in seen:
                raise ValueError(f"models[{k}] network {j} is the same network as models[{seen[fp][0]}] network "
                                 f"{seen[fp][1]} (equal weights): merging a copy only weighs that network twice")
            seen[fp] = (k, j)
        rec = m.metadata.get("members") if m.members > 1 else None
        if not rec or len(rec) != len(mine):
            h = m.history
            rec = [{"seed": m.seed, "best_epoch": h.best_epoch, "best_val_loss": h.best_val_loss,
                    "epochs": h.epochs, "seconds": float(h.seconds), "stopped_by_user": bool(h.stopped_by_user)}]
        for net, r in zip(mine, rec):
            nets.append(copy.deepcopy(net).to("cpu"))
            info.append({**r, "from": str(m.metadata.get("file", f"models[{k}]"))})
    out = copy.deepcopy(m0)
    out.module = EnsembleModule(nets).to(m0.device).eval()
    out.members = len(nets)
    out._copies = {}
    out.metadata = dict(m0.metadata)
    out.metadata["members"] = info
    out.metadata["merged_from"] = [{"file": str(m.metadata.get("file", f"models[{k}]")),
                                    "command": m.metadata.get("command"), "n_train": m.metadata.get("n_train"),
                                    "members": m.members} for k, m in enumerate(models)]
    out.metadata.pop("file", None)
    return out
