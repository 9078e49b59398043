"""``load_segmenter(path=None)``: the shipped needle segmenter (or the classical baseline) behind one interface.

``seg.segment(image, kind)`` takes a 2D image of any numeric dtype and intensity scale and ``kind`` in
``"axial"`` / ``"refined"``, and returns :class:`~tracker_core.segmentation.detections.Detection` objects
(``.mask`` bool with the image's shape, ``.score`` in 0..1: the mask's expected IoU under the network's own map),
best first. An optional
:class:`~tracker_core.segmentation.roi.RegionOfInterest` drops detections the robot cannot have made.

Weight files are ``torch.save`` dictionaries loaded with ``torch.load(weights_only=True)`` (never unpickled):
``{"format": WEIGHTS_FORMAT, "format_version": 1, "config": {...}, "state_dict": {...}, "threshold": float,
"min_area_px": int, "group_px": int, "meta": {...}}``. Anything else is a :class:`SegmenterError` that names
the file and what is wrong.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from .classical import ClassicalSegmenter
from .detections import Detection, instances_from_probability
from .errors import SegmenterError, check_kind
from .model import KIND_CHANNEL, KINDS, NeedleUNet, UNetConfig
from .normalize import normalize_image
from .roi import RegionOfInterest
from .weight_files import file_sha256, torch_load

WEIGHTS_FORMAT = "needle-console/needle-unet"
WEIGHTS_FORMAT_VERSION = 1
#: The shipped weights.
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "static" / "models" / "needle_unet.pt"
#: Threads torch uses for inference unless told otherwise (the target machine has 2 cores).
DEFAULT_THREADS = 2

#: ``(row_start, row_stop, col_start, col_stop)`` of a slice, half-open, in pixels.
Window = tuple[int, int, int, int]

#: Context (px) around a window that goes through a four-level network with it: the U-Net's output at a pixel
#: depends on its input up to ~ this far (measured on the validation split, with the crop on the pooling grid: 16 px
#: changed the mask at up to 53 pixels of 68 slices, 24 px at 8, 32 px at none (|Δp| ≤ 0.025), 48 px nothing).
#: Each further level doubles the reach, so the context scales with the network's pooling (:func:`window_context_px`;
#: a five-level network, measured on 120 `calib` slices: 32 px changed 48 mask pixels in 17 slices, 48 px 7 in 6,
#: 64 px none, |Δp| ≤ 0.002; a six-level one (shipped since the thirtieth session), the same way: 32 px 169 pixels
#: in 19 slices, 48 px 5 in 2, 64 px none (|Δp| ≤ 0.012), 96 px identical maps. The rule's 128 px for six levels is
#: on the safe side of that).
WINDOW_CONTEXT_PX = 32


def window_context_px(config: UNetConfig) -> int:
    """The context a window needs for a network of ``config``: :data:`WINDOW_CONTEXT_PX` for four levels, doubled
    per further level, halved per level fewer (at least 8 px)."""
    return max(8, WINDOW_CONTEXT_PX * config.multiple // 8)


#: Ring (px) of :func:`~tracker_core.segmentation.detections.expected_iou`, the learned segmenter's detection score.
#: Chosen on the ``calib`` split with the shipped weights (twenty-sixth session): every ring of 1–8 px beat the mean
#: probability (axial mAP50-95 0.254 → 0.284); from 2 px on the axial figures are flat and the refined ones rise
#: slowly (+0.004 at 8 px); 4 px is about the reach of the artefact's uncertain edge (docs/benchmarks.md).
SCORE_RING_PX = 4


@runtime_checkable
class Segmenter(Protocol):
    """What the tracker calls."""

    name: str

    def segment(self, image: object, kind: str, roi: RegionOfInterest | None = None,
                threshold: float | None = None,
                window: tuple[int, int, int, int] | None = None) -> list[Detection]: ...


def _fuse(model: NeedleUNet) -> nn.Module:
    """Fold each BatchNorm into the preceding conv (eval mode): same output, fewer kernels."""
    model = model.eval()
    for seq in [*model.down, *model.dec]:
        assert isinstance(seq, nn.Sequential)
        layers = list(seq)
        fused: list[nn.Module] = []
        i = 0
        while i < len(layers):
            layer = layers[i]
            if isinstance(layer, nn.Conv2d) and i + 1 < len(layers) and isinstance(layers[i + 1], nn.BatchNorm2d):
                bn = layers[i + 1]
                assert isinstance(bn, nn.BatchNorm2d)
                fused.append(fuse_conv_bn_eval(layer, bn))
                i += 2
            else:
                fused.append(layer)
                i += 1
        seq._modules.clear()
        for j, m in enumerate(fused):
            seq.add_module(str(j), m)
    return model


class NeedleSegmenter:
    """The learned segmenter: :class:`NeedleUNet` → per-kind probability → connected components."""

    def __init__(self, model: NeedleUNet, threshold: float = 0.5, min_area_px: int = 3, group_px: int = 2,
                 name: str = "needle-unet", meta: dict[str, object] | None = None,
                 kind_thresholds: dict[str, float] | None = None,
                 kind_min_area_px: dict[str, int] | None = None, score_ring_px: int = SCORE_RING_PX) -> None:
        self.name = name
        self.config = model.config
        self.threshold = float(threshold)
        #: Per-kind probability thresholds (calibrated on the validation split); ``threshold`` otherwise.
        self.kind_thresholds = {check_kind(k): float(v) for k, v in (kind_thresholds or {}).items()}
        #: Per-kind smallest instance (pixels), calibrated on the validation split; ``min_area_px`` otherwise.
        self.kind_min_area_px = {check_kind(k): int(v) for k, v in (kind_min_area_px or {}).items()}
        self.min_area_px = int(min_area_px)
        self.group_px = int(group_px)
        #: Detections are scored by their expected IoU with this ring (px); 0: the mean probability instead.
        self.score_ring_px = int(score_ring_px)
        self.meta = dict(meta or {})
        #: SHA-256 of the weight file it was loaded from (None if built in memory): the learned refiners are
        #: trained for one segmenter and used only with it.
        self.weights_sha256: str | None = None
        # A fused copy: the caller's model (e.g. the one being trained) is left as it is.
        self._net = _fuse(copy.deepcopy(model)).to(memory_format=torch.channels_last)  # type: ignore[call-overload]

    def window_box(self, shape: tuple[int, int], window: Window) -> tuple[int, int, int, int]:
        """The part of an image of ``shape`` that goes through the network for ``window``: the window
        clipped to the image, grown by :func:`window_context_px` and started on the network's pooling grid
        (a multiple of ``config.multiple``), as ``(row_start, row_stop, col_start, col_stop)``."""
        h, w = shape
        r0, r1, c0, c1 = (int(v) for v in window)
        r0, r1, c0, c1 = max(r0, 0), min(r1, h), max(c0, 0), min(c1, w)
        if r0 >= r1 or c0 >= c1:
            raise ValueError(f"window {tuple(window)} lies outside the {h}×{w} image")
        m, ctx = self.config.multiple, window_context_px(self.config)
        return (max(r0 - ctx, 0) // m * m, min(r1 + ctx, h), max(c0 - ctx, 0) // m * m, min(c1 + ctx, w))

    def probability(self, image: object, kind: str, window: Window | None = None) -> NDArray[np.float32]:
        """Per-pixel needle probability (rows, columns) for ``kind``; the image may be any numeric dtype.

        ``window`` ``(row_start, row_stop, col_start, col_stop)``: only that part of the slice (with the context
        :meth:`window_box` adds) goes through the network, after the whole image is normalised; the map keeps
        the image's shape and is 0 outside the window. Inside it, it equals the whole image's (measured: |Δp| ≤
        0.025 on the validation split; the tests allow 0.05)."""
        ch = KIND_CHANNEL[check_kind(kind)]
        x = normalize_image(image)
        full_h, full_w = x.shape
        box = None if window is None else self.window_box((full_h, full_w), window)
        if box is not None:
            x = x[box[0]:box[1], box[2]:box[3]]
        h, w = x.shape
        m = self.config.multiple
        ph, pw = (-h) % m, (-w) % m
        if ph or pw:
            x = np.pad(x, ((0, ph), (0, pw)), mode="reflect")
        t = torch.from_numpy(np.ascontiguousarray(x))[None, None].contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            logits = self._net(t)[0, ch, :h, :w]
            prob = torch.sigmoid(logits).numpy().astype(np.float32)
        if box is None or window is None:
            return prob
        out = np.zeros((full_h, full_w), dtype=np.float32)
        r0, r1, c0, c1 = (int(v) for v in window)
        r0, r1, c0, c1 = max(r0, 0), min(r1, full_h), max(c0, 0), min(c1, full_w)
        out[r0:r1, c0:c1] = prob[r0 - box[0]:r1 - box[0], c0 - box[2]:c1 - box[2]]
        return out

    def segment(self, image: object, kind: str, roi: RegionOfInterest | None = None,
                threshold: float | None = None, window: Window | None = None) -> list[Detection]:
        """Needle detections in ``image`` for ``kind``, best first (see module doc); with ``window`` only
        inside it (see :meth:`probability`: the caller's region of interest, e.g. where the kinematics put
        the needle, at a fraction of the cost of the whole slice)."""
        return self.segment_with_probability(image, kind, roi, threshold, window)[0]

    def segment_with_probability(self, image: object, kind: str, roi: RegionOfInterest | None = None,
                                 threshold: float | None = None, window: Window | None = None
                                 ) -> tuple[list[Detection], NDArray[np.float32]]:
        """:meth:`segment` and the probability map it came from (one pass through the network)."""
        prob = self.probability(image, kind, window)
        thr = self.kind_thresholds.get(kind, self.threshold) if threshold is None else threshold
        dets = instances_from_probability(prob, kind, thr, self.kind_min_area_px.get(kind, self.min_area_px),
                                          self.group_px, score_ring_px=self.score_ring_px)
        return (roi.filter(dets) if roi is not None else dets), prob


# ---------------------------------------------------------------------------------------------- weight files
def save_weights(path: str | Path, model: NeedleUNet, threshold: float = 0.5, min_area_px: int = 3,
                 group_px: int = 2, meta: dict[str, object] | None = None,
                 kind_thresholds: dict[str, float] | None = None,
                 kind_min_area_px: dict[str, int] | None = None) -> Path:
    """Write a weight file that :func:`load_segmenter` reads (float32 state dict + plain metadata)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to(torch.float32).clone() if v.is_floating_point() else v.detach().clone()
             for k, v in model.state_dict().items()}
    torch.save({"format": WEIGHTS_FORMAT, "format_version": WEIGHTS_FORMAT_VERSION,
                "config": model.config.to_dict(), "state_dict": state, "threshold": float(threshold),
                "min_area_px": int(min_area_px), "group_px": int(group_px), "meta": dict(meta or {}),
                "kind_thresholds": {k: float(v) for k, v in (kind_thresholds or {}).items()},
                "kind_min_area_px": {k: int(v) for k, v in (kind_min_area_px or {}).items()}}, p)
    return p


