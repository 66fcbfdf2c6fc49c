"""The PPy / PVDF / PPy trilayer and classical laminate theory (CLT).

Layers are listed from the bottom face (z < 0) to the top face. The swelling
("electrical expansion") strain of an active layer is ``sign * beta * V``:
the paper's thermal analogy ``eps_V = beta * dV`` (Madden's diffusive elastic
metal model). Positive pixel voltage makes the data-line electrode the anode;
the anode PPy takes up TFSI- and swells (paper, Fig. 1C). We put the data lines
on the bottom face, so ``V > 0`` expands the bottom PPy (+beta V), shrinks the
top PPy (-beta V) and curls the pixel **concave up** (edges rise above the
centre pin). Curvature is positive when concave up: ``kappa = d2w/dx2`` and the
bending strain is ``-z * kappa``.

Material values (the paper's Table S1 is not available; stated assumptions):

=========  ==========  ======  ==========================================
layer      thickness   E       source / assumption
=========  ==========  ======  ==========================================
PPy        12 um       800 MPa PPy(TFSI) films, 0.4-1.0 GPa wet (Smela &
                               Gadegaard 2001; Hara et al. 2004); 800 MPa
                               chosen, as the FEM issue specifies
PVDF       90 um       440 MPa porous Durapore HVLP membrane wet with PC;
                               dense PVDF is 1-2.5 GPa, 75 % porosity and
                               the electrolyte soften it; assumption
all        --          nu=0.3  assumption (typical polymer films)
=========  ==========  ======  ==========================================

``DEFAULT_BETA`` is the electrical expansion coefficient. It is *fitted* to the
strip data shipped in ``data/strip`` by the nonlinear shell FEM of the clamped strip
(``parmslab.fem.calibrate_beta``: 0.01176 +/- 0.00005 1/V, R2 0.99992 on the trajectory
length; the simulated bench's truth is 0.0118); the analytic circular-arc model
(``parmslab.actuator.fit_strip_sweep``) is biased low by about 11 % on the 5 mm strip
(notebook 03 explains why). With the values above it gives a free pixel about 0.15 /mm of curvature at 1 V,
which yields height differences of 20-30 mm over the 54 mm sheet (the paper's
range).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Electrical expansion coefficient, 1/V (strain per volt in the PPy layers).
#: Fitted to the shipped strip data with the FEM strip (module docstring, notebook 03).
DEFAULT_BETA: float = 0.0118


@dataclass(frozen=True)
class Layer:
    """One isotropic layer of the laminate.

    Parameters
    ----------
    name : str
        Label.
    thickness : float
        Thickness, mm, > 0.
    E : float
        Young's modulus, MPa (N/mm^2), > 0.
    nu : float
        Poisson ratio, in (-1, 0.5).
    strain_sign : int
        Swelling strain per volt is ``strain_sign * beta`` (+1, -1 or 0 for passive).
    """

    name: str
    thickness: float
    E: float
    nu: float = 0.3
    strain_sign: int = 0

    def __post_init__(self) -> None:
        for f, lo in (("thickness", 0.0), ("E", 0.0)):
            v = getattr(self, f)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= lo:
                raise ValueError(f"Layer {self.name!r}: {f} must be finite and > 0, got {v!r}")
        if not (-1.0 < self.nu < 0.5):
            raise ValueError(f"Layer {self.name!r}: nu must be in (-1, 0.5), got {self.nu!r}")
        if self.strain_sign not in (-1, 0, 1):
            raise ValueError(f"Layer {self.name!r}: strain_sign must be -1, 0 or 1, got {self.strain_sign!r}")


def trilayer(
    t_ppy: float = 0.012, t_pvdf: float = 0.090,
    E_ppy: float = 800.0, E_pvdf: float = 440.0,
    nu_ppy: float = 0.3, nu_pvdf: float = 0.3,
) -> tuple[Layer, Layer, Layer]:
    """The paper's PPy / PVDF / PPy stack (bottom to top); thicknesses in mm, moduli in MPa."""
    return (
        Layer("PPy bottom", t_ppy, E_ppy, nu_ppy, +1),
        Layer("PVDF", t_pvdf, E_pvdf, nu_pvdf, 0),
        Layer("PPy top", t_ppy, E_ppy, nu_ppy, -1),
    )


