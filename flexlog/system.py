"""`GraspDetectorSystem`: any grasp detector (`flexlog.detection.GraspDetector`: FlexLoG, the antipodal baseline,
your own) as a Drake LeafSystem (the only module of flexlog that imports pydrake).

Detection runs once per distinct input (a cache entry that every output reads), so evaluating `grasps_W`,
`detection` and `grasp_heatmap` at the same context costs one detection; it is deterministic for a context (seeded
from the constructor's seed).
"""

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem, ValueProducer
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U

from flexlog.detection import Detection, GraspDetector
from flexlog.detector import FlexLoG
from flexlog.geometry import DepthError, Intrinsics, check_depth, valid_depth_mask
from flexlog.grasp import GraspSet
from flexlog.guidance import Uniform
from flexlog.inputs import InputError, check_guidance, check_intrinsics, check_pose, check_seed


class GraspDetectorSystem(LeafSystem):
    """Ranked grasps in the world frame from a depth image, the camera pose and a guidance request.

    `detector`: a `GraspDetector` (its `detect` returns a `Detection`); None means `FlexLoG.pretrained()`, the
    shipped weights. The RGB image is passed on when the port is connected.

    @system{GraspDetectorSystem,
      @input_port{depth_image} (ImageDepth32F, metres; 0/NaN/inf = no return),
      @input_port{X_WC} (abstract RigidTransform: camera optical frame in the world),
      @input_port{guidance} (abstract guidance request; Uniform() when unconnected),
      @input_port{rgb_image} (optional ImageRgba8U: for an RGB-D heatmap network and a click's colour edges),
      @output_port{grasps_W} (abstract GraspSet, world frame, ranked by score),
      @output_port{detection} (abstract Detection: the grasps with the reason when there is none, per-stage
        timings and heatmaps),
      @output_port{grasp_heatmap} (ImageDepth32F holding scores in [0, 1]: for uniform/heatmap guidance the best
        local score per region spliced into the image, else zeros),
      @output_port{detection_reason} (abstract str: why the detection found no grasp, "" otherwise)}
    """

    def __init__(self, detector: GraspDetector | None, intrinsics: Intrinsics, seed: int = 0):
        super().__init__()
        self._detector = detector if detector is not None else FlexLoG.pretrained()
        if not isinstance(self._detector, GraspDetector):
            raise TypeError(f"detector must implement flexlog.detection.GraspDetector (a detect method), got "
                            f"{type(self._detector).__name__}")
        self._intrinsics = check_intrinsics(intrinsics)
        self._seed = check_seed(seed)
        w, h = intrinsics.width, intrinsics.height
        self._depth_port = self.DeclareAbstractInputPort("depth_image", Value(ImageDepth32F(w, h)))
        self._X_WC_port = self.DeclareAbstractInputPort("X_WC", Value(RigidTransform()))
        self._guidance_port = self.DeclareAbstractInputPort("guidance", AbstractValue.Make(Uniform()))
        self._rgb_port = self.DeclareAbstractInputPort("rgb_image", Value(ImageRgba8U(w, h)))
        self._detection = self.DeclareCacheEntry(
            "detection", ValueProducer(allocate=lambda: AbstractValue.Make(Detection(GraspSet.empty("W"))),
                                       calc=self._CalcDetection),
            prerequisites_of_calc={self.all_input_ports_ticket()})
        self.DeclareAbstractOutputPort("grasps_W", lambda: AbstractValue.Make(GraspSet.empty("W")),
                                       self._CalcGrasps, prerequisites_of_calc={self._detection.ticket()})
        self.DeclareAbstractOutputPort("detection", lambda: AbstractValue.Make(Detection(GraspSet.empty("W"))),
                                       self._CalcDetectionOutput, prerequisites_of_calc={self._detection.ticket()})
        self.DeclareAbstractOutputPort("grasp_heatmap", lambda: Value(ImageDepth32F(w, h)), self._CalcHeatmap,
                                       prerequisites_of_calc={self._detection.ticket()})
        self.DeclareAbstractOutputPort("detection_reason", lambda: AbstractValue.Make(""), self._CalcReason,
                                       prerequisites_of_calc={self._detection.ticket()})

    @property
    def detector(self) -> GraspDetector:
        return self._detector

    def _CalcDetection(self, context, value):
        k = self._intrinsics
        image = self._depth_port.Eval(context)
        if (image.width(), image.height()) != (k.width, k.height):
            raise DepthError(f"GraspDetectorSystem: input port 'depth_image' is {image.width()} x {image.height()} "
                             f"but the block's intrinsics are for {k.width} x {k.height}")
        depth = np.array(image.data, copy=False)[:, :, 0]
        X_WC = self._X_WC_port.Eval(context).GetAsMatrix4()
        guidance = self._guidance_port.Eval(context) if self._guidance_port.HasValue(context) else Uniform()
        rgb = None
        if self._rgb_port.HasValue(context):
            rgba = self._rgb_port.Eval(context)
            if (rgba.width(), rgba.height()) != (k.width, k.height):
                raise InputError(f"GraspDetectorSystem: input port 'rgb_image' is {rgba.width()} x {rgba.height()} "
                                 f"but the block's intrinsics are for {k.width} x {k.height}")
            rgb = np.array(rgba.data, copy=False)[:, :, :3]
        # Each port's value checked under its name: an error says which port to look at.
        for port, check in (("depth_image", lambda: check_depth(depth, k)), ("X_WC", lambda: check_pose(X_WC)),
                            ("guidance", lambda: check_guidance(guidance))):
            try:
                check()
            except ValueError as e:
                raise type(e)(f"GraspDetectorSystem: input port '{port}': {e}") from e
        if not valid_depth_mask(depth).any():  # a blank frame is no grasp, not a failed simulation
            value.set_value(Detection(GraspSet.empty("W"), reason="input port 'depth_image' has no valid pixel (all 0, "
                                      "NaN or inf)", timings={"total": 0.0}))
            return
        detection = self._detector.detect(depth, k, guidance, X_WC=X_WC, seed=self._seed, rgb=rgb)
        if not isinstance(detection, Detection):
            raise TypeError(f"{type(self._detector).__name__}.detect must return a flexlog.detection.Detection, got "
                            f"{type(detection).__name__}")
        value.set_value(detection)

    def _CalcGrasps(self, context, output):
        output.set_value(self._detection.Eval(context).grasps)

    def _CalcDetectionOutput(self, context, output):
        output.set_value(self._detection.Eval(context))

    def _CalcReason(self, context, output):
        output.set_value(self._detection.Eval(context).reason)

    def _CalcHeatmap(self, context, output):
        detection: Detection = self._detection.Eval(context)
        image = ImageDepth32F(self._intrinsics.width, self._intrinsics.height)
        if detection.heatmap is not None:
            image.mutable_data[:, :, 0] = detection.heatmap
        output.set_value(image)


# The name the block had when it served FlexLoG alone.
FlexLoGSystem = GraspDetectorSystem
