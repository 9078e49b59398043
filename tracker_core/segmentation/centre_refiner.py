"""The learned cross-section centre refiner: where in a cross-section the needle crosses it, from the image.

The axis from the two cross-sections runs through their masks' centroids, and the centroid of a susceptibility
artifact is not the needle: the readout shifts the dipole pattern's lobes by their off-resonance, the tissue
around the needle makes it lopsided, and the segmenter's mask adds its own errors (measured on simulated
cross-sections: the simulator's own label's centroid is 0.5 mm off along the readout, the segmenter's ~1 mm rms;
docs/tracking.md). The direction out of the refined plane, which the refined slice cannot see, rests on these
centres alone.

A patch is sampled around the mask's centroid on a grid aligned with the physics — ``e1`` the in-plane direction
of B0's projection (the readout's where B0 runs nearly along the normal), ``e2 = n × e1`` — ±6 mm at 0.75 mm,
from the normalised image and the segmenter's ``axial`` probability. A small network, given also cos θ (needle to
B0) and the readout direction in (e1, e2), returns the crossing's offset from the centroid (mm, along e1 and e2),
clipped to ``max_offset_mm``. Trained on simulated cross-sections (``needle-console train-refiners --kind
centre``) segmented by one segmenter, whose SHA-256 the file records.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn

from tracker_core.geometry import check_affine
from tracker_core.localization.tip_offset import angle_to_b0_deg

from .errors import SegmenterError
from .normalize import normalize_image
from .plane_patch import sample_plane_grid
from .weight_files import read_refiner_file

CENTRE_REFINER_FORMAT = "needle-console/centre-refiner"
CENTRE_REFINER_FORMAT_VERSION = 1
DEFAULT_CENTRE_REFINER = Path(__file__).resolve().parents[2] / "static" / "models" / "centre_refiner.pt"
#: Patch grid (mm) along e1 and e2 about the centroid.
PATCH_MM: NDArray[np.float64] = np.arange(-6.0, 6.0 + 1e-9, 0.75)
#: Scalars: cos θ, the readout's components along e1 and e2.
N_SCALARS = 3


def centre_frame(T_patient_pixel: ArrayLike, b0_patient: ArrayLike
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """``(e1, e2, n)``: B0's projection into the slice's plane (the readout if that is shorter than 0.2), the
    in-plane perpendicular ``n × e1``, and the slice normal — unit vectors, patient frame."""
    T = check_affine(T_patient_pixel, "T_patient_pixel")
    n = np.cross(T[:3, 0], T[:3, 1])
    n /= float(np.linalg.norm(n))
    b = np.asarray(b0_patient, dtype=np.float64).reshape(3)
    b = b / float(np.linalg.norm(b))
    e1 = b - float(b @ n) * n
    if float(np.linalg.norm(e1)) < 0.2:
        e1 = T[:3, 1] - float(T[:3, 1] @ n) * n
    e1 /= float(np.linalg.norm(e1))
    return e1, np.cross(n, e1), n


def centre_patch(image01: NDArray[np.floating], probability: NDArray[np.floating], T_patient_pixel: ArrayLike,
                 centre_patient: ArrayLike, e1: ArrayLike, e2: ArrayLike) -> NDArray[np.float32]:
    """``(2, len(PATCH_MM), len(PATCH_MM))``: both maps sampled bilinearly at ``centre + x·e1 + y·e2``."""
    if np.ndim(image01) != 2 or np.shape(probability) != np.shape(image01):
        raise ValueError(f"image and probability must be 2D arrays of one shape, got {np.shape(image01)} and "
                         f"{np.shape(probability)}")
    return sample_plane_grid((image01, probability), T_patient_pixel, centre_patient, e1, e2, PATCH_MM, PATCH_MM)


def centre_scalars(T_patient_pixel: ArrayLike, axis_patient: ArrayLike, b0_patient: ArrayLike,
                   e1: ArrayLike, e2: ArrayLike) -> NDArray[np.float32]:
    """cos θ (needle to B0) and the readout direction's components along ``e1`` and ``e2``."""
    T = check_affine(T_patient_pixel, "T_patient_pixel")
    read = T[:3, 1] / float(np.linalg.norm(T[:3, 1]))
    theta = angle_to_b0_deg(axis_patient, b0_patient)
    return np.array([np.cos(np.radians(theta)), float(read @ np.asarray(e1)), float(read @ np.asarray(e2))],
                    dtype=np.float32)