def load_weights(path: str | Path) -> tuple[NeedleUNet, dict[str, object]]:
    """Read and validate a weight file; returns the model (eval mode) and the file's other fields."""
    p = Path(path)
    blob = torch_load(p)
    if not isinstance(blob, dict):
        raise SegmenterError(f"{p}: expected a dictionary with 'format' and 'state_dict', got {type(blob).__name__}")
    fmt = blob.get("format")
    if fmt != WEIGHTS_FORMAT:
        raise SegmenterError(f"{p}: 'format' is {fmt!r}, expected {WEIGHTS_FORMAT!r} (not a needle segmenter file)")
    ver = blob.get("format_version")
    if ver != WEIGHTS_FORMAT_VERSION:
        raise SegmenterError(f"{p}: format_version {ver!r} is not supported (expected {WEIGHTS_FORMAT_VERSION})")
    for key in ("config", "state_dict"):
        if not isinstance(blob.get(key), dict):
            raise SegmenterError(f"{p}: missing or malformed {key!r}")
    try:
        config = UNetConfig.from_dict(blob["config"])
    except ValueError as exc:
        raise SegmenterError(f"{p}: bad 'config': {exc}") from exc
    if config.in_channels != 1 or config.out_channels != len(KINDS):
        raise SegmenterError(f"{p}: config expects {config.in_channels} input / {config.out_channels} output "
                             f"channels; this segmenter needs 1 / {len(KINDS)}")
    model = NeedleUNet(config)
    try:
        model.load_state_dict(blob["state_dict"], strict=True)
    except RuntimeError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        raise SegmenterError(f"{p}: weights do not match the architecture in its config "
                             f"(channels={list(config.channels)}): {' '.join(lines[:3])[:400]}") from exc
    for k, v in model.state_dict().items():
        if v.is_floating_point() and not torch.all(torch.isfinite(v)):
            raise SegmenterError(f"{p}: tensor {k!r} contains NaN or infinite values")
    thr = blob.get("threshold", 0.5)
    if not isinstance(thr, float) or not 0.0 < thr < 1.0:
        raise SegmenterError(f"{p}: 'threshold' must be a float in (0, 1), got {thr!r}")
    kt = blob.get("kind_thresholds", {})
    if not isinstance(kt, dict) or not all(k in KINDS and isinstance(v, float) and 0.0 < v < 1.0
                                           for k, v in kt.items()):
        raise SegmenterError(f"{p}: 'kind_thresholds' must map {list(KINDS)} to floats in (0, 1), got {kt!r}")
    ka = blob.get("kind_min_area_px", {})
    if not isinstance(ka, dict) or not all(k in KINDS and isinstance(v, int) and v >= 0 for k, v in ka.items()):
        raise SegmenterError(f"{p}: 'kind_min_area_px' must map {list(KINDS)} to non-negative ints, got {ka!r}")
    return model.eval(), blob


