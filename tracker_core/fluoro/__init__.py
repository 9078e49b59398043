"""Two-view fluoroscopy registration and planning for an iSYS1-style robot (paper 001, docs/fluoro.md).

C-arm geometry from DICOM XA tags (:mod:`.carm`, :mod:`.dicom_tags`), a simulated C-arm writing XA
DICOM (:mod:`.sim_carm`, :mod:`.phantoms`), LoG sphere detection (:mod:`.blobs`), rays → candidates →
RANSAC + ICP/Kabsch (:mod:`.correspondence`), Levenberg-Marquardt refinement (:mod:`.refine`), the
whole registration (:mod:`.registration`), epipolar planning and triangulation (:mod:`.planning`,
:mod:`.triangulation`) and the session state a panel draws (:mod:`.session`).
"""

from .blobs import Blob, attenuation_image, detect_blobs, expected_radius_px, refine_center, snap_to_blob
from .carm import CArmProjection, carm_axes, load_views, orientation_vector
from .correspondence import Candidate, LayoutMatch, closest_points, kabsch, match_layout, ray_candidates
from .dicom_tags import CArmTags, read_carm_tags, read_intensity
from .errors import CArmGeometryError, FluoroError, PlanningError, RegistrationError
from .planning import (
    PlannedPath,
    clip_line_to_image,
    epipolar_line,
    epipolar_segment,
    fundamental_matrix,
    overlays_for_views,
    plan_from_marks,
    project_polyline,
    snap_to_line,
)
from .refine import RefineResult, refine_poses, reprojection_errors
from .registration import RegistrationResult, detect_spheres, register_end_effector
from .session import FluoroSession
from .sim_carm import GeometryPerturbation, Phantom, SimulatedCArm, SimulatedImage, Sphere, write_pair
from .triangulation import Triangulated, triangulate

__all__ = [
    "Blob",
    "CArmGeometryError",
    "CArmProjection",
    "CArmTags",
    "Candidate",
    "FluoroError",
    "FluoroSession",
    "GeometryPerturbation",
    "LayoutMatch",
    "Phantom",
    "PlannedPath",
    "PlanningError",
    "RefineResult",
    "RegistrationError",
    "RegistrationResult",
    "SimulatedCArm",
    "SimulatedImage",
    "Sphere",
    "Triangulated",
    "attenuation_image",
    "carm_axes",
    "clip_line_to_image",
    "closest_points",
    "detect_blobs",
    "detect_spheres",
    "epipolar_line",
    "epipolar_segment",
    "expected_radius_px",
    "fundamental_matrix",
    "kabsch",
    "load_views",
    "match_layout",
    "orientation_vector",
    "overlays_for_views",
    "plan_from_marks",
    "project_polyline",
    "ray_candidates",
    "read_carm_tags",
    "read_intensity",
    "refine_center",
    "refine_poses",
    "register_end_effector",
    "reprojection_errors",
    "snap_to_blob",
    "snap_to_line",
    "triangulate",
    "write_pair",
]
