"""UR5e constants and a pure-numpy forward kinematics on Universal Robots' published DH parameters.

The URDF in `station/models/ur5e/` is generated from these tables (`generate_ur5e.py`) so that its link
frames are the DH frames: the pose of `tool0` in `base_link` computed by Drake equals `fk_dh(q)` to
rounding.

Frames: B is the robot base (`base_link`, z up along the shoulder pan axis); the flange frame (`tool0`) has
z out of the tool flange. Standard DH: T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i), theta_i = q_i (no
joint offsets), X_B_flange = T_1 ... T_6.

The module imports no pydrake at import time; only `make_parser` does, inside the function.
"""

from pathlib import Path

import numpy as np

from station.gripper_model import GRIPPER_URL

# Universal Robots, "DH parameters for calculations of kinematics and dynamics" (UR5e), metres and radians.
DH_D = np.array([0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996])
DH_A = np.array([0.0, -0.425, -0.3922, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])

JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
LINK_NAMES = (
    "base_link",
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
)
BASE_FRAME = "base_link"
FLANGE_FRAME = "tool0"
MODEL_NAME = "ur5e"

# Joint position limits (rad): +-360 deg on every joint as on the real arm, except the elbow, which the URDF
# restricts to +-180 deg (its cable and self-collision make the rest of the range useless).
Q_LOWER = np.array([-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi])
Q_UPPER = -Q_LOWER
# Joint speed limits (rad/s): UR5e data sheet, 180 deg/s on all joints.
V_MAX = np.full(6, np.pi)
# Joint acceleration limits (rad/s^2) for planning and time scaling. The UR5e's acceleration is a
# configurable safety/program setting rather than a data-sheet number (URScript's movej default is only
# 1.4 rad/s^2); 8 rad/s^2 is a brisk value the shoulder and elbow drives reach with a 2F-85 and a light
# object, used on every joint.
A_MAX = np.full(6, 8.0)
# Joint torque limits (N m): size-3 drives (base, shoulder, elbow) 150 N m, size-1 wrist drives 28 N m.
EFFORT_MAX = np.array([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])

PACKAGE_NAME = "station"
UR5E_URL = "package://station/models/ur5e/ur5e.urdf"


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """One standard DH row, Rz(theta) Tz(d) Tx(a) Rx(alpha), as a 4x4 homogeneous transform."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    return np.array([
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def _check_q(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (6,):
        raise ValueError(f"q must have shape (6,), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"q must be finite, got {q}")
    return q


def dh_frames(q) -> np.ndarray:
    """Poses X_B_i of the DH frames i = 0..6 in the base frame B, shape (7, 4, 4); frame 6 is the flange."""
    q = _check_q(q)
    X = np.empty((7, 4, 4))
    X[0] = np.eye(4)
    for i in range(6):
        X[i + 1] = X[i] @ dh_transform(q[i], DH_D[i], DH_A[i], DH_ALPHA[i])
    return X


def fk_dh(q) -> np.ndarray:
    """Pose X_B_flange (4x4) of the flange frame `tool0` in base frame B at joint positions q (6,), rad."""
    return dh_frames(q)[6]


def model_url() -> str:
    """`package://` URL of the UR5e URDF (register the package first with `add_package_paths`)."""
    return UR5E_URL


def gripper_url() -> str:
    """`package://` URL of the Robotiq 2F-85 SDFormat model."""
    return GRIPPER_URL


def package_xml_path() -> Path:
    """Path of `station/package.xml`, found next to this module (never an absolute, hard-coded path)."""
    return Path(__file__).resolve().with_name("package.xml")


def add_package_paths(package_map) -> None:
    """Register the `station` package with a pydrake `PackageMap` so that `package://station/...` resolves.

    Idempotent: a map that already knows `station` at the same place is left as is.
    """
    path = package_xml_path()
    if package_map.Contains(PACKAGE_NAME):
        if Path(package_map.GetPath(PACKAGE_NAME)).resolve() == path.parent:
            return
    package_map.AddPackageXml(str(path))


def make_parser(plant, scene_graph=None):
    """A pydrake `Parser` for `plant` that resolves `package://station/...` and works offline.

    Drake's default PackageMap declares the remote `drake_models` package, and with package_map networking
    denied (`DRAKE_ALLOW_NETWORK=none` or `=meshcat`, as in our tests) that declaration alone makes the
    `Parser` constructor throw unless drake_models is already in the download cache. This helper constructs
    the parser with the variable unset for the duration of the constructor (nothing is downloaded: remote
    packages are fetched only when used), then removes `drake_models` from the parser's map, so that a model
    that refers to it fails with "unknown package" instead of downloading. The variable is restored at once.
    """
    import os

    from pydrake.multibody.parsing import Parser

    saved = os.environ.pop("DRAKE_ALLOW_NETWORK", None)
    try:
        parser = Parser(plant, scene_graph) if scene_graph is not None else Parser(plant)
    finally:
        if saved is not None:
            os.environ["DRAKE_ALLOW_NETWORK"] = saved
    package_map = parser.package_map()
    if package_map.Contains("drake_models"):
        package_map.Remove("drake_models")
    add_package_paths(package_map)
    return parser
