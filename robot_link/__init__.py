"""robot_link: the robot side of the console.

- :mod:`.model_config` / :mod:`.kinematics`: the Sunram7-like MODEL (static/robots/sunram7_like.toml),
  forward kinematics, IK rounded to whole steps, reachability that says why not.
- :mod:`.registration`: fiducial detection in a pre-op volume, order-free matching, Kabsch → T_patient_robot.
- :mod:`.client`: OpenIGTLink client of the controller (/work/shared/robot-igtl.md), typed errors, watchdog.
- :mod:`.sim_controller` / :mod:`.stepper` / :mod:`.sim_world`: the simulated controller with skipping
  pneumatic steppers and its ground truth for the simulated scanner.
- :mod:`.correction`: joint offsets from the imaged needle, REREF_, continue / re-plan / retract.
"""

from .client import JointState, LinkEvent, RobotClient, Status
from .correction import (
    CorrectionPlan,
    CorrectionPolicy,
    NeedleObservation,
    OffsetEstimate,
    apply_correction,
    estimate_offsets,
    plan_correction,
)
from .errors import RobotDisconnected, RobotError, RobotProtocolError, RobotRefused, RobotTimeout
from .igtl_wire import DEFAULT_PORT, REASONS, STATES
from .kinematics import IKResult, JointViolation, KinematicsError, SerialNeedleRobot, load_default_robot
from .model_config import DEFAULT_ROBOT_CONFIG, JointSpec, RobotConfigError, RobotModelConfig, load_robot_config
from .registration import (
    AmbiguousFiducialsError,
    FiducialDetections,
    RegistrationError,
    RegistrationResult,
    TooFewFiducialsError,
    detect_fiducials,
    kabsch,
    match_layout,
    register_points,
    register_robot,
)
from .sim_controller import SimController, SimControllerConfig
from .sim_world import Truth, needle_from_truth, needle_segment_from_truth

__all__ = [
    "DEFAULT_PORT",
    "DEFAULT_ROBOT_CONFIG",
    "REASONS",
    "STATES",
    "AmbiguousFiducialsError",
    "CorrectionPlan",
    "CorrectionPolicy",
    "FiducialDetections",
    "IKResult",
    "JointSpec",
    "JointState",
    "JointViolation",
    "KinematicsError",
    "LinkEvent",
    "NeedleObservation",
    "OffsetEstimate",
    "RegistrationError",
    "RegistrationResult",
    "RobotClient",
    "RobotConfigError",
    "RobotDisconnected",
    "RobotError",
    "RobotModelConfig",
    "RobotProtocolError",
    "RobotRefused",
    "RobotTimeout",
    "SerialNeedleRobot",
    "SimController",
    "SimControllerConfig",
    "Status",
    "TooFewFiducialsError",
    "Truth",
    "apply_correction",
    "detect_fiducials",
    "estimate_offsets",
    "kabsch",
    "load_default_robot",
    "load_robot_config",
    "match_layout",
    "needle_from_truth",
    "needle_segment_from_truth",
    "plan_correction",
    "register_points",
    "register_robot",
]
