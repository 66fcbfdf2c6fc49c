"""Training data for the surrogates: read FEM datasets, derive fields, split train/test.

FEM datasets are written by :mod:`parmslab.dataset` (HDF5 chunk files: voltages ``V``
of shape ``(n, rows, cols)`` in V, displacement ``disp`` ``(n, 20, 20, 3)`` in mm,
z = ``[..., 2]``, ``converged``, ``seconds``, the dataset's own ``test`` split).
:func:`load_fem_data` reads one or more such files or directories with h5py (also
files naming the displacement ``displacement``), skips chunks not marked complete and
samples that did not converge, and keeps the ``test`` flags.
"""

from __future__ import annotations

import glob
import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ..geometry import ArrayGeometry

__all__ = ["FEMData", "load_fem_data", "surface_field", "split_indices", "fem_files", "augment_symmetry",
           "augmented_split", "taylor_augment"]

Array = NDArray[np.float64]
ArrayLikeV = Array

_V_KEYS = ("V", "voltages", "voltage")
_U_KEYS = ("disp", "displacement", "U", "u")


@dataclass
class FEMData:
    """FEM samples: ``V`` ``(N, rows, cols)`` V and displacement ``U`` ``(N, n, n, 3)`` mm.

    ``provenance`` lists the files (with a content hash), sample counts and any
    attributes the files carry (geometry, solver, seed...).

    Examples
    --------
    >>> import numpy as np
    >>> d = FEMData(np.zeros((3, 6, 6)), np.ones((3, 20, 20, 3)))
    >>> len(d), d.n, d.surface("total").shape
    (3, 20, (3, 20, 20))
    """

    V: Array
    U: Array
    provenance: dict[str, Any] = field(default_factory=dict)
    geometry: ArrayGeometry | None = None
    seconds: Array | None = None
    test: NDArray[np.bool_] | None = None
    #: ``(N, n * n, rows * cols)`` exact dz/dV of each sample, mm/V (NaN where the file has none);
    #: only with ``load_fem_data(..., jacobians=True)``
    J: Array | None = None

    def __len__(self) -> int:
        return int(self.V.shape[0])

    @property
    def n(self) -> int:
        return int(self.U.shape[1])

    def surface(self, field: str = "z") -> Array:
        return surface_field(self.U, field)

    def subset(self, idx) -> "FEMData":
        return FEMData(self.V[idx], self.U[idx], dict(self.provenance), self.geometry,
                       None if self.seconds is None else self.seconds[idx],
                       None if self.test is None else self.test[idx],
                       None if self.J is None else self.J[idx])


def surface_field(U: Array, field: str = "z") -> Array:
    """Surface representation from a displacement ``(..., n, n, 3)`` mm.

    ``"z"``: ``U[..., 2]``; ``"total"``: ``sqrt(ux^2 + uy^2 + uz^2)`` (the paper's total
    displacement); ``"displacement"``: ``U`` itself.
    """
    U = np.asarray(U, dtype=float)
    if U.ndim < 3 or U.shape[-1] != 3:
        raise ValueError(f"displacement must have shape (..., n, n, 3) mm, got {U.shape}")
    if field == "z":
        return U[..., 2]
    if field == "total":
        return np.sqrt(np.sum(U * U, axis=-1))
    if field == "displacement":
        return U
    raise ValueError(f"field must be 'z', 'total' or 'displacement', got {field!r}")


def split_indices(n: int, n_test: int, seed: int = 0) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Seeded random (train, test) index split of ``n`` samples with ``n_test`` in the test set."""
    if not (0 < n_test < n):
        raise ValueError(f"n_test must be in [1, {n - 1}] for {n} samples, got {n_test}")
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_test:]), np.sort(perm[:n_test])


def fem_files(paths: str | os.PathLike | Sequence[str | os.PathLike]) -> list[Path]:
    """Expand files, directories (their ``*.h5``/``*.hdf5``) and glob patterns, sorted."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            out += sorted(list(p.glob("*.h5")) + list(p.glob("*.hdf5")))
        elif p.is_file():
            out.append(p)
        else:
            hits = sorted(glob.glob(str(p)))
            if not hits:
                raise FileNotFoundError(f"no FEM dataset at {p}")
            out += [Path(h) for h in hits]
    seen, uniq = set(), []
    for p in out:
        if p.resolve() not in seen:
            seen.add(p.resolve())
            uniq.append(p)
    if not uniq:
        raise FileNotFoundError(f"no .h5 dataset files in {paths}")
    return uniq


