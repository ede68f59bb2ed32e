"""Key layout, wildcards checked against Zenoh's own key-expression algebra, and refused run ids."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st

from nsb_swarm.protocol.keys import (
    Keys,
    RobotIds,
    concrete_key,
    intersects,
    selector_key,
    validate_chunk,
    validate_keyexpr,
)


def zenoh_intersects(a: str, b: str) -> bool:
    return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


def test_layout_is_the_documented_one():
    keys = Keys("run1")
    assert keys.root == "nsb/run1"
    assert keys.scenario == "nsb/run1/scenario"
    assert keys.tick == "nsb/run1/tick"
    assert keys.control == "nsb/run1/control"
    assert keys.world_alive == "nsb/run1/alive/world"
    assert keys.state(7) == "nsb/run1/robot/7/state"
    assert keys.pose(7) == "nsb/run1/robot/7/pose"
    assert keys.command(7) == "nsb/run1/robot/7/command"
    assert keys.telemetry(7) == "nsb/run1/robot/7/telemetry"
    assert keys.alive(7) == "nsb/run1/alive/robot/7"
    assert keys.poses == "nsb/run1/robot/*/pose"
    assert keys.commands == "nsb/run1/robot/*/command"
    assert keys.telemetry_all == "nsb/run1/robot/*/telemetry"
    assert keys.robots_alive == "nsb/run1/alive/robot/*"
    assert keys.robot(7) == "nsb/run1/robot/7/**"
    assert Keys("r", prefix="lab").pose(0) == "lab/r/robot/0/pose"


@pytest.mark.parametrize("i", [0, 7, 40, 1234])
def test_wildcards_match_every_robot_and_nothing_else(i):
    keys = Keys("run1")
    wildcard_of = {
        keys.pose(i): keys.poses,
        keys.command(i): keys.commands,
        keys.telemetry(i): keys.telemetry_all,
        keys.alive(i): keys.robots_alive,
    }
    for key, wildcard in wildcard_of.items():
        for other in wildcard_of.values():
            assert zenoh_intersects(key, other) == (other == wildcard), (key, other)
    for key in (keys.scenario, keys.tick, keys.control, keys.world_alive, keys.state(i)):
        assert not any(zenoh_intersects(key, wildcard) for wildcard in wildcard_of.values())


def test_robot_subtree_holds_everything_about_that_robot_only():
    keys = Keys("run1")
    mine = [keys.state(7), keys.pose(7), keys.command(7), keys.telemetry(7)]
    others = [keys.pose(17), keys.pose(70), keys.state(0), keys.tick, keys.alive(7)]
    assert all(zenoh_intersects(keys.robot(7), key) for key in mine)
    assert not any(zenoh_intersects(keys.robot(7), key) for key in others)


def test_runs_and_prefixes_do_not_hear_each_other():
    a, b, c = Keys("a"), Keys("b"), Keys("a", prefix="other")
    for wildcard in (a.poses, a.commands, a.robots_alive, a.robot(1)):
        for key in (b.pose(1), b.command(1), b.alive(1), c.pose(1), c.command(1), c.alive(1)):
            assert not zenoh_intersects(wildcard, key)


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "*", "**", "x$y", "q?", "h#", "@verbatim", 5, None])
def test_invalid_run_ids_and_prefixes_are_refused(bad):
    with pytest.raises(ValueError, match="run id"):
        Keys(bad)
    with pytest.raises(ValueError, match="prefix"):
        Keys("ok", prefix=bad)


@pytest.mark.parametrize("good", ["run-1", "t12x3x999", "2026_05_09", "a.b", "exp+seed=3"])
def test_valid_run_ids_make_valid_zenoh_keys(good):
    keys = Keys(good)
    for key in (keys.pose(3), keys.poses, keys.robot(3), keys.alive(3), keys.scenario):
        assert str(zenoh.KeyExpr(key)) == key


def test_robot_id_is_parsed_from_every_robot_key():
    keys = Keys("run1")
    for i in (0, 3, 41, 100000):
        for key in (keys.state(i), keys.pose(i), keys.command(i), keys.telemetry(i), keys.alive(i)):
            assert keys.robot_id(key) == i


@pytest.mark.parametrize(
    "key, message",
    [
        ("nsb/run2/robot/3/pose", "not a robot key of run"),
        ("nsb/run1/tick", "not a robot key of run"),
        ("nsb/run1/alive/world", "not a robot key of run"),
        ("nsb/run1/robot/x/pose", "not a non-negative integer"),
        ("nsb/run1/robot/07/pose", "not a non-negative integer"),
        ("nsb/run1/robot/-1/pose", "not a non-negative integer"),
        ("nsb/run1/robot/*/pose", "not a non-negative integer"),
        ("nsb/run1/robot/\u0663/pose", "not a non-negative integer"),  # an Arabic-Indic digit
        ("nsb/run1/alive/robot/", "not a non-negative integer"),
    ],
)
def test_robot_id_refuses_keys_without_a_robot_id(key, message):
    with pytest.raises(ValueError, match=message):
        Keys("run1").robot_id(key)


@pytest.mark.parametrize("bad", [-1, True, 1.0, "3", None])
def test_robot_keys_refuse_non_integer_ids(bad):
    with pytest.raises(ValueError, match="robot id"):
        Keys("run1").pose(bad)


def test_concrete_key_and_selector_key():
    assert concrete_key("a/b") == "a/b"
    with pytest.raises(ValueError, match="wildcards"):
        concrete_key("a/*")
    assert selector_key("a/**?x=1;y=2") == "a/**"
    with pytest.raises(ValueError):
        selector_key("a//b?x=1")


def test_validate_chunk_names_the_thing():
    assert validate_chunk("ok", "run id") == "ok"
    with pytest.raises(ValueError, match="^run id 'a/b' contains forbidden character"):
        validate_chunk("a/b", "run id")


# Key expressions built from these chunks cover literals, both wildcards, malformed chunks and every
# canonical-form rule of the subset the project uses.
_CHUNKS = st.sampled_from(["a", "b", "ab", "*", "**", "", "a*", "*b", "***"])
_KEYEXPRS = st.lists(_CHUNKS, min_size=1, max_size=5).map("/".join)


def _zenoh_accepts(keyexpr: str) -> bool:
    try:
        zenoh.KeyExpr(keyexpr)
    except zenoh.ZError:
        return False
    return True


def _we_accept(keyexpr: str) -> bool:
    try:
        validate_keyexpr(keyexpr)
    except ValueError:
        return False
    return True


@given(_KEYEXPRS)
def test_validation_agrees_with_zenoh(keyexpr):
    assert _we_accept(keyexpr) == _zenoh_accepts(keyexpr)


@given(_KEYEXPRS, _KEYEXPRS)
def test_intersects_agrees_with_zenoh(a, b):
    if _we_accept(a) and _we_accept(b):
        assert intersects(a, b) == zenoh_intersects(a, b)


@pytest.mark.parametrize("outside", ["a/$*b", "a/@v", "a/b?x", "a#"])
def test_validation_refuses_what_is_outside_the_subset(outside):
    with pytest.raises(ValueError):
        validate_keyexpr(outside)


def test_robot_ids_remember_keys_and_give_minus_one_for_foreign_ones():
    keys = Keys("run1")
    ids = RobotIds(keys)
    assert ids(keys.pose(7)) == 7 and ids(keys.pose(7)) == 7 and ids(keys.alive(3)) == 3
    assert ids("nsb/run1/robot/07/pose") == -1 and ids("nsb/run2/robot/3/pose") == -1
    for j in range(RobotIds.LIMIT + 10):  # a flood of distinct keys: answered, not all remembered
        assert ids(f"nsb/other/{j}") == -1
    assert len(ids._ids) == RobotIds.LIMIT
