"""``MRSimulator``: 2D bSSFP slices and the 3D TrueFISP volume of the phantom with a titanium needle.

Per sub-voxel isochromat (physics.md, "From field to image"): off-resonance ``Δf = γ̄·ΔBz(needle) +
background inhomogeneity (+ fat shift for the fat compartment)``; the bSSFP (or GRE) steady state at that
``Δf``; a readout displacement of ``Δf / BW_px`` pixels along the read direction; a slice-select shift
``Δz = Δf·thickness / BW_RF`` weighted by the slice profile (spins beyond the RF band are not excited);
then complex summation into output pixels, coil shading, complex Gaussian noise and the magnitude.

Speed comes from sampling: one in-plane sample and three through-plane samples per pixel far from the
needle, and sub-voxel sampling (0.5 mm, then 0.25 mm) only within radii where the needle's field makes
the phase vary within a pixel (:mod:`tracker_core.mrsim.sampling`). The phantom's texture is
precomputed; per-slice work is the needle region and a resample.

Frames: patient LPS mm throughout; B0 points along device +z, i.e. ``T_patient_device[:3, :3] @ ẑ``
(patient −z for head-first supine). Slice pixels follow :meth:`SlicePose.T_patient_pixel`: column u
along ``phase``, row v along ``read``; the read direction is the frequency-encoding one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike
from scipy import ndimage

from tracker_core.geometry import FloatArray, SlicePose, check_transform
from tracker_core.geometry import T_device_patient as hfs_T_device_patient
from tracker_core.volume import Volume

from .constants import GAMMA_BAR_HZ_PER_T, fat_shift_hz
from .needle import Needle
from .phantom import Phantom
from .sampling import (
    counts_along,
    fine_radius_mm,
    segment_slab_distance,
    strata,
)
from .sequences import SequenceParams, bssfp_signal, gre_signal
from .tissues import Tissue, relaxation_table

#: Default radius of a registration fiducial sphere (mm).
FIDUCIAL_RADIUS_MM = 4.0
#: Artifact label threshold: signal below this fraction of the needle-free background.
ARTIFACT_FRACTION = 0.5
#: ... where the needle-free background is above this fraction of the signal scale (no label in air).
ARTIFACT_FLOOR_FRACTION = 0.02


def artifact_dark(signal: np.ndarray, background: np.ndarray, floor: float) -> np.ndarray:
    """The label's rule, pixel by pixel: ``signal`` below :data:`ARTIFACT_FRACTION` of the needle-free
    ``background``, where the background is above ``floor`` (:data:`ARTIFACT_FLOOR_FRACTION` · signal scale)."""
    return np.asarray((background > floor) & (signal < ARTIFACT_FRACTION * background))


class SimulationError(ValueError):
    """Input the simulator refuses (a needle outside the field of view, bad sizes, bad transforms)."""


@dataclass(frozen=True)
class NeedleTruth:
    """The physical needle as seen from one slice (kept apart from the visible artifact).

    Pixel coordinates are ``(u, v)`` = (column, row) in the slice's pixel frame, fractional; the
    out-of-plane distances are signed along the slice normal (mm, positive on the normal's side).
    """

    entry_patient: FloatArray
    """Skin entry point (patient mm); the hub end if the needle never enters tissue (``inserted`` False)."""
    tip_patient: FloatArray
    axis_patient: FloatArray
    """Unit vector from entry toward tip (the needle's direction)."""
    entry_pixel: FloatArray
    tip_pixel: FloatArray
    entry_offplane_mm: float
    tip_offplane_mm: float
    inserted: bool
    gauge: int
    diameter_mm: float
    angle_to_b0_deg: float


@dataclass(frozen=True, eq=False)
class SliceResult:
    """One simulated slice and its ground truth."""

    image: np.ndarray
    """float32 magnitude (rows, cols), arbitrary units (tissue ~100–1000)."""
    T_patient_pixel: FloatArray
    pose: SlicePose
    spacing: tuple[float, float]
    thickness_mm: float
    truth: NeedleTruth | None
    artifact_mask: np.ndarray
    """bool (rows, cols): the artifact region connected to the needle, signal < ½ the needle-free signal."""
    params: SequenceParams
    field_strength_T: float
    noise_free: np.ndarray = field(repr=False)
    """float32 magnitude before noise."""

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.image.shape[0]), int(self.image.shape[1]))


@dataclass
class _Pattern:
    """Sub-sample offsets of one pixel group: (du, dv) in pixels, w in mm, and the weight of each sample.

    ``profile``: weight each spin by the slice profile at its shifted position (the fine patterns cover
    the slab and its edges); otherwise the three coarse strata inside the slab count 1/3 each.
    ``nearest``: splat each spin to the nearest pixel (sub-pixel samples) or linearly between two
    (one sample standing for the whole pixel).
    """

    du: np.ndarray
    dv: np.ndarray
    w: np.ndarray
    weight: float
    profile: bool
    nearest: bool


def _coarse_pattern(half: float) -> _Pattern:
    return _Pattern(np.zeros(3), np.zeros(3), np.array([-2.0 * half / 3.0, 0.0, 2.0 * half / 3.0]), 1.0 / 3.0,
                    profile=False, nearest=False)


def _grid_pattern(nu: int, nv: int, nw: int, w_half: float, thickness: float) -> _Pattern:
    su, sv = strata(nu), strata(nv)
    sw = strata(nw) * (2.0 * w_half)
    U, V, W = np.meshgrid(su, sv, sw, indexing="ij")
    weight = (2.0 * w_half / nw) / thickness / (nu * nv)
    return _Pattern(U.ravel(), V.ravel(), W.ravel(), weight, profile=True, nearest=True)