@dataclass(frozen=True)
class Laminate:
    """A stack of isotropic layers in classical laminate theory.

    Parameters
    ----------
    layers : tuple of Layer
        Bottom to top. Default: :func:`trilayer`.

    Examples
    --------
    >>> lam = Laminate()
    >>> round(lam.thickness, 3)
    0.114
    >>> round(lam.curvature_per_volt(0.0118), 2)     # free pixel, 1/mm per V
    0.15
    """

    layers: tuple[Layer, ...] = trilayer()

    def __post_init__(self) -> None:
        if len(self.layers) == 0:
            raise ValueError("layers must contain at least one Layer")
        for L in self.layers:
            if not isinstance(L, Layer):
                raise TypeError(f"layers must be Layer objects, got {type(L).__name__}")

    # ------------------------------------------------------------- geometry
    @property
    def thickness(self) -> float:
        """Total thickness, mm."""
        return float(sum(L.thickness for L in self.layers))

    def interfaces(self) -> np.ndarray:
        """z of the layer interfaces measured from the mid-thickness, mm (bottom to top)."""
        z = np.concatenate([[0.0], np.cumsum([L.thickness for L in self.layers])])
        return z - self.thickness / 2

    def _integrals(self, weight: str) -> tuple[float, float, float]:
        """Integrals of a layer modulus times (1, z, z^2) over the thickness."""
        zi = self.interfaces()
        s0 = s1 = s2 = 0.0
        for k, L in enumerate(self.layers):
            if weight == "biaxial":      # E/(1-nu): equibiaxial stiffness
                m = L.E / (1 - L.nu)
            elif weight == "plane":      # E/(1-nu^2): Q11
                m = L.E / (1 - L.nu**2)
            elif weight == "beam":       # E: uniaxial stress
                m = L.E
            else:  # pragma: no cover
                raise ValueError(weight)
            a, b = zi[k], zi[k + 1]
            s0 += m * (b - a)
            s1 += m * (b**2 - a**2) / 2
            s2 += m * (b**3 - a**3) / 3
        return s0, s1, s2

    def _eigen_integrals(self, beta: float, weight: str) -> tuple[float, float]:
        """Force and moment resultants of the swelling strain at 1 V: (N0 [N/mm], M0 [N])."""
        zi = self.interfaces()
        n0 = m0 = 0.0
        for k, L in enumerate(self.layers):
            if L.strain_sign == 0:
                continue
            # isotropic swelling: the in-plane stress it causes is E/(1-nu) * eps
            # in a plate (both "biaxial" and "plane"), E * eps in a beam.
            m = L.E if weight == "beam" else L.E / (1 - L.nu)
            eps = L.strain_sign * beta
            a, b = zi[k], zi[k + 1]
            n0 += m * eps * (b - a)
            m0 += m * eps * (b**2 - a**2) / 2
        return n0, m0

    # ------------------------------------------------------------ stiffness
    @property
    def membrane_stiffness(self) -> float:
        """A11 = sum E t / (1 - nu^2), N/mm."""
        return self._integrals("plane")[0]

    @property
    def bending_stiffness(self) -> float:
        """D11 about the mid-plane = sum E/(1-nu^2) int z^2 dz, N*mm.

        For the (symmetric) default stack the mid-plane is the neutral plane.
        """
        a0, a1, a2 = self._integrals("plane")
        return a2 - a1**2 / a0      # about the neutral plane (equals a2 when symmetric)

    @property
    def nu_eff(self) -> float:
        """Thickness-and-stiffness weighted Poisson ratio."""
        num = sum(L.E * L.thickness * L.nu / (1 - L.nu**2) for L in self.layers)
        den = sum(L.E * L.thickness / (1 - L.nu**2) for L in self.layers)
        return float(num / den)

    def equivalent_plate(self) -> tuple[float, float, float]:
        """A homogeneous plate (E, h, nu) with the same membrane and bending stiffness.

        Returns
        -------
        E : float, MPa; h : float, mm; nu : float
        """
        A = self.membrane_stiffness
        D = self.bending_stiffness
        nu = self.nu_eff
        h = math.sqrt(12 * D / A)
        E = A * (1 - nu**2) / h
        return E, h, nu

    # ---------------------------------------------------------- curvature
    def curvature_per_volt(self, beta: float = DEFAULT_BETA, mode: str = "plate") -> float:
        """Natural (stress-free) curvature produced by 1 V, 1/mm per V.

        Parameters
        ----------
        beta : float
            Electrical expansion coefficient, 1/V.
        mode : {"plate", "cylindrical", "beam"}
            ``"plate"``: a free plate element, curvature equal in both in-plane
            directions (a pixel's natural curvature, the FEM's input);
            ``"cylindrical"``: a wide strip bent into a cylinder (the transverse
            curvature suppressed; ``(1 + nu)`` times the plate value for equal nu);
            ``"beam"``: a narrow beam under uniaxial stress.
        """
        if not math.isfinite(beta):
            raise ValueError(f"beta must be finite (1/V), got {beta!r}")
        if mode == "plate":
            w = "biaxial"
        elif mode == "cylindrical":
            w = "plane"
        elif mode == "beam":
            w = "beam"
        else:
            raise ValueError(f"mode must be 'plate', 'cylindrical' or 'beam', got {mode!r}")
        a0, a1, a2 = self._integrals(w)
        n0, m0 = self._eigen_integrals(beta, w)
        # Free laminate: [N, M] = [[a0, -a1], [-a1, a2]] [eps_m, kappa] - [n0, -m0] = 0
        # with strain(z) = eps_m - z*kappa (kappa > 0 concave up).
        det = a0 * a2 - a1**2
        kappa = (a0 * (-m0) + a1 * n0) / det
        return float(kappa)

    def natural_curvature(self, V, beta: float = DEFAULT_BETA, mode: str = "plate"):
        """Natural curvature for voltage(s) ``V`` (V), 1/mm: linear in V."""
        from .checks import real_array
        return real_array("V", V, "V") * self.curvature_per_volt(beta, mode)

    def beta_for_curvature(self, kappa_per_volt: float, mode: str = "plate") -> float:
        """The beta (1/V) that gives ``kappa_per_volt`` (1/mm per V)."""
        return kappa_per_volt / self.curvature_per_volt(1.0, mode)


