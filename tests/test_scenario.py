"""Scenario files: validation errors point at file, key and line; seeded generation; exact dict round trip."""

from __future__ import annotations

import json
import re

import msgpack
import numpy as np
import pytest

from nsb_swarm.agent.params import PRESETS, ControllerParams, GaziPassinoMu
from nsb_swarm.world.scenario import (
    CASES,
    Scenario,
    ScenarioError,
    key_lines,
    load_case,
    load_scenario,
    parse_scenario,
    unstable_gains,
)

SMALL = [
    'name = "small"',
    "[run]",
    "seed = 3",
    "dt = 0.1",
    "horizon = 1.0",
    "[robots]",
    "count = 4",
    "[obstacles]",
    "count = 2",
    "radius = 20.0",
    "safety_margin = 10.0",
    "[goal]",
    "radius = 5.0",
    "[controller]",
    'preset = "paper"',
]


def _write(tmp_path, lines: list[str]):
    path = tmp_path / "scenario.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _with(replacements: dict[str, str], extra: dict[str, list[str]] | None = None) -> list[str]:
    """SMALL with whole lines replaced (by their text) and lines added after a table header."""
    lines = [replacements.get(line, line) for line in SMALL]
    for header, added in (extra or {}).items():
        at = lines.index(header) + 1
        lines[at:at] = added
    return lines