def _read_h5(path: Path, jacobians: bool = False):
    """(V, U, attrs, seconds, test, J) of one file, or None for an incomplete chunk."""
    import h5py

    with h5py.File(path, "r") as f:
        if "complete" in f.attrs and not bool(f.attrs["complete"]):
            return None
        def find(keys):
            for k in keys:
                if k in f:
                    return k
            for grp in f.values():   # one level of groups
                if isinstance(grp, h5py.Group):
                    for k in keys:
                        if k in grp:
                            return f"{grp.name}/{k}"
            return None

        kv, ku = find(_V_KEYS), find(_U_KEYS)
        if kv is None or ku is None:
            raise ValueError(f"{path}: needs datasets {_V_KEYS[0]!r} and {_U_KEYS[0]!r}, found {list(f.keys())}")
        V = np.asarray(f[kv], dtype=float)
        U = np.asarray(f[ku], dtype=float)
        ks = next((k for k in ("seconds", "time", "solve_seconds") if k in f), None)
        sec = np.asarray(f[ks], dtype=float) if ks is not None else None
        attrs = {k: (v.item() if hasattr(v, "item") and np.ndim(v) == 0 else
                     (v.tolist() if hasattr(v, "tolist") else v)) for k, v in f.attrs.items()}
        test = np.asarray(f["test"], dtype=bool) if "test" in f else None
        J = None
        if jacobians and "dzdV" in f:      # int8 codes x scale per sample and pixel (parmslab.dataset)
            J = np.asarray(f["dzdV"], dtype=np.float32)
            if "dzdV_scale" in f:
                J = J * np.asarray(f["dzdV_scale"], dtype=np.float32)[:, None, :]
        mask = None
        for k in ("converged", "ok", "valid"):
            if k in f:
                mask = np.asarray(f[k], dtype=bool)
                break
    if mask is not None:
        V, U = V[mask], U[mask]
        sec = sec[mask] if sec is not None and sec.shape[0] == mask.shape[0] else sec
        test = test[mask] if test is not None and test.shape[0] == mask.shape[0] else test
        J = J[mask] if J is not None and J.shape[0] == mask.shape[0] else J
    return V, U, {k: (str(v) if isinstance(v, bytes) else v) for k, v in attrs.items()}, sec, test, J