class CentreRefinerNet(nn.Module):
    """Three 3×3 convolutions (2 → 12 → 24 → 32, strided to 5 × 5) and a head with the scalars → (Δe1, Δe2)."""

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(2, 12, 3, padding=1), nn.ReLU(),
            nn.Conv2d(12, 24, 3, padding=1, stride=2), nn.ReLU(),
            nn.Conv2d(24, 32, 3, padding=1, stride=2), nn.ReLU())
        with torch.no_grad():
            n_feat = int(self.features(torch.zeros(1, 2, len(PATCH_MM), len(PATCH_MM))).numel())
        self.head = nn.Sequential(nn.Linear(n_feat + N_SCALARS, 64), nn.ReLU(), nn.Linear(64, 2))

    def forward(self, patch: torch.Tensor, scalars: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.head(torch.cat([self.features(patch).flatten(1), scalars], dim=1))
        return out


class CentreRefiner:
    """A trained :class:`CentreRefinerNet`, its largest offset and the segmenter it is for."""

    def __init__(self, net: CentreRefinerNet, max_offset_mm: float, segmenter_sha256: str,
                 meta: dict[str, object] | None = None, name: str = "centre-refiner") -> None:
        if not (np.isfinite(max_offset_mm) and max_offset_mm > 0):
            raise SegmenterError(f"centre refiner max_offset_mm must be finite and > 0, got {max_offset_mm}")
        self.net = net.eval()
        self.max_offset_mm = float(max_offset_mm)
        self.segmenter_sha256 = str(segmenter_sha256)
        self.meta = dict(meta or {})
        self.name = name

    def centre_patient(self, image: object, probability: NDArray[np.floating], T_patient_pixel: ArrayLike,
                       centroid_patient: ArrayLike, axis_patient: ArrayLike, b0_patient: ArrayLike
                       ) -> NDArray[np.float64]:
        """Where the needle crosses the slice (patient mm): the centroid moved by the network's offset, whose
        length is clipped to ``max_offset_mm``."""
        e1, e2, _ = centre_frame(T_patient_pixel, b0_patient)
        x = centre_patch(normalize_image(image), probability, T_patient_pixel, centroid_patient, e1, e2)
        z = centre_scalars(T_patient_pixel, axis_patient, b0_patient, e1, e2)
        with torch.no_grad():
            d = self.net(torch.from_numpy(x[None]), torch.from_numpy(z[None]))[0].numpy().astype(np.float64)
        norm = float(np.linalg.norm(d))
        if norm > self.max_offset_mm:
            d *= self.max_offset_mm / norm
        out: NDArray[np.float64] = np.asarray(centroid_patient, dtype=np.float64).reshape(3) + d[0] * e1 + d[1] * e2
        return out


def save_centre_refiner(path: str | Path, net: CentreRefinerNet, max_offset_mm: float, segmenter_sha256: str,
                        meta: dict[str, object] | None = None) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to(torch.float32).clone() for k, v in net.state_dict().items()}
    torch.save({"format": CENTRE_REFINER_FORMAT, "format_version": CENTRE_REFINER_FORMAT_VERSION,
                "state_dict": state, "max_offset_mm": float(max_offset_mm),
                "segmenter_sha256": str(segmenter_sha256), "meta": dict(meta or {})}, p)
    return p


def load_centre_refiner(path: str | Path | None = None) -> CentreRefiner:
    """The shipped centre refiner (``path=None``) or the one in a weight file (a :class:`SegmenterError` naming
    the file and what is wrong otherwise)."""
    p = DEFAULT_CENTRE_REFINER if path is None else Path(path)
    net = CentreRefinerNet()
    blob = read_refiner_file(p, CENTRE_REFINER_FORMAT, CENTRE_REFINER_FORMAT_VERSION, "centre refiner", net)
    m = blob.get("max_offset_mm")
    if not isinstance(m, float) or not np.isfinite(m) or m <= 0:
        raise SegmenterError(f"{p}: 'max_offset_mm' must be a positive float, got {m!r}")
    meta = blob.get("meta")
    return CentreRefiner(net, m, str(blob["segmenter_sha256"]), meta if isinstance(meta, dict) else None,
                         name=f"centre-refiner ({p.name})")
