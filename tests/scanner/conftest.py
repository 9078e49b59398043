"""A simulated scanner on loopback (free ports, fast acquisition) shared by the scanner-link tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tracker_core.scanner import AccessIClient, simulator_licence_path
from tracker_core.scanner.sim_render import MRSimRenderer, StaticWorld
from tracker_core.scanner.sim_server import SimScannerConfig, SimulatedScanner

SMALL_MATRIX = 64
SMALL_FOV_MM = 192.0
FAST = SimScannerConfig(port=0, ws_port=0, slice_period_s=0.03, volume_duration_s=0.4, prepare_s=0.01)


@pytest.fixture(scope="session")
def world() -> StaticWorld:
    return StaticWorld()


@pytest.fixture(scope="session")
def scanner(world: StaticWorld) -> Iterator[SimulatedScanner]:
    # The real physics renderer, kept small: 6 mm volume voxels, 64×64 slices (set in ``sim`` below).
    renderer = MRSimRenderer(world, volume_spacing_mm=6.0)
    sim = SimulatedScanner(renderer=renderer, world=world, config=FAST).start()
    yield sim
    sim.stop()


@pytest.fixture()
def sim(scanner: SimulatedScanner, world: StaticWorld) -> Iterator[SimulatedScanner]:
    scanner.reset()
    world.set_needle(None)
    with scanner.state.lock:
        for t in scanner.state.templates.values():
            if t.dimension == "2D":
                t.is_interactive = True  # a test may have turned it off
                for g in t.groups:
                    g.base_resolution, g.fov_read_mm = SMALL_MATRIX, SMALL_FOV_MM
    yield scanner
    scanner.reset()


def make_client(sim: SimulatedScanner, **kw: object) -> AccessIClient:
    return AccessIClient(sim.base_url, ws_url=sim.ws_url, ca_file=sim.cert_path, **kw)  # type: ignore[arg-type]


@pytest.fixture()
def client(sim: SimulatedScanner) -> Iterator[AccessIClient]:
    c = make_client(sim)
    yield c
    c.close()


@pytest.fixture()
def registered(client: AccessIClient) -> AccessIClient:
    client.register(simulator_licence_path())
    return client
