"""GraspDetectorSystem: driven by FixValue alone, wired to the station's camera in a diagram, and serving any
GraspDetector (FlexLoG, the baseline, a user's own)."""

import numpy as np
import pytest
import torch
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U
from rendered import rendered_view

from flexlog.detection import Detection
from flexlog.detector import FlexLoG
from flexlog.geometry import Intrinsics
from flexlog.grasp import GraspSet
from flexlog.guidance import Click, Mask, Uniform
from flexlog.model import LocalGraspModel, LoGConfig
from flexlog.system import FlexLoGSystem, GraspDetectorSystem
from station.drive import drive_station
from station.station import make_station


@pytest.fixture(scope="module")
def detector():
    torch.manual_seed(0)
    return FlexLoG(LocalGraspModel(LoGConfig()))


def test_fixed_inputs_give_world_frame_grasps_and_a_heatmap(detector):
    _, view, intrinsics = rendered_view()
    system = GraspDetectorSystem(detector, intrinsics, seed=3)
    context = system.CreateDefaultContext()
    image = ImageDepth32F(intrinsics.width, intrinsics.height)
    image.mutable_data[:, :, 0] = view.depth
    system.GetInputPort("depth_image").FixValue(context, image)
    system.GetInputPort("X_WC").FixValue(context, RigidTransform(view.X_WC))
    system.GetInputPort("guidance").FixValue(context, AbstractValue.Make(Uniform(grid_px=40)))
    grasps = system.GetOutputPort("grasps_W").Eval(context)
    assert isinstance(grasps, GraspSet) and grasps.frame == "W" and len(grasps) > 0
    expected = detector.detect(view.depth, intrinsics, Uniform(grid_px=40), X_WC=view.X_WC, seed=3)
    np.testing.assert_allclose(grasps.to_rows(), expected.grasps.to_rows())
    detection = system.GetOutputPort("detection").Eval(context)
    assert isinstance(detection, Detection) and detection.grasps is grasps and detection.timings["total"] > 0
    heatmap = system.GetOutputPort("grasp_heatmap").Eval(context)
    assert heatmap.data.max() > 0
    # Target guidance through the same port.
    target = view.visible_objects()[0]
    system.GetInputPort("guidance").FixValue(context, AbstractValue.Make(Mask(view.label == target.label)))
    on_target = system.GetOutputPort("grasps_W").Eval(context)
    assert 0 < len(on_target) <= len(grasps) + 100
    assert system.GetOutputPort("detection_reason").Eval(context) == ""
    # A click where the camera sees nothing: no grasp, and the detector's reason on its port.
    invalid = ImageDepth32F(intrinsics.width, intrinsics.height)
    invalid.mutable_data[:, :, 0] = np.where(np.arange(intrinsics.width) < 100, 0.0, view.depth)
    system.GetInputPort("depth_image").FixValue(context, invalid)
    system.GetInputPort("guidance").FixValue(context, AbstractValue.Make(Click(((10, 10),))))
    assert len(system.GetOutputPort("grasps_W").Eval(context)) == 0
    assert system.GetOutputPort("detection_reason").Eval(context).startswith("no valid depth within 40 px")


def test_wired_to_the_station_camera(detector):
    scenario, _, intrinsics = rendered_view()
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", make_station(scenario))
    flexlog = builder.AddNamedSystem("flexlog", GraspDetectorSystem(detector, Intrinsics.from_matrix(
        scenario.camera.intrinsics(), scenario.camera.width, scenario.camera.height)))
    builder.Connect(station.GetOutputPort("camera0.depth_image"), flexlog.GetInputPort("depth_image"))
    builder.Connect(station.GetOutputPort("camera0.X_WC"), flexlog.GetInputPort("X_WC"))
    builder.Connect(station.GetOutputPort("camera0.rgb_image"), flexlog.GetInputPort("rgb_image"))
    guidance = builder.AddSystem(ConstantValueSource(AbstractValue.Make(Uniform(grid_px=40))))
    builder.Connect(guidance.get_output_port(), flexlog.GetInputPort("guidance"))
    drive_station(builder, station, scenario.robot.q0, 0.085)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    grasps = diagram.GetSubsystemByName("flexlog").GetOutputPort("grasps_W").Eval(
        flexlog.GetMyContextFromRoot(context))
    assert len(grasps) > 0 and grasps.frame == "W"
    # Grasps lie on what the camera sees of the table (1.4 x 1.6 m top at z = 0), not behind the camera.
    x, y, z = grasps.t.T
    assert np.all((x > -0.4) & (x < 1.1) & (np.abs(y) < 0.85) & (z > -0.02) & (z < 0.3))


def test_the_rgb_image_reaches_the_detector_and_a_wrong_result_is_named():
    """The connected RGB image reaches the detector (a click's colour edges need it); a detector whose detect
    returns something else than a Detection is named in the error."""
    _, view, intrinsics = rendered_view()

    class Recording:
        def __init__(self, result):
            self.calls, self.result = [], result

        def detect(self, depth, intrinsics, guidance=None, X_WC=None, seed=0, rgb=None):
            self.calls.append(rgb)
            return self.result

    rgba = ImageRgba8U(intrinsics.width, intrinsics.height)
    rgba.mutable_data[:, :, :3] = view.rgb
    rgba.mutable_data[:, :, 3] = 255

    def evaluate(detector):
        system = GraspDetectorSystem(detector, intrinsics)
        context = system.CreateDefaultContext()
        image = ImageDepth32F(intrinsics.width, intrinsics.height)
        image.mutable_data[:, :, 0] = view.depth
        system.GetInputPort("depth_image").FixValue(context, image)
        system.GetInputPort("X_WC").FixValue(context, RigidTransform(view.X_WC))
        system.GetInputPort("rgb_image").FixValue(context, rgba)
        return system.GetOutputPort("grasps_W").Eval(context)

    good = Recording(Detection(GraspSet.empty("W")))
    assert len(evaluate(good)) == 0 and len(good.calls) == 1
    np.testing.assert_array_equal(good.calls[0], view.rgb)
    with pytest.raises(TypeError, match="Recording.detect must return a flexlog.detection.Detection"):
        evaluate(Recording(GraspSet.empty("W")))
    with pytest.raises(TypeError, match="GraspDetector"):
        GraspDetectorSystem(object(), intrinsics)
    assert FlexLoGSystem is GraspDetectorSystem


def test_the_baselines_reason_reaches_the_port():
    from flexlog.baselines import AntipodalDetector

    _, view, intrinsics = rendered_view()
    system = GraspDetectorSystem(AntipodalDetector(), intrinsics)
    context = system.CreateDefaultContext()
    image = ImageDepth32F(intrinsics.width, intrinsics.height)
    image.mutable_data[:, :, 0] = view.depth
    system.GetInputPort("depth_image").FixValue(context, image)
    system.GetInputPort("X_WC").FixValue(context, RigidTransform(view.X_WC))
    system.GetInputPort("guidance").FixValue(context, AbstractValue.Make(Mask(np.zeros_like(view.depth, bool))))
    assert len(system.GetOutputPort("grasps_W").Eval(context)) == 0
    assert "mask is empty" in system.GetOutputPort("detection_reason").Eval(context)
    assert system.GetOutputPort("detection").Eval(context).timings["total"] > 0
