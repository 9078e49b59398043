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
    field_envelope_hz,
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
    """Sub-sample offsets of one pixel class: (du, dv) in pixels, w in mm, per-sample weight."""

    du: np.ndarray
    dv: np.ndarray
    w: np.ndarray
    weight: float
    profile: bool
    nearest: bool


def _pattern(nu: int, nv: int, nw: int, w_half: float, thickness: float, profile: bool) -> _Pattern:
    su, sv = strata(nu), strata(nv)
    sw = strata(nw) * (2.0 * w_half)
    U, V, W = np.meshgrid(su, sv, sw, indexing="ij")
    if profile:
        weight = (2.0 * w_half / nw) / thickness / (nu * nv)
    else:
        weight = 1.0 / (nu * nv * nw)
    return _Pattern(U.ravel(), V.ravel(), W.ravel(), weight, profile, nearest=(nu * nv > 1 or profile))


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
    def _spins(self, P: np.ndarray, needle: Needle | None, fiducials: np.ndarray | None, fid_r: float,
               params: SequenceParams, needle_field: bool = True
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Spins at sample points: ``(sample index, complex signal, Δf in Hz, inside-metal flag per sample)``.

        Each sample gives up to two spins (water-like and fat compartments); empty ones are dropped.
        """
        lab, ff = self.phantom.properties_at(P)
        lab = lab.copy()
        ff = ff.copy()
        if fiducials is not None and len(fiducials):
            for c in fiducials:
                d = P - c
                m = np.einsum("ij,ij->i", d, d) <= fid_r * fid_r
                lab[m] = int(Tissue.FIDUCIAL)
                ff[m] = 0.0
        metal = np.zeros(P.shape[0], dtype=bool)
        if needle is not None:
            metal = needle.inside(P)
            lab[metal] = int(Tissue.NEEDLE)
            ff[metal] = 0.0
        wl = np.where(lab == int(Tissue.FAT), int(Tissue.FIBROGLANDULAR), lab)
        w_amp = (1.0 - ff) * self._pd[wl]
        f_amp = ff * self._pd[int(Tissue.FAT)]
        wm = np.flatnonzero(w_amp > 0.01)
        fm = np.flatnonzero(f_amp > 0.01)
        idx = np.concatenate([wm, fm])
        if idx.size == 0:
            return idx, np.zeros(0, np.complex64), np.zeros(0), metal
        Pu = P[idx]
        df_s = self.background_offresonance_hz(Pu)
        if needle is not None and needle_field:
            df_s = df_s + self.needle_offresonance_hz(needle, Pu)
        df_s[wm.size:] += self._fat_shift
        t1 = np.concatenate([self._t1[wl[wm]], np.full(fm.size, self._t1[int(Tissue.FAT)])])
        t2 = np.concatenate([self._t2[wl[wm]], np.full(fm.size, self._t2[int(Tissue.FAT)])])
        amp = np.concatenate([w_amp[wm], f_amp[fm]]) * self.coil_sensitivity(Pu) * self.signal_scale
        flip = math.radians(params.flip_deg)
        if params.kind == "bssfp":
            sig = bssfp_signal(t1, t2, flip, params.TR_ms, params.TE_ms, df_s, math.radians(params.phase_cycle_deg))
        else:
            sig = gre_signal(t1, 0.6 * t2, flip, params.TR_ms, params.TE_ms, df_s)
        sig *= amp.astype(np.float32)
        return idx, sig, df_s, metal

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
        uu, vv = np.meshgrid(np.arange(cols, dtype=np.float64), np.arange(rows, dtype=np.float64))
        pu, pv = uu * col_sp, vv * row_sp  # pixel centres, slice-frame mm
        cls = np.zeros((rows, cols), dtype=np.int8)
        # pattern 0: three strata over [−half, half] (w at −2h/3, 0, 2h/3), weights 1/3, no profile.
        patterns: dict[int, _Pattern] = {}
        patterns[0] = _Pattern(np.zeros(3), np.zeros(3), np.array([-2 * half / 3, 0.0, 2 * half / 3]),
                               1.0 / 3.0, profile=False, nearest=False)
        near_field = np.zeros((rows, cols), dtype=bool)
        D = np.full((rows, cols), np.inf)
        r2 = 0.0
        if needle is not None:
            b = self.b0_dir_patient
            d = needle.direction_patient
            a = needle.radius_mm
            cb = float(abs(d @ b))
            sin2 = max(0.0, 1.0 - cb * cb)
            df0 = GAMMA_BAR_HZ_PER_T * self.field_strength_T * abs(needle.delta_chi) / 2.0
            t_ms = params.TR_ms if params.kind == "bssfp" else params.TE_ms
            px = max(row_sp, col_sp)
            r1 = max(fine_radius_mm(max(px, thk / 3.0), a, df0, sin2, cb, t_ms), a + 3.0 * px)
            r2 = max(fine_radius_mm(0.5, a, df0, sin2, cb, t_ms), a + 1.5 * px)
            r_tip = max(r2, fine_radius_mm(0.5, a, df0, 0.0, cb, t_ms) * 1.3, a + 2.0 * px)
            # Δf below ~0.5 Hz: the needle's field is left out of the coarse samples
            r0 = a * math.sqrt(df0 * max(sin2, 0.5 * cb) / 0.5)
            ext1 = min(thk, thk * field_envelope_hz(r2, a, df0, sin2, cb) / params.rf_bandwidth_hz)
            ext2 = min(thk, thk * field_envelope_hz(1.15 * a, a, df0, sin2, cb) / params.rf_bandwidth_hz)
            hub_s = R @ (needle.hub_patient - origin)
            tip_s = R @ (needle.tip_patient - origin)
            e_s = R @ d
            H = half + 2.0 * edge
            D = segment_slab_distance(pu, pv, hub_s, e_s, needle.length_mm, H)
            ex_tip = max(0.0, abs(float(tip_s[2])) - H)
            Dtip = np.sqrt((pu - tip_s[0]) ** 2 + (pv - tip_s[1]) ** 2 + ex_tip ** 2)
            near_field = D < r0
            cls[D < r1] = 1
            cls[D < r2] = 2
            cls[(Dtip < r_tip) & (D < r_tip)] = 3
            axes = np.eye(3)
            spc = np.array([col_sp, row_sp, 1.0])
            w1 = half + 2.0 * edge + ext1
            w2 = half + 2.0 * edge + ext2
            nu1, nv1, nw1 = counts_along(axes, spc, e_s, 0.5, isotropic=False)
            nw1 = max(math.ceil(2 * w1 / 0.5), math.ceil(2 * w1 / 0.5 * math.sqrt(max(0.0, 1 - e_s[2] ** 2))))
            nu2, nv2, _ = counts_along(axes, spc, e_s, 0.25, isotropic=False)
            nw2 = max(math.ceil(2 * w2 / 0.5),
                      math.ceil(2 * w2 / 0.25 * math.sqrt(max(0.0, 1 - e_s[2] ** 2))))
            patterns[1] = _pattern(nu1, nv1, nw1, w1, thk, profile=True)
            patterns[2] = _pattern(nu2, nv2, nw2, w2, thk, profile=True)
            nu3, nv3, _ = counts_along(axes, spc, e_s, 0.25, isotropic=True)
            patterns[3] = _pattern(nu3, nv3, math.ceil(2 * w2 / 0.25), w2, thk, profile=True)
        if fids is not None:
            fd = self._fiducial_pixels(fids, fid_r, origin, R, pu, pv, half)
            cls[(fd) & (cls < 1)] = 4
            nu4, nv4, _ = counts_along(np.eye(3), np.array([col_sp, row_sp, 1.0]), np.zeros(3), 0.5, isotropic=True)
            w4 = half + 2.0 * edge
            patterns[4] = _pattern(nu4, nv4, math.ceil(2 * w4 / 0.5), w4, thk, profile=True)

        acc_re = np.zeros(rows * cols)
        acc_im = np.zeros(rows * cols)
        metal_px = np.zeros(rows * cols)
        for c, pat in patterns.items():
            pix = np.flatnonzero(cls.ravel() == c)
            if pix.size == 0:
                continue
            if c == 0 and needle is not None:
                # far pixels: the needle's field only where it is not negligible
                far = pix[~near_field.ravel()[pix]]
                near = pix[near_field.ravel()[pix]]
                groups = [(far, False), (near, True)]
            else:
                groups = [(pix, True)]
            for gpix, with_field in groups:
                if gpix.size == 0:
                    continue
                self._accumulate(gpix, pat, cols, rows, col_sp, row_sp, origin, R, thk, half, edge, needle,
                                 fids, fid_r, params, with_field, acc_re, acc_im, metal_px)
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
            mask = self._artifact_mask(clean, cls, D, r2, metal_px.reshape(rows, cols), origin, R, col_sp,
                                       row_sp, thk, fids, fid_r, params, needle)
        return SliceResult(image=image, T_patient_pixel=T, pose=pose, spacing=(row_sp, col_sp), thickness_mm=thk,
                           truth=truth, artifact_mask=mask, params=params, field_strength_T=self.field_strength_T,
                           noise_free=clean)

    def _accumulate(self, pix: np.ndarray, pat: _Pattern, cols: int, rows: int, col_sp: float, row_sp: float,
                    origin: np.ndarray, R: np.ndarray, thk: float, half: float, edge: float,
                    needle: Needle | None, fids: np.ndarray | None, fid_r: float, params: SequenceParams,
                    with_field: bool, acc_re: np.ndarray, acc_im: np.ndarray, metal_px: np.ndarray) -> None:
        ns = pat.du.size
        pv_i = (pix // cols).astype(np.float64)
        pu_i = (pix % cols).astype(np.float64)
        su = (pu_i[:, None] + pat.du[None, :]).ravel()
        sv = (pv_i[:, None] + pat.dv[None, :]).ravel()
        sw = np.broadcast_to(pat.w[None, :], (pix.size, ns)).ravel()
        P = (origin[None, :] + (su * col_sp)[:, None] * R[0][None, :] + (sv * row_sp)[:, None] * R[1][None, :]
             + sw[:, None] * R[2][None, :])
        idx, sig, df, metal = self._spins(P, needle, fids, fid_r, params, needle_field=with_field)
        if metal.any():
            np.add.at(metal_px, np.repeat(pix, ns)[metal], 1.0 / ns)
        if idx.size == 0:
            return
        shift = params.readout_sign * df / params.bandwidth_hz_per_px
        wgt = np.full(idx.size, pat.weight)
        if pat.profile:
            w_eff = sw[idx] + df * (thk / params.rf_bandwidth_hz)
            wgt = wgt * _slice_profile(w_eff, half, edge)
        u_idx = np.rint(su[idx]).astype(np.int64)
        v_new = sv[idx] + shift
        s_re = sig.real.astype(np.float64) * wgt
        s_im = sig.imag.astype(np.float64) * wgt
        if pat.nearest:
            v_idx = np.floor(v_new + 0.5).astype(np.int64)
            ok = (v_idx >= 0) & (v_idx < rows)
            flat = v_idx[ok] * cols + u_idx[ok]
            acc_re += np.bincount(flat, s_re[ok], minlength=rows * cols)
            acc_im += np.bincount(flat, s_im[ok], minlength=rows * cols)
        else:
            v0 = np.floor(v_new).astype(np.int64)
            f = v_new - v0
            for vv, ww in ((v0, 1.0 - f), (v0 + 1, f)):
                ok = (vv >= 0) & (vv < rows)
                flat = vv[ok] * cols + u_idx[ok]
                acc_re += np.bincount(flat, s_re[ok] * ww[ok], minlength=rows * cols)
                acc_im += np.bincount(flat, s_im[ok] * ww[ok], minlength=rows * cols)

    def _artifact_mask(self, clean: np.ndarray, cls: np.ndarray, D: np.ndarray, r2: float, metal: np.ndarray,
                       origin: np.ndarray, R: np.ndarray, col_sp: float, row_sp: float, thk: float,
                       fids: np.ndarray | None, fid_r: float, params: SequenceParams, needle: Needle) -> np.ndarray:
        """The label: pixels near the needle whose signal fell below half the needle-free signal, in the
        connected components that touch the needle's own footprint."""
        rows, cols = clean.shape
        region = np.flatnonzero((cls.ravel() >= 1) & (cls.ravel() <= 3))
        mask = np.zeros(rows * cols, dtype=bool)
        if region.size == 0:
            return mask.reshape(rows, cols)
        # needle-free background of those pixels: coarse samples, no needle at all
        bg_re = np.zeros(rows * cols)
        bg_im = np.zeros(rows * cols)
        half = 0.5 * thk
        pat0 = _Pattern(np.zeros(3), np.zeros(3), np.array([-2 * half / 3, 0.0, 2 * half / 3]), 1.0 / 3.0,
                        profile=False, nearest=True)
        ns = pat0.w.size
        pv_i = (region // cols).astype(np.float64)
        pu_i = (region % cols).astype(np.float64)
        sw = np.broadcast_to(pat0.w[None, :], (region.size, ns)).ravel()
        su = np.repeat(pu_i, ns)
        sv = np.repeat(pv_i, ns)
        P = origin + (su * col_sp)[:, None] * R[0] + (sv * row_sp)[:, None] * R[1] + sw[:, None] * R[2]
        idx, sig, _, _ = self._spins(P, None, fids, fid_r, params)
        flat = np.repeat(region, ns)[idx]
        bg_re += np.bincount(flat, sig.real.astype(np.float64) / 3.0, minlength=rows * cols)
        bg_im += np.bincount(flat, sig.imag.astype(np.float64) / 3.0, minlength=rows * cols)
        bg = np.hypot(bg_re, bg_im)
        floor = 0.02 * self.signal_scale
        img = clean.ravel().astype(np.float64)
        dark = np.zeros(rows * cols, dtype=bool)
        dark[region] = (bg[region] > floor) & (img[region] < ARTIFACT_FRACTION * bg[region])
        dark = dark.reshape(rows, cols)
        seeds = (metal > 0) & dark
        if not seeds.any():
            dmin = float(D.min()) if np.isfinite(D).any() else np.inf
            if dmin < r2:
                seeds = dark & (D <= dmin + 0.75 * max(col_sp, row_sp) + needle.radius_mm)
        if not seeds.any():
            return np.zeros((rows, cols), dtype=bool)
        lab, _ = ndimage.label(dark, structure=np.ones((3, 3), dtype=bool))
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
        # coarse voxels: one sample at the centre, linear splat along the readout (i)
        coarse = np.flatnonzero(cls == 0)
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
            idx, sig, df, _ = self._spins(P, needle, fids, fid_r, params)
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
                           inserted=inserted, gauge=int(needle.gauge), diameter_mm=float(needle.diameter_mm or 0.0),
                           angle_to_b0_deg=needle.angle_to_deg(self.b0_dir_patient))


def _shape2(shape: tuple[int, int]) -> tuple[int, int]:
    try:
        rows, cols = (int(x) for x in shape)
    except (TypeError, ValueError):
        raise SimulationError(f"shape must be (rows, cols), got {shape!r}") from None
    if rows != shape[0] or cols != shape[1] or not (8 <= rows <= 1024 and 8 <= cols <= 1024):
        raise SimulationError(f"shape must be two integers in [8, 1024], got {shape!r}")
    return rows, cols