def _needle_pattern(level: int, ext: float, e: np.ndarray, col_sp: float, row_sp: float, half: float,
                    edge: float, thickness: float) -> _Pattern:
    """Sub-samples for a pixel near the needle (``e``: needle axis in slice axes (u, v, w), unit).

    Level 1: 0.5 mm steps; level 2: 0.3 mm; level 3 (the tip): 0.3 mm in every direction. Along the
    shaft the field does not change, so an axis nearly parallel to the needle gets one or two samples; the
    through-plane range covers the slab, its edges and the slice-select shift ``ext`` (mm).
    """
    step = 0.5 if level == 1 else 0.3
    w_half = half + 2.0 * edge + ext
    euv = math.hypot(float(e[0]), float(e[1]))
    if level == 3:
        nu = math.ceil(col_sp / step)
        nv = math.ceil(row_sp / step)
        dw = step
    else:
        dw = min(0.5, step / max(euv, 1e-3))
        if euv < 0.5:
            nu = max(1, math.ceil(col_sp / step * math.sqrt(max(0.0, 1.0 - float(e[0]) ** 2))))
            nv = max(1, math.ceil(row_sp / step * math.sqrt(max(0.0, 1.0 - float(e[1]) ** 2))))
        else:
            m = 0 if abs(float(e[0])) >= abs(float(e[1])) else 1
            o = 1 - m
            n_along = 1 if abs(float(e[o])) < 0.15 * abs(float(e[m])) else 2
            sp_o = (col_sp, row_sp)[o]
            n_across = max(1, math.ceil(sp_o * abs(float(e[m])) / euv / step))
            nu, nv = (n_along, n_across) if m == 0 else (n_across, n_along)
    nw = max(3, math.ceil(2.0 * w_half / dw))
    return _grid_pattern(nu, nv, nw, w_half, thickness)


#: Slice-select extensions (mm) the fine patterns are built for; a pixel takes the next one up.
_EXT_BINS = (0.3, 1.0, 2.0, 3.5)


