"""The iSYS1-like robot model: closed-form IK, limits, reachability overlays, set-point bodies, config."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_link.isys1 import (
    ISys1Config,
    ISys1ConfigError,
    ISys1Model,
    JointTarget,
    UnreachablePlanError,
    joints_setpoint_body,
    parse_joints_setpoint_body,
)


def test_config_defaults(model: ISys1Model) -> None:
    c = model.config
    assert (c.limits.x_mm, c.limits.y_mm, c.limits.a_deg, c.limits.b_deg) == (20.0, 20.0, 30.0, 30.0)
    assert c.spheres_mm.shape == (5, 3) and c.sphere_diameter_mm == 5.0


@pytest.mark.parametrize("q", [JointTarget(0, 0, 0, 0), JointTarget(12.0, -7.0, 20.0, -15.0),
                               JointTarget(-19.0, 19.0, -29.0, 29.0)])
def test_ik_inverts_fk(model: ISys1Model, q: JointTarget) -> None:
    T = model.forward(q)
    n = T[:3, 2]
    a, b = math.radians(q.a_deg), math.radians(q.b_deg)
    expected = np.array([math.sin(b), -math.sin(a) * math.cos(b), math.cos(a) * math.cos(b)])
    assert n @ expected == pytest.approx(1.0)
    entry, target = T[:3, 3] + 10 * n, T[:3, 3] + 70 * n
    sol = model.inverse(entry, target)
    assert sol.reachable
    np.testing.assert_allclose(sol.q.as_list(), q.as_list(), atol=1e-9)
    assert sol.insertion_mm == pytest.approx(70.0)


def test_limits_and_refusals_name_the_joint(model: ISys1Model) -> None:
    assert model.check_limits(JointTarget(20.0, -20.0, 30.0, -30.0)) == ()
    bad = model.check_limits(JointTarget(20.5, 0, 0, -31.0))
    assert len(bad) == 2 and bad[0].startswith("X = +20.50 mm outside ±20") and bad[1].startswith("B = -31.00 deg")
    # too steep: 40° about x
    s = model.inverse([0, 0, 30], [0, -math.tan(math.radians(40)) * 60, 90])
    assert not s.reachable and any(r.startswith("A = +40.00 deg") for r in s.reasons)
    # pivot outside the XY rectangle
    s = model.inverse([30, 0, 30], [30, 0, 90])
    assert not s.reachable and any(r.startswith("X = +30.00 mm") for r in s.reasons)
    # pointing out of the patient, or past the needle
    assert "away from the patient" in model.inverse([0, 0, 90], [0, 0, 30]).reasons[0]
    assert "needle beyond" in model.inverse([0, 0, 30], [0, 0, 400]).reasons[0]
    with pytest.raises(UnreachablePlanError, match="unreachable: X"):
        model.plan_or_refuse([30, 0, 30], [30, 0, 90], np.eye(4))


def test_reachability_polylines(model: ISys1Model) -> None:
    polys = model.reachability_polylines_robot(100.0)
    rect = polys["xy_rectangle"]
    assert np.allclose(np.abs(rect[:, :2]), 20.0) and np.allclose(rect[:, 2], 0.0)
    ang = polys["angulation_limit"]
    assert np.allclose(ang[:, 2], 100.0) and np.allclose(ang[0], ang[-1])
    for p in ang[:-1]:  # each boundary point is reachable from the pivot with one angle exactly at its limit
        s = model.inverse([0, 0, 0], p)
        a, b = abs(s.q.a_deg), abs(s.q.b_deg)
        assert max(a, b) == pytest.approx(30.0, abs=1e-6) and a <= 30 + 1e-6 and b <= 30 + 1e-6
    T = np.eye(4)
    T[:3, 3] = [5, 6, 7]
    assert np.allclose(model.reachability_polylines_patient(T, 100.0)["xy_rectangle"], rect + np.array([5.0, 6.0, 7.0]))


def test_setpoint_body_round_trip_and_refusal(model: ISys1Model) -> None:
    q = JointTarget(1.5, -2.25, 10.0, -5.5)
    body = joints_setpoint_body(q, model)  # whole steps of 0.05 mm / 0.05 deg (static/robots/isys1_like.toml)
    assert body == {"q": [30, -45, 200, -110, 0], "unit": "steps"}
    assert parse_joints_setpoint_body('{"q": [30, -45, 200, -110, 0], "unit": "steps"}', model) == q
    with pytest.raises(UnreachablePlanError, match=r"A = \+45\.00 deg"):
        joints_setpoint_body(JointTarget(0, 0, 45.0, 0), model)
    with pytest.raises(ValueError, match="unit"):
        parse_joints_setpoint_body({"q": [0, 0, 0, 0, 0], "unit": "mm_deg"})
    with pytest.raises(ValueError, match="five whole steps"):
        parse_joints_setpoint_body({"q": [0, 0, 0, 0], "unit": "steps"})
    with pytest.raises(ValueError, match="five whole steps"):
        parse_joints_setpoint_body({"q": [0, 0, 0.5, 0, 0], "unit": "steps"})


def test_bad_config_names_file_and_key(tmp_path) -> None:
    p = tmp_path / "r.toml"
    p.write_text("[limits]\nx_mm = 20\ny_mm = 20\na_deg = 30\n[guide]\ntip_offset_mm = 1\nmax_insertion_mm = 9\n")
    with pytest.raises(ISys1ConfigError, match=r"r\.toml: missing \[limits\] b_deg"):
        ISys1Config.from_toml(p)
    p.write_text("[limits]\nx_mm = 'wide'\n")
    with pytest.raises(ISys1ConfigError, match="x_mm = 'wide' is not a number"):
        ISys1Config.from_toml(p)
    with pytest.raises(ISys1ConfigError, match="no such robot config"):
        ISys1Config.from_toml(tmp_path / "none.toml")