def trilayer_curvature_closed_form(beta: float, V: float, t_s: float, t_p: float,
                                   E_s: float, E_p: float) -> float:
    """Closed-form beam curvature of a symmetric trilayer with +/- beta V in the faces.

    ``kappa = 3 E_p beta V ((a+t)^2 - a^2) / (2 (E_s a^3 + E_p ((a+t)^3 - a^3)))``
    with ``a = t_s / 2``, ``t = t_p`` (mm, MPa). Independent of :class:`Laminate`,
    used to test it.
    """
    a, t = t_s / 2, t_p
    return 3 * E_p * beta * V * ((a + t) ** 2 - a**2) / (2 * (E_s * a**3 + E_p * ((a + t) ** 3 - a**3)))


def bilayer_curvature_timoshenko(d_eps: float, t1: float, t2: float, E1: float, E2: float) -> float:
    """Timoshenko's (1925) bimetal curvature for a mismatch strain ``d_eps`` (1/mm).

    Layer 1 on the bottom expands by ``d_eps`` relative to layer 2 on top; the
    result is positive (concave up). Beam theory (uniaxial stress).
    """
    m = t1 / t2
    n = E1 / E2
    h = t1 + t2
    return 6 * d_eps * (1 + m) ** 2 / (h * (3 * (1 + m) ** 2 + (1 + m * n) * (m**2 + 1 / (m * n))))
