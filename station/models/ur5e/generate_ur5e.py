"""Writes `ur5e.urdf` (next to this file) from Universal Robots' published UR5e DH and dynamics tables.

Run from the repository root after changing a table:

    python -m station.models.ur5e.generate_ur5e

Kinematics. URDF link i (i = 1..6: shoulder, upper arm, forearm, wrist 1, 2, 3) has its frame L_i on the
axis of joint i, *before* the fixed part F_i = Tz(d_i) Tx(a_i) Rx(alpha_i) of DH row i; DH frame i is L_i
F_i. Joint i's origin in link i-1 is therefore F_{i-1} (identity for joint 1), with axis z, and `tool0` is
welded to `wrist_3_link` at F_6 = Tz(d_6). The URDF's tool0 pose then equals `station.ur5e.fk_dh(q)`
exactly.

Everything attached to link i (centre of mass, inertia, geometry) is tabulated below in DH frame i, where UR
publishes it, and mapped into L_i through F_i by this script.

Dynamics. Masses and centres of mass are UR's published UR5e values. UR's inertia tensors are not used: each
link's rotational inertia is that of a solid cylinder of the link's mass about its centre of mass (radius r,
length l, axis along the link's long direction): I_axis = m r^2 / 2, I_perp = m (3 r^2 + l^2) / 12. The (r,
l) pairs are the housing radius and the link's extent (upper arm and forearm: tube length a2, a3).

Geometry is made of primitives only (no meshes): joint housings are cylinders on the joint axes, the upper
arm and forearm are tubes (capsules for collision), placed with UR's lateral offsets (upper arm tube 0.138 m
out from the shoulder axis plane, forearm tube 0.007 m). Radii: shoulder/elbow housings 0.06 m, upper arm
tube 0.045 m, forearm tube 0.038 m, wrist housings 0.045 m. Collision shapes of adjacent links overlap at
the joints (Drake filters parent/child pairs); non-adjacent links are clear of each other at q = 0 and at
the usual home postures. Two non-adjacent pairs that can never touch are filtered too (`NEVER_COLLIDING`).
"""

from pathlib import Path

import numpy as np

from station import ur5e

OUTPUT = Path(__file__).resolve().with_name("ur5e.urdf")

GREY = (0.82, 0.83, 0.85, 1.0)  # link tubes and joint housings
CAP = (0.45, 0.62, 0.78, 1.0)  # light blue end caps of the joints
DARK = (0.22, 0.23, 0.26, 1.0)  # base plate, flange
STEEL = (0.55, 0.56, 0.58, 1.0)  # tool flange

JOINT_DAMPING = 0.1  # N m s / rad, small viscous friction on every arm joint

# (mass kg, centre of mass in DH frame i (m), cylinder radius r, length l, cylinder axis in DH frame i).
# Index 0 is the base (frame 0 = base_link; UR publishes no base centre of mass, its housing centre is used).
DYNAMICS = [
    (4.0, (0.0, 0.0, 0.045), 0.075, 0.09, "z"),
    (3.761, (0.0, -0.02561, 0.00193), 0.06, 0.15, "y"),
    (8.058, (0.2125, 0.0, 0.11336), 0.06, 0.425, "x"),
    (2.846, (0.15, 0.0, 0.0265), 0.05, 0.3922, "x"),
    (1.37, (0.0, -0.0018, 0.01634), 0.045, 0.12, "z"),
    (1.3, (0.0, 0.0018, 0.01634), 0.045, 0.12, "z"),
    (0.365, (0.0, 0.0, -0.001159), 0.0375, 0.04, "z"),
]

R_SHOULDER = 0.06
R_ELBOW = 0.06
R_UPPER_ARM = 0.045
R_FOREARM = 0.038
R_WRIST = 0.045
R_FLANGE = 0.0315
UPPER_ARM_OFFSET = 0.138  # lateral offset of the upper arm tube from the shoulder axis plane (along z1 = z2)
FOREARM_OFFSET = 0.007  # lateral offset of the forearm tube (along z2 = z3)
CAP_T = 0.01  # thickness of the joint end caps

