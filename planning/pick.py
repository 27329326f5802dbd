"""Grasp selection and the pick-and-place controller block.

`select_and_plan(...)` walks the ranked grasps and keeps the first one whose pre-grasp, grasp and lift poses have
IK solutions, are collision-free in the planning scene built from what the camera sees, and can be reached with an
OMPL plan. `PickAndPlaceController` runs perceive -> select/plan -> approach -> close -> lift -> carry to the bin ->
open -> let go -> retreat up -> home, driving the station's `ur5e.position` and `gripper.position` from its measured
state, and reports each attempt on an output port. The controller judges a grasp by the gripper alone (jaws stopped
on something, not closed on air); whether the object reached the bin is for the scorer, which may read the simulator.
"""

import copy
import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageDepth32F
from pydrake.trajectories import PiecewisePolynomial
from scipy.spatial import cKDTree

from flexlog.detection import Detection
from flexlog.geometry import DepthError, Intrinsics, check_depth
from flexlog.grasp import GraspSet
from flexlog.gripper import PointChecker, collides_with_plane
from flexlog.guidance import TARGETED, GuidanceRequest, Uniform
from flexlog.inputs import check_guidance, check_intrinsics, check_pose
from planning.collision import CollisionConfig, PlanningScene, obstacle_boxes, points_from_depth
from planning.contact import ContactConfig, ContactVerdict, check_contacts, surface_points
from planning.ik import X_G_FLIP, solve_grasp, solve_tool_pose
from planning.ompl_planner import PlannerConfig, plan
from planning.timing import TimingConfig, hold, retime
from station import gripper_model, ur5e
from station.kinematics import R_WT_DOWN
from station.scenario import UR5E_HOME, Scenario
from station.station import BIN_INNER, X_WBIN


