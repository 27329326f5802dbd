"""The static work cell: the table (top at z = 0), the drop bin beside the robot and the floor, with the sizes that
perception, planning and the trials' referee share. Imports nothing else of the station, so that every module
(the clutter generator as much as `make_station`) can use it.
"""

from pydrake.geometry import Box, GeometryInstance, IllustrationProperties, Rgba
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex

from station import ur5e

TABLE_URL = "package://station/models/environment/table.sdf"
BIN_URL = "package://station/models/environment/bin.sdf"
X_WBIN = RigidTransform([0.0, -0.48, 0.0])  # drop bin beside the robot, on the table
FLOOR_Z = -0.75  # the floor under the table (m): what falls off the table comes to rest there
BIN_INNER = (0.26, 0.30, 0.10)  # inner x, y extents and wall height (m), as in bin.sdf
TABLE_CENTRE_XY = (0.35, 0.0)  # the table top's centre and half sizes (m), as in table.sdf; its top is z = 0
TABLE_HALF_XY = (0.7, 0.8)
# Horizontal distance from the robot's base within which the UR5e puts the fingertips, pointing down, on an
# object on the table (closed-form IK: 0.91 m).
REACH = 0.9


def make_parser(plant: MultibodyPlant) -> Parser:
    """A parser resolving `package://station/...` that works offline (see `ur5e.make_parser`)."""
    return ur5e.make_parser(plant)


def add_environment(plant: MultibodyPlant, parser: Parser | None = None) -> tuple[ModelInstanceIndex, ...]:
    """Welds the table (top surface at z = 0) and the drop bin into `plant`."""
    parser = parser or make_parser(plant)
    (table,) = parser.AddModels(url=TABLE_URL)
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("top", table),
                     RigidTransform([*TABLE_CENTRE_XY, -0.025]))
    (bin_,) = parser.AddModels(url=BIN_URL)
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("bin_body", bin_), X_WBIN)
    add_floor(plant)
    return table, bin_


def add_floor(plant: MultibodyPlant) -> None:
    """The floor: a 4 m x 4 m slab whose top is at FLOOR_Z, for collisions and Meshcat (no perception role, so the
    camera's images are those of a room whose floor is out of its range)."""
    X_WF, shape = RigidTransform([0.35, 0.0, FLOOR_Z - 0.05]), Box(4.0, 4.0, 0.1)
    plant.RegisterCollisionGeometry(plant.world_body(), X_WF, shape, "floor", CoulombFriction(0.6, 0.6))
    slab = GeometryInstance(X_WF, shape, "floor_visual")
    illustration = IllustrationProperties()
    illustration.AddProperty("phong", "diffuse", Rgba(0.55, 0.55, 0.58, 1.0))
    slab.set_illustration_properties(illustration)
    plant.RegisterVisualGeometry(plant.world_body(), slab)