# Non-adjacent link pairs that cannot touch at any q: the wrist 2 (3) housing is a cylinder about the joint
# axis that carries the next link, so the gap between the forearm's wrist 1 housing and wrist_2_link (between
# the wrist 2 housing and wrist_3_link) is the same 5 mm in every configuration. Filtering them keeps a
# collision checker's padding from reporting a permanent self-collision.
NEVER_COLLIDING = {
    "forearm_wrist_2": ("forearm_link", "wrist_2_link"),
    "wrist_1_wrist_3": ("wrist_1_link", "wrist_3_link"),
}


def _cyl(name, r, axis, center, lo, hi, material=GREY, collide=True):
    """A cylinder of radius r along `axis` of DH frame i, spanning [lo, hi] on that axis, through `center`."""
    c = list(center)
    k = "xyz".index(axis)
    c[k] = 0.5 * (lo + hi)
    return dict(name=name, shape="cylinder", r=r, length=hi - lo, axis=axis, center=c, material=material,
                collide=collide)


def _tube_x(name, r, z, end, lo, hi, material=GREY):
    """A tube along x of DH frame i at height z: a visual cylinder from x = 0 to `end` (joint axis to joint
    axis, its ends hidden in the housings) and a collision capsule whose cylinder part spans [lo, hi]."""
    return [
        dict(name=name, shape="cylinder", r=r, length=end, axis="x", center=(0.5 * end, 0.0, z),
             material=material, collide=False),
        dict(name=name, shape="capsule", r=r, length=hi - lo, axis="x", center=(0.5 * (lo + hi), 0.0, z),
             material=material, collide=True, visual=False),
    ]


def _geometry():
    """Per link, the shapes in DH frame i (see the module docstring for the layout)."""
    d1, d4, d5, d6 = ur5e.DH_D[0], ur5e.DH_D[3], ur5e.DH_D[4], ur5e.DH_D[5]
    a2, a3 = -ur5e.DH_A[1], -ur5e.DH_A[2]  # positive lengths of the upper arm and forearm
    o = (0.0, 0.0, 0.0)
    zu, zf = UPPER_ARM_OFFSET, FOREARM_OFFSET
    wrist_housing_top = d4 - R_WRIST  # end of the forearm's wrist 1 housing along z3 (wrist 2 housing next)
    return [
        # base_link (frame 0, z up): mounting plate and the fixed half of the shoulder pan joint.
        [
            _cyl("base_plate", 0.075, "z", o, 0.0, 0.012, DARK),
            _cyl("base_housing", R_SHOULDER, "z", o, 0.012, 0.09),
        ],
        # shoulder_link (frame 1: y1 up along the pan axis, z1 the shoulder lift axis, origin at height d1).
        [
            _cyl("pan_housing", R_SHOULDER, "y", o, 0.09 - d1, 0.0),
            _cyl("lift_housing", R_SHOULDER, "z", o, -0.075 + CAP_T, zu - 0.063),
            _cyl("lift_cap", R_SHOULDER, "z", o, -0.075, -0.075 + CAP_T, CAP, collide=False),
        ],
        # upper_arm_link (frame 2 at the elbow axis; the shoulder axis is at x2 = a2 = +0.425 from it).
        [
            _cyl("shoulder_housing", R_SHOULDER, "z", (a2, 0.0, 0.0), zu - 0.063, zu + 0.062),
            _cyl("shoulder_cap", R_SHOULDER, "z", (a2, 0.0, 0.0), zu + 0.062, zu + 0.062 + CAP_T, CAP,
                 collide=False),
            *_tube_x("upper_arm_tube", R_UPPER_ARM, zu, a2, 0.06, a2 - 0.06),
            _cyl("elbow_housing", R_ELBOW, "z", o, zu - 0.063, zu + 0.062),
            _cyl("elbow_cap", R_ELBOW, "z", o, zu + 0.062, zu + 0.062 + CAP_T, CAP, collide=False),
        ],
        # forearm_link (frame 3 at the wrist 1 axis; the elbow axis is at x3 = 0.3922).
        [
            _cyl("elbow_housing", R_ELBOW, "z", (a3, 0.0, 0.0), -0.065, zu - 0.063),
            _cyl("elbow_cap", R_ELBOW, "z", (a3, 0.0, 0.0), -0.075, -0.065, CAP, collide=False),
            *_tube_x("forearm_tube", R_FOREARM, zf, a3, 0.05, a3 - 0.06),
            _cyl("wrist_1_housing", R_WRIST, "z", o, -0.045, wrist_housing_top),
            _cyl("wrist_1_cap", R_WRIST, "z", o, -0.055, -0.045, CAP, collide=False),
        ],
        # wrist_1_link (frame 4: the wrist 1 axis is y4, frame 3's origin at y4 = -d4; z4 the wrist 2 axis).
        [
            _cyl("wrist_1_neck", R_WRIST, "y", o, wrist_housing_top - d4, 0.0),
            _cyl("wrist_2_housing", R_WRIST, "z", o, -0.045, d5 - 0.05),
            _cyl("wrist_2_cap", R_WRIST, "z", o, -0.055, -0.045, CAP, collide=False),
        ],
        # wrist_2_link (frame 5: the wrist 2 axis is -y5, frame 4's origin at y5 = +d5; z5 the wrist 3 axis).
        [
            _cyl("wrist_2_neck", R_WRIST, "y", o, 0.0, d5 - 0.05),
            _cyl("wrist_3_housing", R_WRIST, "z", o, -0.045, 0.06),
            _cyl("wrist_3_cap", R_WRIST, "z", o, -0.055, -0.045, CAP, collide=False),
        ],
        # wrist_3_link (frame 6 = flange, z6 out of the flange, the wrist 3 housing ends at z6 = 0.06 - d6).
        [
            _cyl("wrist_3_output", R_WRIST, "z", o, 0.06 - d6, -0.006),
            _cyl("flange", R_FLANGE, "z", o, -0.006, 0.0, STEEL),
        ],
    ]


