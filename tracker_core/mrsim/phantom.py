"""A breast phantom in patient LPS mm: fat / fibroglandular texture, skin, chest wall, a lesion.

Layout (head-first, patient LPS: +x left, +y posterior, +z head), default field of view 288 × 288 × 192 mm
centred on the patient origin:

* the breast is a half-ellipsoid on the chest wall: base plane ``y = 40 mm``, pointing anterior (−y) to
  the nipple at ``y = −55 mm``; semi-axes ≈ 75 mm (x) × 95 mm (depth, y) × 65 mm (z), centre ``x = z = 0``
  (the exact sizes vary a little with the seed);
* skin 1.5 mm thick; subcutaneous fat; fibroglandular tissue concentrated in the middle (a seeded,
  smoothed random field thresholded softly, so texture differs per seed);
* pectoral muscle from ``y = 40`` to ``65 mm`` across the field of view, then lung (no signal);
* outside: air. The robot stands in the air outside the breast surface (anterior or lateral to it), so
  a needle enters through the skin: :meth:`Needle.entry_in` finds that point.

The default lesion is the paper's 23 × 14 × 7 mm box (x × y × z) at ``(10, −15, 5)`` mm, inside the
fibroglandular region. Everything is deterministic from ``seed``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy import ndimage

from tracker_core.geometry import FloatArray

from .tissues import BREAST_TISSUES, Tissue

#: Spacing (mm) of the precomputed texture grid; sampled with trilinear interpolation.
TEXTURE_SPACING_MM = 1.0


class PhantomError(ValueError):
    """A phantom or lesion that cannot be built (sizes, positions)."""


def _points(points_patient: ArrayLike) -> tuple[np.ndarray, tuple[int, ...]]:
    P = np.asarray(points_patient, dtype=np.float64)
    if P.shape[-1] != 3:
        raise PhantomError(f"points must have 3 coordinates (patient mm), got shape {P.shape}")
    return P.reshape(-1, 3), P.shape[:-1]


@dataclass(frozen=True, eq=False)
class Lesion:
    """A lesion: an axis-aligned box (edge lengths along patient x, y, z) or a sphere, in patient mm."""

    kind: Literal["box", "sphere"]
    center_patient: FloatArray
    size_mm: FloatArray
    """Box edge lengths (x, y, z) in mm; for a sphere all three equal the diameter."""

    @classmethod
    def box(cls, center_patient: ArrayLike, size_mm: ArrayLike = (23.0, 14.0, 7.0)) -> Lesion:
        c = np.asarray(center_patient, dtype=np.float64).reshape(-1)
        s = np.asarray(size_mm, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise PhantomError(f"Lesion.box: center_patient must be 3 finite numbers, got {c.tolist()}")
        if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise PhantomError(f"Lesion.box: size_mm must be 3 positive numbers, got {s.tolist()}")
        return cls("box", c, s)

    @classmethod
    def sphere(cls, center_patient: ArrayLike, diameter_mm: float = 10.0) -> Lesion:
        c = np.asarray(center_patient, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise PhantomError(f"Lesion.sphere: center_patient must be 3 finite numbers, got {c.tolist()}")
        if not (math.isfinite(diameter_mm) and diameter_mm > 0):
            raise PhantomError(f"Lesion.sphere: diameter_mm must be > 0, got {diameter_mm}")
        return cls("sphere", c, np.full(3, float(diameter_mm)))

    def contains(self, points_patient: ArrayLike) -> np.ndarray:
        P, shape = _points(points_patient)
        rel = P - self.center_patient
        if self.kind == "box":
            inside = np.all(np.abs(rel) <= 0.5 * self.size_mm, axis=1)
        else:
            inside = np.einsum("ij,ij->i", rel, rel) <= (0.5 * self.size_mm[0]) ** 2
        return np.asarray(inside.reshape(shape))


def _unit_std(x: np.ndarray) -> np.ndarray:
    return np.asarray(x / max(float(x.std()), 1e-9), dtype=np.float32)


@functools.lru_cache(maxsize=8)
def _gland_grid(seed: int, shape_kji: tuple[int, int, int], origin: tuple[float, float, float],
                centre: tuple[float, float, float], semi_axes: tuple[float, float, float],
                base_y: float) -> np.ndarray:
    """Fibroglandular volume fraction on the texture grid (read-only float32 ``[k, j, i]``).

    Gland: a seeded random field, smoothed more along y (the chest-wall-to-nipple axis, along which ducts
    and lobes run), denser centrally and behind the nipple, absent in a subcutaneous and a retro-mammary
    fat layer. Septa: thin fibrous sheets through the fat (Cooper's ligaments), the zero set of a
    band-passed field, which bSSFP shows as a dark web in bright fat.
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7E47]))
    h = TEXTURE_SPACING_MM
    noise = rng.standard_normal(shape_kji).astype(np.float32)
    # sigma per array axis (z, y, x): longer along y
    coarse = _unit_std(ndimage.gaussian_filter(noise, sigma=(5.0 / h, 10.0 / h, 5.0 / h), mode="reflect", truncate=3.0))
    fine = _unit_std(ndimage.gaussian_filter(noise, sigma=(1.2 / h, 2.4 / h, 1.2 / h), mode="reflect"))
    noise2 = rng.standard_normal(shape_kji).astype(np.float32)
    band = _unit_std(ndimage.gaussian_filter(noise2, sigma=2.5 / h, mode="reflect")
                     - ndimage.gaussian_filter(noise2, sigma=4.5 / h, mode="reflect"))
    del noise, noise2
    nk, nj, ni = shape_kji
    x = (origin[0] + h * np.arange(ni, dtype=np.float32) - centre[0]) / semi_axes[0]
    y = (origin[1] + h * np.arange(nj, dtype=np.float32) - centre[1]) / semi_axes[1]
    z = (origin[2] + h * np.arange(nk, dtype=np.float32) - centre[2]) / semi_axes[2]
    Z, Y, X = np.meshgrid(z, y, x, indexing="ij")
    F = X * X + Y * Y + Z * Z - 1.0
    g = 2.0 * np.sqrt((X / semi_axes[0]) ** 2 + (Y / semi_axes[1]) ** 2 + (Z / semi_axes[2]) ** 2)
    depth = np.maximum(-F / np.maximum(g, 1e-6), 0.0)
    behind = np.maximum(base_y - (origin[1] + h * np.arange(nj, dtype=np.float32)), 0.0)[None, :, None]
    central = 1.0 - 2.4 * (X * X + Z * Z) + 0.4 * np.minimum(-Y, 1.0)
    logit = 1.6 * coarse + 0.55 * fine + central - 4.0 * np.exp(-depth / 8.0) - 3.0 * np.exp(-behind / 7.0)
    fg = 1.0 / (1.0 + np.exp(-3.0 * logit))
    septa = np.exp(-((band / 0.09) ** 2)) * np.exp(-(np.maximum(depth - 2.0, 0.0) / 40.0))
    out = np.maximum(fg, 0.85 * septa).astype(np.float32)
    out.setflags(write=False)
    return out


