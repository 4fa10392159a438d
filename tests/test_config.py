"""Scenario files: strict typed loading, every problem reported, overrides, dump round trip, and
the up-front feasibility flag."""

import dataclasses
import json
import math
import re
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pfr_mujoco import config_schema
from pfr_mujoco.config import (
    CheckParams,
    EgoParams,
    LaneChange,
    ObstacleParams,
    PerceptionParams,
    RoadParams,
    Scenario,
    ScenarioError,
    SimParams,
    SpeedChange,
    apply_overrides,
    dump_scenario,
    feasibility,
    load_scenario,
    loads_scenario,
    scenario_to_dict,
)
from pfr_mujoco.config_schema import FieldError, from_dict, param, toml_value
from pfr_mujoco.vehicle import ParameterError, VehicleParams

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"

MINIMAL = 'format_version = 1\nname = "t"\n'

VALID = """\
format_version = 1
name = "valid"
description = "a \\"quoted\\" description\\nover two lines, with ü"
reconstructed = true
seed = 7
mu = 0.85

[road]
lane_width = 3.5
n_lanes = 2

[ego]
speed = 20.0

[obstacle]
x0 = 160.0
y0 = 0.0
speed = -5.0

[obstacle.lane_change]
start_time = 6.0
duration = 3.0
target_y = 3.5

[obstacle.speed_change]
start_time = 1.0
duration = 2.0
target_speed = -2.0

[perception]
trigger_distance = 35.0
position_noise_std = 0.1

[sim]
duration = 10.4

[checks]
safe_distance = 2.0

[vehicle]
mass = 1600.0

[vehicle.tyre]
law = "linear"
"""


def _with(extra: str) -> str:
    return MINIMAL + extra


# ---- bad scenarios: one problem each, with the message fragment --------------------------------

