"""The learned tip refiner: where along the needle the physical tip lies, from the image around the artifact's end.

The refined slice's mask ends where the segmenter's probability falls below its threshold; the physical tip lies
some way before (or beyond) that end. The offset table (:mod:`tracker_core.localization.tip_offset`) gives its
median per angle to B0 and readout; the refiner reads it from the slice itself. A patch is sampled on a grid
aligned with the located needle — ``S`` from 18 mm before the artifact's tip end to 12 mm beyond it, ``L``
±4.5 mm across, 0.75 mm apart, in the slice's plane — from two channels: the normalised image and the
segmenter's ``refined`` probability. A small convolutional network, given also cos θ (angle to B0) and the
readout relation, returns the offset along the axis: physical tip = artifact tip + offset · axis (mm), the same
quantity as ``NeedleEstimate.tip_offset_mm``.

It is trained on simulated refined slices (``needle-console train-refiners --kind tip``), segmented
by one particular segmenter: the weight file records that segmenter's SHA-256, and the tracker uses the refiner
only with it. Weight files are ``torch.save`` dictionaries loaded with ``weights_only=True``:
``{"format": TIP_REFINER_FORMAT, "format_version": 1, "state_dict": {...}, "offset_range_mm": [lo, hi],
"segmenter_sha256": str, "meta": {...}}``; anything else is a :class:`SegmenterError` naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn

from tracker_core.geometry import check_affine
from tracker_core.localization.tip_offset import READOUTS, angle_to_b0_deg, readout_relation

from .errors import SegmenterError
from .normalize import normalize_image
from .plane_patch import sample_plane_grid
from .weight_files import read_refiner_file

TIP_REFINER_FORMAT = "needle-console/tip-refiner"
TIP_REFINER_FORMAT_VERSION = 1
#: The shipped weights.
DEFAULT_TIP_REFINER = Path(__file__).resolve().parents[2] / "static" / "models" / "tip_refiner.pt"

#: Patch grid (mm): along the needle from the artifact's tip end, and across it in the slice's plane.
PATCH_ALONG_MM: NDArray[np.float64] = np.arange(-18.0, 12.0 + 1e-9, 0.75)
PATCH_ACROSS_MM: NDArray[np.float64] = np.arange(-4.5, 4.5 + 1e-9, 0.75)
#: Scalar inputs: cos θ and the readout relation one-hot, in :data:`READOUTS` order.
N_SCALARS = 1 + len(READOUTS)


def tip_patch(image01: NDArray[np.floating], probability: NDArray[np.floating], T_patient_pixel: ArrayLike,
              tip_patient: ArrayLike, axis_patient: ArrayLike) -> NDArray[np.float32]:
    """The refiner's input patch ``(2, len(PATCH_ALONG_MM), len(PATCH_ACROSS_MM))``: ``image01`` and
    ``probability`` (both the slice's shape) sampled bilinearly at ``tip + s·a + l·(n × a)``, with ``a`` the
    axis projected into the slice's plane and ``n`` its normal (edge values beyond the image)."""
    T = check_affine(T_patient_pixel, "T_patient_pixel")
    if np.ndim(image01) != 2 or np.shape(probability) != np.shape(image01):
        raise ValueError(f"image and probability must be 2D arrays of one shape, got {np.shape(image01)} and "
                         f"{np.shape(probability)}")
    A = T[:3, :2]
    n = np.cross(A[:, 0], A[:, 1])
    n /= float(np.linalg.norm(n))
    a = np.asarray(axis_patient, dtype=np.float64).reshape(3)
    a = a - float(a @ n) * n
    na = float(np.linalg.norm(a))
    if na < 1e-6:
        raise ValueError("the needle axis is perpendicular to the slice: no patch along it")
    a /= na
    return sample_plane_grid((image01, probability), T, tip_patient, a, np.cross(n, a), PATCH_ALONG_MM,
                             PATCH_ACROSS_MM)


def tip_scalars(axis_patient: ArrayLike, T_patient_pixel: ArrayLike, b0_patient: ArrayLike) -> NDArray[np.float32]:
    """The refiner's scalar inputs: cos θ to B0 and the slice's readout relation to the needle, one-hot."""
    T = check_affine(T_patient_pixel, "T_patient_pixel")
    a = np.asarray(axis_patient, dtype=np.float64).reshape(3)
    theta = angle_to_b0_deg(a, b0_patient)
    read = T[:3, 1] / float(np.linalg.norm(T[:3, 1]))
    ro = readout_relation(read, a)
    return np.array([np.cos(np.radians(theta))] + [float(ro == r) for r in READOUTS], dtype=np.float32)


class TipRefinerNet(nn.Module):
    """Four 3×3 convolutions (2 → 12 → 16 → 24 → 24 channels, strided down to 6 × 4) and a two-layer head
    that also takes the scalars; ~39 k parameters, well under a millisecond per patch on a CPU."""

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(2, 12, 3, padding=1), nn.ReLU(),
            nn.Conv2d(12, 16, 3, padding=1, stride=(2, 1)), nn.ReLU(),
            nn.Conv2d(16, 24, 3, padding=1, stride=2), nn.ReLU(),
            nn.Conv2d(24, 24, 3, padding=1, stride=2), nn.ReLU())
        with torch.no_grad():
            n_feat = int(self.features(torch.zeros(1, 2, len(PATCH_ALONG_MM), len(PATCH_ACROSS_MM))).numel())
        self.head = nn.Sequential(nn.Linear(n_feat + N_SCALARS, 48), nn.ReLU(), nn.Linear(48, 1))

    def forward(self, patch: torch.Tensor, scalars: torch.Tensor) -> torch.Tensor:
        f = self.features(patch).flatten(1)
        out: torch.Tensor = self.head(torch.cat([f, scalars], dim=1))[:, 0]
        return out