BAD = [
    pytest.param(
        _with({"count = 4": "cont = 4"}),
        "cont = 4",
        "robots.cont",
        "did you mean 'robots.count'",
        id="unknown-key",
    ),
    pytest.param(_with({"dt = 0.1": 'dt = "fast"'}), 'dt = "fast"', "run.dt", "wrong type", id="wrong-type"),
    pytest.param(_with({"dt = 0.1": "dt = nan"}), "dt = nan", "run.dt", "expected a finite number", id="nan"),
    pytest.param(
        _with({}, {"[robots]": ["positions = [[1, 1], [2, inf], [3, 3], [4, 4]]"]}),
        "positions = [[1, 1], [2, inf], [3, 3], [4, 4]]",
        "robots.positions",
        "expected finite numbers",
        id="inf-position",
    ),
    pytest.param(_with({"dt = 0.1": "dt = nan"}), "dt = nan", "run.dt", "expected a finite number", id="nan"),
    pytest.param(
        _with({"radius = 20.0": "radius = -3.0"}),
        "radius = -3.0",
        "obstacles.radius",
        "negative radius",
        id="negative-radius",
    ),
    pytest.param(_with({"count = 4": "count = 0"}), "count = 0", "robots.count", "N >= 1", id="no-robots"),
    pytest.param(
        _with(
            {},
            {
                "[obstacles]": ["centres = [[100.0, 100.0]]"],
                "[robots]": ["positions = [[1, 1], [2, 9], [105, 95], [400, 400]]"],
            },
        ),
        "positions = [[1, 1], [2, 9], [105, 95], [400, 400]]",
        "robots.positions",
        "robot 2 at [105.0, 95.0] starts inside the safety distance of obstacle 0",
        id="robot-inside",
    ),
    pytest.param(
        _with({}, {"[obstacles]": ["centres = [[100.0, 100.0]]"], "[goal]": ["position = [110.0, 100.0]"]}),
        "position = [110.0, 100.0]",
        "goal.position",
        "inside the safety distance of obstacle 0",
        id="goal-inside",
    ),
    pytest.param(
        _with({'preset = "paper"': 'stack = ["obstacle", "gaol"]'}),
        'stack = ["obstacle", "gaol"]',
        "controller.stack",
        "unknown tasks ['gaol']",
        id="unknown-task",
    ),
    pytest.param(
        _with({'preset = "paper"': 'preset = "fast"'}),
        'preset = "fast"',
        "controller.preset",
        "unknown preset 'fast'",
        id="unknown-preset",
    ),
    pytest.param(
        SMALL + ["[controller.mu]", "centres = [-5.0, 0.0, 5.0]", "outputs = [-1.0, 0.0]"],
        "[controller.mu]",
        "controller.mu",
        "3 centres but 2 outputs: one output per rule",
        id="mu-shape",
    ),
    pytest.param(
        SMALL + ["[controller.mu]", "centres = [-5.0, 0.0, 5.0, 9.0]", "outputs = [-1.0, 0.0, 1.0, 0.5]"],
        "[controller.mu]",
        "controller.mu",
        "the last output must be 0",
        id="mu-attraction-not-decaying",
    ),
    pytest.param(
        SMALL + ["[controller.mu]", "centres = [-5.0, 0.0, 5.0]", "outputs = [1.0, 0.0, 1.0]"],
        "[controller.mu]",
        "controller.mu",
        "outputs of negative centres must be negative",
        id="mu-sign",
    ),
    pytest.param(
        _with({"radius = 5.0": "radius = 0.0"}),
        "radius = 0.0",
        "goal.radius",
        "must be positive",
        id="goal-radius",
    ),
    pytest.param(
        _with({}, {"[robots]": ["positions = [[1, 1], [9, 9]]"]}),
        "positions = [[1, 1], [9, 9]]",
        "robots.positions",
        "2 positions for count = 4 robots",
        id="positions-count",
    ),
    pytest.param(
        _with({'preset = "paper"': 'stack = ["obstacle", "goal", "obstacle"]'}),
        'stack = ["obstacle", "goal", "obstacle"]',
        "controller.stack",
        "each task at most once",
        id="duplicate-task",
    ),
    pytest.param(
        _with({"dt = 0.1": "dt = 2.0", "horizon = 1.0": "horizon = 4.0"}),
        "dt = 2.0",
        "run.dt",
        "|lambda_o| dt = 3 >= 2",
        id="unstable-dt",
    ),
    pytest.param(
        _with(
            {'preset = "paper"': 'stack = ["obstacle", "collision", "goal"]'},
            {"[controller]": ["lambda_c = -30.0"]},
        ),
        "dt = 0.1",
        "run.dt",
        "|lambda_c| dt = 3",
        id="unstable-collision-gain",
    ),
    pytest.param(
        _with({"horizon = 1.0": "horizon = 1.05"}),
        "horizon = 1.05",
        "run.horizon",
        "whole number of steps",
        id="horizon-steps",
    ),
    pytest.param(
        _with({}, {"[controller]": ['pinv = "qr"']}),
        'pinv = "qr"',
        "controller.pinv",
        "pinv must be one of",
        id="bad-choice",
    ),
    pytest.param(
        _with({}, {"[controller]": ['stack = ["goal"]']}),
        'stack = ["goal"]',
        "controller.stack",
        "either preset or stack",
        id="preset-and-stack",
    ),
    pytest.param(
        _with({"count = 2": "count = 40", "radius = 20.0": "radius = 60.0"}),
        "count = 40",
        "obstacles.count",
        "could not place obstacle",
        id="overcrowded",
    ),
    pytest.param(
        SMALL + ["[controller.mu]", 'kind = "gazi-passino"', "a = 0.5", "b = 0.1"],
        "[controller.mu]",
        "controller.mu",
        "need b > a > 0",
        id="gazi-passino-gains",
    ),
]


@pytest.mark.parametrize(("lines", "bad_line", "key", "reason"), BAD)
def test_bad_scenario_names_file_key_line_and_reason(tmp_path, lines, bad_line, key, reason):
    path = _write(tmp_path, lines)
    with pytest.raises(ScenarioError) as caught:
        load_scenario(path)
    line = lines.index(bad_line) + 1
    message = str(caught.value)
    assert message.startswith(f"{path}:{line}: {key}: ")
    assert reason in message
    assert (caught.value.file, caught.value.key, caught.value.line) == (str(path), key, line)


def test_toml_syntax_error_carries_its_own_line(tmp_path):
    lines = _with({"count = 4": "count = = 4"})
    path = _write(tmp_path, lines)
    with pytest.raises(ScenarioError, match=rf"^{path}:{lines.index('count = = 4') + 1}: TOML syntax"):
        load_scenario(path)


def test_unstable_dt_is_accepted_when_allowed(tmp_path):
    path = _write(tmp_path, _with({"dt = 0.1": "dt = 2.0", "horizon = 1.0": "horizon = 4.0"}))
    assert load_scenario(path, allow_unstable_dt=True).dt == 2.0


