"""Tool-pose inverse kinematics through Drake's `InverseKinematics` (a numerical solve on the station's plant).

Enough for scripted motions (the station demo, tests). The planning package has the closed-form UR5e solver.
"""

import numpy as np
from pydrake.math import RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.plant import MultibodyPlant
from pydrake.solvers import Solve

from station import gripper_model, ur5e

# Tool pointing straight down, jaws closing along the world y axis.
R_WT_DOWN = RotationMatrix(np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]))


class IkError(RuntimeError):
    """No arm configuration reaches the requested tool pose."""


def solve_tool_pose(plant: MultibodyPlant, p_WT: np.ndarray, q_guess: np.ndarray,
                    R_WT: RotationMatrix = R_WT_DOWN, position_tolerance: float = 1e-4,
                    angle_tolerance: float = 1e-3) -> np.ndarray:
    """The 6 arm joint angles closest to `q_guess` that put the gripper's tool frame T at (p_WT, R_WT)."""
    plant_context = plant.CreateDefaultContext()
    ik = InverseKinematics(plant, plant_context)
    tcp = plant.GetFrameByName(gripper_model.TCP_FRAME)
    p_WT = np.asarray(p_WT, float)
    ik.AddPositionConstraint(tcp, np.zeros(3), plant.world_frame(), p_WT - position_tolerance,
                             p_WT + position_tolerance)
    ik.AddOrientationConstraint(plant.world_frame(), R_WT, tcp, RotationMatrix(), angle_tolerance)
    arm_index = [plant.GetJointByName(n).position_start() for n in ur5e.JOINT_NAMES]
    guess = plant.GetPositions(plant_context).copy()
    guess[arm_index] = q_guess
    prog = ik.get_mutable_prog()
    prog.AddQuadraticErrorCost(np.eye(len(guess)), guess, ik.q())
    result = Solve(prog, guess)
    if not result.is_success():
        raise IkError(f"no IK solution for the tool at {np.round(p_WT, 3).tolist()}")
    return result.GetSolution(ik.q())[arm_index]