def load_segmenter(path: str | Path | None = None, num_threads: int | None = DEFAULT_THREADS
                   ) -> NeedleSegmenter | ClassicalSegmenter:
    """The shipped segmenter (``path=None``), the one in a weight file, or ``"classical"`` (the baseline).

    ``num_threads`` sets torch's intra-op threads (process-wide) unless None.
    """
    if isinstance(path, str) and path == "classical":
        return ClassicalSegmenter()
    return load_needle_segmenter(path, num_threads)


def load_needle_segmenter(path: str | Path | None = None, num_threads: int | None = DEFAULT_THREADS
                          ) -> NeedleSegmenter:
    """The learned segmenter from a weight file (``None``: the shipped one); see :func:`load_segmenter`."""
    if num_threads is not None:
        torch.set_num_threads(int(num_threads))
    p = DEFAULT_WEIGHTS if path is None else Path(path)
    model, blob = load_weights(p)
    meta = blob.get("meta")
    min_area, group = blob.get("min_area_px", 3), blob.get("group_px", 2)
    if not isinstance(min_area, int) or not isinstance(group, int) or min_area < 0 or group < 0:
        raise SegmenterError(f"{p}: 'min_area_px' and 'group_px' must be non-negative ints, "
                             f"got {min_area!r}, {group!r}")
    thr = blob["threshold"]
    assert isinstance(thr, float)  # checked in load_weights
    seg = NeedleSegmenter(model, threshold=thr, min_area_px=min_area, group_px=group,
                          name=f"needle-unet ({p.name})", meta=meta if isinstance(meta, dict) else None,
                          kind_thresholds=blob.get("kind_thresholds") or None,  # type: ignore[arg-type]
                          kind_min_area_px=blob.get("kind_min_area_px") or None)  # type: ignore[arg-type]
    seg.weights_sha256 = file_sha256(p)
    return seg