def test_override_errors_name_the_overrides(tmp_path):
    with pytest.raises(ScenarioError, match=r"^<overrides>: robots\.count: needs N >= 1"):
        load_scenario(_write(tmp_path, SMALL), overrides={"robots.count": 0})


def test_a_table_checked_as_a_whole_names_the_overrides_when_they_changed_it(tmp_path):
    overrides = {"controller.mu.kind": "gazi-passino", "controller.mu.a": 0.3, "controller.mu.b": 0.2}
    with pytest.raises(ScenarioError, match=r"^<overrides>: controller\.mu: bad gazi-passino mu"):
        load_scenario(_write(tmp_path, SMALL), overrides=overrides)


def test_a_negative_seed_is_refused(tmp_path):
    with pytest.raises(ScenarioError, match=r"^<overrides>: run\.seed: a seed is a non-negative integer"):
        load_scenario(_write(tmp_path, SMALL), seed=-1)


def test_overrides_and_seed_replace_file_values(tmp_path):
    path = _write(tmp_path, SMALL)
    s = load_scenario(path, seed=11, overrides={"run.horizon": 2.0, "controller.lambda_o": -0.5})
    assert (s.seed, s.horizon, s.steps, s.params.lambda_o) == (11, 2.0, 20, -0.5)


def test_an_override_of_the_stack_or_the_preset_replaces_the_files_other(tmp_path):
    """SMALL names its stack by preset: --set controller.stack=[...] replaces it, and the other way round;
    the file (or the overrides) giving both is still refused."""
    path = _write(tmp_path, SMALL)
    overridden = load_scenario(path, overrides={"controller.stack": ["goal", "swarm"]})
    assert overridden.params.stack == ("goal", "swarm")
    both = {"controller.preset": "safe", "controller.stack": ["goal"]}
    with pytest.raises(ScenarioError, match=r"^<overrides>: controller\.stack: give either preset or stack"):
        load_scenario(path, overrides=both)
    by_stack = _write(tmp_path, _with({'preset = "paper"': 'stack = ["goal"]'}))
    assert load_scenario(by_stack, overrides={"controller.preset": "safe"}).params.stack == PRESETS["safe"]


def test_key_lines_follow_tables_and_dotted_keys():
    text = "a = 1\n[run]\ndt = 0.1 # s\n\n[controller.mu]\nkind = 'fuzzy'\n[goal]\nx.y = 2\n"
    assert key_lines(text) == {
        "a": 1,
        "run": 2,
        "run.dt": 3,
        "controller.mu": 5,
        "controller.mu.kind": 6,
        "goal": 7,
        "goal.x.y": 8,
    }


def test_key_not_written_points_at_its_table(tmp_path):
    lines = _with({"count = 4": "region = [0.0, 0.0, 1.0, 1.0]"})  # the default 21 robots do not fit
    path = _write(tmp_path, lines)
    where = rf"^{path}:{lines.index('[robots]') + 1}: robots.count: "
    with pytest.raises(ScenarioError, match=where + r"21 robots at least 1 m apart cannot fit in the region"):
        load_scenario(path)


@pytest.mark.parametrize(
    "count, region, reason",
    [
        (10**11, [0, 0, 500, 500], "at most 10000 robots (the swarm term is pairwise: N^2 per step), got"),
        (200_000, [0, 0, 300, 300], "at most 10000 robots"),
        (21, [0, 0, 3, 3], "21 robots at least 1 m apart cannot fit in the region [0.0, 0.0, 3.0, 3.0]"),
        (15, [0, 0, 3, 3], "could not place robot"),  # room for 20 by area, not when drawn one by one
    ],
)
def test_a_swarm_too_big_for_its_region_is_refused_at_once(tmp_path, count, region, reason):
    """A count no region could hold used to hang the drawing of start positions (minutes, or for ever)."""
    lines = _with({"count = 4": f"count = {count}\nregion = {region}"})
    with pytest.raises(ScenarioError, match=re.escape(reason)):
        load_scenario(_write(tmp_path, lines))


