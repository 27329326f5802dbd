"""Low-level driver of the 2F-85: a position-controlled opening with a closing speed and a settable grip force.

The gripper's single actuated joint (`left_finger_joint`, the right finger follows through a coupler) is a
PD-controlled actuator solved implicitly by SAP. `GripperDriver` turns the station's commands into that
actuator's desired state:

- the reference opening moves toward the commanded width at `speed` (the real gripper closes at 20-150 mm/s);
  an opening command starts it from the measured opening, so a gripper squeezing an object lets go at once;
- the desired finger position is kept within `2 * force_limit / kp` of the measured one, so that a blocked
  finger (closed on an object) pushes with exactly the force limit: the joint force 2 F splits into F per jaw
  through the coupler. This is how the real gripper behaves: it closes at a set speed and squeezes with a set
  force once the fingers stop.
"""

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from station import gripper_model

FINGER_KP = 4000.0  # N/m on the finger joint (implicit PD in SAP, so stiff gains stay stable)
FINGER_KD = 40.0  # N s/m


class GripperDriver(LeafSystem):
    """Rate-limits the commanded opening and caps the squeeze force.

    @system{GripperDriver,
      @input_port{position} (commanded opening width, m),
      @input_port{force_limit} (grip force per jaw, N),
      @input_port{state} (measured opening width and its rate),
      @output_port{finger_desired_state} (q, v desired of the actuated finger joint)}

    The discrete state is the reference width, updated every `period` seconds.
    """

    def __init__(self, period: float, width0: float, speed: float = 0.1, kp: float = FINGER_KP):
        super().__init__()
        if not (isinstance(period, int | float) and 0 < period <= 1.0):
            raise ValueError(f"GripperDriver: period must be in (0, 1] s, got {period!r}")
        if not (isinstance(width0, int | float) and np.isfinite(width0)):
            raise ValueError(f"GripperDriver: width0 must be a finite opening (m), got {width0!r}")
        if not gripper_model.SPEED_MIN <= speed <= gripper_model.SPEED_MAX:
            raise ValueError(f"gripper speed must be in [{gripper_model.SPEED_MIN}, {gripper_model.SPEED_MAX}]"
                             f" m/s, got {speed}")
        self._period = period
        self._speed = speed
        self._kp = kp
        self._position_port = self.DeclareVectorInputPort("position", 1)
        self._force_port = self.DeclareVectorInputPort("force_limit", 1)
        self._state_port = self.DeclareVectorInputPort("state", 2)
        self._ref = self.DeclareDiscreteState(np.array([np.clip(width0, 0.0, gripper_model.STROKE)]))
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._UpdateReference)
        self.DeclareVectorOutputPort("finger_desired_state", 2, self._CalcDesiredState,
                                     prerequisites_of_calc={self.xd_ticket(), self.all_input_ports_ticket()})

    def _commanded_width(self, context) -> float:
        width = float(self._position_port.Eval(context)[0])
        if not np.isfinite(width):
            raise ValueError(f"gripper.position must be finite, got {width}")
        return float(np.clip(width, 0.0, gripper_model.STROKE))

    def _UpdateReference(self, context, discrete_state):
        ref = context.get_discrete_state(self._ref).GetAtIndex(0)
        step = self._speed * self._period
        target = self._commanded_width(context)
        if target > ref:
            # Opening starts from where the fingers are: a reference left behind them by a squeeze (closing on an
            # object drives it on to the commanded width) would otherwise first have to climb back, holding the
            # object for that long (0.4 s after a 4 cm grasp at 0.1 m/s).
            ref = max(ref, min(float(self._state_port.Eval(context)[0]), target))
        discrete_state.get_mutable_vector(self._ref).SetAtIndex(0, ref + np.clip(target - ref, -step, step))

    def _CalcDesiredState(self, context, output: BasicVector):
        ref = context.get_discrete_state(self._ref).GetAtIndex(0)
        target = self._commanded_width(context)
        force = float(self._force_port.Eval(context)[0])
        if not np.isfinite(force):
            raise ValueError(f"gripper.force_limit must be finite, got {force}")
        force = float(np.clip(force, gripper_model.FORCE_MIN, gripper_model.FORCE_MAX))
        width = float(self._state_port.Eval(context)[0])
        q_ref, q = ref / 2.0, width / 2.0
        band = 2.0 * force / self._kp  # joint force 2F at the edge of the band
        q_des = float(np.clip(q_ref, q - band, q + band))
        # Feed the reference's rate forward while it moves freely; not while the force cap holds the finger.
        v_des = 0.0
        if abs(target - ref) > 1e-9 and q_des == q_ref:
            v_des = 0.5 * self._speed * float(np.sign(target - ref))
        output.SetFromVector([q_des, v_des])