@dataclass
class PickConfig:
    """Settings of grasp selection and execution."""

    # Ranked grasps tried per attempt. Among scanned objects in clutter most of a detector's top grasps sweep
    # the gripper through a neighbour or fail the contact test, so the list goes deeper than the first few.
    max_candidates: int = 40
    # Among those, grasps that approach within `prefer_tilt_deg` of straight down and open at most `prefer_width`
    # are tried first (each group in rank order): steep and wide grasps scrape or push the object on the way in
    # (docs/decisions.md, "Upright, narrow grasps first").
    prefer_tilt_deg: float = 45.0
    prefer_width: float = 0.08
    # Grasps within this distance (m) and angle of one that closed on nothing or slipped since the last object
    # went into the bin are tried last: the same view gives the same detection, and the same grasp fails again.
    avoid_failed_distance: float = 0.02
    avoid_failed_angle_deg: float = 30.0
    # Each grasp is executed up to `extra_depth` deeper than detected (fingertips further along the approach, the
    # grasp point kept), while the fingertips stay `table_band` above the table and the deeper approach and lift
    # sweep through no observed point; else `extra_depth_step` less, down to the detected depth. The detector's
    # shallow depth touches an object with the pads' last centimetre only (docs/decisions.md, "Grasps executed up
    # to 2 cm deeper"). The housing, which the sweeps' gripper boxes leave out, stays `housing_clearance` behind
    # every observed point across its face.
    extra_depth: float = 0.02
    extra_depth_step: float = 0.005
    housing_clearance: float = 0.005
    pregrasp_distance: float = 0.08  # m back along the approach
    lift_height: float = 0.15  # m straight up after closing
    # Observed points less than this above the table top (z = 0) are the table: the approach and lift sweeps
    # check the gripper boxes against the table plane instead of against them (depth noise puts table points a
    # few mm above z = 0, right where the fingertips of a low grasp go). The detector's support-plane threshold.
    table_band: float = 0.006
    # A sweep pose collides when its gripper boxes hold at least this many observed points: one or two are a
    # graze of an edge or depth noise (flying pixels), which the detector's check at every 2nd pixel also lets by.
    sweep_min_points: int = 3
    # The drop: the tool (fingertips) goes above the bin centre, pointing down, low enough that the held object's
    # lowest possible point (its observed points and their shadow down to the table at the grasp) is
    # `drop_clearance` above the bin's rim, but never higher than `drop_height` above the table: dropped from
    # higher, objects bounce over the rim.
    drop_height: float = 0.30
    drop_clearance: float = 0.03
    # Carrying a held object: a fraction of the joint velocity and acceleration limits below `timing`'s, so that
    # the stop above the bin does not throw a loosely held object (or one riding on it) over the far wall.
    carry_speed_factor: float = 0.35
    close_width: float = 0.0  # commanded opening when closing
    # N per jaw (the 2F-85 gives 20-235). The pads hold an object against turning about the closing axis by
    # torsional friction, which grows with the force: scanned household objects (0.1-1.1 kg, grasped off their
    # centre of mass) need it more than the light primitives (docs/contact.md).
    grip_force: float = 100.0
    open_width: float = 0.085
    empty_width: float = 0.004  # an opening below this after closing means the jaws met: nothing held
    close_time: float = 0.9  # s allowed for the jaws to close and squeeze
    # Letting go: the controller waits until the jaws read open (within 5 mm of `open_width`, or `open_time` at
    # most), then `release_dwell` more for the object to fall clear, then moves the tool straight up by
    # `retreat_height` before going home: going home at once drags an object still leaning on a finger out
    # of the bin.
    open_time: float = 1.5
    release_dwell: float = 0.3
    retreat_height: float = 0.08
    settle_time: float = 0.3  # s to wait before perceiving
    approach_speed: float = 0.15  # speed factor of the straight approach / lift
    max_attempts: int = 10
    # Grasps whose pads would meet the observed surface outside the friction cone, over too small a patch or at
    # the fingertips only (planning/contact.py) are refused before any IK or planning: such grasps pinch an edge
    # or a corner and slip (docs/contact.md). The test looks at most `contact_candidates` ranked grasps.
    check_contact: bool = True
    contact_candidates: int = 300
    contact: ContactConfig = field(default_factory=ContactConfig)
    collision: CollisionConfig = field(default_factory=CollisionConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)

    def __post_init__(self):
        def check(ok: bool, message: str) -> None:
            if not ok:
                raise ValueError(f"PickConfig.{message}")

        check(self.max_candidates >= 1 and self.max_attempts >= 1 and self.sweep_min_points >= 1
              and self.contact_candidates >= 1,
              "max_candidates, max_attempts, sweep_min_points and contact_candidates must be >= 1")
        check(0.0 <= self.prefer_tilt_deg <= 180.0, f"prefer_tilt_deg must be in [0, 180], got {self.prefer_tilt_deg}")
        check(self.prefer_width > 0.0, f"prefer_width must be > 0, got {self.prefer_width}")
        check(self.avoid_failed_distance >= 0.0 and 0.0 <= self.avoid_failed_angle_deg <= 180.0,
              "avoid_failed_distance must be >= 0 and avoid_failed_angle_deg in [0, 180]")
        check(0.0 <= self.table_band <= 0.05, f"table_band must be in [0, 0.05] m, got {self.table_band}")
        check(gripper_model.FORCE_MIN <= self.grip_force <= gripper_model.FORCE_MAX,
              f"grip_force must be in [{gripper_model.FORCE_MIN}, {gripper_model.FORCE_MAX}] N, got {self.grip_force}")
        check(0.0 <= self.close_width < self.empty_width < self.open_width <= gripper_model.STROKE,
              "widths must satisfy 0 <= close_width < empty_width < open_width <= the stroke")
        check(0.0 <= self.extra_depth <= gripper_model.PAD_LENGTH,
              f"extra_depth must be in [0, {gripper_model.PAD_LENGTH}] m (the pad length), got {self.extra_depth}")
        check(self.extra_depth_step > 0.0, f"extra_depth_step must be > 0 m, got {self.extra_depth_step}")
        check(self.housing_clearance >= 0.0, f"housing_clearance must be >= 0 m, got {self.housing_clearance}")
        check(self.pregrasp_distance >= 0.0 and self.lift_height >= 0.0,
              "pregrasp_distance and lift_height must be >= 0")
        check(self.drop_clearance >= 0.0 and self.drop_height >= BIN_INNER[2] + self.drop_clearance,
              f"drop_clearance must be >= 0 and drop_height >= the bin's wall height ({BIN_INNER[2]} m) plus it")
        check(0.0 < self.carry_speed_factor <= 1.0, f"carry_speed_factor must be in (0, 1], got "
              f"{self.carry_speed_factor}")
        check(self.open_time > 0.0 and self.release_dwell >= 0.0 and self.retreat_height >= 0.0,
              "open_time must be > 0, release_dwell and retreat_height >= 0")

    def drop_height_for(self, below: float) -> float:
        """The tool's height above the table at the drop for an object reaching `below` m under the tool (see
        `held_object_points`): its lowest point `drop_clearance` above the bin's rim, at most `drop_height`."""
        low = BIN_INNER[2] + self.drop_clearance
        return float(np.clip(low + below, low, self.drop_height))


@dataclass
class PickPlan:
    grasp_index: int
    X_WG: np.ndarray
    width: float
    q_pre: np.ndarray
    q_grasp: np.ndarray
    q_lift: np.ndarray
    path_to_pre: np.ndarray
    flipped: bool
    depth: float  # the grasp's depth (m): the fingertips are this far beyond the grasp point along the approach
    contact: ContactVerdict | None = None  # the pad contact test at that depth (planning/contact.py)


@dataclass
class SelectionResult:
    plan: PickPlan | None
    reason: str
    planning_time: float
    tried: int
    failures: dict[str, int] = field(default_factory=dict)


def _offset_along(X: np.ndarray, d_world: np.ndarray) -> np.ndarray:
    out = X.copy()
    out[:3, 3] = X[:3, 3] + d_world
    return out


def valid_configurations(X_WG: np.ndarray, depth: float, q_ref: np.ndarray, is_valid):
    """The arm configurations, closest to q_ref first, among all IK solutions of the grasp pose and of its
    jaw-swapped twin, that `is_valid` accepts; each with the flip (identity or the twin's 4x4) it used."""
    candidates = []
    for flip in (np.eye(4), X_G_FLIP):
        ik = solve_grasp(X_WG @ flip, depth, q_ref, try_flipped=False)
        candidates += [(float(np.linalg.norm(q - q_ref)), k, q, flip) for k, q in enumerate(ik.solutions)]
    for _, _, q, flip in sorted(candidates, key=lambda c: (c[0], c[1])):
        if is_valid(q):
            yield q, flip