@pytest.mark.parametrize("case", CASES)
def test_same_seed_same_scenario_and_seeds_differ(case):
    assert load_case(case, seed=5) == load_case(case, seed=5)
    assert load_case(case, seed=5) != load_case(case, seed=6)


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("seed", range(8))
def test_drawn_layout_keeps_every_constraint(case, seed):
    s = load_case(case, seed=seed)
    robot_obstacle = np.linalg.norm(s.initial_positions[:, None] - s.obstacle_centres[None], axis=-1)
    assert np.all(robot_obstacle >= s.d_o), "a robot starts inside a safety zone"
    assert np.all(np.linalg.norm(s.goal - s.obstacle_centres, axis=-1) >= s.d_o), (
        "the goal is in a safety zone"
    )
    between = np.linalg.norm(s.obstacle_centres[:, None] - s.obstacle_centres[None], axis=-1)
    reach = s.d_o[:, None] + s.d_o[None]
    off_diagonal = ~np.eye(len(s.d_o), dtype=bool)
    assert np.all(between[off_diagonal] >= reach[off_diagonal]), "safety zones overlap"
    robots = np.linalg.norm(s.initial_positions[:, None] - s.initial_positions[None], axis=-1)
    assert np.all(robots[~np.eye(s.n_robots, dtype=bool)] >= s.contact_distance)
    assert np.all((s.initial_positions >= 0) & (s.initial_positions <= s.arena))


def test_explicit_positions_override_generation(tmp_path):
    lines = _with(
        {},
        {
            "[robots]": ["positions = [[1, 1], [2, 9], [300, 300], [400, 400]]"],
            "[obstacles]": ["centres = [[100.0, 100.0], [200.0, 100.0]]", "radii = [10.0, 12.5]"],
            "[goal]": ["position = [250.0, 250.0]"],
        },
    )
    s = load_scenario(_write(tmp_path, lines))
    assert s.initial_positions.tolist() == [[1, 1], [2, 9], [300, 300], [400, 400]]
    assert s.obstacle_centres.tolist() == [[100, 100], [200, 100]]
    assert s.d_o.tolist() == [20.0, 22.5]
    assert s.goal.tolist() == [250.0, 250.0]


def test_fixing_robots_keeps_drawn_obstacles(tmp_path):
    drawn = load_scenario(_write(tmp_path, SMALL))
    fixed = load_scenario(
        _write(tmp_path, _with({}, {"[robots]": ["positions = [[1, 1], [2, 9], [3, 1], [4, 9]]"]}))
    )
    assert np.array_equal(drawn.obstacle_centres, fixed.obstacle_centres)
    assert np.array_equal(drawn.goal, fixed.goal)


def _exotic(tmp_path) -> Scenario:
    lines = _with(
        {'preset = "paper"': 'stack = ["obstacle", "collision", "goal", "swarm"]'},
        {"[controller]": ["v_max = 3.3", 'pinv = "dls"'], "[robots]": ["sensing_range = 40.0"]},
    )
    mu = ["[controller.mu]", 'kind = "gazi-passino"', "a = 0.1", "b = 0.7", "c = 12.5"]
    return load_scenario(_write(tmp_path, lines + mu))


@pytest.mark.parametrize("codec", ["none", "msgpack", "json"])
def test_dict_round_trip_is_exact(tmp_path, codec):
    rng = np.random.default_rng(1)
    for s in (load_case("a", seed=int(rng.integers(1000))), load_case("d"), _exotic(tmp_path)):
        d = s.to_dict()
        if codec == "msgpack":
            d = msgpack.unpackb(msgpack.packb(d))
        elif codec == "json":
            d = json.loads(json.dumps(d, allow_nan=False))
        back = Scenario.from_dict(d)
        assert back == s
        assert np.array_equal(back.initial_positions, s.initial_positions)
        assert back.params == s.params and back.sensing_range == s.sensing_range


def test_to_dict_is_plain_data(tmp_path):
    def plain(value) -> bool:
        if isinstance(value, dict):
            return all(isinstance(k, str) and plain(v) for k, v in value.items())
        if isinstance(value, list):
            return all(plain(v) for v in value)
        return value is None or type(value) in (str, int, float, bool)

    s = _exotic(tmp_path)
    assert plain(s.to_dict())
    assert s.params.mu == GaziPassinoMu(a=0.1, b=0.7, c=12.5) and s.params.v_max == 3.3
    assert load_case("a").to_dict()["robots"]["sensing_range"] is None