BAD = [
    ("unknown top-level key", _with("foo = 1\n"), r"^foo: unknown key"),
    ("unknown nested key", _with("[ego]\nspeeed = 1.0\n"),
     r"ego\.speeed: unknown key \(did you mean 'speed'\?\)"),
    ("unknown section", _with("[egoo]\nspeed = 1.0\n"), r"egoo: unknown key"),
    ("string for float", _with("[ego]\nspeed = \"fast\"\n"),
     r"ego\.speed: expected a number, got string 'fast'"),
    ("bool for float", _with("mu = true\n"), r"mu: expected a number, got boolean true"),
    ("bool for int", _with("seed = false\n"), r"seed: expected an integer, got boolean false"),
    ("float for int", _with("seed = 1.5\n"), r"seed: expected an integer, got float 1\.5"),
    ("int for string", _with("description = 3\n"), r"description: expected a string"),
    ("string for bool", _with("reconstructed = \"yes\"\n"), r"reconstructed: expected a boolean"),
    ("date for string", 'format_version = 1\nname = 1979-05-27\n', r"name: expected a string"),
    ("number for table", _with("ego = 5\n"), r"ego: expected a table, got integer 5"),
    ("array for table", _with("[obstacle]\nlane_change = [1, 2]\n"),
     r"obstacle\.lane_change: expected a table, got an array"),
    ("NaN", _with("mu = nan\n"), r"mu: must be finite, got nan"),
    ("inf", _with("[ego]\nspeed = inf\n"), r"ego\.speed: must be finite, got inf"),
    ("-inf", _with("[obstacle]\nspeed = -inf\n"), r"obstacle\.speed: must be finite, got -inf"),
    ("huge int", _with("mu = " + "9" * 400 + "\n"), r"mu: number out of range"),
    ("mu zero", _with("mu = 0\n"), r"mu: must be in \(0, 2\], got 0\.0"),
    ("mu negative", _with("mu = -0.3\n"), r"mu: must be in \(0, 2\], got -0\.3"),
    ("mu above 2", _with("mu = 2.5\n"), r"mu: must be in \(0, 2\], got 2\.5"),
    ("negative ego speed", _with("[ego]\nspeed = -1\n"), r"ego\.speed: must be >= 0, got -1\.0"),
    ("negative seed", _with("seed = -1\n"), r"seed: must be in \[0, 9223372036854775808\), got -1"),
    ("physics_dt zero", _with("[sim]\nphysics_dt = 0.0\n"),
     r"sim\.physics_dt: must be in \(0, 0\.005\]"),
    ("physics_dt negative", _with("[sim]\nphysics_dt = -0.001\n"), r"sim\.physics_dt: must be in"),
    ("physics_dt above 5 ms", _with("[sim]\nphysics_dt = 0.006\n"),
     r"sim\.physics_dt: must be in \(0, 0\.005\], got 0\.006"),
    ("tracker_dt not a multiple", _with("[sim]\ntracker_dt = 0.0515\n"),
     r"sim\.tracker_dt: 0\.0515 is not a multiple of sim\.physics_dt 0\.001"),
    ("tracker_dt below physics_dt", _with("[sim]\ntracker_dt = 0.0005\n"),
     r"sim\.tracker_dt: 0\.0005 is not a multiple of sim\.physics_dt"),
    ("planner_dt not a multiple", _with("[sim]\ntracker_dt = 0.03\n"),
     r"^sim\.planner_dt: 0\.1 is not a multiple of sim\.tracker_dt 0\.03$"),
    ("trigger distance zero", _with("[perception]\ntrigger_distance = 0\n"),
     r"perception\.trigger_distance: must be > 0, got 0\.0"),
    ("negative noise", _with("[perception]\nvelocity_noise_std = -0.1\n"),
     r"perception\.velocity_noise_std: must be >= 0"),
    ("duration zero", _with("[sim]\nduration = 0\n"), r"sim\.duration: must be > 0"),
    ("duration negative", _with("[sim]\nduration = -3.0\n"), r"sim\.duration: must be > 0"),
    ("narrow lane", _with("[road]\nlane_width = 2.0\n"),
     r"road\.lane_width: 2\.0 m is narrower than the vehicle width 1\.85 m \+ 0\.2 m"),
    ("no lanes", _with("[road]\nn_lanes = 0\n"), r"road\.n_lanes: must be >= 1"),
    ("obstacle overlaps ego", _with("[obstacle]\nx0 = 3.0\n"),
     r"obstacle\.x0: obstacle starts inside the ego vehicle"),
    ("obstacle overlaps ego from behind", _with("[obstacle]\nx0 = -4.0\ny0 = 0.5\n"),
     r"obstacle\.x0: obstacle starts inside the ego vehicle"),
    ("ego off the road", _with("[ego]\ny0 = -2.0\n"), r"ego\.y0: the ego body .* off the road"),
    ("road too short", _with("[road]\nlength = 100.0\n"),
     r"sim\.duration: at ego\.speed 15 m/s the ego drives 225 m in 15 s, past the road end"),
    ("zero obstacle width", _with("[obstacle]\nwidth = 0.0\n"), r"obstacle\.width: must be > 0"),
    ("obstacle kind", _with("[obstacle]\nkind = \"pedestrian\"\n"),
     r"obstacle\.kind: must be one of 'vehicle', got 'pedestrian'"),
    ("lane change incomplete", _with("[obstacle.lane_change]\nstart_time = 1.0\n"),
     r"obstacle\.lane_change\.duration: missing"),
    ("lane change zero duration",
     _with("[obstacle.lane_change]\nstart_time = 1.0\nduration = 0.0\ntarget_y = 3.5\n"),
     r"obstacle\.lane_change\.duration: must be > 0"),
    ("speed change negative start",
     _with("[obstacle.speed_change]\nstart_time = -1.0\nduration = 1.0\ntarget_speed = 0\n"),
     r"obstacle\.speed_change\.start_time: must be >= 0"),
    ("vehicle mass", _with("[vehicle]\nmass = -1700.0\n"),
     r"vehicle\.mass: must be a finite number > 0, got -1700\.0"),
    ("vehicle cross-field", _with("[vehicle]\nwheel_mass = 500.0\n"),
     r"vehicle\.wheel_mass: four unsprung masses"),
    ("tyre law", _with("[vehicle.tyre]\nlaw = \"magic\"\n"), r"vehicle\.tyre\.law: must be one of"),
    ("format_version missing", 'name = "t"\n', r"^format_version: missing$"),
    ("format_version wrong", 'format_version = 2\nname = "t"\n',
     r"format_version: must be one of 1, got 2"),
    ("format_version as float", 'format_version = 1.0\nname = "t"\n',
     r"format_version: expected an integer"),
    ("name missing", "format_version = 1\n", r"^name: missing$"),
    ("TOML syntax error", _with("[ego]\nspeed = = 3\n"), r"^<string>: invalid TOML: .*line 4"),
    ("duplicate key", _with("mu = 0.5\nmu = 0.6\n"), r"<string>: invalid TOML"),
]