def first_valid_configuration(X_WG: np.ndarray, depth: float, q_ref: np.ndarray, is_valid,
                              ) -> tuple[np.ndarray, np.ndarray] | None:
    """The first of `valid_configurations`, or None when there is none."""
    return next(valid_configurations(X_WG, depth, q_ref, is_valid), None)


def _sweep_collides(grasps_W: GraspSet, i: int, points: PointChecker, direction: np.ndarray, distance: float,
                    min_points: int = 1, step: float = 0.01) -> bool:
    """Whether the gripper boxes of grasp i, moved from the grasp along `direction` up to `distance`, hold at
    least `min_points` of the observed `points` (indexed once per selection) at some step (points between the
    jaws are the target, not a collision) or reach below the table top."""
    offsets = np.arange(0.0, distance + 1e-9, step)
    sweep = grasps_W.take(np.full(len(offsets), i))
    sweep.t = sweep.t + offsets[:, None] * direction
    if collides_with_plane(sweep, np.zeros(3), np.array([0.0, 0.0, 1.0])).any():
        return True
    return bool((points.check(sweep, min_between=0).n_colliding >= min_points).any())


def _sweeps_clear(grasp: GraspSet, depth: float, points: PointChecker, config: PickConfig) -> bool:
    """Whether the one grasp of `grasp`, executed at `depth` (set on it), approaches from the pre-grasp and lifts
    without its gripper boxes holding `config.sweep_min_points` observed points or reaching below the table."""
    grasp.depth = np.array([depth])
    approach = grasp.R[0, :, 0]
    return not (_sweep_collides(grasp, 0, points, -approach, config.pregrasp_distance, config.sweep_min_points)
                or _sweep_collides(grasp, 0, points, np.array([0.0, 0.0, 1.0]), config.lift_height,
                                   config.sweep_min_points))


def preferred_order(grasps_W: GraspSet, n: int, config: PickConfig, avoid=()) -> np.ndarray:
    """Indices of the first n ranked grasps: those within `config.prefer_tilt_deg` of a straight-down approach and
    `config.prefer_width` first, then the others, then those near a grasp of `avoid` (world 4x4 poses of grasps
    that failed: within `avoid_failed_distance` and with approach and closing axes within
    `avoid_failed_angle_deg`, either jaw order); each group in rank order."""
    R, t = grasps_W.R[:n], grasps_W.t[:n]
    upright = R[:, 2, 0] <= -np.cos(np.deg2rad(config.prefer_tilt_deg))  # world z of the approach axis
    preferred = upright & (grasps_W.width[:n] <= config.prefer_width)
    near = np.zeros(len(R), dtype=bool)
    cos_limit = np.cos(np.deg2rad(config.avoid_failed_angle_deg))
    for X in avoid:
        X = np.asarray(X, dtype=float)
        close = np.linalg.norm(t - X[:3, 3], axis=1) <= config.avoid_failed_distance
        same_approach = R[:, :, 0] @ X[:3, 0] >= cos_limit
        same_closing = np.abs(R[:, :, 1] @ X[:3, 1]) >= cos_limit
        near |= close & same_approach & same_closing
    return np.argsort(2 * near + ~preferred, kind="stable")


def deeper_depths(grasps_W: GraspSet, config: PickConfig, extra: float | None = None) -> np.ndarray:
    """(K,) the grasps' depths grown by up to `extra` (default `config.extra_depth`): as far as keeps the
    fingertips `config.table_band` above the table top (z = 0), never less deep than detected."""
    extra = config.extra_depth if extra is None else extra
    a_z = grasps_W.R[:, 2, 0]  # world z of the approach axis
    tip_z = grasps_W.t[:, 2] + grasps_W.depth * a_z
    room = np.where(a_z < -1e-6, (tip_z - config.table_band) / np.maximum(-a_z, 1e-6), np.inf)
    return grasps_W.depth + np.clip(room, 0.0, extra)


# The gripper's housing in a grasp frame G (x approach, y closing, z height): its face lies this far behind the
# fingertips, and it spans |y| <= HOUSING_HALF[0], |z| <= HOUSING_HALF[1] (station/gripper_model.py).
HOUSING_FACE = gripper_model.FINGERTIP_DISTANCE - gripper_model.COUPLING_THICKNESS - gripper_model.HOUSING_SIZE[2]
HOUSING_HALF = (gripper_model.HOUSING_SIZE[1] / 2, gripper_model.HOUSING_SIZE[0] / 2)


def housing_depth_limit(points_W: np.ndarray, X_WG: np.ndarray, clearance: float) -> float:
    """The deepest grasp depth (m, grasp point to fingertips) at which the gripper's housing stays `clearance`
    behind every observed point (n, 3, world) across its face; inf when none is there."""
    p_G = (np.asarray(points_W, dtype=float).reshape(-1, 3) - X_WG[:3, 3]) @ X_WG[:3, :3]
    across = (np.abs(p_G[:, 1]) <= HOUSING_HALF[0]) & (np.abs(p_G[:, 2]) <= HOUSING_HALF[1])
    if not across.any():
        return np.inf
    return float(p_G[across, 0].min() + HOUSING_FACE - clearance)


