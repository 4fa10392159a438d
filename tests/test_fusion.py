"""Fuzzy fusion module (method.md section 4, eqs 17-19, Table 2)."""

import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pfr_mujoco.planning.fields import FieldParams, stability_field
from pfr_mujoco.planning.fusion import RULE_TABLE, SET_NAMES, FuzzyFusion, fusion_weight

P = FieldParams()
US_MAX = stability_field(1.0, P)  # 4.3402778 with the defaults
TC_MAX = P.tc_max

# Table 2 of method.md, copied literally (rows: t_c set, columns: U_s set)
METHOD_TABLE = """
| NB | ZO | PS | PS | PM | PM | PB | PB |
| NM | NS | ZO | PS | PS | PM | PM | PB |
| NS | NS | NS | ZO | PS | PS | PM | PM |
| ZO | NM | NS | NS | ZO | PS | PS | PM |
| PS | NM | NM | NS | NS | ZO | PS | PS |
| PM | NB | NM | NM | NS | NS | ZO | PS |
| PB | NB | NB | NM | NM | NS | NS | ZO |
"""

LOOKUP_TOL = 5e-3
"""Bilinear lookup of the raw fuzzy surface (97 x 97 nodes) against skfuzzy [-] (measured 4.3e-3
on 20000 random points: the min of two memberships kinks across the cells)."""
MONOTONE_TOL = 1e-2
"""Monotone lookup (the default behind fusion_weight) against skfuzzy [-] (measured 8.6e-3)."""
REVERSAL_TOL = 0.016
"""Largest increase of the raw Mamdani surface along t_c (decrease along U_s) [-]."""

finite = functools.partial(st.floats, allow_nan=False, allow_infinity=False)
t_cs = finite(min_value=-1.0, max_value=8.0)
u_ss = finite(min_value=-1.0, max_value=8.0)


@functools.cache
def fusion(monotone: bool = True) -> FuzzyFusion:
    return FuzzyFusion(P, monotone=monotone)


def test_rule_table_matches_method_md_cell_by_cell():
    rows = [line.strip("| ").split(" | ") for line in METHOD_TABLE.strip().splitlines()]
    assert [r[0] for r in rows] == list(SET_NAMES)
    for i, row in enumerate(rows):
        for j, name in enumerate(row[1:]):
            assert RULE_TABLE[i][j] == name, (SET_NAMES[i], SET_NAMES[j])


def test_golden_values_at_set_vertices():
    # at a vertex pair exactly one rule fires with strength 1, so c0* is the centroid of one set:
    # PB (right half-triangle on [8/3, 4]): 4 - (4/3)/3 = 32/9 -> c0 = (32/9 + 4)/8 = 17/18
    # ZO: 0 -> 1/2;  PM (full triangle): 8/3 -> (8/3 + 4)/8 = 5/6;  NB: -32/9 -> 1/18
    ff = fusion()
    cases = [((0.0, US_MAX), 17 / 18),  # t_c NB, U_s PB -> PB
             ((TC_MAX / 2, US_MAX / 2), 0.5),  # ZO, ZO -> ZO
             ((0.0, US_MAX / 2), 5 / 6),  # NB, ZO -> round(1.5) = 2 = PM
             ((TC_MAX, 0.0), 1 / 18)]  # PB, NB -> NB
    for (t_c, u_s), c0 in cases:
        assert ff.evaluate_skfuzzy(t_c, u_s) == pytest.approx(c0, abs=1e-12)
        assert fusion_weight(t_c, u_s) == pytest.approx(c0, abs=1e-9)


def test_inputs_scaled_and_clipped():
    ff = fusion()
    xt, xu = ff.scale_inputs([-1.0, 0.0, 2.5, 5.0, 9.0, np.nan], [-1, 0, US_MAX / 2, US_MAX, 99,
                                                                  np.nan])
    assert xt == pytest.approx([-4, -4, 0, 4, 4, 4])
    assert xu == pytest.approx([-4, -4, 0, 4, 4, -4])


@settings(max_examples=300, deadline=None)
@given(t_c=t_cs, u_s=u_ss)
def test_c0_in_unit_interval(t_c, u_s):
    c0 = fusion_weight(t_c, u_s)
    assert isinstance(c0, float) and 0.0 <= c0 <= 1.0