@pytest.mark.parametrize(("text", "pattern"), [c[1:] for c in BAD], ids=[c[0] for c in BAD])
def test_bad_scenario_is_rejected_naming_the_field(text, pattern):
    with pytest.raises(ScenarioError, match=re.compile(pattern, re.M)):
        loads_scenario(text)


def test_every_problem_is_reported_together():
    text = _with(
        "mu = -1\nfoo = 2\n[ego]\nspeed = -3\n[sim]\nphysics_dt = 0.01\nduration = 0\n"
        "[obstacle]\nx0 = 1.0\n[vehicle]\nmass = 0.0\n[perception]\ntrigger_distance = -5\n"
    )
    with pytest.raises(ScenarioError) as info:
        loads_scenario(text)
    paths = [e.path for e in info.value.errors]
    assert set(paths) == {"mu", "foo", "ego.speed", "sim.physics_dt", "sim.duration",
                          "obstacle.x0", "vehicle.mass", "perception.trigger_distance"}
    assert str(info.value).splitlines() == [f"{e.path}: {e.message}" for e in info.value.errors]
    assert isinstance(info.value, ValueError)


def test_type_errors_in_different_sections_are_reported_together():
    text = _with('mu = "high"\n[ego]\nspeed = true\n[sim]\nplanner_dt = nan\n[road]\nbogus = 1\n')
    with pytest.raises(ScenarioError) as info:
        loads_scenario(text)
    assert [e.path for e in info.value.errors] == ["mu", "road.bogus", "ego.speed",
                                                   "sim.planner_dt"]


def test_minimal_file_takes_documented_defaults():
    s = loads_scenario(MINIMAL)
    assert s == Scenario(name="t")
    assert (s.mu, s.seed, s.road.lane_width, s.road.n_lanes, s.road.length) == (0.85, 0, 3.5, 2,
                                                                                  400.0)
    assert (s.sim.physics_dt, s.sim.tracker_dt, s.sim.planner_dt) == (0.001, 0.05, 0.1)
    assert (s.checks.safe_distance, s.checks.rho_limit) == (2.0, 1.0)
    assert (s.obstacle.length, s.obstacle.width, s.obstacle.kind) == (4.8, 1.85, "vehicle")
    assert s.obstacle.lane_change is None and s.obstacle.speed_change is None
    assert s.sim.physics_steps_per_tracker == 50 and s.sim.tracker_steps_per_planner == 2


def test_int_is_accepted_for_float_and_stored_as_float():
    s = loads_scenario(_with("mu = 1\n[ego]\nspeed = 25\n"))
    assert s.mu == 1.0 and type(s.mu) is float and type(s.ego.speed) is float


def test_loading_does_not_rewrite_values():
    s = loads_scenario(VALID)
    assert s.obstacle.lane_change == LaneChange(start_time=6.0, duration=3.0, target_y=3.5)
    assert s.obstacle.speed_change == SpeedChange(start_time=1.0, duration=2.0, target_speed=-2.0)
    assert s.vehicle.mass == 1600.0 and s.vehicle.tyre.law == "linear"
    assert s.description == 'a "quoted" description\nover two lines, with ü'
    assert s.sim.duration == 10.4 and s.perception.position_noise_std == 0.1


