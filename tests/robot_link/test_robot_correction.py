"""Correction: skipped steps make believed and real diverge; a perfect needle observation re-references them."""

from __future__ import annotations

import time

import numpy as np
import pytest

from robot_link import (
    CorrectionPolicy,
    NeedleObservation,
    RobotClient,
    SimController,
    Truth,
    apply_correction,
    estimate_offsets,
    load_default_robot,
    needle_from_truth,
    plan_correction,
)
from tracker_core.geometry import transform_points

ROBOT = load_default_robot()


def observe(tr: Truth, *, age_s: float = 0.0, confidence: float = 0.95) -> NeedleObservation:
    """A perfect imaged needle from the ground truth: entry 3 mm out of the guide, the real tip and axis."""
    tip, d = needle_from_truth(tr)
    entry = tr.T_patient_guide[:3, 3] + 3.0 * d
    return NeedleObservation(entry, tip, d, time.time() - age_s, confidence)


def settle(c: RobotClient) -> None:
    c.wait_until_idle(10.0)


def test_skips_diverge_as_injected_and_correction_restores_agreement(
    client: RobotClient, controller: SimController
) -> None:
    client.set_state("MANUAL")
    client.move_joints([40, -20, 12, 10, -8, 0])
    settle(client)
    tr0 = client.sim_truth()
    assert tr0.q_real == tr0.q_believed  # trusted reference: nothing lost yet
    client.sim_inject("skip", joint="yaw", steps=3)
    client.sim_inject("skip", joint="pitch", steps=2)
    client.move_joints([40, -20, 12, 20, -14, 0])
    settle(client)
    client.insert(30.0)
    settle(client)
    tr = client.sim_truth()
    diff = np.subtract(tr.q_believed, tr.q_real)
    assert diff.tolist() == [0, 0, 0, 3, -2, 0]  # yaw short by 3 steps, pitch by 2 (moving negative)

    target = tr.tip_patient_mm + 15.0 * needle_from_truth(tr)[1]
    plan = plan_correction(ROBOT, tr.T_patient_robot, tr.q_believed, observe(tr), target,
                           suspect_joints=["yaw", "pitch", "insertion"])
    assert plan.decision == "continue" and plan.reref_steps is not None and not plan.limited
    np.testing.assert_allclose(plan.estimate.offset_steps, -diff, atol=0.05)  # type: ignore[union-attr]
    apply_correction(client, plan)
    after = client.sim_truth()
    assert np.max(np.abs(np.subtract(after.q_believed, after.q_real))) <= 1
    assert after.q_real == tr.q_real  # REREF_ does not move the robot


def test_pressure_drop_is_corrected_over_bounded_updates(client: RobotClient, controller: SimController) -> None:
    client.set_state("MANUAL")
    client.move_joints([0, 0, 0, 6, 4, 40])
    settle(client)
    client.sim_inject("pressureDrop", supply_kPa=80.0, duration_s=0.5, joints=["lateral_x"])
    client.move_joints([13, 0, 0, 6, 4, 40])  # finishes while the rack is disengaged
    settle(client)
    time.sleep(0.6)
    tr = client.sim_truth()
    lost = tr.q_believed[0] - tr.q_real[0]
    assert lost == 12  # 13 steps counted, rack 3 pitches (of 4 steps) behind, it snapped forward 1
    pol = CorrectionPolicy(max_correction_steps=8)
    target = tr.tip_patient_mm + 30.0 * needle_from_truth(tr)[1]
    for expected_left in (4, 0):
        tr = client.sim_truth()
        plan = plan_correction(ROBOT, tr.T_patient_robot, tr.q_believed, observe(tr), target, policy=pol,
                               suspect_joints=["lateral_x"])
        assert plan.reref_steps is not None
        assert abs(plan.reref_steps[0] - tr.q_believed[0]) <= pol.max_correction_steps
        apply_correction(client, plan)
        now = client.sim_truth()
        assert now.q_believed[0] - now.q_real[0] == expected_left
    assert plan.limited is False


