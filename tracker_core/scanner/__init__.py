"""The scanner link: the Access-i client (REST + websocket image stream) and the simulated scanner.

Contract: shared/access-i.md; implementation notes: docs/access-i-implementation.md. The client
(``AccessIClient``, ``ImageStream``, ``ScannerFrame``) never depends on the simulator (``sim_*``
modules, imported on demand: ``from tracker_core.scanner.sim_server import SimulatedScanner``).
"""

from .client import AccessIClient, ExecutionState, HostControlState, TemplateInfo
from .errors import (
    FrameError,
    ScannerDisconnected,
    ScannerError,
    ScannerProtocolError,
    ScannerRefused,
    ScannerTimeout,
)
from .frames import ScannerFrame, decode_frame
from .licence import Licence, LicenceError, load_licence, simulator_licence_path
from .series import VolumeAssembler, assemble_volume
from .stream import ImageStream, StreamEvent, StreamStats
from .tls import client_ssl_context

__all__ = [
    "AccessIClient",
    "ExecutionState",
    "FrameError",
    "HostControlState",
    "ImageStream",
    "Licence",
    "LicenceError",
    "ScannerDisconnected",
    "ScannerError",
    "ScannerFrame",
    "ScannerProtocolError",
    "ScannerRefused",
    "ScannerTimeout",
    "StreamEvent",
    "StreamStats",
    "TemplateInfo",
    "VolumeAssembler",
    "assemble_volume",
    "client_ssl_context",
    "decode_frame",
    "load_licence",
    "simulator_licence_path",
]