def test_scenario_objects_are_frozen():
    s = loads_scenario(MINIMAL)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.mu = 0.3  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.ego.speed = 1.0  # type: ignore[misc]


def test_my_sections_document_every_field_with_a_unit():
    for cls in (Scenario, RoadParams, EgoParams, LaneChange, SpeedChange, ObstacleParams,
                PerceptionParams, SimParams, CheckParams):
        docs = config_schema.field_docs(cls)
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(f.type) or f.name in {"road", "ego", "obstacle",
                                                             "perception", "sim", "checks",
                                                             "vehicle", "lane_change",
                                                             "speed_change"}:
                continue
            assert f.name in docs, f"{cls.__name__}.{f.name} has no docstring"
            assert re.search(r"\[[^\]]+\]\.?$", docs[f.name]), f"{cls.__name__}.{f.name}: unit"


# ---- files: read errors, and every shipped scenario -----------------------------------------

def test_missing_file_names_the_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(ScenarioError, match="cannot read") as info:
        load_scenario(path)
    assert info.value.errors[0].path == str(path)


def test_directory_and_non_utf8_files_are_scenario_errors(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path)
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(MINIMAL.encode() + b'description = "caf\xe9"\n')
    with pytest.raises(ScenarioError, match="not UTF-8"):
        load_scenario(bad)


def test_syntax_error_in_file_names_the_file_and_line(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text(MINIMAL + "[sim\nduration = 3\n")
    with pytest.raises(ScenarioError, match=r"broken\.toml: invalid TOML: .*line 3") as info:
        load_scenario(path)
    assert info.value.errors[0].path == str(path)


SCENARIO_FILES = sorted(SCENARIOS.glob("*.toml"))


def test_the_shipped_scenarios_exist():
    names = {p.stem for p in SCENARIO_FILES}
    assert {"paper_test1", "paper_test2", "paper_test3", "iso3888_2",
            "paper_test2_low_mu"} <= names


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=[p.name for p in SCENARIO_FILES])
def test_every_scenario_file_loads_and_round_trips(path):
    s = load_scenario(path)
    assert s.name == path.stem
    assert loads_scenario(dump_scenario(s)) == s
    assert loads_scenario(dump_scenario(s, comments=False)) == s


PAPER = {1: (15.0, 5.0, 50.0), 2: (20.0, -5.0, 35.0), 3: (25.0, -10.0, 30.0)}


@pytest.mark.parametrize("n", sorted(PAPER))
def test_paper_scenarios_match_method_table(n):
    s = load_scenario(SCENARIOS / f"paper_test{n}.toml")
    v, v_obs, d_t = PAPER[n]
    assert (s.ego.speed, s.obstacle.speed, s.perception.trigger_distance) == (v, v_obs, d_t)
    assert s.reconstructed and s.mu == 0.85 and s.checks.safe_distance == 2.0
    assert s.obstacle.y0 == s.ego.y0 == 0.0  # obstacle in the ego lane
    closing = v - v_obs
    t_detect = (s.obstacle.x0 - s.ego.x0 - d_t) / closing
    assert t_detect == pytest.approx(5.0, abs=0.1)
    assert s.sim.duration >= t_detect + d_t / closing + 4.0 - 1e-9
    assert "RECONSTRUCTED" in (SCENARIOS / f"paper_test{n}.toml").read_text()


def test_low_mu_variant_is_test2_with_mu_0_4():
    base = load_scenario(SCENARIOS / "paper_test2.toml")
    low = load_scenario(SCENARIOS / "paper_test2_low_mu.toml")
    assert low.mu == 0.4
    assert dataclasses.replace(low, mu=base.mu, name=base.name,
                               description=base.description) == base


def test_iso_scenario_is_a_stopped_vehicle_in_lane():
    s = load_scenario(SCENARIOS / "iso3888_2.toml")
    assert s.obstacle.speed == 0.0 and s.obstacle.y0 == 0.0
    assert s.ego.speed == pytest.approx(80 / 3.6, abs=1e-3)
    assert feasibility(s) == []


