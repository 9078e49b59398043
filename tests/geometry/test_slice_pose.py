"""SlicePose: construction, DICOM round trip, T_patient_pixel, and the Access-i normalisation rules."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from tracker_core.geometry import GeometryError, SlicePose, invert_affine, largest_component_index, transform_points

from .strategies import near_degenerate_unit_vectors, rotations, translations, unit_vectors

SETTINGS = settings(max_examples=80, deadline=None, derandomize=True)
shapes = st.tuples(st.integers(1, 40), st.integers(1, 40))
spacings = st.tuples(st.floats(0.2, 4.0), st.floats(0.2, 4.0))


def pose_from_rotation(R: np.ndarray, position: np.ndarray) -> SlicePose:
    """Columns of R as (phase, read, normal): a right-handed pose."""
    return SlicePose(position, R[:, 2], R[:, 0], R[:, 1])


@st.composite
def poses(draw: st.DrawFn) -> SlicePose:
    return pose_from_rotation(draw(rotations()), draw(translations))


@st.composite
def near_degenerate_poses(draw: st.DrawFn) -> SlicePose:
    n = draw(near_degenerate_unit_vectors())
    hint = draw(st.one_of(near_degenerate_unit_vectors(), unit_vectors()))
    if abs(float(hint @ n)) > 0.99:
        hint = None
    return SlicePose.from_normal(draw(translations), n, hint)


def pixel_centres(pose: SlicePose, shape: tuple[int, int], spacing: tuple[float, float]) -> np.ndarray:
    v, u = np.mgrid[0:shape[0], 0:shape[1]]
    uvw = np.column_stack([u.ravel(), v.ravel(), np.zeros(u.size)]).astype(float)
    return transform_points(pose.T_patient_pixel(shape, spacing), uvw)


# ------------------------------------------------------------------------------------- construction
@SETTINGS
@given(unit_vectors(), unit_vectors(), translations)
def test_from_normal_is_right_handed_and_keeps_the_normal(n: np.ndarray, hint: np.ndarray, pos: np.ndarray) -> None:
    assume(np.linalg.norm(hint - (hint @ n) * n) > 1e-3)  # parallel hints: see the test below
    p = SlicePose.from_normal(pos, n * 2.5, hint)  # the normal need not be unit
    np.testing.assert_allclose(p.normal, n, atol=1e-12)
    np.testing.assert_allclose(np.cross(p.phase, p.read), p.normal, atol=1e-12)
    np.testing.assert_allclose(p.rotation.T @ p.rotation, np.eye(3), atol=1e-12)
    # Gram-Schmidt done right: read = h − (h·n) n, normalised (in the span of h and n, toward h)
    expected = hint - (hint @ n) * n
    np.testing.assert_allclose(p.read, expected / np.linalg.norm(expected), atol=1e-9)
    assert p.read @ hint > 0
    np.testing.assert_allclose(p.position, pos)


@SETTINGS
@given(unit_vectors())
def test_from_normal_without_hint_is_well_conditioned(n: np.ndarray) -> None:
    p = SlicePose.from_normal([0, 0, 0], n)
    np.testing.assert_allclose(p.normal, n, atol=1e-12)
    assert abs(p.read @ n) < 1e-12 and abs(np.linalg.norm(p.read) - 1) < 1e-12


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"normal": [0, 0, 2], "phase": [1, 0, 0], "read": [0, 1, 0]}, "normal is not unit length"),
    ({"normal": [0, 0, 1], "phase": [1, 0.1, 0], "read": [0, 1, 0]}, "phase is not unit length"),
    ({"normal": [0, 0, 1], "phase": [1, 0, 0], "read": [0.6, 0.8, 0]}, "phase and read are not orthogonal"),
    ({"normal": [0, 0, -1], "phase": [1, 0, 0], "read": [0, 1, 0]}, "left-handed"),
    ({"normal": [0, 0, np.nan], "phase": [1, 0, 0], "read": [0, 1, 0]}, "normal: contains NaN"),
    ({"normal": [0, 1], "phase": [1, 0, 0], "read": [0, 1, 0]}, "expected 3 components"),
])
def test_constructor_refuses_bad_vectors(kwargs: dict, match: str) -> None:
    with pytest.raises(GeometryError, match=match):
        SlicePose.from_vectors([0, 0, 0], **kwargs)


def test_from_normal_refuses_a_hint_parallel_to_the_normal() -> None:
    with pytest.raises(GeometryError, match="read_hint is parallel to the normal"):
        SlicePose.from_normal([0, 0, 0], [0, 0, 1], [0, 0, -3])


def test_from_normal_refuses_zero_normal() -> None:
    with pytest.raises(GeometryError, match="zero-length"):
        SlicePose.from_normal([0, 0, 0], [0, 0, 0])


# ------------------------------------------------------------------------------------- DICOM
@SETTINGS
@given(poses(), shapes, spacings)
def test_dicom_round_trip(pose: SlicePose, shape: tuple[int, int], spacing: tuple[float, float]) -> None:
    ipp, iop, ps = pose.to_dicom(shape, spacing)
    np.testing.assert_allclose(iop[:3], pose.phase)  # row cosine = phase
    np.testing.assert_allclose(iop[3:], pose.read)  # column cosine = read
    np.testing.assert_allclose(ps, spacing)  # (row spacing, column spacing)
    back = SlicePose.from_dicom(ipp, iop, ps, shape)
    assert back.allclose(pose, atol=1e-9)
    np.testing.assert_allclose(np.cross(iop[:3], iop[3:]), pose.normal, atol=1e-12)


@SETTINGS
@given(poses(), shapes, spacings)
def test_T_patient_pixel_matches_the_dicom_formula(pose: SlicePose, shape: tuple[int, int],
                                                    spacing: tuple[float, float]) -> None:
    rows, cols = shape
    row_sp, col_sp = spacing
    ipp, iop, _ = pose.to_dicom(shape, spacing)
    T = pose.T_patient_pixel(shape, spacing)
    for u, v in ((0, 0), (cols - 1, 0), (0, rows - 1), (cols - 1, rows - 1), (cols // 2, rows // 3)):
        # DICOM: P = IPP + column·Δcol·rowcos + row·Δrow·colcos
        expected = ipp + u * col_sp * iop[:3] + v * row_sp * iop[3:]
        np.testing.assert_allclose(transform_points(T, [u, v, 0.0]), expected, atol=1e-9)
    # the centre pixel coordinate is the slice position
    np.testing.assert_allclose(transform_points(T, [(cols - 1) / 2, (rows - 1) / 2, 0.0]), pose.position, atol=1e-9)
    # w is millimetres along the normal
    np.testing.assert_allclose(pose.signed_distance(transform_points(T, [1.0, 2.0, 3.5])), 3.5, atol=1e-9)
    np.testing.assert_allclose(invert_affine(T) @ T, np.eye(4), atol=1e-9)


@pytest.mark.parametrize(("iop", "match"), [
    ([1, 0, 0, 0, 1], "6 values"),
    ([1, 0, 0, 0.1, 1, 0], "column cosine is not unit length"),
    ([1, 0, 0, 0.0995037, 0.9950372, 0], "not orthogonal"),
    ([1.1, 0, 0, 0, 1, 0], "row cosine is not unit length"),
])
def test_from_dicom_refuses_non_orthonormal_orientation(iop: list[float], match: str) -> None:
    with pytest.raises(GeometryError, match=match):
        SlicePose.from_dicom([0, 0, 0], iop, [1, 1], (4, 4))


def test_from_dicom_refuses_bad_spacing() -> None:
    with pytest.raises(GeometryError, match="PixelSpacing"):
        SlicePose.from_dicom([0, 0, 0], [1, 0, 0, 0, 1, 0], [1, 0], (4, 4))


# ------------------------------------------------------------------------------------- Access-i rules
def check_normalisation(pose: SlicePose, shape: tuple[int, int], spacing: tuple[float, float]) -> None:
    out, shape2, spacing2 = pose.normalized_for_access_i_grid(shape, spacing)
    # conforming: unit, orthogonal, normal = phase × read, largest component of each positive
    assert out.is_access_i_conforming()
    np.testing.assert_allclose(out.rotation.T @ out.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.cross(out.phase, out.read), out.normal, atol=1e-12)
    for v in (out.normal, out.phase, out.read):
        assert v[largest_component_index(v)] > 0
    # same plane, same centre
    np.testing.assert_array_equal(out.position, pose.position)
    assert abs(abs(out.normal @ pose.normal) - 1.0) < 1e-12
    # phase/read were only rotated by a multiple of 90° (and swapped with the normal flip)
    assert any(np.allclose(out.phase, s * w, atol=1e-12) for s in (1, -1) for w in (pose.phase, pose.read))
    assert any(np.allclose(out.read, s * w, atol=1e-12) for s in (1, -1) for w in (pose.phase, pose.read))
    # same pixel footprint: every new pixel centre is an old pixel centre, one to one
    new_in_old = transform_points(invert_affine(pose.T_patient_pixel(shape, spacing)),
                                  pixel_centres(out, shape2, spacing2))
    np.testing.assert_allclose(new_in_old, np.round(new_in_old), atol=1e-6)
    uv = np.round(new_in_old).astype(int)
    assert np.all(uv[:, 2] == 0)
    assert np.all((uv[:, 0] >= 0) & (uv[:, 0] < shape[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < shape[0]))
    assert len({(a, b) for a, b, _ in uv}) == shape[0] * shape[1]
    # idempotent, bit for bit
    again = out.normalized_for_access_i()
    for a, b in ((again.normal, out.normal), (again.phase, out.phase), (again.read, out.read)):
        np.testing.assert_array_equal(a, b)
    assert out.normalized_for_access_i_grid(shape2, spacing2)[1] == shape2


@SETTINGS
@given(poses(), shapes, spacings)
def test_access_i_normalisation_on_random_poses(pose: SlicePose, shape: tuple[int, int],
                                                spacing: tuple[float, float]) -> None:
    check_normalisation(pose, shape, spacing)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(near_degenerate_poses(), shapes, spacings)
def test_access_i_normalisation_on_near_degenerate_poses(pose: SlicePose, shape: tuple[int, int],
                                                         spacing: tuple[float, float]) -> None:
    check_normalisation(pose, shape, spacing)


def test_normalisation_examples() -> None:
    # A conforming axial pose is left alone.
    axial = SlicePose([1, 2, 3], [0, 0, 1], [1, 0, 0], [0, 1, 0])
    assert axial.is_access_i_conforming()
    assert axial.normalized_for_access_i().allclose(axial, atol=0)
    # Normal toward the feet: flipped, phase and read exchanged.
    feet = SlicePose([0, 0, 0], [0, 0, -1], [0, 1, 0], [1, 0, 0])
    out, shape, spacing = feet.normalized_for_access_i_grid((10, 20), (1.0, 2.0))
    np.testing.assert_array_equal(out.normal, [0, 0, 1])
    np.testing.assert_array_equal(out.phase, [1, 0, 0])
    np.testing.assert_array_equal(out.read, [0, 1, 0])
    assert shape == (20, 10) and list(spacing) == [2.0, 1.0]
    # Phase negative, read positive: rotated by 90° (r, −p).
    p = SlicePose([0, 0, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0])
    out = p.normalized_for_access_i()
    np.testing.assert_array_equal(out.phase, [1, 0, 0])
    np.testing.assert_array_equal(out.read, [0, 1, 0])


def test_tie_rule_takes_the_lowest_index() -> None:
    assert largest_component_index([0.5, -0.5, 0.1]) == 0
    assert largest_component_index([0.1, -0.5, 0.5]) == 1
    assert largest_component_index([0.1, -0.5, 0.5 + 1e-6]) == 2
    s = 1 / np.sqrt(2)
    # normal (−s, s, 0): the tie goes to x, which is negative, so the normal is flipped
    pose = SlicePose.from_normal([0, 0, 0], [-s, s, 0], [0, 0, 1])
    out = pose.normalized_for_access_i()
    np.testing.assert_allclose(out.normal, [s, -s, 0], atol=1e-15)
    assert out.is_access_i_conforming()


@SETTINGS
@given(poses(), st.floats(0.1, 10.0), st.floats(0.1, 10.0), st.floats(0.1, 10.0), st.booleans())
def test_nearest_access_i_fixes_lengths_and_handedness(pose: SlicePose, a: float, b: float, c: float,
                                                       left_handed: bool) -> None:
    n = -pose.normal if left_handed else pose.normal
    out = SlicePose.nearest_access_i(pose.position, n * a, pose.phase * b, pose.read * c)
    assert out.is_access_i_conforming()
    assert abs(abs(out.normal @ pose.normal) - 1) < 1e-12
    expected = pose.normalized_for_access_i()
    assert out.allclose(expected, atol=1e-9)
    # idempotent on conforming input
    assert SlicePose.nearest_access_i(out.position, out.normal, out.phase, out.read).allclose(out, atol=1e-12)


def test_nearest_access_i_orthonormalises_small_errors() -> None:
    out = SlicePose.nearest_access_i([0, 0, 0], [0, 0, 1], [1, 2e-4, 0], [-1e-4, 1, 3e-4])
    np.testing.assert_allclose(out.rotation.T @ out.rotation, np.eye(3), atol=1e-12)
    assert out.is_access_i_conforming()
    assert abs(out.normal @ [0, 0, 1] - 1) < 1e-6


@pytest.mark.parametrize(("normal", "phase", "read", "match"), [
    ([0, 0, 1], [1, 0, 0], [1, 0, 0], "phase and read cannot be made orthonormal"),
    ([0, 0, 1], [1, 0, 0], [0.1, 1, 0], "phase and read cannot be made orthonormal: cosine 0.0995"),
    ([1, 0, 0], [1, 0, 0], [0, 1, 0], "normal and phase cannot be made orthonormal"),
    ([0, 0, 0], [1, 0, 0], [0, 1, 0], "normal: zero-length"),
    ([0, 0, 1], [np.nan, 0, 0], [0, 1, 0], "phase: contains NaN"),
    ([0, 0, 1], [1, 0, 0], [0, np.inf, 0], "read: contains NaN or infinite"),
])
def test_nearest_access_i_refuses_what_cannot_be_made_orthonormal(normal: list[float], phase: list[float],
                                                                  read: list[float], match: str) -> None:
    with pytest.raises(GeometryError, match=match):
        SlicePose.nearest_access_i([0, 0, 0], normal, phase, read)


def relabelings(pose: SlicePose) -> list[SlicePose]:
    """All 8 right-handed (normal, phase, read) labelings of the same plane on the same pixel grid axes."""
    out = []
    for n, p, r in ((pose.normal, pose.phase, pose.read), (-pose.normal, pose.read, pose.phase)):
        for pp, rr in ((p, r), (r, -p), (-p, -r), (-r, p)):
            out.append(SlicePose(pose.position, n, pp, rr))
    return out


@SETTINGS
@given(st.one_of(poses(), near_degenerate_poses()))
def test_exactly_one_labeling_conforms_and_it_is_the_result(pose: SlicePose) -> None:
    conforming = [c for c in relabelings(pose) if c.is_access_i_conforming()]
    assert len(conforming) == 1
    assert conforming[0].allclose(pose.normalized_for_access_i(), atol=1e-12)
    # every labeling normalises to the same pose
    for c in relabelings(pose):
        assert c.normalized_for_access_i().allclose(conforming[0], atol=1e-12)


def test_nearest_access_i_with_a_looser_tolerance() -> None:
    with pytest.raises(GeometryError, match="cosine"):
        SlicePose.nearest_access_i([0, 0, 0], [0, 0, 1], [1, 0, 0], [0.1, 1, 0])
    out = SlicePose.nearest_access_i([0, 0, 0], [0, 0, 1], [1, 0, 0], [0.1, 1, 0], tol=0.2)
    np.testing.assert_allclose(out.rotation.T @ out.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(out.normal, [0, 0, 1], atol=1e-12)
    # the nearest rotation splits the skew between phase and read
    assert 0 < np.degrees(np.arccos(out.phase @ [1, 0, 0])) < 5.71
