"""`FlexLoGSystem`: the FlexLoG detector as a Drake LeafSystem (the only module of flexlog that imports pydrake).

Detection runs once per distinct input (a cache entry that both outputs read), so evaluating `grasps_W` and
`grasp_heatmap` at the same context costs one detection; it is deterministic for a context (seeded from the
constructor's seed).
"""

import inspect

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem, ValueProducer
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U

from flexlog.detector import Detection, FlexLoG
from flexlog.geometry import Intrinsics
from flexlog.grasp import GraspSet
from flexlog.guidance import GuidanceRequest, Uniform


class FlexLoGSystem(LeafSystem):
    """Ranked grasps in the world frame from a depth image, the camera pose and a guidance request.

    `detector` is a `FlexLoG`, or any object with the same `detect(depth, intrinsics, guidance, X_WC=, seed=)`
    method (e.g. the antipodal baseline), so that every grasp source plugs into a diagram the same way; None means
    `FlexLoG.pretrained()`, the shipped weights. A detector whose `detect` takes `rgb=` gets the RGB image when
    the port is connected.

    @system{FlexLoGSystem,
      @input_port{depth_image} (ImageDepth32F, metres; 0/NaN/inf = no return),
      @input_port{X_WC} (abstract RigidTransform: camera optical frame in the world),
      @input_port{guidance} (abstract guidance request; Uniform() when unconnected),
      @input_port{rgb_image} (optional ImageRgba8U: for an RGB-D heatmap network and a click's colour edges),
      @output_port{grasps_W} (abstract GraspSet, world frame, ranked by score),
      @output_port{grasp_heatmap} (ImageDepth32F holding scores in [0, 1]: for uniform/heatmap guidance the best
        local score per region spliced into the image, else zeros),
      @output_port{detection_reason} (abstract str: why the detection found no grasp, "" otherwise; from the
        detector's `last.reason`, "" for a detector without one)}
    """

    def __init__(self, detector, intrinsics: Intrinsics, seed: int = 0):
        super().__init__()
        self._detector = detector if detector is not None else FlexLoG.pretrained()
        self._takes_rgb = "rgb" in inspect.signature(self._detector.detect).parameters
        self._intrinsics = intrinsics
        self._seed = seed
        w, h = intrinsics.width, intrinsics.height
        self._depth_port = self.DeclareAbstractInputPort("depth_image", Value(ImageDepth32F(w, h)))
        self._X_WC_port = self.DeclareAbstractInputPort("X_WC", Value(RigidTransform()))
        self._guidance_port = self.DeclareAbstractInputPort("guidance", AbstractValue.Make(Uniform()))
        self._rgb_port = self.DeclareAbstractInputPort("rgb_image", Value(ImageRgba8U(w, h)))
        self._detection = self.DeclareCacheEntry(
            "detection", ValueProducer(allocate=lambda: AbstractValue.Make((GraspSet.empty("W"), Detection())),
                                       calc=self._CalcDetection),
            prerequisites_of_calc={self.all_input_ports_ticket()})
        self.DeclareAbstractOutputPort("grasps_W", lambda: AbstractValue.Make(GraspSet.empty("W")),
                                       self._CalcGrasps, prerequisites_of_calc={self._detection.ticket()})
        self.DeclareAbstractOutputPort("grasp_heatmap", lambda: Value(ImageDepth32F(w, h)), self._CalcHeatmap,
                                       prerequisites_of_calc={self._detection.ticket()})
        self.DeclareAbstractOutputPort("detection_reason", lambda: AbstractValue.Make(""), self._CalcReason,
                                       prerequisites_of_calc={self._detection.ticket()})

    def _CalcDetection(self, context, value):
        depth = np.array(self._depth_port.Eval(context).data, copy=False)[:, :, 0]
        X_WC = self._X_WC_port.Eval(context).GetAsMatrix4()
        guidance: GuidanceRequest = (self._guidance_port.Eval(context) if self._guidance_port.HasValue(context)
                                     else Uniform())
        kwargs = {}
        if self._takes_rgb and self._rgb_port.HasValue(context):
            kwargs["rgb"] = np.array(self._rgb_port.Eval(context).data, copy=False)[:, :, :3]
        grasps = self._detector.detect(depth, self._intrinsics, guidance, X_WC=X_WC, seed=self._seed, **kwargs)
        last = getattr(self._detector, "last", None)
        value.set_value((grasps, last if isinstance(last, Detection) else Detection()))

    def _CalcGrasps(self, context, output):
        output.set_value(self._detection.Eval(context)[0])

    def _CalcReason(self, context, output):
        output.set_value(self._detection.Eval(context)[1].reason)

    def _CalcHeatmap(self, context, output):
        detection: Detection = self._detection.Eval(context)[1]
        image = ImageDepth32F(self._intrinsics.width, self._intrinsics.height)
        if detection.heatmap is not None:
            image.mutable_data[:, :, 0] = detection.heatmap
        output.set_value(image)