# ---- dump / scenario_to_dict ---------------------------------------------------------------

def test_dump_round_trip_with_optional_sections_and_odd_strings():
    s = loads_scenario(VALID)
    text = dump_scenario(s)
    assert "[obstacle.lane_change]" in text and "[vehicle.tyre]" in text
    assert loads_scenario(text) == s
    s2 = dataclasses.replace(s, description="tab\t, nul\x00, del\x7f, bs\\, \U0001F697",
                             obstacle=dataclasses.replace(s.obstacle, lane_change=None))
    assert loads_scenario(dump_scenario(s2)) == s2


def test_scenario_to_dict_is_json_and_complete():
    s = loads_scenario(VALID)
    d = scenario_to_dict(s)
    assert json.loads(json.dumps(d)) == d
    assert d["obstacle"]["lane_change"]["target_y"] == 3.5
    assert d["vehicle"]["tyre"]["law"] == "linear" and d["mu"] == 0.85
    assert scenario_to_dict(loads_scenario(MINIMAL))["obstacle"]["speed_change"] is None


# ---- overrides ----------------------------------------------------------------------------

def test_overrides_are_parsed_as_toml_values_on_a_copy():
    raw = {"format_version": 1, "name": "t", "ego": {"speed": 10.0}}
    out = apply_overrides(raw, ["ego.speed=25", "mu=0.4", "reconstructed=true",
                                'description="a b"', "name=plain_word", "obstacle.y0 = -1"])
    assert out["ego"]["speed"] == 25 and type(out["ego"]["speed"]) is int
    assert out["mu"] == 0.4 and out["reconstructed"] is True
    assert out["description"] == "a b" and out["name"] == "plain_word"
    assert out["obstacle"] == {"y0": -1}
    assert raw == {"format_version": 1, "name": "t", "ego": {"speed": 10.0}}


