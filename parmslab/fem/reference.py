"""CalculiX reference: Abaqus-format decks, a ``ccx`` runner and a ``.frd`` reader.

Two ways of loading the sheet are written:

* ``method="eigenstrain"`` (used for the cross-checks): the swelling is imposed as
  an initial *plastic* strain on S8R shells (``*INITIAL CONDITIONS, TYPE=PLASTIC
  STRAIN``, a linear-through-thickness strain ``-z k`` at the two thickness
  integration points of the expanded C3D20R elements; a very high yield stress
  keeps it frozen). It is exact for a strip up to half a circle but is applied at
  once (no ramp), so CalculiX 2.20 only converges for small to moderate sheets.
* ``method="expansion"``: the paper's thermal analogy (voltage as temperature,
  beta as the expansion coefficient of the PPy layers of a composite shell);
  written for Abaqus users. **CalculiX 2.20 loses curvature with it at large
  rotation** (about cos(rotation)), so do not use it as a large-deformation
  reference in CalculiX.

The homogenised plate uses ``Laminate.equivalent_plate()`` (same A and D as
the shell solver).
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..geometry import ArrayGeometry
from ..laminate import DEFAULT_BETA, Laminate
from .field import DECAY_LENGTH_BLOCKERS, DECAY_LENGTH_OPEN, _bilinear, _fine_field
from .mesh import _axis_nodes

Array = NDArray[np.float64]


class CalculixError(RuntimeError):
    """ccx is missing, failed, or wrote no results."""


@dataclass
class QuadMesh:
    """An 8-node (serendipity) quadrilateral mesh on a tensor grid of corner lines (mm)."""

    nodes: Array            # (n, 2)
    elements: NDArray[np.int64]   # (m, 8) CalculiX S8R order, 0-based
    centres: Array          # (m, 2)
    xs: Array
    ys: Array


def quad_mesh(xs: Array, ys: Array) -> QuadMesh:
    """S8R mesh with corner nodes at the tensor grid (xs, ys) and mid-side nodes."""
    nx, ny = len(xs), len(ys)
    # refined index grid: corners at even, mid-sides at odd positions
    X2 = np.empty(2 * nx - 1)
    X2[0::2] = xs
    X2[1::2] = 0.5 * (xs[1:] + xs[:-1])
    Y2 = np.empty(2 * ny - 1)
    Y2[0::2] = ys
    Y2[1::2] = 0.5 * (ys[1:] + ys[:-1])
    ids = -np.ones((2 * ny - 1, 2 * nx - 1), dtype=np.int64)
    pts = []
    for j in range(2 * ny - 1):
        for i in range(2 * nx - 1):
            if i % 2 == 1 and j % 2 == 1:
                continue                      # no centre node in S8R
            ids[j, i] = len(pts)
            pts.append((X2[i], Y2[j]))
    els, cen = [], []
    for j in range(ny - 1):
        for i in range(nx - 1):
            J, I = 2 * j, 2 * i
            els.append([ids[J, I], ids[J, I + 2], ids[J + 2, I + 2], ids[J + 2, I],
                        ids[J, I + 1], ids[J + 1, I + 2], ids[J + 2, I + 1], ids[J + 1, I]])
            cen.append((0.5 * (xs[i] + xs[i + 1]), 0.5 * (ys[j] + ys[j + 1])))
    return QuadMesh(np.asarray(pts), np.asarray(els, dtype=np.int64), np.asarray(cen), xs, ys)


def sheet_quad_mesh(geometry: ArrayGeometry, h: float = 1.5) -> QuadMesh:
    """S8R mesh of the sheet with element edges on pixel, gap and pin edges (h in mm)."""
    hx, hy = geometry.half_extent

    def axis(centres: Array, half: float) -> Array:
        b = [0.0, half, geometry.pin / 2]
        for c in centres:
            b += [abs(c - geometry.pixel / 2), abs(c + geometry.pixel / 2), abs(c - geometry.pitch / 2),
                  abs(c + geometry.pitch / 2)]
        b = sorted({round(v, 12) for v in b if v <= half + 1e-9})
        pos = _axis_nodes(b, h)
        return np.concatenate([-pos[:0:-1], pos]) if pos[0] == 0.0 else np.concatenate([-pos[::-1], pos])

    return quad_mesh(axis(geometry.column_x(), hx), axis(geometry.row_y(), hy))


def element_voltage(geometry: ArrayGeometry, qm: QuadMesh, V: Array, blockers: bool = True) -> Array:
    """Mean voltage (V) of each quad element from the conduction solve of :mod:`.field`."""
    ell = DECAY_LENGTH_BLOCKERS if blockers else DECAY_LENGTH_OPEN
    spacing = min(0.25, geometry.pixel / 10, max(geometry.gap, 1e-3) / 4, ell)
    spacing = max(spacing, min(geometry.sample_size) / 800)
    xs, ys, Phi = _fine_field(geometry, float(ell), float(spacing))
    g = (np.arange(4) + 0.5) / 4
    c = qm.nodes[qm.elements[:, :4]]                    # (m, 4, 2) corners
    x0, x1 = c[:, 0, 0], c[:, 1, 0]
    y0, y1 = c[:, 0, 1], c[:, 3, 1]
    px = (x0[:, None, None] + (x1 - x0)[:, None, None] * g[None, :, None]) * np.ones((1, 1, 4))
    py = (y0[:, None, None] + (y1 - y0)[:, None, None] * g[None, None, :]) * np.ones((1, 4, 1))
    vals = _bilinear(xs, ys, Phi, px.ravel(), py.ravel()) @ np.asarray(V, float).ravel()
    return vals.reshape(len(c), -1).mean(axis=1)


def write_deck(qm: QuadMesh, curvature: Array, fixed: Array, laminate: Laminate = Laminate(), *,
               method: str = "eigenstrain", nlgeom: bool = True, uniaxial: bool = False,
               voltage: Array | None = None, beta: float = DEFAULT_BETA) -> str:
    """Abaqus/CalculiX input deck text.

    Parameters
    ----------
    qm : QuadMesh
    curvature : (m,) natural curvature of each element, 1/mm (method "eigenstrain").
    fixed : indices of nodes with all translations fixed.
    method : "eigenstrain" (initial plastic strain, CalculiX-safe) or "expansion"
        (the paper's thermal analogy: a 3-layer composite shell with expansion
        coefficient +-beta in the PPy layers and the element voltage as
        temperature; ``voltage`` (m,) in V is required).
    nlgeom : geometric nonlinearity.
    uniaxial : the eigenstrain acts along x only (strip test) instead of isotropically.
    """
    if method not in ("eigenstrain", "expansion"):
        raise ValueError(f"method must be 'eigenstrain' or 'expansion', got {method!r}")
    E, hh, nu = laminate.equivalent_plate()
    lines = ["*HEADING", f"parmslab reference deck ({method})", "*NODE, NSET=NALL"]
    lines += [f"{i + 1}, {x:.9g}, {y:.9g}, 0.0" for i, (x, y) in enumerate(qm.nodes)]
    lines.append("*ELEMENT, TYPE=S8R, ELSET=EALL")
    lines += [f"{k + 1}, " + ", ".join(str(int(n) + 1) for n in e) for k, e in enumerate(qm.elements)]
    lines.append("*NSET, NSET=NFIX")
    fx = [str(int(i) + 1) for i in fixed]
    lines += [", ".join(fx[i:i + 12]) for i in range(0, len(fx), 12)]
    if method == "eigenstrain":
        lines += ["*MATERIAL, NAME=LAM", "*ELASTIC", f"{E:.9g}, {nu:.6g}", "*PLASTIC", "1.0E9, 0.0",
                  "*SHELL SECTION, ELSET=EALL, MATERIAL=LAM", f"{hh:.9g}",
                  "*INITIAL CONDITIONS, TYPE=PLASTIC STRAIN"]
        zq = hh / 2 / math.sqrt(3.0)
        for k, kap in enumerate(np.asarray(curvature, float)):
            for ip in range(8):
                z = -zq if ip < 4 else zq
                exx = -z * kap
                eyy = 0.0 if uniaxial else exx
                lines.append(f"{k + 1}, {ip + 1}, {exx:.9e}, {eyy:.9e}, 0.0, 0.0, 0.0, 0.0")
    else:
        if voltage is None:
            raise ValueError("method 'expansion' needs voltage (m,) in V")
        lay = laminate.layers
        lines += []
        for L in lay:
            nm = L.name.replace(" ", "_").upper()
            lines += [f"*MATERIAL, NAME={nm}", "*ELASTIC", f"{L.E:.9g}, {L.nu:.6g}",
                      "*EXPANSION, ZERO=0.0", f"{L.strain_sign * beta:.9g}"]
        lines += ["*SHELL SECTION, ELSET=EALL, COMPOSITE"]
        lines += [f"{L.thickness:.9g}, , {L.name.replace(' ', '_').upper()}" for L in lay]
        lines += ["*INITIAL CONDITIONS, TYPE=TEMPERATURE", "NALL, 0.0"]
    lines += ["*BOUNDARY", "NFIX, 1, 3, 0.0"]
    lines += ["*STEP" + (", NLGEOM, INC=200" if nlgeom else ""),
              "*CONTROLS, PARAMETERS=TIME INCREMENTATION", "100, 150, 150, 300, 100, 100, , 100",
              "*STATIC", "0.1, 1.0, 1e-6, 0.25" if method == "expansion" else "1.0, 1.0"]
    if method == "expansion":
        # element voltages mapped to nodes (mean of the adjacent elements)
        acc = np.zeros(len(qm.nodes))
        cnt = np.zeros(len(qm.nodes))
        for e, v in zip(qm.elements, voltage):
            acc[e] += v
            cnt[e] += 1
        tn = acc / np.maximum(cnt, 1)
        lines.append("*TEMPERATURE")
        lines += [f"{i + 1}, {t:.9g}" for i, t in enumerate(tn)]
    lines += ["*NODE FILE, OUTPUT=2D", "U", "*END STEP", ""]
    return "\n".join(lines)


def read_frd_displacements(path: str | Path) -> tuple[dict[int, Array], dict[int, Array]]:
    """Node coordinates and the last displacement block of a ``.frd`` file: ({id: xyz}, {id: u})."""
    coords: dict[int, Array] = {}
    disp: dict[int, Array] = {}
    block = None
    with open(path) as fh:
        for line in fh:
            if line.startswith("    2C"):
                block = "coords"
                continue
            if line.startswith(" -4  DISP"):
                block = "disp"
                disp = {}
                continue
            if line.startswith(" -3"):
                block = None
                continue
            if block and line.startswith(" -1"):
                nid = int(line[3:13])
                vals = [float(line[13 + 12 * k: 25 + 12 * k]) for k in range(3)]
                (coords if block == "coords" else disp)[nid] = np.array(vals)
    return coords, disp


def ccx_available() -> bool:
    return shutil.which("ccx") is not None


def run_ccx(deck: str, workdir: str | Path | None = None, timeout: float = 600.0) -> tuple[Array, Array]:
    """Run ``ccx`` on a deck in a temporary directory; return (node xyz (n, 3), displacement (n, 3)) mm."""
    exe = shutil.which("ccx")
    if exe is None:
        raise CalculixError("ccx (CalculiX) not found: install the Debian package calculix-ccx")
    tmp = tempfile.mkdtemp(prefix="parmslab_ccx_") if workdir is None else str(workdir)
    try:
        Path(tmp, "job.inp").write_text(deck)
        env = dict(os.environ, OMP_NUM_THREADS="1", CCX_NPROC_STIFFNESS="1")
        p = subprocess.run([exe, "-i", "job"], cwd=tmp, capture_output=True, text=True, timeout=timeout, env=env)
        frd = Path(tmp, "job.frd")
        if not frd.exists() or "DISP" not in frd.read_text():
            tail = (p.stdout + p.stderr)[-800:]
            raise CalculixError(f"ccx wrote no displacement results (exit {p.returncode}): {tail}")
        if "*ERROR" in p.stdout or "divergence" in p.stdout.lower() and "job finished" not in p.stdout.lower():
            raise CalculixError(f"ccx failed: {p.stdout[-800:]}")
        coords, disp = read_frd_displacements(frd)
        n = deck.split("*NODE, NSET=NALL\n", 1)[1].split("\n*", 1)[0].count("\n") + 1
        ids = list(range(1, n + 1))
        if any(i not in disp or i not in coords for i in ids):
            raise CalculixError("ccx results do not cover the nodes 1..n of the deck")
        return np.array([coords[i] for i in ids]), np.array([disp[i] for i in ids])
    finally:
        if workdir is None:
            shutil.rmtree(tmp, ignore_errors=True)


@dataclass
class ReferenceSolution:
    """CalculiX result on its own S8R mesh: nodes (n, 3) and displacement (n, 3), mm."""

    nodes: Array
    displacement: Array
    mesh: QuadMesh

    def z_at(self, x: Array, y: Array) -> Array:
        """z displacement at reference points (bilinear on the corner grid), mm."""
        from .sheet import interpolate_nodal
        xs, ys = self.mesh.xs, self.mesh.ys
        # corner nodes of the deck: every even position of the refined grid (see quad_mesh)
        nx = len(xs)
        rows = []
        for j in range(len(ys)):
            base = j * ((2 * nx - 1) + nx)          # full rows (2nx-1 nodes) and mid rows (nx nodes)
            rows.append(base + 2 * np.arange(nx))
        idx = np.concatenate(rows)

        class _M:  # the corner grid as a structured mesh
            pass
        m = _M()
        m.xs, m.ys = xs, ys
        return interpolate_nodal(m, self.displacement[idx], x, y)


def solve_sheet_ccx(V, geometry: ArrayGeometry = ArrayGeometry(), *, beta: float = DEFAULT_BETA,
                    laminate: Laminate = Laminate(), h: float = 1.5, nlgeom: bool = True,
                    blockers: bool = True, timeout: float = 600.0) -> ReferenceSolution:
    """The sheet in CalculiX (S8R, eigenstrain method), pinned at the centre patch.

    Parameters
    ----------
    V : (rows, cols) pixel voltages, V.
    h : element size, mm.
    """
    Vc = geometry.check_voltages(V)
    qm = sheet_quad_mesh(geometry, h)
    ev = element_voltage(geometry, qm, Vc, blockers)
    kap = laminate.natural_curvature(ev, beta, mode="plate")
    fixed = np.nonzero(geometry.in_pin(qm.nodes[:, 0], qm.nodes[:, 1]))[0]
    deck = write_deck(qm, kap, fixed, laminate, nlgeom=nlgeom)
    nodes, u = run_ccx(deck, timeout=timeout)
    if len(nodes) != len(qm.nodes):
        raise CalculixError(f"ccx returned {len(nodes)} nodes, the deck has {len(qm.nodes)}")
    return ReferenceSolution(np.column_stack([qm.nodes, np.zeros(len(qm.nodes))]), u, qm)


def solve_strip_ccx(length: float, width: float, curvature: float, *, h: float = 1.0,
                    laminate: Laminate = Laminate(), nlgeom: bool = True,
                    timeout: float = 600.0) -> tuple[float, float]:
    """Tip (x, z) in mm of a strip clamped at x <= 0 with uniaxial eigen-curvature (1/mm), CalculiX S8R."""
    nxe = max(2, int(math.ceil(length / h)))
    hx = length / nxe
    xs = np.linspace(-hx, length, nxe + 2)
    ys = np.linspace(-width / 2, width / 2, max(2, int(math.ceil(width / h))) + 1)
    qm = quad_mesh(xs, ys)
    kap = np.where(qm.centres[:, 0] > 0, curvature, 0.0)
    fixed = np.nonzero(qm.nodes[:, 0] <= 1e-9)[0]
    deck = write_deck(qm, kap, fixed, laminate, nlgeom=nlgeom, uniaxial=True)
    nodes, u = run_ccx(deck, timeout=timeout)
    tip = np.abs(nodes[:, 0] - length) < 1e-6
    p = nodes[tip] + u[tip]
    return float(p[:, 0].mean()), float(p[:, 2].mean())


def linear_plate_morley(geometry: ArrayGeometry, V, beta: float = DEFAULT_BETA, h: float = 0.5,
                        laminate: Laminate = Laminate()) -> tuple[Array, Array, Array]:
    """Small-deflection reference: the linear Kirchhoff plate with the same thermal moment,
    solved by scikit-fem's Morley element (an independent code), the pin patch clamped.

    Returns ``(xs, ys, w)``: the node lines (mm) of the structured triangulation and the
    deflection ``w`` (len(ys), len(xs)) in mm at its nodes (``w[j, i]`` at ``(xs[i], ys[j])``).
    """
    from skfem import Basis, BilinearForm, ElementTriMorley, LinearForm, MeshTri, asm, condense, solve
    from skfem.helpers import dd, ddot, trace

    from .mesh import sheet_mesh

    ms = sheet_mesh(geometry, h)
    mesh = MeshTri.init_tensor(ms.xs, ms.ys)
    basis = Basis(mesh, ElementTriMorley(), intorder=4)
    D, nu = laminate.bending_stiffness, laminate.nu_eff
    kpv = laminate.curvature_per_volt(beta)
    xs, ys, Phi = _fine_field(geometry, DECAY_LENGTH_BLOCKERS, 0.25)
    Vf = np.asarray(V, float).ravel()

    @BilinearForm
    def a(u, v, w):
        return D * ((1 - nu) * ddot(dd(u), dd(v)) + nu * trace(dd(u)) * trace(dd(v)))

    @LinearForm
    def rhs(v, w):
        X, Y = w.x
        kap = (_bilinear(xs, ys, Phi, X.ravel(), Y.ravel()) @ Vf).reshape(X.shape) * kpv
        return D * (1 + nu) * kap * trace(dd(v))

    A = asm(a, basis)
    b = asm(rhs, basis)
    half = geometry.pin / 2 + 1e-9
    pin_nodes = np.nonzero((np.abs(mesh.p[0]) <= half) & (np.abs(mesh.p[1]) <= half))[0]
    mid = mesh.p[:, mesh.facets].mean(axis=1)
    pin_facets = np.nonzero((np.abs(mid[0]) <= half) & (np.abs(mid[1]) <= half))[0]
    fixed = np.concatenate([basis.nodal_dofs[0, pin_nodes], basis.facet_dofs[0, pin_facets]])
    w = solve(*condense(A, b, D=fixed))[basis.nodal_dofs[0]]
    # scikit-fem numbers the tensor mesh's nodes with y fastest: place them by coordinates
    i = np.searchsorted(ms.xs, mesh.p[0] - 1e-9)
    j = np.searchsorted(ms.ys, mesh.p[1] - 1e-9)
    out = np.full((len(ms.ys), len(ms.xs)), np.nan)
    out[j, i] = w
    if not np.all(np.isfinite(out)):
        raise RuntimeError("linear_plate_morley: node lines of scikit-fem's mesh do not match the sheet mesh")
    return ms.xs, ms.ys, out