class TipRefiner:
    """A trained :class:`TipRefinerNet` with the offset range it was trained on and the segmenter it is for."""

    def __init__(self, net: TipRefinerNet, offset_range_mm: tuple[float, float], segmenter_sha256: str,
                 meta: dict[str, object] | None = None, name: str = "tip-refiner") -> None:
        lo, hi = (float(v) for v in offset_range_mm)
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise SegmenterError(f"tip refiner offset range must be finite with lo < hi, got {offset_range_mm}")
        self.net = net.eval()
        self.offset_range_mm = (lo, hi)
        self.segmenter_sha256 = str(segmenter_sha256)
        self.meta = dict(meta or {})
        self.name = name

    def offset_mm(self, image: object, probability: NDArray[np.floating], T_patient_pixel: ArrayLike,
                  artifact_tip_patient: ArrayLike, axis_patient: ArrayLike, b0_patient: ArrayLike) -> float:
        """Physical tip = ``artifact_tip + offset · axis``: the offset (mm), within the trained range.

        ``image`` is the slice as received (any dtype or scale: it is normalised as the segmenter normalises
        it); ``probability`` the segmenter's ``refined`` probability map of the same slice."""
        patch = tip_patch(normalize_image(image), probability, T_patient_pixel, artifact_tip_patient, axis_patient)
        z = tip_scalars(axis_patient, T_patient_pixel, b0_patient)
        with torch.no_grad():
            y = float(self.net(torch.from_numpy(patch[None]), torch.from_numpy(z[None]))[0])
        lo, hi = self.offset_range_mm
        return float(np.clip(y, lo, hi))


def save_tip_refiner(path: str | Path, net: TipRefinerNet, offset_range_mm: tuple[float, float],
                     segmenter_sha256: str, meta: dict[str, object] | None = None) -> Path:
    """Write a weight file :func:`load_tip_refiner` reads."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to(torch.float32).clone() for k, v in net.state_dict().items()}
    torch.save({"format": TIP_REFINER_FORMAT, "format_version": TIP_REFINER_FORMAT_VERSION, "state_dict": state,
                "offset_range_mm": [float(offset_range_mm[0]), float(offset_range_mm[1])],
                "segmenter_sha256": str(segmenter_sha256), "meta": dict(meta or {})}, p)
    return p


def load_tip_refiner(path: str | Path | None = None) -> TipRefiner:
    """The shipped tip refiner (``path=None``) or the one in a weight file; a :class:`SegmenterError` that names
    the file and what is wrong otherwise."""
    p = DEFAULT_TIP_REFINER if path is None else Path(path)
    net = TipRefinerNet()
    blob = read_refiner_file(p, TIP_REFINER_FORMAT, TIP_REFINER_FORMAT_VERSION, "tip refiner", net)
    rng = blob.get("offset_range_mm")
    if not (isinstance(rng, list) and len(rng) == 2 and all(isinstance(v, float) for v in rng)):
        raise SegmenterError(f"{p}: 'offset_range_mm' must be two floats, got {rng!r}")
    meta = blob.get("meta")
    return TipRefiner(net, (rng[0], rng[1]), str(blob["segmenter_sha256"]), meta if isinstance(meta, dict) else None,
                      name=f"tip-refiner ({p.name})")