def test_overrides_are_validated_like_the_file(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(MINIMAL)
    s = load_scenario(path, ["ego.speed=25", "mu=0.4", "sim.duration=10"])
    assert (s.ego.speed, s.mu, s.sim.duration) == (25.0, 0.4, 10.0)
    with pytest.raises(ScenarioError, match=r"mu: must be in \(0, 2\], got 5\.0"):
        load_scenario(path, ["mu=5"])
    with pytest.raises(ScenarioError, match=r"ego\.speed: expected a number, got string 'fast'"):
        loads_scenario(MINIMAL, ["ego.speed=fast"])


def test_override_can_add_an_optional_section():
    s = loads_scenario(MINIMAL, ["obstacle.lane_change.start_time=6", "obstacle.lane_change."
                                 "duration=3", "obstacle.lane_change.target_y=3.5"])
    assert s.obstacle.lane_change == LaneChange(6.0, 3.0, 3.5)


@pytest.mark.parametrize(("override", "pattern"), [
    ("ego.sped=1", r"^ego\.sped: unknown key \(did you mean 'speed'\?\)"),
    ("nosuch=1", r"^nosuch: unknown key"),
    ("mu.x=1", r"^mu\.x: unknown key: mu is not a table"),
    ("vehicle.tyre.lw=1", r"^vehicle\.tyre\.lw: unknown key"),
    ("ego.speed", r"^<override>: 'ego\.speed' is not of the form key=value"),
    ("=3", r"^<override>: '=3' is not of the form key=value"),
])
def test_bad_override_names_the_key(override, pattern):
    with pytest.raises(ScenarioError, match=re.compile(pattern, re.M)):
        loads_scenario(MINIMAL, [override])


def test_bad_overrides_are_reported_together_and_table_clash_is_caught():
    with pytest.raises(ScenarioError) as info:
        apply_overrides({}, ["a=1", "ego.b=2", "mu=0.5"])
    assert [e.path for e in info.value.errors] == ["a", "ego.b"]
    with pytest.raises(ScenarioError, match=r"ego\.speed: cannot set: ego is integer 3"):
        apply_overrides({"ego": 3}, ["ego.speed=1"])


# ---- feasibility ------------------------------------------------------------------------

def test_feasibility_flags_an_obviously_infeasible_scenario():
    # 30 m/s towards a stopped car seen at 10 m: stop 900/(2*0.85*9.81) + 3 = 57.0 m,
    # swerve 30 * sqrt(2 * 1.85 / (0.85 * 9.81)) = 20.0 m (boxes just pass: half widths 0.925 + 0.925).
    s = loads_scenario(_with("[ego]\nspeed = 30\n[obstacle]\nx0 = 60\nspeed = 0\n"
                             "[perception]\ntrigger_distance = 10\n[sim]\nduration = 5\n"))
    assert feasibility(s) == [
        "perception.trigger_distance: 10 m is shorter than the friction-limited swerve distance "
        "20.0 m and stop distance 57.0 m: no planner can avoid this obstacle"]
    assert feasibility(s, s.vehicle) == feasibility(s)


def test_feasibility_uses_the_initial_gap_when_it_is_shorter():
    s = loads_scenario(_with("[ego]\nspeed = 30\n[obstacle]\nx0 = 8\nspeed = 0\n"
                             "[perception]\ntrigger_distance = 50\n[sim]\nduration = 5\n"))
    assert feasibility(s)[0].startswith("obstacle.x0: the initial gap: 8 m is shorter")


def test_feasibility_passes_receding_and_adjacent_lane_obstacles():
    away = loads_scenario(_with("[ego]\nspeed = 10\n[obstacle]\nspeed = 20\n"
                                "[perception]\ntrigger_distance = 1\n"))
    assert feasibility(away) == []
    # a stopped car one lane over needs only 0.35 m more offset: swerve is short
    side = loads_scenario(_with("[ego]\nspeed = 20\n[obstacle]\ny0 = 3.5\nspeed = 0\n"
                                "[perception]\ntrigger_distance = 10\n"))
    assert feasibility(side) == []


def test_feasibility_counts_the_worst_speed_of_a_speed_change():
    text = _with("[ego]\nspeed = 20\n[obstacle]\nspeed = 15\n[perception]\ntrigger_distance = 15\n"
                 "[sim]\nduration = 10\n")
    assert feasibility(loads_scenario(text)) == []
    braking = text + "[obstacle.speed_change]\nstart_time = 5\nduration = 1\ntarget_speed = -10\n"
    assert feasibility(loads_scenario(braking))


@pytest.mark.parametrize("n", [1, 2])
def test_paper_tests_1_and_2_are_feasible(n):
    assert feasibility(load_scenario(SCENARIOS / f"paper_test{n}.toml")) == []


def test_paper_test_3_is_feasible():
    assert feasibility(load_scenario(SCENARIOS / "paper_test3.toml")) == []


# ---- the generic loader, with sections typed elsewhere ------------------------------------------

@dataclasses.dataclass(frozen=True)
class _Gains:
    gain: float = param(1.0, ge=0)
    weights: tuple[float, ...] = (1.0, 2.0)
    pair: tuple[int, str] = (1, "a")
    mode: str = param("fast", choices=("fast", "slow"))

    def validate(self):
        if self.gain > 10:
            raise ParameterError(f"gain must be at most 10, got {self.gain}")
        if self.weights and self.weights[0] > 5:
            raise ParameterError(f"planner.weights must start <= 5, got {self.weights[0]}")
        if len(self.weights) > 3:
            raise ValueError("too many weights")


@dataclasses.dataclass(frozen=True)
class _Extended(Scenario):
    planner: _Gains = param(_Gains())  # the one line that adds a section


def test_a_section_from_another_module_is_one_field():
    config_schema.check_schema(_Extended)
    s = from_dict(_Extended, {"format_version": 1, "name": "x",
                              "planner": {"gain": 3, "weights": [0.5, 1]}})
    assert s.planner == _Gains(gain=3.0, weights=(0.5, 1.0))
    assert from_dict(_Extended, config_schema.parse_toml(config_schema.to_toml(s))) == s
    raw = config_schema.apply_overrides({"format_version": 1, "name": "x"},
                                        ["planner.gain=2"], _Extended)
    assert from_dict(_Extended, raw).planner.gain == 2.0


@pytest.mark.parametrize(("planner", "expected"), [
    ({"gain": 11}, "planner.gain: must be at most 10, got 11.0"),
    ({"weights": [6]}, "planner.weights: must start <= 5, got 6.0"),
    ({"weights": [1, 1, 1, 1]}, "planner: too many weights"),
    ({"weights": [1, "x"]}, "planner.weights[1]: expected a number, got string 'x'"),
    ({"pair": [1]}, "planner.pair: expected an array of 2 items, got 1"),
    ({"pair": [1, 2]}, "planner.pair[1]: expected a string, got integer 2"),
    ({"mode": "medium"}, "planner.mode: must be one of 'fast', 'slow', got 'medium'"),
    ({"gain": -1}, "planner.gain: must be >= 0, got -1.0"),
])
def test_section_validate_errors_land_at_the_section_path(planner, expected):
    with pytest.raises(ScenarioError) as info:
        from_dict(_Extended, {"format_version": 1, "name": "x", "planner": planner})
    assert [str(e) for e in info.value.errors] == [expected]


def test_unsupported_field_type_fails_the_schema_check():
    @dataclasses.dataclass(frozen=True)
    class Bad:
        table: dict = dataclasses.field(default_factory=dict)

    with pytest.raises(TypeError, match="table: field type"):
        config_schema.check_schema(Bad)


def test_field_error_str():
    assert str(FieldError("a.b", "bad")) == "a.b: bad"
    assert str(ScenarioError([FieldError("a", "x"), FieldError("b", "y")])) == "a: x\nb: y"


# ---- properties -------------------------------------------------------------------------

BASE_TEXT = VALID
WEIRD_VALUES = ["nan", "-inf", "inf", "1e999", "-0.0", "0", "-1", "true", '"x"', "[1, 2]",
                "{a = 1}", "1979-05-27", "07:32:00", "1979-05-27T07:32:00Z", "9" * 30, "0x1F",
                "[]", '""', "3.5", "1e-300", "[[1]]", "{}", "'lit'", '"""m\nl"""']


@st.composite
def mutated(draw):
    text = BASE_TEXT
    op = draw(st.sampled_from(["truncate", "splice", "value", "drop_line", "dup_line"]))
    lines = text.splitlines(keepends=True)
    if op == "truncate":
        return text[:draw(st.integers(0, len(text)))]
    if op == "splice":
        i = draw(st.integers(0, len(text)))
        j = draw(st.integers(i, min(len(text), i + 8)))
        junk = draw(st.text(alphabet=st.sampled_from(list('[]{}=".,#\n 0123456789abcz\\\'-+e')) |
                            st.characters(), max_size=8))
        return text[:i] + junk + text[j:]
    k = draw(st.integers(0, len(lines) - 1))
    if op == "drop_line":
        return "".join(lines[:k] + lines[k + 1:])
    if op == "dup_line":
        return "".join(lines[:k + 1] + lines[k:])
    if " = " not in lines[k]:
        return text
    key = lines[k].split(" = ")[0]
    value = draw(st.sampled_from(WEIRD_VALUES) | st.text(max_size=6) |
                 st.floats().map(repr) | st.integers(-10**20, 10**20).map(str))
    lines[k] = f"{key} = {value}\n"
    return "".join(lines)


def _check_loaded(s):
    assert loads_scenario(dump_scenario(s)) == s
    assert isinstance(feasibility(s), list)
    json.dumps(scenario_to_dict(s), allow_nan=False)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated())
