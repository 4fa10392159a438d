"""Adaptive fusion weight c0 from a Mamdani fuzzy system (method.md section 4, eqs 17-19).

Inputs: time to collision t_c [s] and the stability potential U_s [-], each clipped to its range
(t_c in [0, tc_max], U_s in [0, U_s(rho = 1)]) and scaled linearly to [-4, 4] (eqs 17-18). Seven
triangular sets NB..PB centred at -4, -8/3, ..., 4 with half-width 4/3 (trapezoidal shoulders at
both ends) on inputs and output; rule ``c0*(i, j) = round_half_away((j - i) / 2)`` clipped to
[-3, 3] (Table 2); AND = min, implication = min (clip), aggregation = max, centroid; then
``c0 = (c0* + 4) / 8`` (eq 19).

:meth:`FuzzyFusion.evaluate_skfuzzy` is the reference, built from scikit-fuzzy's membership and
defuzzification functions. The fast path is a bilinear lookup of the same surface precomputed on a
grid whose nodes contain every set vertex; ``tests/test_fusion.py`` bounds its error against the
reference.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import skfuzzy as fuzz

from .fields import FieldParams, stability_field

SET_NAMES = ("NB", "NM", "NS", "ZO", "PS", "PM", "PB")
SET_CENTRES = tuple(-4.0 + 4.0 * k / 3.0 for k in range(7))
"""Centres of the seven sets on the scaled universe [-4, 4]."""
HALF_WIDTH = 4.0 / 3.0
"""Half-width of every triangular set on the scaled universe."""


def _round_half_away(x: float) -> int:
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


RULE_INDEX = tuple(
    tuple(min(3, max(-3, _round_half_away((j - i) / 2))) + 3 for j in range(-3, 4))
    for i in range(-3, 4)
)
"""Output set index (0 = NB ... 6 = PB) of rule (t_c set i, U_s set j)."""
RULE_TABLE = tuple(tuple(SET_NAMES[k] for k in row) for row in RULE_INDEX)
"""Table 2: RULE_TABLE[i][j] is the c0* set for t_c set i and U_s set j (NB..PB each)."""


def membership_functions(universe: np.ndarray) -> np.ndarray:
    """The seven sets NB..PB sampled on ``universe``, shape (7, len(universe))."""
    hw = HALF_WIDTH
    mfs = [fuzz.trapmf(universe, [-4 - 2 * hw, -4 - hw, -4.0, -4 + hw])]
    mfs += [fuzz.trimf(universe, [c - hw, c, c + hw]) for c in SET_CENTRES[1:-1]]
    mfs.append(fuzz.trapmf(universe, [4 - hw, 4.0, 4 + hw, 4 + 2 * hw]))
    return np.array(mfs)


def _centroid_rows(x: np.ndarray, mfx: np.ndarray) -> np.ndarray:
    """Row-wise centroid of piecewise-linear memberships; the formula of ``skfuzzy.centroid``."""
    dx = np.diff(x)
    y1, y2 = mfx[..., :-1], mfx[..., 1:]
    area = 0.5 * dx * (y1 + y2)
    moment = x[:-1] * area + dx**2 * (y1 + 2.0 * y2) / 6.0
    return moment.sum(axis=-1) / np.fmax(area.sum(axis=-1), np.finfo(float).eps)


def _monotone(s: np.ndarray) -> np.ndarray:
    """Nearby node values non-increasing along axis 0 and non-decreasing along axis 1."""
    down = 0.5 * (np.minimum.accumulate(s, axis=0)
                  + np.maximum.accumulate(s[::-1], axis=0)[::-1])
    # both running extremes of a column-wise non-increasing array stay non-increasing in axis 0
    return 0.5 * (np.maximum.accumulate(down, axis=1)
                  + np.minimum.accumulate(down[:, ::-1], axis=1)[:, ::-1])


class FuzzyFusion:
    """The fuzzy fusion module: (t_c, U_s) -> c0 in [0, 1].

    Args:
        params: field parameters (tc_max and the stability field that sets U_s(rho = 1)).
        us_max: upper end of the U_s input range [-]; default ``stability_field(1, params)``.
        universe_points: samples of the scaled universe [-4, 4] for the skfuzzy evaluation;
            (universe_points - 1) must be a multiple of 6.
        lookup_points: nodes per axis of the lookup surface; (lookup_points - 1) must be a
            multiple of 6 so that every set vertex is a node.
        use_lookup: if False, :meth:`__call__` evaluates the fuzzy system directly.
        monotone: project the lookup surface onto monotone node values (see below).

    The Mamdani surface of Table 2 is monotone only approximately: with max aggregation, two rules
    that conclude the same set let its strength rise again between two input sets, so c0 can
    increase with t_c (or fall with U_s) by up to 0.015 (measured on a 241 x 241 grid). With
    ``monotone=True`` (default) each node value is replaced by the mean of the running min and the
    reverse running max along t_c, then the same (max/min) along U_s; this keeps the nodes within
    half a reversal of the skfuzzy surface and makes the bilinear lookup exactly non-increasing in
    t_c and non-decreasing in U_s.
    """

    def __init__(self, params: FieldParams | None = None, *, us_max: float | None = None,
                 universe_points: int = 601, lookup_points: int = 97,
                 use_lookup: bool = True, monotone: bool = True) -> None:
        params = params or FieldParams()
        params.validate()
        self.tc_max = float(params.tc_max)
        self.us_max = float(stability_field(1.0, params) if us_max is None else us_max)
        if not (math.isfinite(self.us_max) and self.us_max > 0):
            raise ValueError(f"fusion.us_max must be > 0, got {us_max!r}")
        for name, count in (("universe_points", universe_points),
                            ("lookup_points", lookup_points)):
            if count < 7 or (count - 1) % 6:  # every set vertex must be a sample
                raise ValueError(f"fusion.{name} - 1 must be a multiple of 6, got {count!r}")
        self.universe = np.linspace(-4.0, 4.0, universe_points)
        self.mfs = membership_functions(self.universe)
        self.use_lookup = use_lookup
        self.nodes = np.linspace(-4.0, 4.0, lookup_points)
        nt, nu = np.meshgrid(self.nodes, self.nodes, indexing="ij")
        self.surface_raw = self._evaluate_scaled(nt.ravel(), nu.ravel()).reshape(nt.shape)
        """c0 of the fuzzy system at the nodes, indexed [i_tc, i_us] (scaled inputs)."""
        self.surface = _monotone(self.surface_raw) if monotone else self.surface_raw
        """The node values the lookup interpolates."""
        self._rows = self.surface.tolist()

    # ---- scaling (eqs 17-18) -------------------------------------------------------------
    def scale_inputs(self, t_c, U_s):
        """Clip and scale to [-4, 4]; NaN t_c counts as tc_max and NaN U_s as 0."""
        t = np.nan_to_num(np.asarray(t_c, dtype=float), nan=self.tc_max)
        u = np.nan_to_num(np.asarray(U_s, dtype=float), nan=0.0)
        return (8.0 * np.clip(t, 0.0, self.tc_max) / self.tc_max - 4.0,
                8.0 * np.clip(u, 0.0, self.us_max) / self.us_max - 4.0)

    # ---- the fuzzy system --------------------------------------------------------------------
    def evaluate_skfuzzy(self, t_c: float, U_s: float) -> float:
        """Reference evaluation of one point with scikit-fuzzy (interp_membership, defuzz)."""
        xt, xu = (float(a) for a in self.scale_inputs(t_c, U_s))
        mu_t = [fuzz.interp_membership(self.universe, mf, xt) for mf in self.mfs]
        mu_u = [fuzz.interp_membership(self.universe, mf, xu) for mf in self.mfs]
        agg = np.zeros_like(self.universe)
        for i in range(7):
            for j in range(7):
                w = np.fmin(mu_t[i], mu_u[j])  # AND = min
                if w > 0:
                    agg = np.fmax(agg, np.fmin(w, self.mfs[RULE_INDEX[i][j]]))  # clip, max
        c0_star = fuzz.defuzz(self.universe, agg, "centroid")
        return float((c0_star + 4.0) / 8.0)

    def _evaluate_scaled(self, xt: np.ndarray, xu: np.ndarray) -> np.ndarray:
        """The same system vectorised over points (scaled inputs, 1-D arrays)."""
        mu_t = np.stack([np.interp(xt, self.universe, mf) for mf in self.mfs], axis=-1)
        mu_u = np.stack([np.interp(xu, self.universe, mf) for mf in self.mfs], axis=-1)
        fire = np.fmin(mu_t[:, :, None], mu_u[:, None, :])  # (n, 7, 7)
        idx = np.array(RULE_INDEX)
        strength = np.stack([np.where(idx == k, fire, 0.0).max(axis=(1, 2)) for k in range(7)],
                            axis=-1)  # (n, 7): max over the rules that conclude set k
        out = np.empty(len(xt))
        for lo in range(0, len(xt), 2048):  # chunks bound the (n, 7, N) temporary
            s = strength[lo:lo + 2048]
            agg = np.fmin(s[:, :, None], self.mfs[None, :, :]).max(axis=1)
            out[lo:lo + 2048] = _centroid_rows(self.universe, agg)
        return (out + 4.0) / 8.0

    def evaluate_direct(self, t_c, U_s):
        """Direct (vectorised, no lookup) evaluation; same shapes as :meth:`__call__`."""
        xt, xu = np.broadcast_arrays(*self.scale_inputs(t_c, U_s))
        out = self._evaluate_scaled(xt.ravel(), xu.ravel()).reshape(xt.shape)
        return out if out.ndim else float(out)

    def lookup(self, t_c, U_s):
        """Bilinear interpolation of the precomputed surface; same shapes as :meth:`__call__`."""
        if np.ndim(t_c) == 0 and np.ndim(U_s) == 0:
            return self._lookup_scalar(float(t_c), float(U_s))
        xt, xu = np.broadcast_arrays(*self.scale_inputs(t_c, U_s))
        m = len(self.nodes) - 1
        ut, uu = (xt + 4.0) * (m / 8.0), (xu + 4.0) * (m / 8.0)
        i = np.minimum(ut.astype(int), m - 1)
        j = np.minimum(uu.astype(int), m - 1)
        ft, fu = ut - i, uu - j
        s = self.surface
        return ((1 - ft) * ((1 - fu) * s[i, j] + fu * s[i, j + 1])
                + ft * ((1 - fu) * s[i + 1, j] + fu * s[i + 1, j + 1]))

    def _lookup_scalar(self, t_c: float, U_s: float) -> float:
        # plain-float path: the planner calls this once per step
        t = self.tc_max if math.isnan(t_c) else min(max(t_c, 0.0), self.tc_max)
        u = 0.0 if math.isnan(U_s) else min(max(U_s, 0.0), self.us_max)
        m = len(self.nodes) - 1
        ut, uu = t / self.tc_max * m, u / self.us_max * m
        i, j = min(int(ut), m - 1), min(int(uu), m - 1)
        ft, fu = ut - i, uu - j
        r0, r1 = self._rows[i], self._rows[i + 1]
        return ((1 - ft) * ((1 - fu) * r0[j] + fu * r0[j + 1])
                + ft * ((1 - fu) * r1[j] + fu * r1[j + 1]))

    def __call__(self, t_c, U_s):
        """c0 in [0, 1] for t_c [s] and U_s [-] (scalars -> float, arrays broadcast)."""
        return self.lookup(t_c, U_s) if self.use_lookup else self.evaluate_direct(t_c, U_s)


_DEFAULT_PARAMS = FieldParams()


@functools.lru_cache(maxsize=16)
def _fusion(params: FieldParams, us_max: float | None) -> FuzzyFusion:
    return FuzzyFusion(params, us_max=us_max)


def fusion_weight(t_c, U_s, *, params: FieldParams | None = None,
                  us_max: float | None = None):
    """Fusion weight c0 in [0, 1] (eqs 17-19), non-increasing in t_c, non-decreasing in U_s.

    Args:
        t_c: time to collision [s], clipped to [0, params.tc_max]; NaN counts as tc_max.
        U_s: stability potential [-], clipped to [0, us_max]; NaN counts as 0.
        params: field parameters (default :class:`FieldParams`).
        us_max: top of the U_s range [-]; default U_s(rho = 1) of ``params``.

    Returns:
        c0, a float for scalar inputs, else an array of the broadcast shape. Deterministic; uses
        the cached monotone lookup surface of :class:`FuzzyFusion` (built once per parameter set,
        about 0.7 s; then microseconds per scalar call), within 0.01 of the skfuzzy evaluation.
    """
    return _fusion(params or _DEFAULT_PARAMS, None if us_max is None else float(us_max))(t_c, U_s)
