"""Feeding the station's command inputs from scripts: trajectories or constants, for demos, tests and benchmarks."""

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, TrajectorySource
from pydrake.trajectories import Trajectory


def _source(builder: DiagramBuilder, name: str, value):
    if isinstance(value, Trajectory):
        return builder.AddNamedSystem(name, TrajectorySource(value))
    return builder.AddNamedSystem(name, ConstantVectorSource(np.atleast_1d(np.asarray(value, dtype=float))))


def drive_station(builder: DiagramBuilder, station: Diagram, arm, width, force=40.0) -> None:
    """Connects `ur5e.position`, `gripper.position` and `gripper.force_limit` of `station` (already in `builder`)
    to sources: each of arm (6), width (1) and force (1) is a Drake Trajectory or a constant."""
    for port, name, value in (("ur5e.position", "arm_command", arm), ("gripper.position", "gripper_command", width),
                              ("gripper.force_limit", "gripper_force", force)):
        builder.Connect(_source(builder, name, value).get_output_port(), station.GetInputPort(port))