def select_and_plan(grasps_W: GraspSet, q_now: np.ndarray, scene: PlanningScene, points_W: np.ndarray,
                    config: PickConfig, avoid=(), surface_W: np.ndarray | None = None) -> SelectionResult:
    """The first of the top `config.max_candidates` grasps, in `preferred_order` (upright ones first, those near a
    failed grasp of `avoid` last, each group in rank order), with reachable pre-grasp, grasp and lift poses, a
    collision-free pre-grasp in the planning scene, an approach and lift that sweep the gripper through no
    observed point, and an OMPL plan to the pre-grasp. The final approach is checked with the gripper boxes
    against the observed points rather than with the planning scene, whose voxels include the target itself.

    With `config.check_contact`, the top `config.contact_candidates` grasps are first screened by the pad contact
    test (planning/contact.py) on `surface_W` (the observed points with their occluded shadows, see
    `surface_points`; default: the observed points above the table), the top `max_candidates` of those that pass
    are ordered as above, and each is executed at a depth whose contact passes."""
    start = time.perf_counter()
    failures: dict[str, int] = {}

    def fail(reason: str) -> None:
        failures[reason] = failures.get(reason, 0) + 1

    n = min(config.max_candidates, len(grasps_W))
    points_W = np.asarray(points_W, dtype=float).reshape(-1, 3)
    points_above = points_W[points_W[:, 2] >= config.table_band]
    above_table = PointChecker(points_above)
    # The depths of each grasp's deeper variants, deepest first (each step `extra_depth_step` less): (steps, K).
    steps = np.arange(config.extra_depth, 1e-9, -config.extra_depth_step)
    deeper = np.array([deeper_depths(grasps_W, config, e) for e in steps]).reshape(len(steps), len(grasps_W))
    candidates_of = np.arange(len(grasps_W))
    refusal = None  # grasp index, depth -> "" when its pad contact passes, else the kind of failure
    surface = points_above if surface_W is None else np.asarray(surface_W, dtype=float).reshape(-1, 3)
    tree = cKDTree(surface) if len(surface) else None

    def contact_of(i: int, depth: float, turning: bool = True) -> ContactVerdict:
        return check_contacts(surface, grasps_W.X[i], float(grasps_W.width[i]), depth, config.contact, tree,
                              grip_force=config.grip_force if turning else None)

    if config.check_contact and len(grasps_W):
        # The screen tests the faces only; the turning test, which follows the held object, waits for the
        # candidates that come to it.
        def refusal(i: int, depth: float) -> str:
            verdict = contact_of(i, depth, turning=False)
            return "" if verdict.ok else verdict.reason.split(" (")[0]

        deepest = deeper[0] if len(deeper) else grasps_W.depth
        passing = []
        for i in range(min(config.contact_candidates, len(grasps_W))):
            why = refusal(i, float(deepest[i]))
            if why and (why := refusal(i, float(grasps_W.depth[i]))):
                fail(why)
            else:
                passing.append(i)
        candidates_of = np.asarray(passing, dtype=int)
    ranked = grasps_W.take(candidates_of)
    order = candidates_of[preferred_order(ranked, min(n, len(ranked)), config, avoid)]
    for tried, i in enumerate(order, start=1):
        X_WG = grasps_W.X[i]
        approach = X_WG[:3, 0]
        X_pre = _offset_along(X_WG, -config.pregrasp_distance * approach)
        X_lift = _offset_along(X_WG, np.array([0.0, 0.0, config.lift_height]))
        detected = float(grasps_W.depth[i])
        depths = []  # the distinct deeper depths the housing allows, deepest first, then the detected one
        candidates = deeper[:, i][deeper[:, i] > detected + 1e-4]
        if candidates.size:
            limit = housing_depth_limit(points_above, X_WG, config.housing_clearance)
            for d in candidates[candidates <= limit + 1e-6]:
                if all(abs(d - e) > 1e-4 for e in depths):
                    depths.append(float(d))
        depths.append(detected)
        grasp = grasps_W.take([i])
        depth, why, contact = None, "approach or lift sweeps the gripper through observed points", None
        for d in depths:
            if not _sweeps_clear(grasp, d, above_table, config):
                continue
            contact = contact_of(i, d)
            if refusal is not None and not contact.ok:
                why = contact.reason.split(" (")[0] + " at a depth whose approach is clear"
                continue
            depth = d
            break
        if depth is None:
            fail(why)
            continue
        # Each valid pre-grasp configuration in turn (closest first) with its grasp and lift: the arm moves
        # between them in straight joint-space segments, so its links are checked along those too (a far IK
        # branch can lay the forearm on the table on the way in).
        chain, why = None, "pre-grasp unreachable or in collision"
        for q_pre, flip in valid_configurations(X_pre, depth, q_now, scene.is_valid):
            ik_grasp = solve_grasp(X_WG @ flip, depth, q_pre, try_flipped=False)
            ik_lift = solve_grasp(X_lift @ flip, depth, q_pre, try_flipped=False) if ik_grasp.ok else ik_grasp
            if not (ik_grasp.ok and ik_lift.ok):
                why = "grasp or lift unreachable"
            elif np.max(np.abs(ik_grasp.q - q_pre)) > 1.0 or np.max(np.abs(ik_lift.q - ik_grasp.q)) > 1.0:
                why = "grasp or lift needs another arm configuration"
            elif not scene.arm_path_clear([q_pre, ik_grasp.q, ik_lift.q]):
                why = "the arm would touch the table, the bin or an observed point on the approach or lift"
            else:
                chain = (q_pre, flip, ik_grasp, ik_lift)
                break
        if chain is None:
            fail(why)
            continue
        q_pre, flip, ik_grasp, ik_lift = chain
        result = plan(q_now, [q_pre], scene.is_valid, scene.edge_valid, ur5e.Q_LOWER, ur5e.Q_UPPER,
                      config.planner)
        if not result.ok:
            fail(f"planning: {result.reason}")
            continue
        return SelectionResult(PickPlan(i, X_WG, float(grasps_W.width[i]), q_pre, ik_grasp.q, ik_lift.q,
                                        result.path, bool(flip[1, 1] < 0), depth, contact), "",
                               time.perf_counter() - start,
                               tried,
                               failures)
    reason = "no grasp found" if len(grasps_W) == 0 else (
        "no feasible grasp: " + ", ".join(f"{k} x{v}" for k, v in sorted(failures.items())))
    return SelectionResult(None, reason, time.perf_counter() - start, n, failures)


