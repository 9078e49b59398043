"""Sunram7-like MODEL: config validation, FK, IK round trips, rounding to whole steps, reachability."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_link import (
    DEFAULT_ROBOT_CONFIG,
    KinematicsError,
    RobotConfigError,
    SerialNeedleRobot,
    load_default_robot,
    load_robot_config,
)

ROBOT = load_default_robot()


def test_shipped_config_is_labelled_a_model_and_matches_the_contract_table() -> None:
    cfg = load_robot_config()
    assert "MODEL" in cfg.disclaimer and "Sunram7-like" == cfg.name
    by = {j.name: j for j in cfg.joints}
    assert (by["lateral_x"].min, by["lateral_x"].max, by["lateral_x"].step) == (-50.0, 50.0, 0.25)
    assert (by["yaw"].min, by["yaw"].max, by["yaw"].step, by["yaw"].unit) == (-30.0, 30.0, 0.5, "deg")
    assert (by["insertion"].min, by["insertion"].max) == (0.0, 100.0)
    assert by["yaw"].pitch_steps == 4  # 2 × cylinders
    assert ROBOT.max_steps[0] == 200 and ROBOT.min_steps[3] == -60
    assert cfg.stepper.step_rate_loaded_hz == 8.0 and cfg.stepper.step_rate_unloaded_hz == 30.0
    assert cfg.stepper.skip_probability(cfg.stepper.supply_nominal_kPa) == 0.0
    assert cfg.stepper.supply_min_kPa == cfg.stepper.motion_supply_min_kPa == 585.0
    assert cfg.stepper.skip_probability(cfg.stepper.skip_pressure_min_kPa) == cfg.stepper.skip_prob_max


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "robot.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("step = 0.25\nunit = \"mm\"\ncylinders = 2\nloaded = false\n\n[[joints]]\nname = \"craniocaudal_z\"",
         "step = 0.3\nunit = \"mm\"\ncylinders = 2\nloaded = false\n\n[[joints]]\nname = \"craniocaudal_z\"",
         "joints[0].min"),
        ('unit = "deg"', 'unit = "mm"', "joints[3].unit"),
        ("[17.0, 35.0, 18.0]", "[30.0, 15.0, 5.0]", "fiducials.positions_mm"),
        ("standoff_mm = 3.0", "", "guide.standoff_mm"),
        ("supply_min_kPa = 585.0", "supply_min_kPa = 700.0", "stepper.supply_min_kPa"),
        ("supply_min_kPa = 585.0", 'supply_min_kPa = "low"', "stepper.supply_min_kPa"),
    ],
)
def test_bad_config_names_the_file_and_field(tmp_path: Path, old: str, new: str, field: str) -> None:
    text = DEFAULT_ROBOT_CONFIG.read_text()
    assert old in text
    p = _write(tmp_path, text.replace(old, new, 1))
    with pytest.raises(RobotConfigError) as ei:
        load_robot_config(p)
    assert str(p) in str(ei.value) and field in str(ei.value)


def test_motion_supply_minimum_defaults_to_90_percent_of_nominal(tmp_path: Path) -> None:
    text = DEFAULT_ROBOT_CONFIG.read_text()
    assert "supply_min_kPa = 585.0" in text
    cfg = load_robot_config(_write(tmp_path, text.replace("supply_min_kPa = 585.0", "").replace(
        "supply_nominal_kPa = 650.0", "supply_nominal_kPa = 500.0")))
    assert cfg.stepper.supply_min_kPa is None and cfg.stepper.motion_supply_min_kPa == pytest.approx(450.0)
    cfg = load_robot_config(_write(tmp_path, text.replace("supply_min_kPa = 585.0", "supply_min_kPa = 400.0")))
    assert cfg.stepper.motion_supply_min_kPa == 400.0


def test_missing_config_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(RobotConfigError, match="not found"):
        load_robot_config(tmp_path / "nope.toml")


def test_home_pose_and_remote_centre() -> None:
    T = ROBOT.guide_pose(np.zeros(ROBOT.n))
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 60.0])
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, 1.0])
    # Rotating a curved rack swings the guide about the remote centre (0, 0, 70): that point stays
    # on the needle line at 10 mm from the guide tip.
    q = np.array([0, 0, 0, 20.0, -15.0, 0])
    o, n, _ = ROBOT.needle_pose(q)
    np.testing.assert_allclose(o + 10.0 * n, [0.0, 0.0, 70.0], atol=1e-9)
    assert not np.allclose(o, [0, 0, 60])
    # Insertion moves the tip along the needle only.
    q2 = q.copy()
    q2[-1] = 40.0
    np.testing.assert_allclose(ROBOT.needle_tip(q2), o + 40.0 * n, atol=1e-9)
    np.testing.assert_allclose(ROBOT.guide_pose(q2), ROBOT.guide_pose(q), atol=1e-12)


def test_joint_count_is_checked() -> None:
    with pytest.raises(KinematicsError, match="6 joint values"):
        ROBOT.guide_pose([0, 0, 0])


joint_values = st.tuples(
    *[st.floats(j.min, j.max, allow_nan=False) for j in ROBOT.joints[:-1]],
    st.floats(ROBOT.config.standoff_mm + 1.0, ROBOT.joints[-1].max),
)


@settings(max_examples=60, deadline=None)
@given(joint_values)
def test_fk_ik_round_trip_with_entry_point(q_t: tuple[float, ...]) -> None:
    q = np.array(q_t)
    o, n, tip = ROBOT.needle_pose(q)
    res = ROBOT.solve(tip, entry_robot=o + ROBOT.config.standoff_mm * n)
    assert res.reachable, res.reason
    np.testing.assert_allclose(res.q_exact, q, atol=1e-6)
    # Rounding to whole steps: within half a step on every joint, error reported at the target.
    assert np.all(np.abs(res.steps - res.steps_exact) <= 0.5 + 1e-9)
    np.testing.assert_allclose(res.rounding_steps, res.steps - res.steps_exact, atol=1e-12)
    np.testing.assert_allclose(res.rounding_error_mm, np.linalg.norm(ROBOT.needle_tip_steps(res.steps) - tip),
                               atol=1e-9)
    assert res.rounding_error_mm < 1.5  # half a step on each joint, seen at <= 100 mm


@settings(max_examples=40, deadline=None)
@given(joint_values)
def test_ik_with_direction_reaches_the_target_along_that_direction(q_t: tuple[float, ...]) -> None:
    q = np.array(q_t)
    _, n, tip = ROBOT.needle_pose(q)
    res = ROBOT.solve(tip, direction_robot=n)
    if not res.reachable:  # the slides chosen for least travel may hit a limit; it must say which
        assert res.violations and res.reason
        return
    q2 = res.q_exact
    np.testing.assert_allclose(ROBOT.needle_tip(q2), tip, atol=1e-6)
    np.testing.assert_allclose(ROBOT.guide_pose(q2)[:3, 2], n, atol=1e-8)
    assert not ROBOT.limit_violations(q2, tol=1e-6)


def test_direction_only_target_uses_the_needle_line_redundancy_to_stay_within_limits() -> None:
    # The least-travel guide position needs height_y = 34 mm (> 30); sliding the guide along the needle
    # line (and inserting less) reaches the same target along the same direction within every limit.
    th = np.deg2rad(28.0)
    q = np.array([0.0, 34.0 * np.tan(th), 34.0, 0.0, 28.0, 50.0])
    _, n, tip = ROBOT.needle_pose(q)
    res = ROBOT.solve(tip, direction_robot=n)
    assert res.reachable and res.extra.get("guide_moved_along_needle") == 1.0
    assert not ROBOT.limit_violations(res.q_exact, tol=1e-6)
    np.testing.assert_allclose(ROBOT.needle_tip(res.q_exact), tip, atol=1e-4)
    assert np.all(np.abs(res.rounding_steps) <= 0.5 + 1e-9) and res.target_error_mm < 0.5


def test_ik_without_entry_or_direction_points_from_the_home_guide_tip() -> None:
    target = np.array([8.0, -5.0, 110.0])
    res = ROBOT.solve(target)
    assert res.reachable
    d = (target - ROBOT.home_tip_robot) / np.linalg.norm(target - ROBOT.home_tip_robot)
    np.testing.assert_allclose(res.direction_robot, d)
    assert res.target_error_mm < 1.0


def test_unreachable_target_says_which_joint_and_by_how_much() -> None:
    res = ROBOT.solve([80.0, 0.0, 100.0], direction_robot=[0.0, 0.0, 1.0])
    assert not res.reachable
    (v,) = res.violations
    assert v.joint == "lateral_x" and v.limit == 50.0
    assert v.excess == pytest.approx(30.0, abs=1e-6)
    assert "lateral_x" in res.reason and "30.00 mm" in res.reason
    # The commanded steps are the nearest reachable pose, inside every limit.
    assert not ROBOT.step_violations(res.steps)
    assert res.steps[0] == ROBOT.max_steps[0]


def test_direction_beyond_the_rack_angles_is_explained() -> None:
    res = ROBOT.solve([10.0, 5.0, 100.0], direction_robot=[0.7, 0.0, 0.7])
    assert not res.reachable
    assert [v.joint for v in res.violations] == ["yaw"]
    assert res.violations[0].excess == pytest.approx(15.0, abs=1e-6)
    assert res.direction_error_deg > 10.0  # the nearest reachable pose cannot point that way


def test_too_deep_target_blames_the_insertion() -> None:
    res = ROBOT.solve([0.0, 0.0, 200.0], entry_robot=[0.0, 0.0, 63.0])
    assert not res.reachable
    assert [v.joint for v in res.violations] == ["insertion"]
    assert res.violations[0].excess == pytest.approx(40.0, abs=1e-6)


def test_insertion_reserve_slides_the_guide_along_the_needle_line_without_an_entry_point() -> None:
    # Home guide tip (0, 0, 60) → a target 98 mm down a tilted line: with 5 mm of the 100 mm insertion kept
    # for the correction loop the guide moves 3+ mm along the same line and the needle still ends on the target.
    d = np.array([0.1, -0.05, 1.0]) / np.linalg.norm([0.1, -0.05, 1.0])
    target = ROBOT.home_tip_robot + 98.0 * d
    free = ROBOT.solve(target)
    kept = ROBOT.solve(target, insertion_reserve_mm=5.0)
    assert free.reachable and kept.reachable
    q_free, q_kept = ROBOT.from_steps(free.steps), ROBOT.from_steps(kept.steps)
    assert q_free[-1] == pytest.approx(98.0, abs=0.3)
    assert q_kept[-1] <= 95.0 + 1e-9
    # Independent check from forward kinematics: same line, same target, guide further along it.
    o_free, _, tip_free = ROBOT.needle_pose(q_free)
    o_kept, n_kept, tip_kept = ROBOT.needle_pose(q_kept)
    assert np.linalg.norm(tip_kept - target) < 0.6 and np.linalg.norm(tip_free - target) < 0.6
    assert np.degrees(np.arccos(np.clip(n_kept @ d, -1, 1))) < 0.5
    assert (o_kept - o_free) @ d >= 2.9


def test_insertion_reserve_refuses_a_fixed_entry_that_needs_the_travel_and_says_why() -> None:
    # With an entry point the guide sits 3 mm before it: the insertion is fixed at 3 + 94 = 97 mm.
    entry = np.array([0.0, 0.0, 63.0])
    target = np.array([0.0, 0.0, 157.0])
    assert ROBOT.solve(target, entry_robot=entry).reachable
    res = ROBOT.solve(target, entry_robot=entry, insertion_reserve_mm=5.0)
    assert not res.reachable
    (v,) = res.violations
    assert v.joint == "insertion" and v.value == pytest.approx(97.0, abs=1e-6) and v.limit == pytest.approx(95.0)
    assert "leaving 3.00 mm of its 100 mm travel" in res.reason and "keeps 5 mm" in res.reason
    assert not ROBOT.step_violations(res.steps)
    with pytest.raises(KinematicsError, match="insertion_reserve_mm"):
        ROBOT.solve(target, insertion_reserve_mm=-1.0)


def test_degenerate_requests_are_refused() -> None:
    with pytest.raises(KinematicsError, match="coincide"):
        ROBOT.solve([0, 0, 100], entry_robot=[0, 0, 100])
    with pytest.raises(KinematicsError, match="either"):
        ROBOT.solve([0, 0, 100], entry_robot=[0, 0, 70], direction_robot=[0, 0, 1])
    with pytest.raises(KinematicsError, match="target_robot"):
        ROBOT.solve([0, np.nan, 100])


def test_steps_and_units_round_trip() -> None:
    steps = np.array([4, -8, 12, 2, -6, 40])
    np.testing.assert_allclose(ROBOT.from_steps(steps), [1.0, -2.0, 3.0, 1.0, -3.0, 10.0])
    np.testing.assert_allclose(ROBOT.to_steps(ROBOT.from_steps(steps)), steps)
    assert [v.joint for v in ROBOT.step_violations([201, 0, 0, 0, 0, -1])] == ["lateral_x", "insertion"]


def test_a_generic_chain_without_the_closed_form_still_solves(tmp_path: Path) -> None:
    # Swap the two curved racks' axes: still a valid robot; IK must find exact solutions numerically.
    text = DEFAULT_ROBOT_CONFIG.read_text().replace('name = "height_y"\nkind = "prismatic"\naxis = [0.0, 1.0, 0.0]',
                                                    'name = "height_y"\nkind = "prismatic"\naxis = [0.0, 0.8, 0.6]')
    p = tmp_path / "tilted.toml"
    p.write_text(text)
    robot = SerialNeedleRobot.from_file(p)
    q = np.array([10.0, -5.0, 8.0, 12.0, -7.0, 50.0])
    o, n, tip = robot.needle_pose(q)
    res = robot.solve(tip, entry_robot=o + 3.0 * n)
    assert res.reachable
    np.testing.assert_allclose(res.q_exact, q, atol=1e-5)