def _tz(d):
    X = np.eye(4)
    X[2, 3] = d
    return X


def _fixed_part(i: int) -> np.ndarray:
    """F_i = Tz(d_i) Tx(a_i) Rx(alpha_i) of DH row i (1-based; F_0 = identity)."""
    if i == 0:
        return np.eye(4)
    return ur5e.dh_transform(0.0, ur5e.DH_D[i - 1], ur5e.DH_A[i - 1], ur5e.DH_ALPHA[i - 1])


def _axis_rotation(axis: str) -> np.ndarray:
    """Rotation taking a shape's z axis onto `axis` of its frame."""
    if axis == "z":
        return np.eye(3)
    if axis == "x":  # Ry(+pi/2): z -> x
        return np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # Rx(-pi/2): z -> y


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of a rotation matrix."""
    pitch = np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0]))
    if np.hypot(R[0, 0], R[1, 0]) > 1e-9:
        roll = np.arctan2(R[2, 1], R[2, 2])
        yaw = np.arctan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: put everything in yaw
        roll = 0.0
        yaw = np.arctan2(-R[0, 1], R[1, 1])
    return float(roll), float(pitch), float(yaw)


def _num(v: float) -> str:
    v = round(float(v), 13)
    if v == 0.0:
        v = 0.0  # no "-0"
    return f"{v:.15g}"


def _vec(values) -> str:
    return " ".join(_num(v) for v in values)


def _origin(X: np.ndarray) -> str:
    return f'<origin xyz="{_vec(X[:3, 3])}" rpy="{_vec(_rpy(X[:3, :3]))}"/>'


def _cylinder_inertia(m: float, r: float, length: float, axis: str) -> np.ndarray:
    axial = 0.5 * m * r**2
    perp = m * (3.0 * r**2 + length**2) / 12.0
    diag = [perp, perp, perp]
    diag["xyz".index(axis)] = axial
    return np.diag(diag)


def _inertial_xml(i: int, F: np.ndarray) -> list[str]:
    m, com, r, length, axis = DYNAMICS[i]
    p_L = F[:3, :3] @ np.asarray(com) + F[:3, 3]
    I_L = F[:3, :3] @ _cylinder_inertia(m, r, length, axis) @ F[:3, :3].T
    return [
        "    <inertial>",
        f'      <origin xyz="{_vec(p_L)}" rpy="0 0 0"/>',
        f'      <mass value="{_num(m)}"/>',
        f'      <inertia ixx="{_num(I_L[0, 0])}" ixy="{_num(I_L[0, 1])}" ixz="{_num(I_L[0, 2])}"'
        f' iyy="{_num(I_L[1, 1])}" iyz="{_num(I_L[1, 2])}" izz="{_num(I_L[2, 2])}"/>',
        "    </inertial>",
    ]


def _shape_xml(shape: dict, F: np.ndarray, role: str) -> list[str]:
    X_D = np.eye(4)
    X_D[:3, :3] = _axis_rotation(shape["axis"])
    X_D[:3, 3] = shape["center"]
    X_L = F @ X_D
    r, length = shape["r"], shape["length"]
    if shape["shape"] == "capsule":
        geometry = f'<drake:capsule radius="{_num(r)}" length="{_num(length)}"/>'
    else:
        geometry = f'<cylinder radius="{_num(r)}" length="{_num(length)}"/>'
    lines = [
        f'    <{role} name="{shape["name"]}">',
        f"      {_origin(X_L)}",
        f"      <geometry>{geometry}</geometry>",
    ]
    if role == "visual":
        lines.append(f'      <material><color rgba="{_vec(shape["material"])}"/></material>')
    lines.append(f"    </{role}>")
    return lines


def urdf_text() -> str:
    """The full URDF document as a string (deterministic; `main` writes it to `OUTPUT`)."""
    links, geometry = ur5e.LINK_NAMES, _geometry()
    out = [
        '<?xml version="1.0"?>',
        "<!-- GENERATED by station/models/ur5e/generate_ur5e.py from UR's published UR5e DH and dynamics",
        "     parameters. Do not edit by hand: change the tables in the script and run it again. -->",
        f'<robot name="{ur5e.MODEL_NAME}" xmlns:drake="http://drake.mit.edu">',
    ]
    for i, link in enumerate(links):
        F = _fixed_part(i)
        out.append(f'  <link name="{link}">')
        out += _inertial_xml(i, F)
        for shape in geometry[i]:
            if shape.get("visual", True):
                out += _shape_xml(shape, F, "visual")
        for shape in geometry[i]:
            if shape["collide"]:
                out += _shape_xml(shape, F, "collision")
        out.append("  </link>")
    out.append(f'  <link name="{ur5e.FLANGE_FRAME}"/>')
    for j, joint in enumerate(ur5e.JOINT_NAMES):
        out += [
            f'  <joint name="{joint}" type="revolute">',
            f'    <parent link="{links[j]}"/>',
            f'    <child link="{links[j + 1]}"/>',
            f"    {_origin(_fixed_part(j))}",
            '    <axis xyz="0 0 1"/>',
            f'    <limit lower="{_num(ur5e.Q_LOWER[j])}" upper="{_num(ur5e.Q_UPPER[j])}"'
            f' effort="{_num(ur5e.EFFORT_MAX[j])}" velocity="{_num(ur5e.V_MAX[j])}"'
            f' drake:acceleration="{_num(ur5e.A_MAX[j])}"/>',
            f'    <dynamics damping="{_num(JOINT_DAMPING)}"/>',
            "  </joint>",
        ]
    out += [
        '  <joint name="flange_joint" type="fixed">',
        f'    <parent link="{links[-1]}"/>',
        f'    <child link="{ur5e.FLANGE_FRAME}"/>',
        f"    {_origin(_fixed_part(6))}",
        "  </joint>",
    ]
    for group, (link_a, link_b) in NEVER_COLLIDING.items():
        out += [
            f'  <drake:collision_filter_group name="{group}">',
            f'    <drake:member link="{link_a}"/>',
            f'    <drake:member link="{link_b}"/>',
            f'    <drake:ignored_collision_filter_group name="{group}"/>',
            "  </drake:collision_filter_group>",
        ]
    for joint in ur5e.JOINT_NAMES:
        out += [
            "  <transmission>",
            "    <type>transmission_interface/SimpleTransmission</type>",
            f'    <joint name="{joint}"/>',
            f'    <actuator name="{joint}"/>',
            "  </transmission>",
        ]
    out.append("</robot>")
    return "\n".join(out) + "\n"


def main() -> None:
    OUTPUT.write_text(urdf_text())
    print(f"wrote {OUTPUT}")


if __name__ == "__main__":
    main()
