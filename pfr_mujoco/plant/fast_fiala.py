"""Compiled (numba) tyre applier for the default configuration: Fiala law, load-proportional
stiffness. The same formulas as the numpy path in ``Plant._step_once`` and
``FialaTyre.combined`` (tests compare the two every step); one call per physics step instead of
some sixty numpy operations on 4-element arrays.

numba is used because it clearly beats hand-written C here: the kernel stays Python source next
to the numpy reference, and numba caches the compiled code. Without numba the plant falls back to
the numpy path.
"""

from __future__ import annotations

import math

try:
    import numba
except ImportError:  # pragma: no cover - numba is a declared dependency
    numba = None

_TINY = 1e-9


def _apply(axle, pos, lin, ang, fz, k_kappa, k_alpha, mu, v_low, r2, wheel_body, spin_dof,
           xfrc, qvel, qfrc_applied, dof_damping, damping, force_re, force_im, slip_re, slip_im,
           omega):
    """Tyre forces of the four wheels into ``xfrc`` and the implicit spin damping (see plant)."""
    for i in range(4):
        ax, ay = axle[i, 0], axle[i, 1]
        n = math.hypot(ax, ay)
        ex, ey = ay / n, -ax / n  # heading = axle x z
        hz = pos[i, 2]
        vhx, vhy = lin[i, 0], lin[i, 1]
        vcx = vhx - ang[i, 1] * hz  # contact-point velocity v_hub + w x (-hz e_z)
        vcy = vhy + ang[i, 0] * hz
        v_den = max(abs(vhx * ex + vhy * ey), v_low)
        sx = (vcx * ex + vcy * ey) / v_den  # -kappa
        sy = (vcy * ex - vcx * ey) / v_den  # tan(alpha)
        ck = k_kappa[i] * fz[i]
        ca = k_alpha[i] * fz[i]
        dx = -(ck * sx)
        dy = -(ca * sy)
        s = math.hypot(dx, dy)
        z = s / (3.0 * mu * fz[i] + _TINY)
        zc = min(z, 1.0)
        zm = max(z, 1.0)
        g = (zc * (zc * (1.0 / 3.0) - 1.0) + 1.0) / zm
        s_dg = zc * (zc * (2.0 / 3.0) - 1.0) / zm
        cos = dx / (s + _TINY)
        k_tan = g + s_dg * (cos * cos)
        fx, fy = g * dx, g * dy
        fwx = fx * ex - fy * ey
        fwy = fx * ey + fy * ex
        b = wheel_body[i]
        xfrc[b, 0] = fwx
        xfrc[b, 1] = fwy
        xfrc[b, 3] = hz * fwy
        xfrc[b, 4] = -hz * fwx
        dof = spin_dof[i]
        w = qvel[dof]
        new = r2 * ck * k_tan / v_den
        qfrc_applied[dof] = damping[i] * w
        dof_damping[dof] = new
        damping[i] = new
        force_re[i], force_im[i] = fx, fy
        slip_re[i], slip_im[i] = sx, sy
        omega[i] = w


apply = numba.njit(cache=True, nogil=True)(_apply) if numba is not None else None
"""The compiled kernel (None without numba)."""
