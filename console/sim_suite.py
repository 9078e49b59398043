"""``SimSuite``: the simulated MRI suite in-process — the simulated scanner (HTTPS + wss) and, when
available, the simulated robot controller (OpenIGTLink), sharing one world: the scanner draws the
needle where the robot REALLY put it (skipped steps included), via the controller's ``truth()``.

Used by ``needle-console sim world``, ``serve`` / ``run --headless`` on the simulated suite, benchmarks
and tests. Port 0 picks free ports; ``endpoints()`` says where everything listens.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tracker_core.geometry import FloatArray
from tracker_core.scanner.sim_render import (
    MRSimRenderer,
    NeedleState,
    SliceRenderer,
    StaticWorld,
    VolumeResliceRenderer,
    WorldSource,
)
from tracker_core.scanner.sim_server import SimScannerConfig, SimulatedScanner

log = logging.getLogger(__name__)

#: Below this exposed length (mm) the needle is still inside its guide: nothing to draw.
MIN_EXPOSED_MM = 0.5


@dataclass
class SimSuiteConfig:
    host: str = "127.0.0.1"
    scanner_port: int = 7787
    ws_port: int = 7788
    robot_port: int = 18944
    with_robot: bool = True
    """Start the simulated robot controller (if ``robot_link.sim_controller`` is importable)."""
    renderer: str = "mrsim"
    """``mrsim`` (physics, the default) or ``reslice`` (a static volume, for quick runs)."""
    slice_period_s: float = 0.289
    volume_duration_s: float = 4.0
    volume_spacing_mm: float = 1.5
    seed: int = 0
    needle_gauge: int = 14
    cert_out: Path | None = None
    robot_initial_steps: list[int] | None = None
    """Start pose of the simulated robot (whole steps per joint; default home)."""
    lesion: Any = None
    """The phantom's lesion (a ``tracker_core.mrsim.Lesion``; None: the phantom's default 23×14×7 mm box)."""
    skip_prob_at_nominal: float | None = None
    """Per-step loss probability of the simulated steppers at nominal pressure (None: the robot TOML's)."""
    step_rate_loaded_hz: float | None = None
    step_rate_unloaded_hz: float | None = None


class RobotWorld:
    """A ``WorldSource`` reading the simulated controller's in-process ``truth()``: the real needle (the
    stretch out of the guide, from the guide tip to the real tip) and the real fiducials."""

    def __init__(self, controller: Any, gauge: int = 14) -> None:
        self.controller = controller
        self.gauge = gauge

    def needle(self) -> NeedleState | None:
        tr = self.controller.truth()
        guide_tip = np.asarray(tr.T_patient_guide[:3, 3], dtype=np.float64)
        tip = np.asarray(tr.tip_patient_mm, dtype=np.float64)
        exposed = float(np.linalg.norm(tip - guide_tip))
        if exposed < MIN_EXPOSED_MM:
            return None
        d = np.asarray(tr.T_patient_guide[:3, 2], dtype=np.float64)
        return NeedleState(tip_patient=tip, direction_patient=d / np.linalg.norm(d), gauge=self.gauge,
                           length_mm=exposed, entry_patient=None)

    def fiducials_patient(self) -> FloatArray | None:
        return np.asarray(self.controller.truth().fiducials_patient_mm, dtype=np.float64)

    def fiducial_radius_mm(self) -> float:
        """The robot's fiducial spheres are drawn at the size its configuration says they are."""
        return float(self.controller.model_config.fiducial_diameter_mm) / 2.0


class SimSuite:
    """Starts and stops the simulated scanner and robot controller together (context manager)."""

    def __init__(self, config: SimSuiteConfig | None = None, *, renderer: SliceRenderer | None = None) -> None:
        self.config = config or SimSuiteConfig()
        self.robot: Any = None
        self.world: WorldSource = StaticWorld()
        self._renderer = renderer
        self.scanner: SimulatedScanner | None = None
        self._lock = threading.Lock()

    def start(self) -> SimSuite:
        cfg = self.config
        if cfg.with_robot:
            try:
                from robot_link.sim_controller import SimController, SimControllerConfig
            except ImportError as exc:
                log.warning("simulated robot controller not available (%s); scanner only", exc)
            else:
                self.robot = SimController(SimControllerConfig(
                    host=cfg.host, port=cfg.robot_port, seed=cfg.seed, initial_steps=cfg.robot_initial_steps,
                    skip_prob_at_nominal=cfg.skip_prob_at_nominal, step_rate_loaded_hz=cfg.step_rate_loaded_hz,
                    step_rate_unloaded_hz=cfg.step_rate_unloaded_hz)).start()
                self.world = RobotWorld(self.robot, gauge=cfg.needle_gauge)
        renderer = self._renderer or self._make_renderer()
        try:
            self.scanner = SimulatedScanner(renderer=renderer, world=self.world, config=SimScannerConfig(
                host=cfg.host, port=cfg.scanner_port, ws_port=cfg.ws_port, slice_period_s=cfg.slice_period_s,
                volume_duration_s=cfg.volume_duration_s)).start()
        except BaseException:
            self.stop()
            raise
        if cfg.cert_out is not None:
            Path(cfg.cert_out).write_bytes(self.scanner.certificate.cert_pem)
        return self

    def _make_renderer(self) -> SliceRenderer:
        cfg = self.config
        if cfg.renderer == "mrsim":
            simulator = None
            if cfg.lesion is not None:
                from tracker_core.mrsim import MRSimulator, Phantom

                simulator = MRSimulator(Phantom.breast(seed=cfg.seed, lesion=cfg.lesion), seed=cfg.seed)
            return MRSimRenderer(self.world, simulator=simulator, seed=cfg.seed,
                                 volume_spacing_mm=cfg.volume_spacing_mm)
        if cfg.renderer == "reslice":
            return VolumeResliceRenderer(world=self.world, seed=cfg.seed)
        raise ValueError(f"SimSuiteConfig.renderer must be 'mrsim' or 'reslice', got {cfg.renderer!r}")

    def stop(self) -> None:
        if self.scanner is not None:
            self.scanner.stop()
            self.scanner = None
        if self.robot is not None:
            self.robot.stop()
            self.robot = None

    def __enter__(self) -> SimSuite:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def scanner_url(self) -> str:
        assert self.scanner is not None, "SimSuite not started"
        return self.scanner.base_url

    @property
    def scanner_ws_url(self) -> str:
        assert self.scanner is not None, "SimSuite not started"
        return self.scanner.ws_url

    @property
    def scanner_cert_pem(self) -> bytes:
        assert self.scanner is not None, "SimSuite not started"
        return self.scanner.certificate.cert_pem

    @property
    def scanner_cert_path(self) -> Path:
        assert self.scanner is not None, "SimSuite not started"
        return self.scanner.cert_path

    @property
    def robot_url(self) -> str | None:
        return None if self.robot is None else f"igtl://{self.config.host}:{self.robot.port}"

    def endpoints(self) -> dict[str, Any]:
        return {"scanner": self.scanner_url, "scanner_images": self.scanner_ws_url, "robot": self.robot_url,
                "scanner_certificate": str(self.config.cert_out or self.scanner_cert_path)}


def config_for_scenario(scenario: Any, *, host: str = "127.0.0.1", ports: tuple[int, int, int] = (0, 0, 0),
                        with_robot: bool = True, cert_out: Path | None = None) -> SimSuiteConfig:
    """The suite settings a ``console.scenario.Scenario`` describes: phantom seed and lesion, needle gauge,
    stepper skipping and rates, scanner timing (the scenario file format: docs/scenarios.md)."""
    from tracker_core.mrsim import Lesion

    le = scenario.lesion
    lesion = (Lesion.sphere(center_patient=le.center_patient_mm, diameter_mm=le.diameter_mm) if le.kind == "sphere"
              else Lesion.box(center_patient=le.center_patient_mm, size_mm=le.size_mm))
    return SimSuiteConfig(host=host, scanner_port=ports[0], ws_port=ports[1], robot_port=ports[2],
                          with_robot=with_robot, cert_out=cert_out,
                          renderer=scenario.renderer, slice_period_s=scenario.slice_period_s,
                          volume_duration_s=scenario.volume_duration_s, seed=scenario.seed,
                          needle_gauge=scenario.needle_gauge, lesion=lesion,
                          skip_prob_at_nominal=scenario.skip_prob, step_rate_loaded_hz=scenario.step_rate_loaded_hz,
                          step_rate_unloaded_hz=scenario.step_rate_unloaded_hz)


def suite_for_scenario(scenario: Any, *, host: str = "127.0.0.1", ports: tuple[int, int, int] = (0, 0, 0)) -> SimSuite:
    """A (not yet started) suite set up as ``scenario`` describes; ports default to free ones."""
    return SimSuite(config_for_scenario(scenario, host=host, ports=ports))
