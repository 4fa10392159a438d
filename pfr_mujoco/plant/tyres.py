"""Tyre laws behind one vectorised interface.

``TyreLaw.forces(fz, kappa, tan_alpha, c_kappa, c_alpha, mu) -> (Fx, Fy, dFx/dkappa)`` works on
arrays of any shape (one entry per wheel). Sign conventions (ISO 8855, tyre frame x along the wheel
heading, y to the left):

- ``kappa = -V_sx / max(|V_x|, V_low)``: positive when the tread moves backwards (driving);
- ``tan_alpha = V_sy / max(|V_x|, V_low)``: positive when the contact slides to the left;
- ``Fx = +C_kappa kappa`` and ``Fy = -C_alpha tan_alpha`` in the linear range, so the force always
  opposes the slip velocity and the tyre can only dissipate power.

Combined slip uses the linear force demand ``f = (C_kappa kappa, -C_alpha tan_alpha)``: the force
points along ``f`` and its magnitude follows the law's saturation curve of ``|f|``, limited to
``mu Fz`` (friction circle). The Fiala brush curve reproduces the saturation slip angle
``tan(alpha_sat) = 3 mu Fz / C_alpha`` that the stability envelope uses.
"""

from __future__ import annotations

import numpy as np

_TINY = 1e-9


class TyreLaw:
    """Base class: saturation curve ``F(s)`` of the demand magnitude ``s`` and its slope."""

    name = "base"

    def curve(self, s, f_max, c_alpha):
        """Force magnitude and dF/ds for demand magnitude s [N] and capacity f_max = mu Fz [N]."""
        raise NotImplementedError

    def combined(self, fz, demand, mu, c_alpha):
        """Combined-slip force from the complex linear force demand (hot path of the plant).

        Args:
            fz: normal loads [N] (>= 0).
            demand: complex linear demand ``C_kappa kappa - 1j C_alpha tan_alpha`` [N].
            mu: friction coefficient [-].
            c_alpha: cornering stiffnesses at this load [N/rad].

        Returns:
            (F, k): complex force ``Fx + 1j Fy`` in the tyre frame [N] and the tangent ratio
            ``k = (dFx/dkappa) / C_kappa`` [-].
        """
        s = np.abs(demand)
        mag, slope = self.curve(s, mu * fz, c_alpha)
        s_safe = np.maximum(s, _TINY)
        g = np.where(s > _TINY, mag / s_safe, slope)  # F(s)/s, -> F'(0) at s = 0
        s_dg = np.where(s > _TINY, slope - g, 0.0)  # s * d(F/s)/ds
        cos2 = (demand.real / s_safe) ** 2
        return g * demand, g + s_dg * cos2

    def forces(self, fz, kappa, tan_alpha, c_kappa, c_alpha, mu):
        """Tyre forces and the longitudinal slip stiffness at the operating point.

        Args:
            fz: normal loads [N] (<= 0 means airborne: no force).
            kappa: longitudinal slips [-].
            tan_alpha: tangents of the slip angles [-].
            c_kappa: longitudinal slip stiffnesses at this load [N].
            c_alpha: cornering stiffnesses at this load [N/rad].
            mu: friction coefficient [-] (scalar or per wheel).

        Returns:
            (Fx, Fy, dFx_dkappa) in the tyre frame [N, N, N].
        """
        fz = np.maximum(np.asarray(fz, dtype=float), 0.0)
        kappa = np.asarray(kappa, dtype=float)
        tan_alpha = np.asarray(tan_alpha, dtype=float)
        demand = c_kappa * kappa - 1j * (c_alpha * tan_alpha)
        f, k = self.combined(fz, demand, mu, c_alpha)
        return f.real, f.imag, c_kappa * k


class FialaTyre(TyreLaw):
    """Fiala brush tyre: cubic up to full sliding at s = 3 mu Fz, then mu Fz (default law)."""

    name = "fiala"

    def __init__(self):
        self._ones: dict[tuple, np.ndarray] = {}  # constant arrays by shape (hot path)

    def curve(self, s, f_max, c_alpha):
        fm = np.maximum(f_max, _TINY)
        z = s / (3 * fm)
        sliding = z >= 1.0
        zc = np.minimum(z, 1.0)
        mag = np.where(sliding, f_max, fm * (3 * zc - 3 * zc**2 + zc**3))
        slope = np.where(sliding, 0.0, (1 - zc) ** 2)
        airborne = f_max <= 0
        return np.where(airborne, 0.0, mag), np.where(airborne, 0.0, slope)

    def combined(self, fz, demand, mu, c_alpha):
        # Closed form without branches: with z = s / (3 mu Fz), zc = min(z, 1), zm = max(z, 1),
        # F/s = (1 - zc + zc^2/3) / zm and s d(F/s)/ds = zc (2 zc/3 - 1) / zm; both are exact on
        # either side of full sliding (z = 1) and give F = 0 for Fz = 0.
        s = np.abs(demand)
        z = s / (3.0 * mu * fz + _TINY)
        one = self._ones.get(z.shape)
        if one is None:
            one = self._ones[z.shape] = np.ones(z.shape)
        zc = np.minimum(z, one)
        zm = np.maximum(z, one)
        g = (zc * (zc * (1.0 / 3.0) - 1.0) + 1.0) / zm
        s_dg = zc * (zc * (2.0 / 3.0) - 1.0) / zm
        cos = demand.real / (s + _TINY)
        return g * demand, g + s_dg * (cos * cos)


class LinearTyre(TyreLaw):
    """Linear tyre: F = s with no saturation (the tracker's model; no friction limit)."""

    name = "linear"

    def curve(self, s, f_max, c_alpha):
        on_ground = f_max > 0
        return np.where(on_ground, s, 0.0), np.where(on_ground, 1.0, 0.0)


class PacejkaTyre(TyreLaw):
    """Magic Formula on the equivalent lateral slip x = s / C_alpha, peak mu Fz.

    ``F = mu Fz sin(C atan(B x - E (B x - atan(B x))))`` with ``B = C_alpha / (C mu Fz)`` so that
    the initial slope equals the cornering stiffness (BCD = C_alpha).
    """

    name = "pacejka"

    def __init__(self, c: float = 1.9, e: float = 0.97):
        self.c = c
        self.e = e

    def curve(self, s, f_max, c_alpha):
        fm = np.maximum(f_max, _TINY)
        c, e = self.c, self.e
        b = c_alpha / (c * fm)
        x = s / c_alpha
        bx = b * x
        phi = bx - e * (bx - np.arctan(bx))
        mag = fm * np.sin(c * np.arctan(phi))
        dphi = b - e * (b - b / (1 + bx * bx))
        slope = fm * np.cos(c * np.arctan(phi)) * c / (1 + phi * phi) * dphi / c_alpha
        airborne = f_max <= 0
        return np.where(airborne, 0.0, mag), np.where(airborne, 0.0, slope)


def make_tyre_law(name: str, *, pacejka_c: float = 1.9, pacejka_e: float = 0.97) -> TyreLaw:
    """Tyre law by name: "fiala", "linear" or "pacejka"."""
    if name == "fiala":
        return FialaTyre()
    if name == "linear":
        return LinearTyre()
    if name == "pacejka":
        return PacejkaTyre(pacejka_c, pacejka_e)
    raise ValueError(f"vehicle.tyre.law must be one of fiala, linear, pacejka; got {name!r}")