def test_from_dict_refuses_missing_keys():
    d = load_case("a").to_dict()
    del d["goal"]
    with pytest.raises(ScenarioError, match="goal: missing key"):
        Scenario.from_dict(d)


@pytest.mark.parametrize(
    ("table", "key", "value", "says"),
    [
        ("controller", "stack", ["goal", "nope"], "<dict>: controller.stack: unknown tasks ['nope']"),
        ("controller", "lambda_o", float("nan"), "<dict>: controller.lambda_o: lambda_o must be a finite"),
        ("controller", "extra", 1.0, "not a scenario: ControllerParams.__init__() got an unexpected keyword"),
        ("run", "dt", -0.1, "<dict>: run.dt: must be a positive number, got -0.1"),
        ("run", "dt", 0.0, "<dict>: run.dt: must be a positive number"),
        ("run", "horizon", 0.01, "<dict>: run.horizon: holds no step"),
        ("run", "horizon", "abc", "not a scenario: could not convert string to float"),
        ("robots", "positions", [], "<dict>: robots.positions: 1 to 10000 finite points"),
        ("robots", "positions", [[0.0, float("inf")]], "<dict>: robots.positions"),
        ("obstacles", "radii", [1.0], "<dict>: obstacles.radii: one radius per obstacle centre"),
        ("goal", "position", [1.0, 2.0, 3.0], "<dict>: goal.position: must be one finite point"),
    ],
)
def test_from_dict_refuses_what_could_not_be_run_naming_the_key(table, key, value, says):
    """A scenario received over the network is checked as a file is: a robot given one it cannot run
    used to take it and fail in the controller at its first command."""
    d = load_case("a").to_dict()
    d[table][key] = value
    with pytest.raises(ScenarioError) as refused:
        Scenario.from_dict(d)
    assert says in str(refused.value)


def test_from_dict_names_an_unknown_mu_kind():
    d = load_case("a").to_dict()
    d["controller"]["mu"]["kind"] = "gauss"
    with pytest.raises(
        ScenarioError, match=r"controller\.mu\.kind: unknown mu kind 'gauss'; known: \['fuzzy'"
    ):
        Scenario.from_dict(d)


def test_sensed_uses_distance_to_the_surface(tmp_path):
    s = _exotic(tmp_path)  # sensing range 40 m
    centre, radius = s.obstacle_centres[0], s.obstacle_radii[0]
    near, far = centre + [radius + 39.0, 0.0], centre + [radius + 41.0, 0.0]
    assert s.sensed(np.array([near, far]))[:, 0].tolist() == [True, False]


def test_unstable_gains_checks_only_tasks_in_the_stack():
    params = ControllerParams(stack=PRESETS["paper"], lambda_o=-1.5, lambda_c=-100.0)
    assert unstable_gains(params, 0.1) == []
    assert unstable_gains(params, 2.0) == ["|lambda_o| dt = 3"]
    assert unstable_gains(ControllerParams(stack=PRESETS["safe"], lambda_c=-100.0), 0.1) == [
        "|lambda_c| dt = 10"
    ]


def test_parse_scenario_names_its_source():
    with pytest.raises(ScenarioError, match=r"^inline:1: nme: unknown key; did you mean 'name'"):
        parse_scenario('nme = "x"\n', "inline")


def test_a_table_set_as_a_value_and_a_file_that_is_not_utf8_say_so(tmp_path):
    with pytest.raises(ScenarioError, match=r"^<overrides>: run: a table, not a value: set its keys"):
        load_case("a", overrides={"run": 5})
    path = tmp_path / "latin1.toml"
    path.write_bytes(b'name = "x"\n[run]\n# caf\xe9\n')
    with pytest.raises(ScenarioError, match=r"latin1.toml:3: not UTF-8 text \(byte 0xe9\)$"):
        load_scenario(path)


def test_a_key_of_the_other_mu_kind_says_whose_key_it_is_and_a_non_string_kind_is_refused():
    with pytest.raises(ScenarioError, match=r"controller.mu.a: a key of the gazi-passino mu; a fuzzy mu"):
        load_case("a", overrides={"controller.mu.a": 0.01})
    with pytest.raises(ScenarioError, match=r"controller.mu.kind: wrong type: expected a str"):
        load_case("a", overrides={"controller.mu.kind": [1]})  # was a TypeError (unhashable list)