@settings(max_examples=300, deadline=None)
@given(t1=t_cs, t2=t_cs, u1=u_ss, u2=u_ss)
def test_c0_monotone(t1, t2, u1, u2):
    (t1, t2), (u1, u2) = sorted((t1, t2)), sorted((u1, u2))
    ulp = 1e-12  # the monotone table is interpolated bilinearly: rounding may move c0 by 1 ulp
    assert fusion_weight(t2, u1) <= fusion_weight(t1, u1) + ulp  # non-increasing in t_c
    assert fusion_weight(t1, u2) >= fusion_weight(t1, u1) - ulp  # non-decreasing in U_s


def test_raw_mamdani_surface_is_monotone_within_bound():
    # max aggregation makes the raw surface dip by up to 0.015 (see FuzzyFusion); bound it here so
    # a change to the sets or rules that worsens it is caught
    s = fusion().surface_raw
    rev_t = max((s[i + 1:] - s[i]).max() for i in range(len(s) - 1))
    rev_u = max((s[:, [j]] - s[:, j + 1:]).max() for j in range(len(s) - 1))
    assert 0.0 <= max(rev_t, rev_u) <= REVERSAL_TOL
    assert np.all(np.diff(fusion().surface, axis=0) <= 0)
    assert np.all(np.diff(fusion().surface, axis=1) >= 0)


def test_lookup_agrees_with_skfuzzy():
    rng = np.random.default_rng(5)
    t = rng.uniform(-0.5, TC_MAX + 0.5, 300)
    u = rng.uniform(-0.5, US_MAX * 1.1, 300)
    ref = np.array([fusion().evaluate_skfuzzy(a, b) for a, b in zip(t, u, strict=True)])
    # the vectorised direct evaluation is the skfuzzy one up to rounding ...
    assert np.abs(fusion().evaluate_direct(t, u) - ref).max() <= 1e-12
    assert np.abs(fusion(monotone=False)(t, u) - ref).max() <= LOOKUP_TOL
    assert np.abs(fusion()(t, u) - ref).max() <= MONOTONE_TOL
    # ... so it stands in for skfuzzy on a denser sample
    t, u = rng.uniform(0, TC_MAX, 20000), rng.uniform(0, US_MAX, 20000)
    ref = fusion().evaluate_direct(t, u)
    assert np.abs(fusion(monotone=False)(t, u) - ref).max() <= LOOKUP_TOL
    assert np.abs(fusion()(t, u) - ref).max() <= MONOTONE_TOL
    # scalar fast path equals the vectorised lookup
    scalar = np.array([fusion()(a, b) for a, b in zip(t[:50], u[:50], strict=True)])
    assert np.abs(scalar - fusion()(t[:50], u[:50])).max() <= 1e-14


@settings(max_examples=25, deadline=None)
@given(t_c=finite(min_value=0, max_value=TC_MAX), u_s=finite(min_value=0, max_value=US_MAX))
def test_surface_antisymmetry(t_c, u_s):
    # Table 2 is antisymmetric (c0*(i, j) = -c0*(-i, -j)) and the sets are symmetric, so
    # c0(t, u) = 1 - c0(mirror t, mirror u)
    ff = fusion()
    c0 = ff.evaluate_skfuzzy(t_c, u_s)
    assert c0 == pytest.approx(1.0 - ff.evaluate_skfuzzy(TC_MAX - t_c, US_MAX - u_s), abs=1e-9)


def test_deterministic_and_vectorised():
    t = np.linspace(0, 5, 12).reshape(3, 4)
    a = fusion_weight(t, 2.0)
    b = FuzzyFusion(P)(t, 2.0)
    assert a.shape == (3, 4) and np.array_equal(a, b)
    assert fusion_weight(1.3, 2.0) == fusion_weight(1.3, 2.0)
    assert fusion_weight(1.3, 2.0, us_max=2 * US_MAX) == pytest.approx(
        fusion_weight(1.3, 1.0), abs=1e-12)  # only the ratio U_s / us_max matters
    assert math.isfinite(fusion_weight(np.nan, np.nan))


def test_urgency_raises_c0():
    # imminent collision and a stressed car weigh the stability field more than a distant threat
    assert fusion_weight(0.5, 0.8 * US_MAX) > 0.8 > 0.2 > fusion_weight(4.5, 0.1 * US_MAX)


@pytest.mark.parametrize("kwargs, match", [
    ({"us_max": 0.0}, "fusion.us_max"),
    ({"us_max": -1.0}, "fusion.us_max"),
    ({"lookup_points": 50}, "fusion.lookup_points"),
    ({"universe_points": 600}, "fusion.universe_points"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FuzzyFusion(P, **kwargs)
    with pytest.raises(ValueError, match="fields.tc_max"):
        FuzzyFusion(FieldParams(tc_max=-1.0))