def test_all_joints_suspect_reports_the_unobservable_combination(controller: SimController) -> None:
    tr = controller.truth()
    q_real = np.array([40, -20, 12, 20, -14, 120])
    qb = q_real + np.array([0, 0, 0, 3, 0, -4])
    tr = Truth(tuple(q_real), tuple(qb), tr.T_patient_robot,
               tr.T_patient_robot @ ROBOT.guide_pose_steps(q_real),
               transform_points(tr.T_patient_robot, ROBOT.needle_tip_steps(q_real)), tr.fiducials_patient_mm)
    est = estimate_offsets(ROBOT, tr.T_patient_robot, qb, observe(tr))
    # Guide sliding along the needle vs. insertion: the image cannot tell them apart.
    assert len(est.unobservable) == 1 and "insertion" in est.unobservable[0]
    assert est.fit_residual_mm < 1e-3
    _, n_b, tip_b = ROBOT.needle_pose(ROBOT.from_steps(qb + est.offset_steps))
    _, n_r, tip_r = ROBOT.needle_pose(ROBOT.from_steps(q_real))
    np.testing.assert_allclose(tip_b, tip_r, atol=1e-3)  # the needle itself is recovered exactly
    np.testing.assert_allclose(n_b, n_r, atol=1e-4)
    assert est.offset_steps[3] == pytest.approx(-3.0, abs=0.05)  # rack angles are observable
    # Restricted to the joints that moved, it is exact.
    est2 = estimate_offsets(ROBOT, tr.T_patient_robot, qb, observe(tr), suspect_joints=["yaw", "insertion"])
    np.testing.assert_allclose(est2.offset_steps, [0, 0, 0, -3, 0, 4], atol=0.02)
    assert est2.unobservable == ()


def _truth_at(controller: SimController, q_real: list[int], q_bel: list[int]) -> Truth:
    T_pr = controller.T_patient_robot_true
    return Truth(tuple(q_real), tuple(q_bel), T_pr, T_pr @ ROBOT.guide_pose_steps(q_real),
                 transform_points(T_pr, ROBOT.needle_tip_steps(q_real)), controller.truth().fiducials_patient_mm)


def test_decisions_continue_replan_retract(controller: SimController) -> None:
    T_pr = controller.T_patient_robot_true
    q_plan = [20, 0, 8, 10, -6, 0]
    on_path = transform_points(T_pr, ROBOT.needle_tip_steps([20, 0, 8, 10, -6, 240]))
    # Yaw lost 6 steps (3°): at 60 mm the path misses by ~3 mm > 2 mm.
    for depth_steps, decision in ((0, "replan"), (80, "retract")):
        q_real = [20, 0, 8, 4, -6, depth_steps]
        q_bel = [20, 0, 8, 10, -6, depth_steps]
        tr = _truth_at(controller, q_real, q_bel)
        plan = plan_correction(ROBOT, T_pr, q_bel, observe(tr), on_path, suspect_joints=["yaw"])
        assert plan.decision == decision, plan.reason
        assert plan.miss_mm > 2.0 and plan.reref_steps == q_real
        assert plan.joints_setpoint is not None and not ROBOT.step_violations(plan.joints_setpoint)
        new_tip_path = ROBOT.needle_pose(ROBOT.from_steps(plan.joints_setpoint))
        o, n, _ = new_tip_path
        tgt_r = ROBOT.needle_tip_steps([20, 0, 8, 10, -6, 240])
        v = tgt_r - o
        assert np.linalg.norm(v - (v @ n) * n) < 1.0  # the re-planned line passes the target
        if decision == "retract":
            assert plan.insert_mm == -10.0 and plan.joints_setpoint[-1] == depth_steps - 40
    tr = _truth_at(controller, q_plan, q_plan)
    plan = plan_correction(ROBOT, T_pr, q_plan, observe(tr), on_path)
    assert plan.decision == "continue" and plan.reref_steps is None and plan.miss_mm < 0.5


def test_reorientation_is_bounded_per_update(controller: SimController) -> None:
    T_pr = controller.T_patient_robot_true
    on_path = transform_points(T_pr, ROBOT.needle_tip_steps([20, 0, 8, 10, -6, 240]))
    q_real = [20, 0, 8, 4, -6, 80]
    tr = _truth_at(controller, q_real, [20, 0, 8, 10, -6, 80])
    pol = CorrectionPolicy(max_reorient_steps=2)
    plan = plan_correction(ROBOT, T_pr, tr.q_believed, observe(tr), on_path, policy=pol, suspect_joints=["yaw"])
    assert plan.decision == "retract" and plan.limited and "bounded" in plan.reason
    assert plan.joints_setpoint is not None
    assert np.max(np.abs(np.subtract(plan.joints_setpoint[:-1], q_real[:-1]))) <= 2


