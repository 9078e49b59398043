"""From blobs in two images to the end-effector pose: rays, 3D candidates, RANSAC + ICP (Kabsch).

1. Each blob gives the ray from its image's X-ray source through the blob centre.
2. Every ray of image A is paired with every ray of image B; where the two lines pass within
   ``gap_tol_mm`` of each other the midpoint of their common perpendicular is a 3D *candidate* for a
   sphere. The tolerance is generous because the DICOM extrinsics are only rough.
3. RANSAC: random triples of candidates are matched to ordered triples of layout spheres whose pairwise
   distances agree (± ``distance_tol_mm``), each hypothesis is fitted by Kabsch, the other spheres are
   assigned to their nearest candidate (one blob per sphere per image) and the fit is iterated as ICP.
   The hypothesis with the most matched spheres and then the lowest RMS wins.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray

from .errors import RegistrationError


@dataclass(frozen=True)
class Candidate:
    """A possible sphere position: the midpoint of the closest approach of ray ``i_a`` and ray ``i_b``."""

    point: FloatArray
    """Patient mm."""
    gap_mm: float
    """Length of the common perpendicular (0 for rays that meet)."""
    i_a: int
    i_b: int


@dataclass(frozen=True)
class LayoutMatch:
    """The winning RANSAC/ICP hypothesis."""

    T_patient_layout: FloatArray
    """Rigid transform of the layout (end-effector / robot frame) into patient mm."""
    sphere_to_candidate: tuple[int, ...]
    """For each layout sphere, the index of its candidate, or −1 when unmatched."""
    candidates: tuple[Candidate, ...]
    rms_mm: float
    """RMS distance of matched candidates to the fitted layout."""
    n_matched: int
    n_hypotheses: int

    def blob_indices(self) -> np.ndarray:
        """(n_spheres, 2) blob index in image A and image B per sphere; −1 where unmatched."""
        out = -np.ones((len(self.sphere_to_candidate), 2), dtype=np.int64)
        for k, c in enumerate(self.sphere_to_candidate):
            if c >= 0:
                out[k] = (self.candidates[c].i_a, self.candidates[c].i_b)
        return out


def closest_points(p: FloatArray, u: FloatArray, q: FloatArray, v: FloatArray) -> tuple[FloatArray, float]:
    """Midpoint and gap of the closest approach of lines p + s·u and q + t·v (unit directions)."""
    w = p - q
    a, b, c = float(u @ u), float(u @ v), float(v @ v)
    d, e = float(u @ w), float(v @ w)
    den = a * c - b * b
    if den < 1e-12:  # parallel: any point; take p's foot on the other line
        s, t = 0.0, e / c
    else:
        s, t = (b * e - c * d) / den, (a * e - b * d) / den
    pa, pb = p + s * u, q + t * v
    return 0.5 * (pa + pb), float(np.linalg.norm(pa - pb))


def ray_candidates(
    origin_a: ArrayLike, dirs_a: ArrayLike, origin_b: ArrayLike, dirs_b: ArrayLike, gap_tol_mm: float = 10.0
) -> list[Candidate]:
    """All pairs of rays (A × B) that pass within ``gap_tol_mm``: candidates, closest first."""
    oa, ob = np.asarray(origin_a, float).reshape(3), np.asarray(origin_b, float).reshape(3)
    da, db = np.atleast_2d(np.asarray(dirs_a, float)), np.atleast_2d(np.asarray(dirs_b, float))
    out = []
    for i in range(len(da)):
        for j in range(len(db)):
            pt, gap = closest_points(oa, da[i], ob, db[j])
            if gap <= gap_tol_mm:
                out.append(Candidate(point=pt, gap_mm=gap, i_a=i, i_b=j))
    out.sort(key=lambda c: c.gap_mm)
    return out


def kabsch(model: ArrayLike, data: ArrayLike, weights: ArrayLike | None = None) -> FloatArray:
    """Rigid T (4×4) minimising Σ w‖T·model − data‖² (SVD with the reflection guard)."""
    A = np.asarray(model, float)
    B = np.asarray(data, float)
    if A.shape != B.shape or A.ndim != 2 or A.shape[1] != 3 or len(A) < 3:
        raise ValueError(f"kabsch needs two (N>=3, 3) arrays, got {A.shape} and {B.shape}")
    w = np.ones(len(A)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    ca, cb = w @ A, w @ B
    H = ((A - ca) * w[:, None]).T @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0)])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ ca
    return T


def _assign(pred: FloatArray, cands: Sequence[Candidate], tol: float) -> list[int]:
    """Greedy nearest assignment of layout spheres (predicted positions) to candidates; blobs used once."""
    pts = np.array([c.point for c in cands])
    d = np.linalg.norm(pred[:, None, :] - pts[None, :, :], axis=2)
    out = [-1] * len(pred)
    used_a: set[int] = set()
    used_b: set[int] = set()
    for flat in np.argsort(d, axis=None):
        k, c = divmod(int(flat), len(cands))
        if d[k, c] > tol:
            break
        if out[k] >= 0 or cands[c].i_a in used_a or cands[c].i_b in used_b:
            continue
        out[k] = c
        used_a.add(cands[c].i_a)
        used_b.add(cands[c].i_b)
    return out


def match_layout(
    candidates: Sequence[Candidate],
    layout_mm: ArrayLike,
    *,
    distance_tol_mm: float = 3.0,
    inlier_tol_mm: float = 4.0,
    max_hypotheses: int = 3000,
    good_rms_mm: float = 0.5,
    icp_iterations: int = 5,
    min_spheres: int = 3,
    rng: np.random.Generator | None = None,
) -> LayoutMatch:
    """RANSAC over candidate triples matched to layout triples, ICP/Kabsch, lowest RMS wins.

    Raises :class:`RegistrationError` when fewer than ``min_spheres`` spheres can be matched.
    """
    L = np.asarray(layout_mm, float)
    if L.ndim != 2 or L.shape[1] != 3 or len(L) < 3:
        raise ValueError(f"layout must be (N>=3, 3) mm, got shape {L.shape}")
    cands = list(candidates)
    if len(cands) < min_spheres:
        raise RegistrationError(
            f"fewer than {min_spheres} spheres found: only {len(cands)} ray intersection candidate(s) "
            f"between the two images (need {min_spheres} of the {len(L)} end-effector spheres)"
        )
    rng = np.random.default_rng(0) if rng is None else rng
    P = np.array([c.point for c in cands])
    Dc = np.linalg.norm(P[:, None] - P[None], axis=2)
    Dl = np.linalg.norm(L[:, None] - L[None], axis=2)
    model_triples = list(itertools.permutations(range(len(L)), 3))
    triples = list(itertools.combinations(range(len(cands)), 3))
    rng.shuffle(triples)  # type: ignore[arg-type]
    best: tuple[int, float, FloatArray, list[int]] | None = None
    n_hyp = 0
    for a, b, c in triples:
        ia = {cands[a].i_a, cands[b].i_a, cands[c].i_a}
        ib = {cands[a].i_b, cands[b].i_b, cands[c].i_b}
        if len(ia) < 3 or len(ib) < 3:
            continue  # one blob cannot be two spheres
        dab, dbc, dac = Dc[a, b], Dc[b, c], Dc[a, c]
        for p, q, r in model_triples:
            if (
                abs(dab - Dl[p, q]) > distance_tol_mm
                or abs(dbc - Dl[q, r]) > distance_tol_mm
                or abs(dac - Dl[p, r]) > distance_tol_mm
            ):
                continue
            n_hyp += 1
            T = kabsch(L[[p, q, r]], P[[a, b, c]])
            assign: list[int] = []
            for _ in range(icp_iterations):
                pred = L @ T[:3, :3].T + T[:3, 3]
                assign = _assign(pred, cands, inlier_tol_mm)
                ks = [k for k in range(len(L)) if assign[k] >= 0]
                if len(ks) < 3:
                    break
                T_new = kabsch(L[ks], P[[assign[k] for k in ks]])
                if np.allclose(T_new, T, atol=1e-9):
                    break
                T = T_new
            ks = [k for k in range(len(L)) if assign[k] >= 0]
            if len(ks) < 3:
                continue
            pred = L @ T[:3, :3].T + T[:3, 3]
            rms = float(np.sqrt(np.mean(np.sum((pred[ks] - P[[assign[k] for k in ks]]) ** 2, axis=1))))
            if best is None or (len(ks), -rms) > (best[0], -best[1]):
                best = (len(ks), rms, T, assign)
            if n_hyp >= max_hypotheses:
                break
        if n_hyp >= max_hypotheses or (best is not None and best[0] == len(L) and best[1] < good_rms_mm):
            break
    if best is None or best[0] < min_spheres:
        got = 0 if best is None else best[0]
        raise RegistrationError(
            f"fewer than {min_spheres} spheres found: the best match of the {len(L)}-sphere layout to "
            f"{len(cands)} candidates explains {got} sphere(s) (distance tol {distance_tol_mm} mm, "
            f"inlier tol {inlier_tol_mm} mm)"
        )
    n, rms, T, assign = best
    return LayoutMatch(
        T_patient_layout=T,
        sphere_to_candidate=tuple(assign),
        candidates=tuple(cands),
        rms_mm=rms,
        n_matched=n,
        n_hypotheses=n_hyp,
    )


def layout_distance_margin_mm(layout_mm: ArrayLike) -> float:
    """Smallest difference between any two pairwise distances of a layout (mm): how distinct it is."""
    L = np.asarray(layout_mm, float)
    d = sorted(float(np.linalg.norm(L[i] - L[j])) for i, j in itertools.combinations(range(len(L)), 2))
    return min((b - a for a, b in itertools.pairwise(d)), default=math.inf)