def _trilinear(grid: np.ndarray, idx_ijk: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of ``grid[k, j, i]`` at fractional indices (N, 3) in (i, j, k), clamped."""
    nk, nj, ni = grid.shape
    f = grid.ravel()
    x = np.clip(idx_ijk[:, 0], 0.0, ni - 1.001)
    y = np.clip(idx_ijk[:, 1], 0.0, nj - 1.001)
    z = np.clip(idx_ijk[:, 2], 0.0, nk - 1.001)
    i0 = x.astype(np.int64)
    j0 = y.astype(np.int64)
    k0 = z.astype(np.int64)
    fx = (x - i0).astype(np.float32)
    fy = (y - j0).astype(np.float32)
    fz = (z - k0).astype(np.float32)
    base = (k0 * nj + j0) * ni + i0
    sj, sk = ni, nj * ni
    c00 = f[base]
    c00 = c00 + (f[base + 1] - c00) * fx
    c10 = f[base + sj]
    c10 = c10 + (f[base + sj + 1] - c10) * fx
    c01 = f[base + sk]
    c01 = c01 + (f[base + sk + 1] - c01) * fx
    c11 = f[base + sk + sj]
    c11 = c11 + (f[base + sk + sj + 1] - c11) * fx
    c00 = c00 + (c10 - c00) * fy
    c01 = c01 + (c11 - c01) * fy
    return np.asarray(c00 + (c01 - c00) * fz)


class Phantom:
    """A breast phantom; build one with :meth:`breast` (or :meth:`uniform` for physics checks)."""

    def __init__(self, *, seed: int = 0, lesion: Lesion | None = None,
                 fov_mm: ArrayLike = (288.0, 288.0, 192.0), fov_center_patient: ArrayLike = (0.0, 0.0, 0.0),
                 semi_axes_mm: ArrayLike = (75.0, 95.0, 65.0), base_y_mm: float = 40.0,
                 skin_mm: float = 1.5, chest_wall_mm: float = 25.0,
                 uniform_tissue: Tissue | None = None) -> None:
        fov = np.asarray(fov_mm, dtype=np.float64).reshape(-1)
        if fov.shape != (3,) or np.any(~np.isfinite(fov)) or np.any(fov <= 0):
            raise PhantomError(f"Phantom: fov_mm must be 3 positive numbers, got {fov.tolist()}")
        ax = np.asarray(semi_axes_mm, dtype=np.float64).reshape(-1)
        if ax.shape != (3,) or np.any(ax <= 5):
            raise PhantomError(f"Phantom: semi_axes_mm must be 3 numbers > 5 mm, got {ax.tolist()}")
        self.seed = int(seed)
        self.fov_mm = fov
        self.fov_center_patient = np.asarray(fov_center_patient, dtype=np.float64).reshape(3)
        self.semi_axes_mm = ax
        self.base_y_mm = float(base_y_mm)
        self.skin_mm = float(skin_mm)
        self.chest_wall_mm = float(chest_wall_mm)
        self.uniform_tissue = uniform_tissue
        self.breast_center_patient = np.array([0.0, self.base_y_mm, 0.0])
        self.lesion = lesion
        # texture grid over the breast's bounding box (plus a margin)
        lo = self.breast_center_patient - np.array([ax[0], ax[1], ax[2]]) - 4.0
        hi = self.breast_center_patient + np.array([ax[0], 4.0, ax[2]]) + 4.0
        n_ijk = np.ceil((hi - lo) / TEXTURE_SPACING_MM).astype(int) + 1
        self._tex_origin = lo
        self._tex = _gland_grid(self.seed, (int(n_ijk[2]), int(n_ijk[1]), int(n_ijk[0])),
                                (float(lo[0]), float(lo[1]), float(lo[2])),
                                tuple(float(v) for v in self.breast_center_patient),  # type: ignore[arg-type]
                                (float(ax[0]), float(ax[1]), float(ax[2])), self.base_y_mm)

    # ------------------------------------------------------------------ construction
    @classmethod
    def breast(cls, seed: int = 0, lesion: Lesion | None = None, **kwargs: object) -> Phantom:
        """The default breast phantom; ``lesion=None`` gives the paper's 23×14×7 mm box at (10, −15, 5) mm.

        The breast's size varies by up to ±6 % with the seed (``semi_axes_mm`` overrides it).
        """
        if lesion is None:
            lesion = Lesion.box(center_patient=(10.0, -15.0, 5.0), size_mm=(23.0, 14.0, 7.0))
        if "semi_axes_mm" not in kwargs:
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xB4EA]))
            kwargs["semi_axes_mm"] = np.array([75.0, 95.0, 65.0]) * rng.uniform(0.94, 1.06, 3)
        ph = cls(seed=seed, lesion=lesion, **kwargs)  # type: ignore[arg-type]
        if not bool(ph.contains(lesion.center_patient[None, :])[0]):
            raise PhantomError(f"lesion centre {lesion.center_patient.tolist()} mm is outside the breast")
        return ph

    @classmethod
    def uniform(cls, tissue: Tissue = Tissue.FIBROGLANDULAR, **kwargs: object) -> Phantom:
        """Homogeneous tissue filling the whole field of view, no lesion: for physics checks."""
        return cls(uniform_tissue=Tissue(tissue), lesion=None, **kwargs)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ geometry
    @property
    def fov(self) -> tuple[FloatArray, FloatArray]:
        """(lower corner, upper corner) of the field of view in patient mm."""
        half = 0.5 * self.fov_mm
        return self.fov_center_patient - half, self.fov_center_patient + half

    def tissue_boxes(self) -> list[tuple[FloatArray, FloatArray]]:
        """Axis-aligned boxes (lower, upper corner; patient mm) outside which there is only air."""
        if self.uniform_tissue is not None:
            return [self.fov]
        c, ax = self.breast_center_patient, self.semi_axes_mm
        lo_fov, hi_fov = self.fov
        breast = (c - ax - 1.0, np.array([c[0] + ax[0], self.base_y_mm, c[2] + ax[2]]) + 1.0)
        muscle = (np.array([lo_fov[0], self.base_y_mm - 1.0, lo_fov[2]]),
                  np.array([hi_fov[0], self.base_y_mm + self.chest_wall_mm + 1.0, hi_fov[2]]))
        return [breast, muscle]

    def in_fov(self, points_patient: ArrayLike) -> np.ndarray:
        P, shape = _points(points_patient)
        lo, hi = self.fov
        return np.asarray(np.all((P >= lo) & (P <= hi), axis=1).reshape(shape))

    def _ellipsoid(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(inside the breast, approximate depth below the skin in mm: −F/|∇F| for F = Σ(x/s)² − 1)."""
        c = self.breast_center_patient
        s = self.semi_axes_mm
        X = (P[:, 0] - c[0]) / s[0]
        Y = (P[:, 1] - c[1]) / s[1]
        Z = (P[:, 2] - c[2]) / s[2]
        F = X * X + Y * Y + Z * Z - 1.0
        gx, gy, gz = X / s[0], Y / s[1], Z / s[2]
        g = 2.0 * np.sqrt(gx * gx + gy * gy + gz * gz)
        depth = -F / np.maximum(g, 1e-9)
        anterior = P[:, 1] <= self.base_y_mm
        return (F <= 0) & anterior, depth

    def _fg_density(self, P: np.ndarray) -> np.ndarray:
        """Fibroglandular volume fraction in [0, 1] (the rest of the breast is fat), from the texture grid."""
        return _trilinear(self._tex, (P - self._tex_origin) * (1.0 / TEXTURE_SPACING_MM))

    def properties_at(self, points_patient: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """``(label, fat_fraction)`` per point: the water-like compartment's :class:`Tissue` (int8) and the
        fat volume fraction in [0, 1] (fat is its own chemically shifted compartment). Air: label 0, 0."""
        P, shape = _points(points_patient)
        n = P.shape[0]
        if self.uniform_tissue is not None:
            lab = np.full(n, int(self.uniform_tissue), dtype=np.int8)
            ff = np.full(n, 1.0 if self.uniform_tissue == Tissue.FAT else 0.0)
            return lab.reshape(shape), ff.reshape(shape)
        lab = np.zeros(n, dtype=np.int8)
        ff = np.zeros(n)
        inside, depth = self._ellipsoid(P)
        if inside.any():
            Pi = P[inside]
            d = depth[inside]
            fg = self._fg_density(Pi)
            li = np.where(fg >= 0.5, int(Tissue.FIBROGLANDULAR), int(Tissue.FAT)).astype(np.int8)
            fi = 1.0 - fg
            skin = d < self.skin_mm
            li[skin] = int(Tissue.SKIN)
            fi[skin] = 0.0
            if self.lesion is not None:
                les = self.lesion.contains(Pi)
                li[les] = int(Tissue.LESION)
                fi[les] = 0.0
            # the fat compartment is labelled FAT; gland-dominated points keep their water label
            lab[inside] = li
            ff[inside] = fi
        y = P[:, 1]
        muscle = (~inside) & (y > self.base_y_mm) & (y <= self.base_y_mm + self.chest_wall_mm)
        lab[muscle] = int(Tissue.MUSCLE)
        return lab.reshape(shape), ff.reshape(shape)

    def tissue_at(self, points_patient: ArrayLike) -> np.ndarray:
        """:class:`Tissue` label (int8) at each point (N, 3) in patient mm (fat/gland by majority)."""
        lab, _ = self.properties_at(points_patient)
        return lab

    def contains(self, points_patient: ArrayLike) -> np.ndarray:
        """True where a point lies in breast tissue (fat, fibroglandular, skin or lesion)."""
        lab = self.tissue_at(points_patient)
        return np.asarray(np.isin(lab, [int(t) for t in BREAST_TISSUES]))

    def __repr__(self) -> str:
        ax = ", ".join(f"{a:.1f}" for a in self.semi_axes_mm)
        return (f"Phantom(seed={self.seed}, breast semi-axes=({ax}) mm, base y={self.base_y_mm} mm, "
                f"lesion={self.lesion.kind if self.lesion else None}, fov={self.fov_mm.tolist()} mm)")