def test_stale_low_confidence_or_inexplicable_observations_are_not_acted_on(controller: SimController) -> None:
    tr = _truth_at(controller, [20, 0, 8, 4, -6, 80], [20, 0, 8, 10, -6, 80])
    tgt = tr.tip_patient_mm
    stale = plan_correction(ROBOT, tr.T_patient_robot, tr.q_believed, observe(tr, age_s=5.0), tgt)
    assert stale.decision == "hold" and "stale" in stale.reason and stale.reref_steps is None
    unsure = plan_correction(ROBOT, tr.T_patient_robot, tr.q_believed, observe(tr, confidence=0.2), tgt)
    assert unsure.decision == "hold" and "confidence" in unsure.reason
    obs = observe(tr)
    bent = NeedleObservation(obs.entry_patient, np.add(obs.tip_patient, [0.0, 15.0, 0.0]), obs.axis_patient,
                             obs.timestamp_s, 0.9)
    odd = plan_correction(ROBOT, tr.T_patient_robot, tr.q_believed, bent, tgt, suspect_joints=["insertion"])
    assert odd.decision == "hold" and "cannot explain" in odd.reason


def test_corrections_never_leave_the_limits(controller: SimController) -> None:
    # Believed at the x limit, real beyond what a REREF could say: the counts are clipped to the limits.
    T_pr = controller.T_patient_robot_true
    q_real = [200, 0, 0, 0, 0, 40]
    q_bel = [196, 0, 0, 0, 0, 40]
    tr = _truth_at(controller, q_real, q_bel)
    pol = CorrectionPolicy(max_correction_steps=2)
    plan = plan_correction(ROBOT, T_pr, q_bel, observe(tr), tr.tip_patient_mm, policy=pol,
                           suspect_joints=["lateral_x"])
    assert plan.reref_steps == [198, 0, 0, 0, 0, 40] and plan.limited


def test_observation_validation() -> None:
    with pytest.raises(ValueError, match="confidence"):
        NeedleObservation(np.zeros(3), np.ones(3), np.ones(3), 0.0, 1.5)
    with pytest.raises(ValueError, match="axis_patient"):
        NeedleObservation(np.zeros(3), np.ones(3), np.zeros(3), 0.0, 0.5)
    with pytest.raises(ValueError, match="tip_patient"):
        NeedleObservation(np.zeros(3), [1, 2], np.ones(3), 0.0, 0.5)


def test_offsets_under_the_deadband_are_not_re_referenced(controller: SimController) -> None:
    q_real = [40, -20, 12, 20, -14, 120]
    for lost, rerefs in ((1, False), (2, True), (3, True)):
        q_bel = [*q_real[:3], q_real[3] + lost, *q_real[4:]]
        tr = _truth_at(controller, q_real, q_bel)
        target = tr.tip_patient_mm + 20.0 * needle_from_truth(tr)[1]
        plan = plan_correction(ROBOT, tr.T_patient_robot, tr.q_believed, observe(tr), target,
                               suspect_joints=["yaw"])
        assert plan.estimate is not None and round(float(plan.estimate.offset_steps[3])) == -lost
        if rerefs:
            assert plan.reref_steps == q_real, lost
        else:  # one step of yaw is within an estimate's noise: the believed count stays
            assert plan.reref_steps is None, lost


def test_a_wrong_tip_depth_re_references_nothing_and_still_sets_the_depth_to_go(
    client: RobotClient, controller: SimController
) -> None:
    """The image's tip depth is its least reliable number (a mask that ran on into the lesion): the joints are
    re-referenced from the needle's line, and the depth still to go is the observed one."""
    client.set_state("MANUAL")
    client.move_joints([10, -6, 4, 8, -4, 0])
    settle(client)
    client.insert(40.0)
    settle(client)
    tr = client.sim_truth()
    assert tr.q_real == tr.q_believed
    good = observe(tr)
    d = good.axis_patient
    wrong = NeedleObservation(good.entry_patient, good.tip_patient + 6.0 * d, d, good.timestamp_s, 0.95)
    target = tr.tip_patient_mm + 20.0 * d
    plan = plan_correction(ROBOT, tr.T_patient_robot, tr.q_believed, wrong, target)
    assert plan.decision == "continue" and plan.reref_steps is None
    assert np.max(np.abs(plan.estimate.offset_steps)) < 1.0  # type: ignore[union-attr]
    assert plan.ahead_mm == pytest.approx(14.0, abs=0.3)  # the observed tip, 6 mm further in
    # With the depth in the fit and a weak prior on every joint, the same observation re-references by many steps.
    loose = CorrectionPolicy(tip_depth_weight=1.0, insertion_prior_sigma_steps=0.0)
    plan2 = plan_correction(ROBOT, tr.T_patient_robot, tr.q_believed, wrong, target, policy=loose)
    assert plan2.reref_steps is not None
    assert np.max(np.abs(np.subtract(plan2.reref_steps, tr.q_believed))) >= 6