def held_object_points(points_W: np.ndarray, X_WG: np.ndarray, width: float, depth: float,
                       ) -> tuple[np.ndarray | None, float]:
    """The observed points (n, 3, world) of the object held by a grasp X_WG of opening `width` and `depth`, in the
    tool frame T at the grasp (None when there are none), and how far below the tool the object can reach once the
    tool points straight down (m, >= 0): the lowest of those points and of their shadows on the table (the object
    rested on the table, so none of it is below the table, and its unseen underside lies in the shadow of its seen
    top)."""
    X_WT = X_WG @ np.linalg.inv(gripper_model.X_TG(depth))
    near = np.linalg.norm(points_W - X_WG[:3, 3], axis=1) < width / 2 + 0.02
    pts = points_W[near & (points_W[:, 2] > 0.005)]
    if len(pts) == 0:
        return None, max(0.0, float(X_WT[2, 3]))
    in_T = (np.vstack([pts, pts * [1.0, 1.0, 0.0]]) - X_WT[:3, 3]) @ X_WT[:3, :3]
    z_down = in_T @ R_WT_DOWN.matrix()[2]  # the points' world height above the tool once it points down
    return in_T[:len(pts)], max(0.0, -float(z_down.min()))


@dataclass
class ExecutedGrasp:
    """The grasp an attempt executed, in the world frame: its pose X_WG (4 x 4, `flexlog.grasp` convention),
    width, height, the depth executed (`PickConfig.extra_depth`) and the depth the detector gave, and its score."""

    X_WG: np.ndarray
    width: float
    height: float
    depth: float
    detected_depth: float
    score: float

    @property
    def centre(self) -> np.ndarray:
        return np.asarray(self.X_WG)[:3, 3]

    def to_row(self) -> list[float]:
        """The 17-float GraspNet row (score, width, height, depth, R, t, object id -1), at the executed depth."""
        X = np.asarray(self.X_WG, dtype=float)
        return [self.score, self.width, self.height, self.depth, *X[:3, :3].ravel(), *X[:3, 3], -1.0]


@dataclass
class AttemptReport:
    """One pick attempt as the controller saw it: the grasp executed (None when none was chosen), the guidance
    target it answered ("" for scene-level guidance), the detection's reason and per-stage timings."""

    attempt: int
    outcome: str  # "released" (the object was carried to the bin and dropped) or "failed"
    reason: str = ""
    grasp: ExecutedGrasp | None = None
    target: str = ""  # the target-oriented guidance request (a click, box or mask), as text
    grasp_width_measured: float = float("nan")
    planning_time: float = 0.0
    detection_time: float = 0.0  # the detection's own "total"
    detection_reason: str = ""
    detection_timings: dict[str, float] = field(default_factory=dict)
    start_time: float = 0.0
    end_time: float = 0.0
    candidates_tried: int = 0
    contact: dict = field(default_factory=dict)  # the chosen grasp's pad contact test (ContactVerdict.summary)


@dataclass
class _Mode:
    """The controller's abstract state."""

    phase: str = "settle"
    phase_start: float = 0.0
    trajectory: PiecewisePolynomial | None = None
    trajectory_start: float = 0.0
    q_hold: np.ndarray = field(default_factory=lambda: np.array(UR5E_HOME))
    width_cmd: float = 0.085
    attempt: int = 0
    plan: PickPlan | None = None
    current: AttemptReport | None = None
    reports: list[AttemptReport] = field(default_factory=list)
    obstacles: np.ndarray | None = None
    points: np.ndarray | None = None
    failures_in_a_row: int = 0
    # World poses of the grasps that closed on nothing or slipped since the last object went into the bin.
    failed_grasps: tuple = ()