class _ByPixel:
    """A per-pixel map seen per sample: ``m[i]`` is the value at sample ``i``'s pixel (``ns`` per pixel)."""

    def __init__(self, per_pixel: np.ndarray, pixels: np.ndarray, ns: int) -> None:
        self.per_pixel, self.pixels, self.ns = per_pixel, pixels, ns

    def __getitem__(self, sample_idx: np.ndarray) -> np.ndarray:
        return np.asarray(self.per_pixel[self.pixels[sample_idx // self.ns]])


def _slice_profile(z: np.ndarray, half: float, edge: float) -> np.ndarray:
    """Excitation profile through the slice: a smoothed rect of width 2·half (its integral is 2·half)."""
    return np.asarray(0.5 * (np.tanh((z + half) / edge) - np.tanh((z - half) / edge)))


class MRSimulator:
    """Simulated MR scanner images of ``phantom`` (with needle and fiducials) at ``field_strength_T``.

    ``T_device_patient`` (4×4, rigid) maps patient LPS into the scanner's device frame; ``None`` means
    head-first supine. ``seed`` fixes the background inhomogeneity, the coil layout and the default noise.
    ``b0_inhomogeneity_hz`` is the peak smooth background off-resonance at 1.5 T (scaled with B0).
    """

    def __init__(self, phantom: Phantom, field_strength_T: float = 1.5, T_device_patient: ArrayLike | None = None,
                 seed: int = 0, *, b0_inhomogeneity_hz: float = 50.0, coil_shading: bool = True,
                 signal_scale: float = 2000.0) -> None:
        if not isinstance(phantom, Phantom):
            raise SimulationError(f"MRSimulator: phantom must be a Phantom, got {type(phantom).__name__}")
        if not (isinstance(field_strength_T, int | float) and math.isfinite(field_strength_T)
                and 0.1 <= field_strength_T <= 11.7):
            raise SimulationError(f"MRSimulator: field_strength_T must be in [0.1, 11.7] T, got {field_strength_T!r}")
        if not (math.isfinite(b0_inhomogeneity_hz) and 0 <= b0_inhomogeneity_hz <= 1000):
            raise SimulationError(f"MRSimulator: b0_inhomogeneity_hz must be in [0, 1000], got {b0_inhomogeneity_hz}")
        if not (math.isfinite(signal_scale) and signal_scale > 0):
            raise SimulationError(f"MRSimulator: signal_scale must be > 0, got {signal_scale}")
        self.phantom = phantom
        self.field_strength_T = float(field_strength_T)
        T = hfs_T_device_patient() if T_device_patient is None else T_device_patient
        try:
            self.T_device_patient = check_transform(T, "T_device_patient")
        except ValueError as exc:
            raise SimulationError(str(exc)) from None
        #: Unit B0 direction in patient LPS (device +z mapped back).
        self.b0_dir_patient: FloatArray = self.T_device_patient[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        self.seed = int(seed)
        self.signal_scale = float(signal_scale)
        self.coil_shading = bool(coil_shading)
        self._calls = 0
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x51A1]))
        # smooth background: random 2nd-order polynomial scaled to the requested peak over the breast
        self._poly = rng.standard_normal(9)
        grid = np.stack(np.meshgrid(*(np.linspace(-1, 1, 7),) * 3, indexing="ij"), -1).reshape(-1, 3)
        pts = phantom.breast_center_patient + grid * np.array([phantom.semi_axes_mm[0], phantom.semi_axes_mm[1],
                                                                phantom.semi_axes_mm[2]])
        peak = float(np.max(np.abs(self._poly_eval(pts)))) or 1.0
        self._poly_amp = b0_inhomogeneity_hz * (self.field_strength_T / 1.5) / peak
        # breast coil: four elements around the breast, jittered by the seed
        c = phantom.breast_center_patient
        ax = phantom.semi_axes_mm
        base = np.array([[-1.15 * ax[0], -0.45 * ax[1], -0.55 * ax[2]], [1.15 * ax[0], -0.45 * ax[1], -0.55 * ax[2]],
                         [-1.15 * ax[0], -0.45 * ax[1], 0.55 * ax[2]], [1.15 * ax[0], -0.45 * ax[1], 0.55 * ax[2]]])
        self._coils = c + base + rng.normal(0.0, 8.0, base.shape)
        self._coil_len = 80.0
        self._coil_norm = 1.0
        self._coil_norm = float(self.coil_sensitivity(c + np.array([0.0, -0.4 * ax[1], 0.0]))[0])
        self._t1, self._t2, self._pd = relaxation_table(self.field_strength_T)
        self._fat_shift = fat_shift_hz(self.field_strength_T)

    # ------------------------------------------------------------------ smooth maps
    def _poly_eval(self, P: np.ndarray) -> np.ndarray:
        x = (P - self.phantom.breast_center_patient) / 100.0
        X, Y, Z = x[:, 0], x[:, 1], x[:, 2]
        c = self._poly
        return np.asarray(c[0] * X + c[1] * Y + c[2] * Z + c[3] * X * X + c[4] * Y * Y + c[5] * Z * Z
                          + c[6] * X * Y + c[7] * X * Z + c[8] * Y * Z)

    def background_offresonance_hz(self, points_patient: ArrayLike) -> np.ndarray:
        """Smooth background off-resonance (Hz) at points (N, 3) in patient mm."""
        P = np.asarray(points_patient, dtype=np.float64).reshape(-1, 3)
        return np.asarray(self._poly_amp * self._poly_eval(P))

    def coil_sensitivity(self, points_patient: ArrayLike) -> np.ndarray:
        """Receive-coil magnitude sensitivity (≈ 1 in the middle of the breast, higher near the elements)."""
        P = np.asarray(points_patient, dtype=np.float64).reshape(-1, 3)
        if not self.coil_shading:
            return np.ones(P.shape[0])
        s = np.zeros(P.shape[0])
        L2 = self._coil_len ** 2
        for c in self._coils:
            d = P - c
            s += 1.0 / (1.0 + np.einsum("ij,ij->i", d, d) / L2)
        return np.asarray(s / self._coil_norm)

    def needle_offresonance_hz(self, needle: Needle, points_patient: ArrayLike) -> np.ndarray:
        """γ̄·ΔBz of the needle (Hz) at points (N, 3), closed form (shaft + tip)."""
        return np.asarray(GAMMA_BAR_HZ_PER_T * self.field_strength_T
                          * needle.field_relative(points_patient, self.b0_dir_patient))

    # ------------------------------------------------------------------ sample evaluation
    def _spins(self, P: np.ndarray, bg_hz: np.ndarray | _ByPixel | None, coil: np.ndarray | _ByPixel | None,
               needle: Needle | None,
               fiducials: np.ndarray | None, fid_r: float, params: SequenceParams, needle_field: bool = True
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Spins at sample points ``P`` (N, 3) with the smooth maps ``bg_hz`` and ``coil`` given per sample
        (``None``: evaluated here at the tissue points).

        Returns ``(sample index, complex signal, Δf in Hz, inside-metal flag per sample)``; each tissue
        sample gives up to two spins (water-like and fat compartments), empty ones are dropped.
        """
        lab, ff = self.phantom.properties_at(P)
        if fiducials is not None and len(fiducials):
            lab = lab.copy()
            ff = ff.copy()
            for c in fiducials:
                dx, dy, dz = P[:, 0] - c[0], P[:, 1] - c[1], P[:, 2] - c[2]
                m = dx * dx + dy * dy + dz * dz <= fid_r * fid_r
                lab[m] = int(Tissue.FIDUCIAL)
                ff[m] = 0.0
        wl = np.where(lab == int(Tissue.FAT), int(Tissue.FIBROGLANDULAR), lab)
        w_amp = (1.0 - ff) * self._pd[wl]
        f_amp = ff * self._pd[int(Tissue.FAT)]
        tissue = np.flatnonzero((w_amp > 0.01) | (f_amp > 0.01))
        metal = np.zeros(P.shape[0], dtype=bool)
        if tissue.size == 0:
            return tissue, np.zeros(0, np.complex64), np.zeros(0), metal
        wa = w_amp[tissue]
        fa = f_amp[tissue]
        Pt = P[tissue]
        df = (self.background_offresonance_hz(Pt) if bg_hz is None else bg_hz[tissue]).astype(np.float32)
        coil_t = self.coil_sensitivity(Pt) if coil is None else np.asarray(coil[tissue])
        if needle is not None:
            fr, ins = needle.field_and_inside(Pt, self.b0_dir_patient, hub_cutoff_mm=100.0)
            if needle_field:
                df = (df + np.float32(GAMMA_BAR_HZ_PER_T * self.field_strength_T) * fr).astype(np.float32)
            metal[tissue[ins]] = True
            wa = np.where(ins, 0.0, wa)
            fa = np.where(ins, 0.0, fa)
        wm = np.flatnonzero(wa > 0.01)
        fm = np.flatnonzero(fa > 0.01)
        loc = np.concatenate([wm, fm])
        idx = tissue[loc]
        df_s = df[loc]
        df_s[wm.size:] += np.float32(self._fat_shift)
        wl_t = wl[tissue]
        t1 = np.concatenate([self._t1[wl_t[wm]], np.full(fm.size, self._t1[int(Tissue.FAT)])])
        t2 = np.concatenate([self._t2[wl_t[wm]], np.full(fm.size, self._t2[int(Tissue.FAT)])])
        amp = np.concatenate([wa[wm], fa[fm]]) * coil_t[loc] * self.signal_scale
        flip = math.radians(params.flip_deg)
        if params.kind == "bssfp":
            sig = bssfp_signal(t1, t2, flip, params.TR_ms, params.TE_ms, df_s, math.radians(params.phase_cycle_deg))
        else:
            sig = gre_signal(t1, 0.6 * t2, flip, params.TR_ms, params.TE_ms, df_s)
        sig *= amp.astype(np.float32)
        return idx, sig, df_s.astype(np.float64), metal

    # ------------------------------------------------------------------ 2D slices
    def slice(self, pose: SlicePose, needle: Needle | None = None, *, shape: tuple[int, int] = (192, 192),
              spacing: tuple[float, float] = (1.5, 1.5), thickness_mm: float = 5.0,
              params: SequenceParams | None = None, fiducials_patient: ArrayLike | None = None,
              fiducial_radius_mm: float | None = None, noise_seed: int | None = None) -> SliceResult:
        """Simulate one 2D slice at ``pose`` (see the module docstring for the model).

        ``noise_seed`` fixes the noise; ``None`` uses (simulator seed, call count), so a fresh simulator
        with the same seed reproduces the same sequence of images.
        """
        if not isinstance(pose, SlicePose):
            raise SimulationError(f"slice: pose must be a SlicePose, got {type(pose).__name__}")
        rows, cols = _shape2(shape)
        sp = np.asarray(spacing, dtype=np.float64).reshape(-1)
        if sp.shape != (2,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0) or np.any(sp > 20):
            raise SimulationError(f"slice: spacing must be two numbers in (0, 20] mm, got {sp.tolist()}")
        if not (isinstance(thickness_mm, int | float) and math.isfinite(thickness_mm) and 0.2 <= thickness_mm <= 50):
            raise SimulationError(f"slice: thickness_mm must be in [0.2, 50] mm, got {thickness_mm!r}")
        params = SequenceParams.bssfp_2d() if params is None else params
        if not isinstance(params, SequenceParams):
            raise SimulationError(f"slice: params must be SequenceParams, got {type(params).__name__}")
        fids, fid_r = self._fiducials(fiducials_patient, fiducial_radius_mm)
        if needle is not None:
            self._check_needle(needle)
        row_sp, col_sp = float(sp[0]), float(sp[1])
        T = pose.T_patient_pixel((rows, cols), (row_sp, col_sp))
        origin = T[:3, 3]
        R = np.stack([pose.phase, pose.read, pose.normal])  # rows: slice axes in patient
        thk = float(thickness_mm)
        half = 0.5 * thk
        edge = 0.1 * thk
        npx = rows * cols
        uu, vv = np.meshgrid(np.arange(cols, dtype=np.float64), np.arange(rows, dtype=np.float64))
        pu, pv = uu * col_sp, vv * row_sp  # pixel centres, slice-frame mm
        centres = origin + pu.reshape(-1, 1) * R[0] + pv.reshape(-1, 1) * R[1]
        # smooth maps once per pixel (they change little over a pixel and the slab)
        maps = (self.background_offresonance_hz(centres), self.coil_sensitivity(centres))
        level = np.zeros(npx, dtype=np.int8)
        groups: list[tuple[np.ndarray, _Pattern, bool]] = []
        D = np.full((rows, cols), np.inf)
        r2 = 0.0
        if needle is not None:
            d = needle.direction_patient
            a = needle.radius_mm
            cb = float(abs(d @ self.b0_dir_patient))
            sin2 = max(0.0, 1.0 - cb * cb)
            df0 = GAMMA_BAR_HZ_PER_T * self.field_strength_T * abs(needle.delta_chi) / 2.0
            t_ms = params.TR_ms if params.kind == "bssfp" else params.TE_ms
            px = max(row_sp, col_sp)
            r1 = max(fine_radius_mm(max(px, thk / 3.0), a, df0, sin2, cb, t_ms), a + 3.0 * px)
            r2 = max(fine_radius_mm(0.5, a, df0, sin2, cb, t_ms), a + 1.5 * px)
            r_tip = max(r2, fine_radius_mm(0.5, a, df0, 0.0, cb, t_ms) * 1.3, a + 2.0 * px)
            # beyond r0 the needle's |Δf| < 0.5 Hz and it is left out
            r0 = a * math.sqrt(df0 * max(sin2, 0.5 * cb) / 0.5)
            hub_s = R @ (needle.hub_patient - origin)
            tip_s = R @ (needle.tip_patient - origin)
            e_s = R @ d
            H = half + 2.0 * edge
            D = segment_slab_distance(pu, pv, hub_s, e_s, needle.length_mm, H)
            ex_tip = max(0.0, abs(float(tip_s[2])) - H)
            Dtip = np.sqrt((pu - tip_s[0]) ** 2 + (pv - tip_s[1]) ** 2 + ex_tip ** 2)
            Df = D.ravel()
            level[Df < r1] = 1
            level[Df < r2] = 2
            level[((Dtip < r_tip) & (D < r_tip)).ravel()] = 3
            # slice-select shift a pixel's spins can have: |Δf| ≤ envelope at its distance from the axis
            ext = np.minimum(thk, thk * df0 * max(sin2, 0.5 * cb) * (a / np.maximum(Df, 1.15 * a)) ** 2
                             / params.rf_bandwidth_hz)
            ext_bin = np.minimum(np.searchsorted(np.array(_EXT_BINS), ext), len(_EXT_BINS))
            bins = (*_EXT_BINS, thk)
            for lev in (1, 2, 3):
                for bi in range(len(bins)):
                    pix = np.flatnonzero((level == lev) & (ext_bin == bi))
                    if pix.size:
                        pat = _needle_pattern(lev, min(bins[bi], thk), e_s, col_sp, row_sp, half, edge, thk)
                        groups.append((pix, pat, True))
            coarse = np.flatnonzero(level == 0)
            near = Df[coarse] < r0
            groups.append((coarse[~near], _coarse_pattern(half), False))
            groups.append((coarse[near], _coarse_pattern(half), True))
        else:
            groups.append((np.arange(npx), _coarse_pattern(half), False))
        if fids is not None:
            fd = self._fiducial_pixels(fids, fid_r, origin, R, pu, pv, half).ravel() & (level == 0)
            if fd.any():
                # take those pixels out of the coarse groups and sample them at 0.5 mm
                groups = [(g[~fd[g]], pat, wf) if not pat.profile else (g, pat, wf) for g, pat, wf in groups]
                fpat = _grid_pattern(math.ceil(col_sp / 0.5), math.ceil(row_sp / 0.5),
                                     math.ceil((thk + 4 * edge) / 0.5), half + 2 * edge, thk)
                groups.append((np.flatnonzero(fd), fpat, True))
        acc_re = np.zeros(npx)
        acc_im = np.zeros(npx)
        metal_px = np.zeros(npx)
        for pix, pat, with_field in groups:
            if pix.size:
                self._accumulate(pix, pat, cols, rows, col_sp, row_sp, origin, R, thk, half, edge,
                                 needle if with_field else None, fids, fid_r, params, maps, acc_re, acc_im, metal_px)
        clean_c = (acc_re + 1j * acc_im).reshape(rows, cols)
        clean = np.abs(clean_c).astype(np.float32)
        rng = self._noise_rng(noise_seed)
        if params.noise_sigma > 0:
            noisy = clean_c + params.noise_sigma * (rng.standard_normal((rows, cols))
                                                    + 1j * rng.standard_normal((rows, cols)))
            image = np.abs(noisy).astype(np.float32)
        else:
            image = clean.copy()
        truth = None
        mask = np.zeros((rows, cols), dtype=bool)
        if needle is not None:
            truth = self._truth(needle, T)
            mask = self._artifact_mask(clean, level.reshape(rows, cols), D, r2, metal_px.reshape(rows, cols),
                                       origin, R, col_sp, row_sp, half, fids, fid_r, params, maps, needle)
        return SliceResult(image=image, T_patient_pixel=T, pose=pose, spacing=(row_sp, col_sp), thickness_mm=thk,
                           truth=truth, artifact_mask=mask, params=params, field_strength_T=self.field_strength_T,
                           noise_free=clean)

    def _accumulate(self, pix: np.ndarray, pat: _Pattern, cols: int, rows: int, col_sp: float, row_sp: float,
                    origin: np.ndarray, R: np.ndarray, thk: float, half: float, edge: float,
                    needle: Needle | None, fids: np.ndarray | None, fid_r: float, params: SequenceParams,
                    maps: tuple[np.ndarray, np.ndarray], acc_re: np.ndarray, acc_im: np.ndarray,
                    metal_px: np.ndarray, chunk: int = 250_000) -> None:
        """Add the spins of pixels ``pix`` sampled with ``pat`` into the complex image accumulators."""
        ns = pat.du.size
        per = max(1, chunk // ns)
        # offsets of the pattern's samples from their pixel centre, patient mm
        off = ((pat.du * col_sp)[:, None] * R[0] + (pat.dv * row_sp)[:, None] * R[1] + pat.w[:, None] * R[2])
        for s0 in range(0, pix.size, per):
            p = pix[s0:s0 + per]
            pv_i = (p // cols).astype(np.float64)
            pu_i = (p % cols).astype(np.float64)
            centre = origin + (pu_i * col_sp)[:, None] * R[0] + (pv_i * row_sp)[:, None] * R[1]
            P = (centre[:, None, :] + off[None, :, :]).reshape(-1, 3)

            idx, sig, df, metal = self._spins(P, _ByPixel(maps[0], p, ns), _ByPixel(maps[1], p, ns), needle, fids,
                                              fid_r, params)
            if metal.any():
                metal_px += np.bincount(p[np.flatnonzero(metal) // ns], minlength=metal_px.size) / ns
            if idx.size == 0:
                continue
            owner_i, k = np.divmod(idx, ns)
            sw_idx = pat.w[k]
            sv_idx = pv_i[owner_i] + pat.dv[k]
            shift = params.readout_sign * df / params.bandwidth_hz_per_px
            s_re = sig.real.astype(np.float64)
            s_im = sig.imag.astype(np.float64)
            wgt = pat.weight
            if pat.profile:
                w_eff = sw_idx + df * (thk / params.rf_bandwidth_hz)
                prof = _slice_profile(w_eff, half, edge) * wgt
                s_re *= prof
                s_im *= prof
            else:
                s_re *= wgt
                s_im *= wgt
            u_idx = p[owner_i] % cols
            v_new = sv_idx + shift
            if pat.nearest:
                v_idx = np.floor(v_new + 0.5).astype(np.int64)
                ok = (v_idx >= 0) & (v_idx < rows)
                flat = v_idx[ok] * cols + u_idx[ok]
                acc_re += np.bincount(flat, s_re[ok], minlength=acc_re.size)
                acc_im += np.bincount(flat, s_im[ok], minlength=acc_im.size)
            else:
                v0 = np.floor(v_new).astype(np.int64)
                f = v_new - v0
                for vv, ww in ((v0, 1.0 - f), (v0 + 1, f)):
                    ok = (vv >= 0) & (vv < rows)
                    flat = vv[ok] * cols + u_idx[ok]
                    acc_re += np.bincount(flat, s_re[ok] * ww[ok], minlength=acc_re.size)
                    acc_im += np.bincount(flat, s_im[ok] * ww[ok], minlength=acc_im.size)

    def _artifact_mask(self, clean: np.ndarray, level: np.ndarray, D: np.ndarray, r2: float, metal: np.ndarray,
                       origin: np.ndarray, R: np.ndarray, col_sp: float, row_sp: float, half: float,
                       fids: np.ndarray | None, fid_r: float, params: SequenceParams,
                       maps: tuple[np.ndarray, np.ndarray], needle: Needle) -> np.ndarray:
        """The label: pixels near the needle whose signal fell below half the needle-free signal, in the
        connected components that touch the needle's own footprint (or its closest approach)."""
        rows, cols = clean.shape
        region = np.flatnonzero(level.ravel() >= 1)
        if region.size == 0:
            return np.zeros((rows, cols), dtype=bool)
        pat = _coarse_pattern(half)
        ns = pat.w.size
        owner = np.repeat(region, ns)
        sw = np.tile(pat.w, region.size)
        su = (owner % cols).astype(np.float64)
        sv = (owner // cols).astype(np.float64)
        P = origin + (su * col_sp)[:, None] * R[0] + (sv * row_sp)[:, None] * R[1] + sw[:, None] * R[2]
        idx, sig, _, _ = self._spins(P, maps[0][owner], maps[1][owner], None, fids, fid_r, params)
        n = rows * cols
        bg = np.hypot(np.bincount(owner[idx], sig.real.astype(np.float64), minlength=n),
                      np.bincount(owner[idx], sig.imag.astype(np.float64), minlength=n)) / ns
        floor = ARTIFACT_FLOOR_FRACTION * self.signal_scale
        img = clean.ravel().astype(np.float64)
        dark = np.zeros(n, dtype=bool)
        dark[region] = artifact_dark(img[region], bg[region], floor)
        dark2 = dark.reshape(rows, cols)
        seeds = (metal > 0) & dark2
        if not seeds.any():
            dmin = float(D.min()) if np.isfinite(D).any() else np.inf
            if dmin < r2:
                seeds = dark2 & (D <= dmin + 0.75 * max(col_sp, row_sp) + needle.radius_mm)
        if not seeds.any():
            return np.zeros((rows, cols), dtype=bool)
        lab, _ = ndimage.label(dark2, structure=np.ones((3, 3), dtype=bool))
        keep = np.unique(lab[seeds])
        keep = keep[keep > 0]
        return np.asarray(np.isin(lab, keep))

    # ------------------------------------------------------------------ 3D volume
    def volume(self, needle: Needle | None = None, *, fiducials_patient: ArrayLike | None = None,
               fiducial_radius_mm: float | None = None, params: SequenceParams | None = None,
               spacing_mm: float = 1.5, noise_seed: int | None = None) -> Volume:
        """The pre-operative 3D TrueFISP: the whole field of view (192×192×128 at 1.5 mm for the default
        288×288×192 mm), axial (i → patient +x, j → +y, k → +z), float32. Readout along i."""
        params = SequenceParams.truefisp_3d() if params is None else params
        if not isinstance(params, SequenceParams):
            raise SimulationError(f"volume: params must be SequenceParams, got {type(params).__name__}")
        if not (math.isfinite(spacing_mm) and 0.3 <= spacing_mm <= 10):
            raise SimulationError(f"volume: spacing_mm must be in [0.3, 10], got {spacing_mm}")
        fids, fid_r = self._fiducials(fiducials_patient, fiducial_radius_mm)
        if needle is not None:
            self._check_needle(needle)
        lo, hi = self.phantom.fov
        n_ijk = np.maximum(1, np.round((hi - lo) / spacing_mm).astype(int))
        ni, nj, nk = (int(x) for x in n_ijk)
        origin = lo + 0.5 * spacing_mm
        nvox = ni * nj * nk
        acc_re = np.zeros(nvox)
        acc_im = np.zeros(nvox)
        cls = np.zeros(nvox, dtype=np.int8)
        patterns: dict[int, tuple[int, int, int]] = {}
        if needle is not None:
            b = self.b0_dir_patient
            d = needle.direction_patient
            a = needle.radius_mm
            cb = float(abs(d @ b))
            sin2 = max(0.0, 1.0 - cb * cb)
            df0 = GAMMA_BAR_HZ_PER_T * self.field_strength_T * abs(needle.delta_chi) / 2.0
            t_ms = params.TR_ms if params.kind == "bssfp" else params.TE_ms
            r1 = max(fine_radius_mm(spacing_mm, a, df0, sin2, cb, t_ms), a + 2.0 * spacing_mm)
            r2 = max(fine_radius_mm(0.5, a, df0, sin2, cb, t_ms), a + 1.0 * spacing_mm)
            r_tip = max(r2, fine_radius_mm(0.5, a, df0, 0.0, cb, t_ms) * 1.3)
            rr = max(r1, r_tip)
            seg = np.stack([needle.hub_patient, needle.tip_patient])
            blo = np.floor((np.clip(seg.min(0) - rr, lo, hi) - origin) / spacing_mm).astype(int)
            bhi = np.ceil((np.clip(seg.max(0) + rr, lo, hi) - origin) / spacing_mm).astype(int)
            blo = np.clip(blo, 0, n_ijk - 1)
            bhi = np.clip(bhi, 0, n_ijk - 1)
            gi, gj, gk = np.meshgrid(np.arange(blo[0], bhi[0] + 1), np.arange(blo[1], bhi[1] + 1),
                                     np.arange(blo[2], bhi[2] + 1), indexing="ij")
            flat = ((gk * nj + gj) * ni + gi).ravel()
            pts = origin + np.stack([gi.ravel(), gj.ravel(), gk.ravel()], 1) * spacing_mm
            dist = needle.distance_to_axis(pts)
            dtip = np.linalg.norm(pts - needle.tip_patient, axis=1)
            c_loc = np.zeros(flat.size, dtype=np.int8)
            c_loc[dist < r1] = 1
            c_loc[dist < r2] = 2
            c_loc[dtip < r_tip] = 3
            cls[flat] = c_loc
            axes = np.eye(3)
            spc = np.full(3, spacing_mm)
            patterns[1] = tuple(counts_along(axes, spc, d, 0.5, isotropic=False))  # type: ignore[assignment]
            patterns[2] = tuple(counts_along(axes, spc, d, 0.25, isotropic=False))  # type: ignore[assignment]
            patterns[3] = tuple(counts_along(axes, spc, d, 0.3, isotropic=True))  # type: ignore[assignment]
        if fids is not None:
            for c in fids:
                blo = np.clip(np.floor((c - fid_r - 2 * spacing_mm - origin) / spacing_mm).astype(int), 0, n_ijk - 1)
                bhi = np.clip(np.ceil((c + fid_r + 2 * spacing_mm - origin) / spacing_mm).astype(int), 0, n_ijk - 1)
                gi, gj, gk = np.meshgrid(np.arange(blo[0], bhi[0] + 1), np.arange(blo[1], bhi[1] + 1),
                                         np.arange(blo[2], bhi[2] + 1), indexing="ij")
                flat = ((gk * nj + gj) * ni + gi).ravel()
                pts = origin + np.stack([gi.ravel(), gj.ravel(), gk.ravel()], 1) * spacing_mm
                r = np.linalg.norm(pts - c, axis=1)
                edge_vox = np.abs(r - fid_r) < 1.0 * spacing_mm
                sel = flat[edge_vox & (cls[flat] == 0)]
                cls[sel] = 4
            patterns[4] = (3, 3, 3)
        # coarse voxels: one sample at the centre, linear splat along the readout (i); only where tissue can be
        cand = np.zeros((nk, nj, ni), dtype=bool)
        boxes = list(self.phantom.tissue_boxes())
        if fids is not None:
            boxes += [(c - fid_r - 1.0, c + fid_r + 1.0) for c in fids]
        for blo_p, bhi_p in boxes:
            i0, j0, k0 = np.clip(np.floor((blo_p - origin) / spacing_mm).astype(int), 0, n_ijk)
            i1, j1, k1 = np.clip(np.ceil((bhi_p - origin) / spacing_mm).astype(int) + 1, 0, n_ijk)
            cand[k0:k1, j0:j1, i0:i1] = True
        coarse = np.flatnonzero(cand.ravel() & (cls == 0))
        self._accumulate_volume(coarse, (1, 1, 1), ni, nj, spacing_mm, origin, needle, fids, fid_r, params,
                                acc_re, acc_im, chunk=600_000)
        for c, counts in patterns.items():
            vox = np.flatnonzero(cls == c)
            if vox.size:
                self._accumulate_volume(vox, counts, ni, nj, spacing_mm, origin, needle, fids, fid_r, params,
                                        acc_re, acc_im, chunk=400_000)
        clean_c = acc_re + 1j * acc_im
        rng = self._noise_rng(noise_seed)
        if params.noise_sigma > 0:
            clean_c = clean_c + params.noise_sigma * (rng.standard_normal(nvox) + 1j * rng.standard_normal(nvox))
        arr = np.abs(clean_c).astype(np.float32).reshape(nk, nj, ni)
        T = np.eye(4)
        T[:3, :3] = np.eye(3) * spacing_mm
        T[:3, 3] = origin
        return Volume(arr, T)

    def _accumulate_volume(self, vox: np.ndarray, counts: tuple[int, int, int], ni: int, nj: int, sp: float,
                           origin: np.ndarray, needle: Needle | None, fids: np.ndarray | None, fid_r: float,
                           params: SequenceParams, acc_re: np.ndarray, acc_im: np.ndarray, chunk: int) -> None:
        n_i, n_j, n_k = counts
        oi, oj, ok_ = np.meshgrid(strata(n_i), strata(n_j), strata(n_k), indexing="ij")
        off = np.stack([oi.ravel(), oj.ravel(), ok_.ravel()], 1)
        ns = off.shape[0]
        nearest = ns > 1
        weight = 1.0 / ns
        nk_tot = acc_re.size // (ni * nj)
        per = max(1, chunk // ns)
        rf = params.rf_bandwidth_hz
        for s in range(0, vox.size, per):
            v = vox[s:s + per]
            k, rem = np.divmod(v, ni * nj)
            j, i = np.divmod(rem, ni)
            base = np.stack([i, j, k], 1).astype(np.float64)
            sub = (base[:, None, :] + off[None, :, :]).reshape(-1, 3)
            P = origin + sub * sp
            idx, sig, df, _ = self._spins(P, None, None, needle, fids, fid_r, params)
            if idx.size == 0:
                continue
            wgt = weight * 0.5 * (np.tanh((df + 0.5 * rf) / (0.05 * rf)) - np.tanh((df - 0.5 * rf) / (0.05 * rf)))
            i_new = sub[idx, 0] + params.readout_sign * df / params.bandwidth_hz_per_px
            jj = np.rint(sub[idx, 1]).astype(np.int64)
            kk = np.rint(sub[idx, 2]).astype(np.int64)
            s_re = sig.real.astype(np.float64) * wgt
            s_im = sig.imag.astype(np.float64) * wgt
            if nearest:
                parts = [(np.floor(i_new + 0.5).astype(np.int64), np.ones(idx.size))]
            else:
                i0 = np.floor(i_new).astype(np.int64)
                f = i_new - i0
                parts = [(i0, 1.0 - f), (i0 + 1, f)]
            for iv, ww in parts:
                ok = (iv >= 0) & (iv < ni) & (jj >= 0) & (jj < nj) & (kk >= 0) & (kk < nk_tot)
                flat = (kk[ok] * nj + jj[ok]) * ni + iv[ok]
                acc_re += np.bincount(flat, s_re[ok] * ww[ok], minlength=acc_re.size)
                acc_im += np.bincount(flat, s_im[ok] * ww[ok], minlength=acc_im.size)

    # ------------------------------------------------------------------ helpers
    def _noise_rng(self, noise_seed: int | None) -> np.random.Generator:
        if noise_seed is None:
            self._calls += 1
            return np.random.default_rng(np.random.SeedSequence([self.seed, 0x9015E, self._calls]))
        if isinstance(noise_seed, bool) or not isinstance(noise_seed, int | np.integer) or noise_seed < 0:
            raise SimulationError(f"noise_seed must be a non-negative integer or None, got {noise_seed!r}")
        return np.random.default_rng(np.random.SeedSequence([self.seed, 0x9015E, 0, int(noise_seed)]))

    def _check_needle(self, needle: Needle) -> None:
        if not isinstance(needle, Needle):
            raise SimulationError(f"needle must be a Needle, got {type(needle).__name__}")
        if not bool(self.phantom.in_fov(needle.tip_patient[None, :])[0]):
            lo, hi = self.phantom.fov
            raise SimulationError(f"needle tip {np.round(needle.tip_patient, 2).tolist()} mm is outside the field of "
                                  f"view [{lo.tolist()}, {hi.tolist()}] mm")

    def _fiducials(self, fiducials_patient: ArrayLike | None, radius: float | None) -> tuple[np.ndarray | None, float]:
        r = FIDUCIAL_RADIUS_MM if radius is None else float(radius)
        if not (math.isfinite(r) and 0.2 <= r <= 30):
            raise SimulationError(f"fiducial_radius_mm must be in [0.2, 30] mm, got {radius!r}")
        if fiducials_patient is None:
            return None, r
        F = np.asarray(fiducials_patient, dtype=np.float64)
        if F.size == 0:
            return None, r
        F = F.reshape(-1, 3) if F.ndim == 1 else F
        if F.ndim != 2 or F.shape[1] != 3 or not np.all(np.isfinite(F)):
            raise SimulationError(f"fiducials_patient must be (N, 3) finite patient mm, got shape {F.shape}")
        return F, r

    def _fiducial_pixels(self, fids: np.ndarray, r: float, origin: np.ndarray, R: np.ndarray, pu: np.ndarray,
                         pv: np.ndarray, half: float) -> np.ndarray:
        out = np.zeros(pu.shape, dtype=bool)
        for c in fids:
            cs = R @ (c - origin)
            if abs(cs[2]) > half + r + 1.0:
                continue
            out |= np.hypot(pu - cs[0], pv - cs[1]) < r + 2.0
        return out

    def _truth(self, needle: Needle, T: np.ndarray) -> NeedleTruth:
        entry = needle.entry_in(self.phantom)
        inserted = entry is not None
        e = needle.hub_patient.copy() if entry is None else entry
        Tinv = np.linalg.inv(T)
        ep = Tinv[:3, :3] @ e + Tinv[:3, 3]
        tp = Tinv[:3, :3] @ needle.tip_patient + Tinv[:3, 3]
        return NeedleTruth(entry_patient=e, tip_patient=needle.tip_patient.copy(),
                           axis_patient=needle.direction_patient.copy(), entry_pixel=ep[:2].copy(),
                           tip_pixel=tp[:2].copy(), entry_offplane_mm=float(ep[2]), tip_offplane_mm=float(tp[2]),
                           inserted=inserted, gauge=int(needle.gauge), diameter_mm=needle.diameter_mm,
                           angle_to_b0_deg=needle.angle_to_deg(self.b0_dir_patient))


def _shape2(shape: tuple[int, int]) -> tuple[int, int]:
    try:
        rows, cols = (int(x) for x in shape)
    except (TypeError, ValueError):
        raise SimulationError(f"shape must be (rows, cols), got {shape!r}") from None
    if rows != shape[0] or cols != shape[1] or not (8 <= rows <= 1024 and 8 <= cols <= 1024):
        raise SimulationError(f"shape must be two integers in [8, 1024], got {shape!r}")
    return rows, cols
