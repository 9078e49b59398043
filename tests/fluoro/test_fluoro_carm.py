"""C-arm projection from DICOM: hand-computed cases, angle conventions, flips, tags, bad input."""

from __future__ import annotations

import math

import numpy as np
import pydicom
import pytest
from fluoro_helpers import small_carm

from tracker_core.fluoro import CArmGeometryError, CArmProjection, load_views, read_carm_tags
from tracker_core.fluoro.sim_carm import SimulatedCArm


def _view(a: float = 0.0, b: float = 0.0, **kw: object) -> CArmProjection:
    args: dict = dict(sid_mm=1000.0, sod_mm=600.0, primary_deg=a, secondary_deg=b, pixel_spacing_mm=(0.2, 0.25),
                      rows=800, columns=1000)
    args.update(kw)
    return CArmProjection.from_angles(**args)


@pytest.mark.parametrize("a,b", [(0, 0), (90, 0), (-90, 0), (-60, 20), (45, -30), (180, 0), (10, 90)])
@pytest.mark.parametrize("flip", [False, True])
def test_isocentre_lands_on_image_centre(a: float, b: float, flip: bool) -> None:
    v = _view(a, b, flip_columns=flip, flip_rows=flip)
    np.testing.assert_allclose(v.project([[0.0, 0.0, 0.0]])[0], [(1000 - 1) / 2, (800 - 1) / 2], atol=1e-9)
    assert v.magnification([[0.0, 0.0, 0.0]])[0] == pytest.approx(1000.0 / 600.0)


def test_magnification_sid_over_sod_per_pixel_spacing() -> None:
    v = _view()
    c = v.project([[0.0, 0.0, 0.0]])[0]
    # AP: image columns run to patient right (−x), rows to the feet (−z), seen from the source
    du = v.project([[-10.0, 0.0, 0.0]])[0] - c
    dv = v.project([[0.0, 0.0, -10.0]])[0] - c
    np.testing.assert_allclose(du, [10 * (1000 / 600) / 0.25, 0.0], atol=1e-9)
    np.testing.assert_allclose(dv, [0.0, 10 * (1000 / 600) / 0.2], atol=1e-9)
    # a point 100 mm nearer the source is magnified SID/(SOD−100)
    assert v.magnification([[0.0, 100.0, 0.0]])[0] == pytest.approx(1000 / 500)