class PickAndPlaceController(LeafSystem):
    """Perceive, plan and execute pick-and-place attempts, one after the other.

    @system{PickAndPlaceController,
      @input_port{ur5e.state} (12: measured q, v),
      @input_port{gripper.state} (2: measured opening and its rate),
      @input_port{detection} (abstract flexlog.detection.Detection: ranked world-frame grasps, the reason when
        there is none, timings; `GraspDetectorSystem`'s output),
      @input_port{depth_image} (ImageDepth32F, for obstacles from the observed cloud),
      @input_port{X_WC} (abstract RigidTransform),
      @input_port{guidance} (optional abstract guidance request the detection answered: a target-oriented one is
        recorded as the attempt's target),
      @output_port{ur5e.position} (6), @output_port{gripper.position} (1), @output_port{gripper.force_limit} (1),
      @output_port{attempts} (abstract list[AttemptReport]), @output_port{done} (1: 1 when finished)}
    """

    def __init__(self, scenario: Scenario, intrinsics: Intrinsics, config: PickConfig | None = None,
                 period: float = 0.02):
        super().__init__()
        if not isinstance(scenario, Scenario):
            raise TypeError(f"PickAndPlaceController: scenario must be a station.scenario.Scenario, got "
                            f"{type(scenario).__name__}")
        if config is not None and not isinstance(config, PickConfig):
            raise TypeError(f"PickAndPlaceController: config must be a PickConfig, got {type(config).__name__}")
        if not (isinstance(period, int | float) and 0 < period <= 1.0):
            raise ValueError(f"PickAndPlaceController: period must be in (0, 1] s, got {period!r}")
        self._scenario = scenario
        self._intrinsics = check_intrinsics(intrinsics)
        self._config = config or PickConfig()
        self._q_home = np.asarray(scenario.robot.q0, dtype=float)
        self._arm_state = self.DeclareVectorInputPort("ur5e.state", 12)
        self._gripper_state = self.DeclareVectorInputPort("gripper.state", 2)
        self._detection = self.DeclareAbstractInputPort("detection", AbstractValue.Make(Detection(GraspSet.empty("W"))))
        self._depth = self.DeclareAbstractInputPort(
            "depth_image", Value(ImageDepth32F(intrinsics.width, intrinsics.height)))
        self._X_WC = self.DeclareAbstractInputPort("X_WC", Value(RigidTransform()))
        self._guidance = self.DeclareAbstractInputPort("guidance", AbstractValue.Make(Uniform()))
        self._mode = self.DeclareAbstractState(AbstractValue.Make(_Mode(q_hold=self._q_home.copy())))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._Update)
        self.DeclareVectorOutputPort("ur5e.position", 6, self._CalcArm, prerequisites_of_calc={
            self.abstract_state_ticket(self._mode), self.time_ticket()})
        self.DeclareVectorOutputPort("gripper.position", 1, self._CalcGripper,
                                     prerequisites_of_calc={self.abstract_state_ticket(self._mode)})
        self.DeclareVectorOutputPort("gripper.force_limit", 1,
                                     lambda context, out: out.SetFromVector([self._config.grip_force]),
                                     prerequisites_of_calc={self.nothing_ticket()})
        self.DeclareAbstractOutputPort("attempts", lambda: AbstractValue.Make([]), self._CalcAttempts,
                                       prerequisites_of_calc={self.abstract_state_ticket(self._mode)})
        self.DeclareVectorOutputPort("done", 1, self._CalcDone,
                                     prerequisites_of_calc={self.abstract_state_ticket(self._mode)})

    # ---- outputs ------------------------------------------------------------------------------------------
    def _CalcArm(self, context, output):
        mode: _Mode = context.get_abstract_state(self._mode).get_value()
        if mode.trajectory is not None:
            t = min(max(context.get_time() - mode.trajectory_start, 0.0), mode.trajectory.end_time())
            output.SetFromVector(mode.trajectory.value(t).ravel())
        else:
            output.SetFromVector(mode.q_hold)

    def _CalcGripper(self, context, output):
        output.SetFromVector([context.get_abstract_state(self._mode).get_value().width_cmd])

    def _CalcAttempts(self, context, output):
        output.set_value(list(context.get_abstract_state(self._mode).get_value().reports))

    def _CalcDone(self, context, output):
        output.SetFromVector([1.0 if context.get_abstract_state(self._mode).get_value().phase == "done" else 0.0])

    # ---- the state machine ---------------------------------------------------------------------------------
    def _Update(self, context, state):
        mode: _Mode = dataclasses.replace(context.get_abstract_state(self._mode).get_value())
        mode.reports = list(mode.reports)
        t = context.get_time()
        width = float(self._gripper_state.Eval(context)[0])
        elapsed = t - mode.phase_start
        cfg = self._config

        def start(phase: str, trajectory: PiecewisePolynomial | None = None) -> None:
            mode.phase, mode.phase_start = phase, t
            if trajectory is not None:
                mode.trajectory, mode.trajectory_start = trajectory, t
                mode.q_hold = trajectory.value(trajectory.end_time()).ravel()

        def trajectory_done() -> bool:
            return mode.trajectory is None or t - mode.trajectory_start >= mode.trajectory.end_time() + 0.1

        def finish(outcome: str, reason: str = "") -> None:
            report = mode.current or AttemptReport(attempt=mode.attempt)
            report.outcome, report.reason, report.end_time = outcome, reason, t
            mode.reports.append(report)
            if outcome == "released":
                mode.failed_grasps = ()
            elif mode.plan is not None and reason.startswith(("empty grasp", "grasp slipped")):
                mode.failed_grasps = mode.failed_grasps + (mode.plan.X_WG,)
            mode.current, mode.plan = None, None
            mode.failures_in_a_row = 0 if outcome == "released" else mode.failures_in_a_row + 1
            mode.attempt += 1

        def go_home_then(next_phase: str) -> None:
            traj = self._plan_in(self._scene(mode.obstacles), q_cmd(), self._q_home)
            start(next_phase, traj if traj is not None else self._straight(q_cmd(), self._q_home))

        def q_cmd() -> np.ndarray:
            return np.asarray(mode.q_hold, dtype=float)

        phase = mode.phase
        if phase == "settle":
            if elapsed >= cfg.settle_time:
                start("perceive")
        elif phase == "perceive":
            if mode.attempt >= cfg.max_attempts:
                start("done")
            else:
                self._perceive_and_plan(context, mode, q_cmd(), t)
                if mode.plan is None:
                    finish("failed", mode.current.reason if mode.current else "no grasp found")
                    start("settle")
                else:
                    approach = self._straight_segments([mode.plan.q_pre, mode.plan.q_grasp], cfg.approach_speed)
                    to_pre = retime(mode.plan.path_to_pre, cfg.timing)
                    start("approach", _concatenate([to_pre.trajectory, approach]))
        elif phase == "approach":
            if trajectory_done():
                mode.width_cmd = cfg.close_width
                start("close")
        elif phase == "close":
            if elapsed >= cfg.close_time:
                mode.current.grasp_width_measured = width
                if width < cfg.empty_width:
                    mode.width_cmd = cfg.open_width
                    finish("failed", "empty grasp: the jaws closed on nothing")
                    go_home_then("return")
                else:
                    start("lift", self._straight_segments([mode.plan.q_grasp, mode.plan.q_lift], cfg.approach_speed))
        elif phase == "lift":
            if trajectory_done():
                if width < cfg.empty_width:
                    mode.width_cmd = cfg.open_width
                    finish("failed", "grasp slipped while lifting")
                    go_home_then("return")
                else:
                    attached, below = held_object_points(
                        mode.points, mode.plan.X_WG, mode.plan.width, mode.plan.depth)
                    # The object now travels with the gripper: its old voxels are not obstacles any more.
                    without_target = obstacle_boxes(mode.points, cfg.collision, ignore_near=[
                        (mode.plan.X_WG[:3, 3], mode.plan.width / 2 + 0.03)])
                    traj = self._plan_carry(q_cmd(), below, without_target, attached)
                    if traj is None:
                        mode.width_cmd = cfg.open_width
                        finish("failed", "carry to the bin: no collision-free plan")
                        go_home_then("return")
                    else:
                        start("carry", traj)
        elif phase == "carry":
            if trajectory_done():
                mode.width_cmd = cfg.open_width
                start("release")
        elif phase == "release":
            if width >= cfg.open_width - 0.005 or elapsed >= cfg.open_time:
                start("let_go")
        elif phase == "let_go":
            if elapsed >= cfg.release_dwell:
                q_up = self._raised(q_cmd(), cfg.retreat_height)
                start("retreat", None if q_up is None else self._straight(q_cmd(), q_up))
        elif phase == "retreat":
            if trajectory_done():
                finish("released")
                go_home_then("return")
        elif phase == "return":
            if trajectory_done():
                mode.width_cmd = cfg.open_width
                start("settle")
        state.get_mutable_abstract_state(self._mode).set_value(mode)

    # ---- helpers -------------------------------------------------------------------------------------------
    def _perceive_and_plan(self, context, mode: _Mode, q_now: np.ndarray, t: float) -> None:
        cfg = self._config
        detection: Detection = self._detection.Eval(context)  # evaluating runs the detector (cached per input)
        if not isinstance(detection, Detection):
            raise TypeError(f"PickAndPlaceController: input port 'detection' must hold a flexlog.detection.Detection, "
                            f"got {type(detection).__name__}")
        grasps = detection.grasps
        if grasps.frame != "W":
            raise ValueError(f"PickAndPlaceController: input port 'detection' must hold world-frame grasps, got "
                             f"frame {grasps.frame!r}")
        guidance: GuidanceRequest | None = self._guidance.Eval(context) if self._guidance.HasValue(context) else None
        image = self._depth.Eval(context)
        k = self._intrinsics
        if (image.width(), image.height()) != (k.width, k.height):
            raise DepthError(f"PickAndPlaceController: input port 'depth_image' is {image.width()} x "
                             f"{image.height()} but the controller's intrinsics are for {k.width} x {k.height}")
        depth = np.array(image.data, copy=False)[:, :, 0]
        X_WC = self._X_WC.Eval(context).GetAsMatrix4()
        for port, check in (("depth_image", lambda: check_depth(depth, k)), ("X_WC", lambda: check_pose(X_WC)),
                            ("guidance", lambda: check_guidance(guidance))):
            try:
                check()
            except ValueError as e:
                raise type(e)(f"PickAndPlaceController: input port '{port}': {e}") from e
        points_W = points_from_depth(depth, self._intrinsics, X_WC)
        obstacles = obstacle_boxes(points_W, cfg.collision)
        mode.points, mode.obstacles = points_W, obstacles
        scene = PlanningScene.build(self._scenario, obstacles, cfg.collision.voxel, config=cfg.collision)
        surface = (surface_points(points_W, depth, self._intrinsics.K, X_WC, above=cfg.table_band)
                   if cfg.check_contact else None)
        selection = select_and_plan(grasps, q_now, scene, points_W, cfg, avoid=mode.failed_grasps,
                                    surface_W=surface)
        reason = selection.reason
        if len(grasps) == 0 and detection.reason:
            reason = f"{reason}: {detection.reason}"
        mode.current = AttemptReport(
            attempt=mode.attempt, outcome="", reason=reason,
            target=repr(guidance) if isinstance(guidance, TARGETED) else "",
            planning_time=selection.planning_time, detection_time=float(detection.timings.get("total", 0.0)),
            detection_reason=detection.reason, detection_timings=dict(detection.timings), start_time=t,
            candidates_tried=selection.tried)
        mode.plan = selection.plan
        if selection.plan is not None:
            i = selection.plan.grasp_index
            mode.current.grasp = ExecutedGrasp(
                np.array(grasps.X[i]), float(grasps.width[i]), float(grasps.height[i]), float(selection.plan.depth),
                float(grasps.depth[i]), float(grasps.score[i]))
            if selection.plan.contact is not None:
                mode.current.contact = selection.plan.contact.summary()

    def _plan_carry(self, q_from: np.ndarray, below: float, obstacles: np.ndarray, attached):
        """The timed carry from q_from to the drop over the bin (see `PickConfig.drop_height_for`), or None. Of the
        drop pose's IK solutions the closest collision-free one is the goal (the closest of all can lay the arm in
        the bin at a low drop); when there is none or no plan reaches it, the highest drop (`drop_height`) is tried."""
        cfg = self._config
        scene = self._scene(obstacles, attached)
        for height in dict.fromkeys([cfg.drop_height_for(below), cfg.drop_height]):
            X_WT = np.eye(4)
            X_WT[:3, :3] = R_WT_DOWN.matrix()
            X_WT[:3, 3] = X_WBIN.translation() + np.array([0.0, 0.0, height])
            ik = solve_tool_pose(X_WT, q_from)
            q_drop = next((q for q in (ik.solutions if ik.ok else []) if scene.is_valid(q)), None)
            if q_drop is not None and (traj := self._plan_in(scene, q_from, q_drop, cfg.carry_speed_factor)):
                return traj
        return None

    def _raised(self, q: np.ndarray, height: float):
        """The configuration with the tool `height` m straight above where it is at q (same orientation), or None
        when there is none (or height is 0)."""
        if height <= 0.0:
            return None
        X_WT = ur5e.fk_dh(q) @ gripper_model.X_FT()  # the station's robot base is the world frame
        X_WT[2, 3] += height
        result = solve_tool_pose(X_WT, q)
        return result.q if result.ok and np.max(np.abs(result.q - q)) < 1.0 else None

    def _scene(self, obstacles, attached=None) -> PlanningScene:
        cfg = self._config
        return PlanningScene.build(self._scenario, obstacles if obstacles is not None else np.zeros((0, 3)),
                                   cfg.collision.voxel, attached=(attached, 0.01) if attached is not None else None,
                                   config=cfg.collision)

    def _plan_in(self, scene: PlanningScene, q_from, q_to, speed_factor: float | None = None):
        cfg = self._config
        result = plan(q_from, [q_to], scene.is_valid, scene.edge_valid, ur5e.Q_LOWER, ur5e.Q_UPPER, cfg.planner)
        if not result.ok:
            return None
        timing = cfg.timing if speed_factor is None else dataclasses.replace(
            cfg.timing, speed_factor=min(speed_factor, cfg.timing.speed_factor))
        timed = retime(result.path, timing)
        return timed.trajectory if timed.ok else None

    def _straight(self, q_from, q_to):
        return self._straight_segments([q_from, q_to], self._config.timing.speed_factor)

    def _straight_segments(self, waypoints, speed_factor):
        timed = retime(np.asarray(waypoints), dataclasses.replace(self._config.timing, speed_factor=speed_factor))
        return timed.trajectory if timed.ok else hold(waypoints[-1], 0.1)


def _concatenate(trajectories: list[PiecewisePolynomial]) -> PiecewisePolynomial:
    """Plays the trajectories one after the other (each starts where the previous ended)."""
    out = None
    for traj in trajectories:
        if traj is None:
            continue
        piece = copy.deepcopy(traj)
        if out is None:
            out = piece
            continue
        piece.shiftRight(out.end_time() - piece.start_time())
        out.ConcatenateInTime(piece)
    return out
