"""The simulated suite: scanner and robot controller share one world; ``sim world`` serves it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from console.scenario import ScenarioError, load_scenario
from console.sim_suite import SimSuite, SimSuiteConfig, config_for_scenario
from tracker_core.geometry import SlicePose
from tracker_core.scanner import AccessIClient, simulator_licence_path

pytestmark = pytest.mark.timeout(90)
ROOT = Path(__file__).resolve().parents[2]


INSERTED_30MM = [0, 0, 0, 0, 0, 120]  # insertion joint: 120 steps × 0.25 mm


@pytest.mark.parametrize("steps", [None, INSERTED_30MM])
def test_scanner_draws_the_robots_real_needle_and_fiducials(tmp_path: Path, steps: list[int] | None) -> None:
    pytest.importorskip("robot_link.sim_controller")
    cert = tmp_path / "scanner.pem"
    cfg = SimSuiteConfig(scanner_port=0, ws_port=0, robot_port=0, slice_period_s=0.03, volume_spacing_mm=6.0,
                         cert_out=cert, robot_initial_steps=steps)
    with SimSuite(cfg) as suite:
        assert suite.robot is not None and suite.robot_url is not None
        c = AccessIClient(suite.scanner_url, ws_url=suite.scanner_ws_url, ca_file=cert)
        try:
            assert c.is_active()
            c.register(simulator_licence_path())
            truth = c.call("GET", "simulation", "getTruth").value  # simulator-only service
        finally:
            c.close()
        real = suite.robot.truth()
        assert np.allclose(truth["fiducials_patient_mm"], real.fiducials_patient_mm)
        world_needle = suite.world.needle()
        if steps is None:  # at home the needle is inside its guide: nothing to draw
            assert world_needle is None and truth["needle"] is None
        else:
            assert world_needle is not None and world_needle.length_mm == pytest.approx(30.0)
            assert np.allclose(truth["needle"]["tip_patient_mm"], real.tip_patient_mm)
            assert np.allclose(truth["needle"]["direction_patient"],
                               real.T_patient_guide[:3, 2] / np.linalg.norm(real.T_patient_guide[:3, 2]))


def test_scenario_settings_and_errors(tmp_path: Path) -> None:
    p = tmp_path / "s.json"
    p.write_text(json.dumps({"seed": 4, "needle_gauge": 18, "scanner": {"slice_period_s": 0.1},
                             "lesion": {"kind": "sphere", "center_patient_mm": [5, -10, 0], "diameter_mm": 5},
                             "robot": {"skip_prob": 0.02}}))
    cfg = config_for_scenario(load_scenario(p))
    assert (cfg.seed, cfg.needle_gauge, cfg.slice_period_s, cfg.skip_prob_at_nominal) == (4, 18, 0.1, 0.02)
    assert np.allclose(cfg.lesion.center_patient, [5, -10, 0])
    p.write_text(json.dumps({"scanner": {"slice_period_s": -1}}))
    with pytest.raises(ScenarioError, match=r"scanner\.slice_period_s"):
        load_scenario(p)
    p.write_text(json.dumps({"scanner": {"slice_perod_s": 1}}))
    with pytest.raises(ScenarioError, match="unknown key"):
        load_scenario(p)
    p.write_text("{")
    with pytest.raises(ScenarioError, match="not valid JSON"):
        load_scenario(p)
    fault = {"kind": "pressure_drop", "after_state": "tracking", "supply_kPa": 400, "duration_s": 5}
    p.write_text(json.dumps({"faults": [{**fault, "in_motion": True}, fault]}))
    armed, plain = load_scenario(p).faults
    assert armed.in_motion and not plain.in_motion
    assert armed.params == plain.params == {"supply_kPa": 400, "duration_s": 5}  # in_motion is not a parameter
    p.write_text(json.dumps({"faults": [{**fault, "in_motion": "yes"}]}))
    with pytest.raises(ScenarioError, match=r"faults\[0\]: in_motion must be true or false"):
        load_scenario(p)


def test_sim_world_command_serves_and_writes_its_certificate(tmp_path: Path) -> None:
    cert = tmp_path / "cert.pem"
    proc = subprocess.Popen([sys.executable, "-m", "console.cli", "sim", "world", "--scanner-port", "0",
                             "--ws-port", "0", "--robot-port", "0", "--renderer", "reslice", "--cert-out", str(cert),
                             "--run-for", "20"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("scanner (Access-i REST): https://127.0.0.1:")
        url = line.split(": ", 1)[1].strip().removesuffix("/SRC/v2/product/")
        deadline = time.monotonic() + 5
        while not cert.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        c = AccessIClient(url, ca_file=cert)  # verifies TLS against the written certificate
        try:
            assert c.is_active() and c.version() == "2.0"
        finally:
            c.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_sim_world_exits_when_the_console_that_started_it_dies(tmp_path: Path) -> None:
    # A "console" process starts the suite with --parent-pid (as SimSuiteProcess does), prints the suite's pid
    # and dies without stopping it; the orphaned suite must not linger on its ports (--run-for bounds it).
    starter = (
        "import subprocess, sys, os\n"
        "p = subprocess.Popen([sys.executable, '-m', 'console.cli', 'sim', 'world', '--scanner-port', '0',"
        " '--ws-port', '0', '--robot-port', '0', '--renderer', 'reslice', '--no-robot', '--run-for', '60',"
        " '--parent-pid', str(os.getpid())], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)\n"
        "print(p.stdout.readline().strip() and p.pid, flush=True)\n"
        "os._exit(0)\n")
    out = subprocess.run([sys.executable, "-c", starter], cwd=ROOT, capture_output=True, text=True, timeout=60)
    pid = int(out.stdout.strip())
    deadline = time.monotonic() + 20
    alive = True
    while alive and time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
            time.sleep(0.1)
        except ProcessLookupError:
            alive = False
        else:  # a zombie (exited, not reaped by its new parent) counts as gone
            stat = Path(f"/proc/{pid}/stat")
            alive = not (stat.exists() and stat.read_text().split(")")[-1].split()[0] == "Z")
    if alive:
        os.kill(pid, 9)
    assert not alive, "the suite outlived the console that started it"


def test_frames_are_rendered_with_the_robots_real_needle(tmp_path: Path) -> None:
    pytest.importorskip("robot_link.sim_controller")
    cfg = SimSuiteConfig(scanner_port=0, ws_port=0, robot_port=0, slice_period_s=0.03, volume_spacing_mm=6.0,
                         robot_initial_steps=INSERTED_30MM)
    with SimSuite(cfg) as suite:
        tip = suite.robot.truth().tip_patient_mm
        c = AccessIClient(suite.scanner_url, ws_url=suite.scanner_ws_url, ca_pem=suite.scanner_cert_pem)
        try:
            c.register(simulator_licence_path())
            stream = c.open_image_stream()
            c.request_control()
            rt = c.find_template(interactive=True)
            axial = SlicePose.from_vectors(tip, [0, 0, 1], [1, 0, 0], [0, 1, 0])
            c.open_template(rt.id)
            for g in range(3):
                c.set_base_resolution(g, 64)
                c.set_field_of_view_read(g, 128.0)
            c.set_slice_pose(0, axial)
            c.close_template()
            c.start(rt.id)
            stream.wait_for_geometry(0, axial, timeout_s=20.0)
            truth = c.call("GET", "simulation", "getTruth").value
            drawn = truth["lastFrameTruth"]["0"]
            assert drawn["renderer"] == "mrsim"
            assert np.allclose(drawn["needle"]["tip_patient"], tip, atol=1e-6)  # the REAL tip, from the robot
            assert drawn["artifact_pixels"] > 0
            c.stop()
        finally:
            c.close()


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs Linux CPU affinity and 2 CPUs")
def test_the_suite_in_a_child_process_can_be_kept_on_a_cpu_of_its_own() -> None:
    """``SimSuiteProcess(cpus=...)`` (bench timing ``suite=pinned``): the child and every thread it starts run
    only there; this process keeps its own CPUs; a set that is not this process's is refused before starting."""
    from console.sim_process import SimSuiteProcess

    mine = os.sched_getaffinity(0)
    last = frozenset({max(mine)})
    with pytest.raises(ValueError, match="subset"):
        SimSuiteProcess(cpus=frozenset({max(mine) + 64}))
    proc = SimSuiteProcess(cpus=last).start()
    try:
        assert proc.proc is not None
        tids = [int(t) for t in os.listdir(f"/proc/{proc.proc.pid}/task")]
        assert len(tids) > 1  # its servers' threads, started after the affinity was set
        assert all(os.sched_getaffinity(t) == last for t in tids)
        assert os.sched_getaffinity(0) == mine
    finally:
        proc.stop()