def _digest(path: Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def load_fem_data(paths, geometry: ArrayGeometry | None = None, jacobians: bool = False) -> FEMData:
    """Read FEM samples from HDF5 files or directories of chunk files.

    Parameters
    ----------
    paths : path, glob pattern or sequence of them
        Dataset files (``.h5``) or directories holding them (e.g. ``data/dataset``).
    geometry : ArrayGeometry, optional
        Expected device; voltages of another shape are refused.
    jacobians : bool
        Also read each sample's exact ``dz/dV`` (``FEMData.J``, NaN for samples of files
        written before :mod:`parmslab.dataset` stored it); ``None`` when no file has any.

    Returns
    -------
    FEMData
        Samples that did not converge (if the file marks them) are left out.
    """
    files = fem_files(paths)
    Vs, Us, secs, tests, info, Js = [], [], [], [], [], []
    for p in files:
        r = _read_h5(p, jacobians)
        if r is None:            # an incomplete chunk of a running generation
            continue
        V, U, attrs, sec, test, J = r
        if V.ndim == 2:
            side = int(round(np.sqrt(V.shape[1])))
            V = V.reshape(V.shape[0], side, side)
        if U.ndim != 4 or U.shape[-1] != 3 or U.shape[0] != V.shape[0]:
            raise ValueError(f"{p}: displacement must be (N, n, n, 3) with N = {V.shape[0]}, got {U.shape}")
        Vs.append(V)
        Us.append(U)
        secs.append(np.full(V.shape[0], np.nan) if sec is None else np.asarray(sec, dtype=float).reshape(-1)[:V.shape[0]])
        tests.append(np.zeros(V.shape[0], bool) if test is None else test)
        Js.append(J)
        info.append({"file": str(p), "sha1": _digest(p), "samples": int(V.shape[0]),
                     "attrs": {k: v for k, v in attrs.items() if isinstance(v, (int, float, str, bool, list))}})
    if not Vs:
        raise FileNotFoundError(f"no complete dataset files in {paths}")
    V, U = np.concatenate(Vs), np.concatenate(Us)
    if geometry is not None and V.shape[1:] != geometry.shape:
        raise ValueError(f"dataset voltages have shape {V.shape[1:]}, the geometry needs {geometry.shape}")
    seconds = np.concatenate(secs)
    test = np.concatenate(tests)
    keep = np.isfinite(V).all(axis=(1, 2)) & np.isfinite(U).all(axis=(1, 2, 3))
    Jall = None
    if any(J is not None for J in Js):
        shape = (U.shape[1] * U.shape[2], V.shape[1] * V.shape[2])
        Jall = np.concatenate([J if J is not None else np.full((len(v),) + shape, np.nan, np.float32)
                               for J, v in zip(Js, Vs)])[keep]
    V, U, seconds, test = V[keep], U[keep], seconds[keep], test[keep]
    prov = {"files": info, "samples": int(V.shape[0]), "n_grid": int(U.shape[1])}
    if Jall is not None:
        prov["with_jacobian"] = int(np.isfinite(Jall).all(axis=(1, 2)).sum())
    return FEMData(V, U, prov, geometry, seconds if np.isfinite(seconds).any() else None,
                   test if test.any() else None, Jall)


#: Symmetry groups of the sheet: mirrors, the square's d4, each also with the reversal V -> -V.
GROUPS = ("none", "mirror", "d4", "sign", "mirror+sign", "d4+sign")


def augment_symmetry(V: ArrayLikeV, U: Array, group: str = "d4", J: Array | None = None,
                     field: str = "z"):
    """Add the mirror images of FEM samples: exact physics, 4x or 8x the data.

    The sheet, its centre pin, its mesh and the sampling grid are symmetric under
    x -> -x and y -> -y (and x <-> y when square), so the mirror image of an
    equilibrium is the equilibrium of the mirrored voltage pattern, with the same
    energy and stability (the tests check this against the FEM). Voltages ``V``
    ``(N, rows, cols)`` (row index along y, column along x) and displacements ``U``
    ``(N, n, n, 3)`` (grid rows along y) or heights ``(N, n, n)`` are transformed
    together; displacement components change sign / swap as the vectors do.

    ``group``: "none", "mirror" (x, y and both: 4x) or "d4" (also the transposes when
    rows == cols and the grid is square: 8x). Returns ``(V', U')`` with the originals first;
    with the Jacobians ``J`` ``(N, n * n, rows * cols)`` of the heights (``U`` of shape
    ``(N, n, n)``), ``(V', U', J')``: the mirror image of a Jacobian is the Jacobian of the
    mirror image (grid points and pixels permuted together).

    Examples
    --------
    >>> V = np.arange(4.0).reshape(1, 2, 2); U = np.zeros((1, 3, 3, 3))
    >>> Va, Ua = augment_symmetry(V, U)
    >>> Va.shape, Ua.shape, Va[1].tolist()
    ((8, 2, 2), (8, 3, 3, 3), [[1.0, 0.0], [3.0, 2.0]])
    """
    if group not in GROUPS:
        raise ValueError(f"group must be one of {GROUPS}, got {group!r}")
    if field not in ("z", "total", "displacement"):
        raise ValueError(f"field must be 'z', 'total' or 'displacement', got {field!r}")
    if group.endswith("sign"):
        base = "none" if group == "sign" else group[: -len("+sign")]
        out = augment_symmetry(V, U, base, J)
        Vm, Um = out[0], out[1]
        Ur = Um.copy()
        if Ur.ndim == 4:
            Ur[..., 2] *= -1
        elif field != "total":
            Ur *= -1
        if J is None:
            return np.concatenate([Vm, -Vm]), np.concatenate([Um, Ur])
        return np.concatenate([Vm, -Vm]), np.concatenate([Um, Ur]), np.concatenate([out[2], out[2]])
    V = np.asarray(V, dtype=float)
    U = np.asarray(U, dtype=float)
    if V.ndim != 3 or U.ndim not in (3, 4) or U.shape[0] != V.shape[0] or U.shape[1] != U.shape[2]:
        raise ValueError(f"V must be (N, rows, cols) and U (N, n, n[, 3]) with the same N, got {V.shape} and {U.shape}")
    if J is not None:
        J = np.asarray(J)
        if U.ndim != 3 or J.shape != (V.shape[0], U.shape[1] * U.shape[2], V.shape[1] * V.shape[2]):
            raise ValueError(f"J must be (N, n*n, rows*cols) with heights U (N, n, n), got {J.shape} and {U.shape}")
        J = J.reshape(V.shape[0], U.shape[1], U.shape[2], V.shape[1], V.shape[2])
    if group == "none":
        return (V, U) if J is None else (V, U, J.reshape(V.shape[0], -1, V.shape[1] * V.shape[2]))
    vec = U.ndim == 4

    def flip(V, U, axis_v, axis_u, comp):
        V2 = np.flip(V, axis=axis_v)
        U2 = np.flip(U, axis=axis_u).copy()
        if vec:
            U2[..., comp] *= -1
        return V2, U2

    outV, outU, outJ = [V], [U], [J]
    for fx, fy in ((True, False), (False, True), (True, True)):
        v, u, j = V, U, J
        if fx:
            v, u = flip(v, u, 2, 2, 0)
            j = None if j is None else np.flip(j, axis=(2, 4))
        if fy:
            v, u = flip(v, u, 1, 1, 1)
            j = None if j is None else np.flip(j, axis=(1, 3))
        outV.append(v)
        outU.append(u)
        outJ.append(j)
    if group == "d4" and V.shape[1] == V.shape[2]:
        for v, u, j in list(zip(outV, outU, outJ)):
            vt = np.swapaxes(v, 1, 2)
            ut = np.swapaxes(u, 1, 2)
            if vec:
                ut = ut[..., [1, 0, 2]]
            outV.append(vt)
            outU.append(ut)
            outJ.append(None if j is None else j.transpose(0, 2, 1, 4, 3))
    if J is None:
        return np.concatenate(outV), np.concatenate(outU)
    k = V.shape[1] * V.shape[2]
    return (np.concatenate(outV), np.concatenate(outU),
            np.concatenate([j.reshape(j.shape[0], -1, k) for j in outJ]))


def taylor_augment(V: Array, Z: Array, J: Array, k: int = 4, radius: float = 0.1, seed: int = 0,
                   vmin: float = -1.0, vmax: float = 1.0) -> tuple[Array, Array]:
    """First-order neighbours of FEM samples from their exact Jacobians (Sobolev-style augmentation).

    For each sample with a finite ``J`` (``dz/dV`` on its branch, from
    :func:`parmslab.fem.sheet_sensitivity`), ``k`` pseudo-samples ``V + d``, ``z + J d`` with
    ``d`` uniform in ``[-radius, radius]`` per pixel (a component that would leave
    ``[vmin, vmax]`` is mirrored back inside). Their error is second order in ``d``: the
    nonlinearity of the sheet over ``radius`` (a few % of the change at 0.1 V; more near a limit
    point, where the Jacobian itself is large). They teach a surrogate the local slopes of the
    FEM, which ``rows * cols`` times more than its values; the held-out test set stays pure FEM.

    Parameters
    ----------
    V : (N, rows, cols) V;  Z : (N, n, n) mm (z only: ``J`` is the Jacobian of z);
    J : (N, n * n, rows * cols) mm/V, NaN rows for samples without one.

    Returns
    -------
    (V', Z') : the pseudo-samples only, ``(M, rows, cols)`` and ``(M, n, n)``, ``M = k * (samples with J)``.

    Examples
    --------
    >>> V = np.zeros((2, 2, 2)); Z = np.zeros((2, 3, 3)); J = np.ones((2, 9, 4)); J[1] = np.nan
    >>> Va, Za = taylor_augment(V, Z, J, k=3)
    >>> Va.shape, Za.shape, bool(np.allclose(Za[0], Va[0].sum()))
    ((3, 2, 2), (3, 3, 3), True)
    """
    V = np.asarray(V, float)
    Z = np.asarray(Z, float)
    J = np.asarray(J, float)
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
        raise ValueError(f"k must be an integer >= 0 (pseudo-samples per sample), got {k!r}")
    if not (0 < radius <= 0.5 * (vmax - vmin)):
        raise ValueError(f"radius must be in (0, {0.5 * (vmax - vmin)}] V, got {radius!r}")
    N = V.shape[0]
    if Z.ndim != 3 or Z.shape[0] != N or J.shape != (N, Z.shape[1] * Z.shape[2], V.shape[1] * V.shape[2]):
        raise ValueError(f"need V (N, rows, cols), Z (N, n, n) and J (N, n*n, rows*cols); got {V.shape}, {Z.shape}, {J.shape}")
    ok = np.flatnonzero(np.isfinite(J).all(axis=(1, 2)))
    rng = np.random.default_rng(seed)
    d = rng.uniform(-radius, radius, size=(len(ok), k, V.shape[1] * V.shape[2]))
    v0 = V[ok].reshape(len(ok), 1, -1)
    out = (v0 + d > vmax) | (v0 + d < vmin)
    d = np.where(out, -d, d)
    Vn = (v0 + d).reshape(-1, *V.shape[1:])
    Zn = (Z[ok].reshape(len(ok), 1, -1) + np.einsum("spk,sqk->sqp", J[ok], d)).reshape(-1, *Z.shape[1:])
    return Vn, Zn


def augmented_split(V: Array, S: Array, val_fraction: float = 0.1, seed: int = 0,
                    group: str = "d4", J: Array | None = None, taylor: int = 0,
                    radius: float = 0.1, return_jacobians: bool = False, field: str = "z"):
    """Early-stopping split of whole FEM samples, then :func:`augment_symmetry` of each part.

    The mirror images of a validation sample stay in the validation set, so early stopping
    never sees a reflection of a training sample. With ``taylor > 0`` and Jacobians ``J``
    (z only) the fit part also gets :func:`taylor_augment` pseudo-samples (before the
    mirror images, so they are mirrored too); validation stays pure FEM. ``field`` is the
    surface's ("z", "total", "displacement"), which the reversal of a ``"+sign"`` group needs.
    Returns ``(V_fit, S_fit, V_val, S_val)``, and with ``return_jacobians=True`` (needs ``J``)
    ``(V_fit, S_fit, J_fit, V_val, S_val)``: the fit part's Jacobians, mirrored with it
    (NaN for its Taylor pseudo-samples and for samples without one), for Sobolev training.

    Examples
    --------
    >>> V = np.zeros((10, 2, 2)); S = np.zeros((10, 4, 4))
    >>> [a.shape[0] for a in augmented_split(V, S)]
    [72, 72, 8, 8]
    """
    if not (0 < val_fraction <= 0.5):
        raise ValueError(f"val_fraction must be in (0, 0.5], got {val_fraction!r}")
    V = np.asarray(V, float)
    S = np.asarray(S, float)
    N = V.shape[0]
    if N < 2:
        raise ValueError(f"need at least 2 samples to split, got {N}")
    perm = np.random.default_rng(seed).permutation(N)
    n_val = max(1, int(round(val_fraction * N)))
    fit_i, val_i = np.sort(perm[n_val:]), np.sort(perm[:n_val])
    Vfit, Sfit = V[fit_i], S[fit_i]
    if (taylor or return_jacobians) and (J is None or S.ndim != 3):
        raise ValueError("taylor augmentation and Sobolev training need the Jacobians J and heights S (N, n, n) (field 'z')")
    Jfit = None if J is None else np.asarray(J, dtype=np.float32)[fit_i]
    if taylor:
        Vt, St = taylor_augment(Vfit, Sfit, Jfit, taylor, radius, seed)
        Vfit, Sfit = np.concatenate([Vfit, Vt]), np.concatenate([Sfit, St])
        Jfit = np.concatenate([Jfit, np.full((len(Vt),) + Jfit.shape[1:], np.nan, np.float32)])
    if return_jacobians:
        Vf, Sf, Jf = augment_symmetry(Vfit, Sfit, group, J=Jfit, field=field)
        Vv, Sv = augment_symmetry(V[val_i], S[val_i], group, field=field)
        return Vf, Sf, Jf, Vv, Sv
    Vf, Sf = augment_symmetry(Vfit, Sfit, group, field=field)
    Vv, Sv = augment_symmetry(V[val_i], S[val_i], group, field=field)
    return Vf, Sf, Vv, Sv