def test_mutated_scenario_text_only_raises_scenario_error(text):
    try:
        s = loads_scenario(text)
    except ScenarioError as exc:
        assert exc.errors and all(isinstance(e, FieldError) for e in exc.errors)
        return
    _check_loaded(s)


KNOWN_KEYS = ["mu", "seed", "name", "ego.speed", "ego.y0", "obstacle.x0", "obstacle.speed",
              "obstacle.lane_change", "obstacle.lane_change.duration", "sim.physics_dt",
              "sim.tracker_dt", "vehicle.mass", "vehicle.tyre.law", "road", "checks.rho_limit"]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(KNOWN_KEYS) | st.text(max_size=12),
                          st.sampled_from(WEIRD_VALUES) | st.text(max_size=8)), max_size=4),
       st.booleans())
def test_random_overrides_only_raise_scenario_error(pairs, with_equals):
    overrides = [f"{k}={v}" if with_equals else f"{k}{v}" for k, v in pairs]
    try:
        s = loads_scenario(MINIMAL, overrides)
    except ScenarioError:
        return
    _check_loaded(s)


@settings(max_examples=200, deadline=None)
@given(st.floats(allow_nan=False, allow_infinity=False), st.text(), st.integers(-2**70, 2**70))
def test_toml_values_round_trip(x, text, n):
    out = config_schema.parse_toml(f"x = {toml_value(x)}\ns = {toml_value(text)}\n"
                                   f"n = {toml_value(n)}\nt = {toml_value((x, x))}\n")
    assert out["x"] == x and math.copysign(1, out["x"]) == math.copysign(1, x)
    assert out["s"] == text and out["n"] == n and out["t"] == [x, x]


