"""``needle-console sim montage --out docs/images/montage.png``: simulated needle slices for a person to judge.

A grid of 192×192 bSSFP slices (cropped around the needle and enlarged): columns are angles to B0 and two
slice kinds (perpendicular to the needle, and the oblique slice along it that the tracker refines to);
rows are gauges and field strengths. The physical needle (skin entry → tip) is drawn over each tile in
green, the tip as a circle, and, with ``--labels``, the artifact label's outline in red. A second file
``<out stem>_raw.png`` holds the same tiles without any overlay.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from tracker_core.geometry import SlicePose
from tracker_core.mrsim import MRSimulator, Needle, Phantom, SequenceParams, SliceResult

ANGLES_DEG = (90.0, 60.0, 45.0, 20.0, 0.0)
ROWS = ((14, 1.5), (18, 1.5), (11, 1.5), (14, 3.0))
CROP_PX = 64
ZOOM = 3


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="docs/images/montage.png", help="PNG to write (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="phantom, simulator and noise seed")
    p.add_argument("--labels", action="store_true", help="also outline the artifact label in red")
    p.add_argument("--physics-out", default=None, metavar="PNG",
                   help="also write the validation figure: cross-sections in uniform tissue (physics.md's check)")
    p.add_argument("--tip", type=float, nargs=3, default=(10.0, -15.0, 5.0), metavar=("X", "Y", "Z"),
                   help="needle tip in patient LPS mm (default: the default lesion's centre)")


def needle_at(theta_deg: float, tip: np.ndarray, gauge: int) -> Needle:
    """Inserted from the left-anterior side (or from above when parallel to B0) at θ to B0 (patient −z)."""
    t = math.radians(theta_deg)
    d = np.array([-0.8 * math.sin(t), 0.6 * math.sin(t), -math.cos(t)])
    return Needle(tip_patient=tip, direction_patient=d, gauge=gauge, length_mm=150.0)


def poses_for(needle: Needle) -> list[tuple[str, SlicePose, np.ndarray]]:
    d = needle.direction_patient
    centre_perp = needle.tip_patient - 20.0 * d
    perp = SlicePose.from_normal(centre_perp, d, read_hint=(0.0, 0.0, 1.0) if abs(d[2]) < 0.9 else (0.0, 1.0, 0.0))
    n_along = np.cross(d, [0.0, 0.0, 1.0])
    if np.linalg.norm(n_along) < 1e-6:
        n_along = np.array([0.6, 0.8, 0.0])
    centre_along = needle.tip_patient - 15.0 * d
    along = SlicePose.from_normal(centre_along, n_along, read_hint=d)
    return [("perp", perp, centre_perp), ("along", along, centre_along)]


def _to_u8(img: np.ndarray, white: float) -> np.ndarray:
    return np.asarray(np.clip(img / max(white, 1e-6) * 255.0, 0, 255), dtype=np.uint8)


def render_tile(res: SliceResult, centre_patient: np.ndarray, labels: bool, title: str
                ) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    T = res.T_patient_pixel
    c = np.linalg.solve(T, np.r_[centre_patient, 1.0])[:2]
    cu = int(np.clip(round(float(c[0])), CROP_PX // 2, res.image.shape[1] - CROP_PX // 2))
    cv = int(np.clip(round(float(c[1])), CROP_PX // 2, res.image.shape[0] - CROP_PX // 2))
    u0, v0 = cu - CROP_PX // 2, cv - CROP_PX // 2
    crop = res.image[v0:v0 + CROP_PX, u0:u0 + CROP_PX]
    tissue = res.image[res.image > 0.1 * float(res.image.max())]
    white = float(np.percentile(tissue, 99.0)) if tissue.size else float(res.image.max())
    g = cv2.resize(_to_u8(crop, white), (CROP_PX * ZOOM, CROP_PX * ZOOM), interpolation=cv2.INTER_NEAREST)
    raw = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
    over = raw.copy()
    t = res.truth
    if labels:
        m = res.artifact_mask[v0:v0 + CROP_PX, u0:u0 + CROP_PX].astype(np.uint8)
        mz = cv2.resize(m, (CROP_PX * ZOOM, CROP_PX * ZOOM), interpolation=cv2.INTER_NEAREST)
        contours, _ = cv2.findContours(mz, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(over, contours, -1, (40, 40, 255), 1)
    if t is not None:
        def px(p: np.ndarray) -> tuple[int, int]:
            return (round((float(p[0]) - u0 + 0.5) * ZOOM), round((float(p[1]) - v0 + 0.5) * ZOOM))

        thick = abs(t.tip_offplane_mm) < 3.0 and abs(t.entry_offplane_mm) < 3.0
        layer = over.copy()
        if thick:
            cv2.line(layer, px(t.entry_pixel), px(t.tip_pixel), (60, 220, 60), 1, cv2.LINE_AA)
            cv2.circle(layer, px(t.tip_pixel), 4, (60, 220, 60), 1, cv2.LINE_AA)
        else:
            # the needle crosses the plane: mark the crossing point
            s = t.entry_offplane_mm / (t.entry_offplane_mm - t.tip_offplane_mm)
            hit = t.entry_pixel + s * (t.tip_pixel - t.entry_pixel)
            cv2.drawMarker(layer, px(hit), (60, 220, 60), cv2.MARKER_CROSS, 10, 1)
        over = cv2.addWeighted(layer, 0.7, over, 0.3, 0.0)
    for img in (raw, over):
        cv2.putText(img, title, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 220, 255), 1, cv2.LINE_AA)
    return raw, over


def build(seed: int, labels: bool, tip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    phantom = Phantom.breast(seed=seed)
    rows_raw, rows_over = [], []
    for gauge, b0 in ROWS:
        sim = MRSimulator(phantom, field_strength_T=b0, seed=seed)
        tiles_raw, tiles_over = [], []
        for theta in ANGLES_DEG:
            needle = needle_at(theta, tip, gauge)
            for kind, pose, centre in poses_for(needle):
                res = sim.slice(pose, needle, params=SequenceParams.bssfp_2d(), noise_seed=seed)
                title = f"{gauge}G {b0:g}T {theta:g}deg {kind}"
                r, o = render_tile(res, centre, labels, title)
                tiles_raw.append(r)
                tiles_over.append(o)
        rows_raw.append(np.hstack(tiles_raw))
        rows_over.append(np.hstack(tiles_over))
    return np.vstack(rows_raw), np.vstack(rows_over)


def build_physics() -> np.ndarray:
    """Cross-sections of 14G/18G needles at θ = 90/45/20/0° at 1.5 and 3 T in uniform fibroglandular tissue
    (bSSFP TR 4 ms, α 60°, 1000 Hz/px, 1 mm pixels, no noise), each labelled with the diameter of its
    < 50 % region: the figure behind the artifact-size table in docs/mrsim.md."""
    import cv2

    tiles_rows = []
    prm = SequenceParams.bssfp_2d(TR_ms=4.0, TE_ms=2.0, flip_deg=60.0, bandwidth_hz_per_px=1000.0, noise_sigma=0.0)
    for b0 in (1.5, 3.0):
        sim = MRSimulator(Phantom.uniform(), field_strength_T=b0, b0_inhomogeneity_hz=0.0, coil_shading=False)
        for gauge in (14, 18):
            row = []
            for theta in (90.0, 45.0, 20.0, 0.0):
                t = math.radians(theta)
                d = np.array([-math.sin(t), 0.0, -math.cos(t)])
                n = Needle(tip_patient=60.0 * d, direction_patient=d, gauge=gauge)
                pose = SlicePose.from_normal((0.0, 0.0, 0.0), d, read_hint=(0.0, 1.0, 0.0))
                res = sim.slice(pose, n, params=prm, shape=(48, 48), spacing=(1.0, 1.0))
                dia = 2.0 * math.sqrt(float(res.artifact_mask.sum()) / math.pi)
                img = res.noise_free[8:40, 8:40]
                g = cv2.resize(_to_u8(img, 1.6 * float(np.median(res.noise_free))), (192, 192),
                               interpolation=cv2.INTER_NEAREST)
                tile = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
                cv2.putText(tile, f"{gauge}G {b0:g}T {theta:g}deg", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                            (0, 220, 255), 1, cv2.LINE_AA)
                cv2.putText(tile, f"<50%: {dia:.1f} mm", (4, 186), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 220, 255), 1,
                            cv2.LINE_AA)
                row.append(tile)
            tiles_rows.append(np.hstack(row))
    return np.vstack(tiles_rows)


def main(args: argparse.Namespace) -> int:
    import cv2

    out = Path(args.out)
    if out.suffix.lower() != ".png":
        print(f"sim montage: --out must be a .png file, got {out}", file=sys.stderr)
        return 2
    out.parent.mkdir(parents=True, exist_ok=True)
    raw, over = build(int(args.seed), bool(args.labels), np.asarray(args.tip, dtype=float))
    raw_path = out.with_name(out.stem + "_raw.png")
    if not cv2.imwrite(str(out), over) or not cv2.imwrite(str(raw_path), raw):
        print(f"sim montage: could not write {out}", file=sys.stderr)
        return 1
    print(f"wrote {out} and {raw_path} ({over.shape[1]}x{over.shape[0]} px, {len(ROWS)}x{2 * len(ANGLES_DEG)} tiles)")
    if args.physics_out:
        phys = Path(args.physics_out)
        phys.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(phys), build_physics()):
            print(f"sim montage: could not write {phys}", file=sys.stderr)
            return 1
        print(f"wrote {phys}")
    return 0