def test_dicom_angle_definitions() -> None:
    ap, lao, rao, cra = _view(0, 0), _view(90, 0), _view(-90, 0), _view(0, 90)
    # source is where the beam comes from: AP = posterior (under the table), detector anterior
    np.testing.assert_allclose(ap.source_patient, [0, 600, 0], atol=1e-9)
    np.testing.assert_allclose(ap.central_ray_patient, [0, -1, 0], atol=1e-12)
    # LAO: detector at the patient's left, so the beam runs right → left (+x)
    np.testing.assert_allclose(lao.central_ray_patient, [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rao.central_ray_patient, [-1, 0, 0], atol=1e-12)
    # cranial: detector towards the head
    np.testing.assert_allclose(cra.central_ray_patient, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(cra.source_patient, [0, 0, -600], atol=1e-9)


def test_flip_mirrors_columns_about_the_centre() -> None:
    a, b = _view(30, 10), _view(30, 10, flip_columns=True)
    p = np.array([[12.0, -7.0, 25.0]])
    ua, ub = a.project(p)[0], b.project(p)[0]
    assert ub[0] == pytest.approx(999 - ua[0])
    assert ub[1] == pytest.approx(ua[1])


def test_rays_pass_through_the_projected_point() -> None:
    v = _view(-40, 15, flip_columns=True)
    pts = np.array([[10.0, 20.0, -30.0], [-50.0, 5.0, 40.0]])
    S, dirs = v.rays(v.project(pts))
    for p, d in zip(pts, dirs, strict=True):
        w = p - S
        assert np.linalg.norm(w - (w @ d) * d) < 1e-9
    np.testing.assert_allclose(np.linalg.svd(v.P)[2][-1][:3] / np.linalg.svd(v.P)[2][-1][3], S, atol=1e-6)


def test_dicom_round_trip_recovers_geometry_and_flip(tmp_path) -> None:
    cam = small_carm(perturbed=False)
    from tracker_core.fluoro.sim_carm import Phantom

    img = cam.acquire(Phantom(), -60.0, 20.0, np.random.default_rng(0))
    path = img.write_dicom(tmp_path / "a.dcm")
    tags = read_carm_tags(path)
    assert (tags.sid_mm, tags.sod_mm, tags.primary_deg, tags.secondary_deg) == (1000.0, 620.0, -60.0, 20.0)
    v = CArmProjection.from_dicom(path)
    assert v.flip_columns and not v.flip_rows  # PatientOrientation told the reader the image is mirrored
    np.testing.assert_allclose(v.P, img.view_dicom.P, atol=1e-9)


def test_enhanced_isocentre_tags_are_read() -> None:
    ds = pydicom.Dataset()
    ds.Rows, ds.Columns = 512, 512
    ds.ImagerPixelSpacing = [0.3, 0.3]
    geo = pydicom.Dataset()
    geo.DistanceSourceToIsocenter = 700.0
    geo.DistanceSourceToDetector = 1100.0
    pos = pydicom.Dataset()
    pos.PositionerPrimaryAngle = 25.0
    pos.PositionerSecondaryAngle = -5.0
    grp = pydicom.Dataset()
    grp.XRayGeometrySequence = [geo]
    grp.PositionerPositionSequence = [pos]
    ds.SharedFunctionalGroupsSequence = [grp]
    t = read_carm_tags(ds)
    assert (t.sid_mm, t.sod_mm, t.primary_deg, t.secondary_deg) == (1100.0, 700.0, 25.0, -5.0)


@pytest.mark.parametrize("tag", ["DistanceSourceToDetector", "DistanceSourceToPatient", "PositionerPrimaryAngle",
                                 "ImagerPixelSpacing"])
def test_missing_tag_is_named(tmp_path, tag: str) -> None:
    from tracker_core.fluoro.sim_carm import Phantom

    img = SimulatedCArm(rows=64, columns=64, pixel_spacing_mm=(4.0, 4.0)).acquire(Phantom(), 0, 0,
                                                                                   np.random.default_rng(0))
    path = img.write_dicom(tmp_path / "x.dcm")
    ds = pydicom.dcmread(path)
    delattr(ds, tag)
    ds.save_as(tmp_path / "bad.dcm")
    with pytest.raises(CArmGeometryError, match=rf"bad\.dcm.*{tag}"):
        CArmProjection.from_dicom(tmp_path / "bad.dcm")


def test_bad_values_and_inconsistent_orientation_are_refused() -> None:
    with pytest.raises(CArmGeometryError, match="shorter than source-to-detector"):
        _view(sod_mm=1200.0)
    with pytest.raises(CArmGeometryError, match="PositionerSecondaryAngle"):
        _view(0, 120)
    ds = pydicom.Dataset()
    ds.Rows, ds.Columns = 64, 64
    ds.ImagerPixelSpacing = [0.3, 0.3]
    ds.DistanceSourceToDetector, ds.DistanceSourceToPatient = 1000.0, 600.0
    ds.PositionerPrimaryAngle, ds.PositionerSecondaryAngle = 0.0, 0.0
    ds.PatientOrientation = ["H", "F"]  # columns cannot run head-wards in an AP view
    with pytest.raises(CArmGeometryError, match="PatientOrientation"):
        CArmProjection.from_dicom(ds)


def test_single_image_and_non_dicom_are_refused(tmp_path) -> None:
    with pytest.raises(CArmGeometryError, match="at least two"):
        load_views([tmp_path / "only.dcm"])
    junk = tmp_path / "junk.dcm"
    junk.write_bytes(b"not dicom at all")
    with pytest.raises(CArmGeometryError, match=r"junk\.dcm"):
        CArmProjection.from_dicom(junk)
    assert math.isfinite(_view().sid_mm)