@settings(max_examples=100, deadline=None)
@given(speed=st.floats(0, 25), obs_speed=st.floats(-30, 30), d_t=st.floats(0.1, 200),
       mu=st.floats(0.05, 2), seed=st.integers(0, 2**63 - 1), description=st.text(max_size=20),
       lane=st.none() | st.tuples(st.floats(0, 10), st.floats(0.1, 5), st.floats(-2, 5)))
def test_valid_scenarios_survive_dump_and_load(speed, obs_speed, d_t, mu, seed, description,
                                               lane):
    s = Scenario(name="h", description=description, seed=seed, mu=mu,
                 ego=EgoParams(speed=speed),
                 obstacle=ObstacleParams(x0=50.0, speed=obs_speed,
                                         lane_change=None if lane is None else LaneChange(*lane)),
                 perception=PerceptionParams(trigger_distance=d_t),
                 sim=SimParams(duration=10.0))
    assert loads_scenario(dump_scenario(s)) == s


@dataclasses.dataclass(frozen=True)
class _TwoCars(Scenario):
    other_vehicle: VehicleParams = param(VehicleParams())


def test_vehicle_messages_land_where_the_section_is_mounted():
    with pytest.raises(ScenarioError) as info:
        from_dict(_TwoCars, {"format_version": 1, "name": "x",
                             "other_vehicle": {"mass": -1.0, "tyre": {"v_low": 0}},
                             "vehicle": {"tyre": {"law": "x"}}})
    assert [e.path for e in info.value.errors] == ["vehicle.tyre.law", "other_vehicle.mass"]


@dataclasses.dataclass(frozen=True)
class _Many(Scenario):
    others: tuple[ObstacleParams, ...] = ()


def test_a_tuple_of_sections_is_an_array_of_tables():
    s = from_dict(_Many, config_schema.parse_toml(MINIMAL + """
[[others]]
x0 = 50.0
[others.lane_change]
start_time = 1.0
duration = 2.0
target_y = 3.5
[[others]]
x0 = 80.0
speed = -3
"""))
    assert [o.x0 for o in s.others] == [50.0, 80.0] and s.others[0].lane_change.target_y == 3.5
    assert from_dict(_Many, config_schema.parse_toml(config_schema.to_toml(s))) == s
    with pytest.raises(ScenarioError, match=r"others\[1\]\.speed: expected a number"):
        from_dict(_Many, {"format_version": 1, "name": "x",
                          "others": [{"x0": 50.0}, {"speed": "x"}]})
