"""The scripted user of the Click-and-Grasp setting: a Drake block that clicks a pixel on one visible object.

Before each attempt, once the arm is back at home (so it hides nothing), the user picks one of the objects it can
see in the camera's label image that is still to be picked (with `clickable`, a test of the object's world
position, e.g. "on the table": an object already in the bin is visible but nobody asks for it again): a seeded draw
among those with at least `min_pixels` visible pixels; when none is that visible, the most visible one with at
least `min_visible` pixels (a person still clicks a half-hidden object when nothing else is left); when none is
visible at all, nothing (label -1: the trial ends the scene, as nobody could name a target). It clicks the
object's "graspable part": the pixel of its visible mask farthest from the mask's border (the arg-max of the
distance transform), the point a person aims at. The click is the detector's guidance (`Click`). The user is part
of the experiment, not of the robot: it reads the label image (ground truth) only to play the person; the robot
still sees only the click.

@system{ScriptedClicker,
  @input_port{label_image} (ImageLabel16I of the camera),
  @input_port{attempts} (abstract list[AttemptReport] of the controller),
  @input_port{ur5e.state} (12),
  @input_port{body_poses} (abstract list of RigidTransform by body index; only with `clickable`),
  @output_port{guidance} (abstract Click),
  @output_port{click} (abstract ClickState: the latest click, the object it was on and every click so far; for
    the referee, which must know the target the user meant)}
"""

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageLabel16I

from flexlog.guidance import Click


@dataclass
class ClickState:
    attempt: int = -1  # the attempt this click is for (-1: none yet)
    label: int = -1  # the clicked body's label (int(body.index())), -1 when nothing was visible
    pixel: tuple[int, int] = (0, 0)  # (u, v); (0, 0) with label -1
    history: tuple = ()  # ((attempt, label, u, v), ...) of every click so far

    def click_for(self, attempt: int) -> tuple[int, int, int]:
        """(label, u, v) of the click made for `attempt`; (-1, 0, 0) when none was."""
        return next(((lab, u, v) for a, lab, u, v in reversed(self.history) if a == attempt), (-1, 0, 0))


def graspable_pixel(mask: np.ndarray) -> tuple[int, int]:
    """(u, v) of the mask pixel farthest from the mask's border."""
    distance = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    v, u = np.unravel_index(int(np.argmax(distance)), distance.shape)
    return int(u), int(v)


class ScriptedClicker(LeafSystem):
    def __init__(self, width: int, height: int, object_labels: list[int], q_home, seed: int = 0,
                 min_pixels: int = 200, home_tolerance: float = 0.02, period: float = 0.05, clickable=None,
                 min_visible: int = 20):
        super().__init__()
        if not 1 <= int(min_visible) <= int(min_pixels):
            raise ValueError(f"ScriptedClicker: need 1 <= min_visible <= min_pixels, got {min_visible}, {min_pixels}")
        self._min_visible = int(min_visible)
        self._clickable = clickable
        self._labels = [int(v) for v in object_labels]
        self._q_home = np.asarray(q_home, dtype=float)
        self._seed = int(seed)
        self._min_pixels = int(min_pixels)
        self._tolerance = float(home_tolerance)
        self._label_port = self.DeclareAbstractInputPort("label_image",
                                                         AbstractValue.Make(ImageLabel16I(width, height)))
        self._attempts_port = self.DeclareAbstractInputPort("attempts", AbstractValue.Make([]))
        self._arm_port = self.DeclareVectorInputPort("ur5e.state", 12)
        self._poses_port = (self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
                            if clickable is not None else None)
        self._state = self.DeclareAbstractState(AbstractValue.Make(ClickState()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._Update)
        self.DeclareAbstractOutputPort("guidance", lambda: AbstractValue.Make(Click((0, 0))), self._CalcGuidance,
                                       prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareAbstractOutputPort("click", lambda: AbstractValue.Make(ClickState()),
                                       lambda context, output: output.set_value(self.state(context)),
                                       prerequisites_of_calc={self.all_state_ticket()})

    def set_object_labels(self, labels: list[int]) -> None:
        """The labels (int(body.index())) of the objects the user may click (known once the plant is built)."""
        self._labels = [int(v) for v in labels]

    def state(self, context) -> ClickState:
        return context.get_abstract_state(self._state).get_value()

    def _Update(self, context, state):
        current = self.state(context)
        attempt = len(self._attempts_port.Eval(context))
        if attempt == current.attempt:
            return
        q = self._arm_port.Eval(context)[:6]
        if np.max(np.abs(q - self._q_home)) > self._tolerance:
            return  # wait until the arm is home and hides nothing
        label_image = np.asarray(self._label_port.Eval(context).data)[:, :, 0]
        flat = label_image.ravel()
        per_label = np.bincount(flat[flat >= 0])  # one pass over the image (Drake's reserved labels are positive too)
        counts = {lab: int(per_label[lab]) if 0 <= lab < len(per_label) else 0 for lab in self._labels}
        visible = [lab for lab in self._labels if counts[lab] >= self._min_visible]
        if self._clickable is not None:
            poses = self._poses_port.Eval(context)
            visible = [lab for lab in visible if self._clickable(np.asarray(poses[lab].translation()))]
        preferred = [lab for lab in visible if counts[lab] >= self._min_pixels]
        rng = np.random.default_rng([self._seed, attempt, 5151])
        if preferred:
            label = preferred[int(rng.integers(len(preferred)))]
        elif visible:
            label = max(visible, key=lambda lab: (counts[lab], -lab))  # the most visible; ties: the lower label
        else:
            label = -1
        pixel = graspable_pixel(label_image == label) if label >= 0 else (0, 0)
        new = ClickState(attempt, label, pixel, current.history + ((attempt, label, pixel[0], pixel[1]),))
        state.get_mutable_abstract_state(self._state).set_value(dataclasses.replace(new))

    def _CalcGuidance(self, context, output):
        s = self.state(context)
        output.set_value(Click(s.pixel))
