"""The referee of the trials: pure functions from the scene's ground truth (object positions before and after an
attempt) and the controller's report to an outcome, and from the scene's state to the reason it stops. It never
touches the simulator; the scene loop (`experiments.trials.scene`) hands it what it needs.

States: object name -> "bin", "table" or "off" (fell off the table), from `classify` of its world position.
"""

import numpy as np

from station.environment import BIN_INNER, TABLE_CENTRE_XY, TABLE_HALF_XY, X_WBIN


def classify(p_W: np.ndarray) -> str:
    """'bin', 'table' or 'off' (fell off the table) for an object position."""
    c = X_WBIN.translation()
    if abs(p_W[0] - c[0]) < BIN_INNER[0] / 2 + 0.01 and abs(p_W[1] - c[1]) < BIN_INNER[1] / 2 + 0.01 and \
            -0.02 < p_W[2] < BIN_INNER[2] + 0.05:
        return "bin"
    on = (abs(p_W[0] - TABLE_CENTRE_XY[0]) < TABLE_HALF_XY[0] and abs(p_W[1] - TABLE_CENTRE_XY[1]) < TABLE_HALF_XY[1]
          and p_W[2] > -0.03)
    return "table" if on else "off"


def states_of(positions: dict[str, np.ndarray]) -> dict[str, str]:
    return {n: classify(p) for n, p in positions.items()}


def reachable_in(scenario):
    """The test of an object position for being in play: on the table and inside the robot's workspace (the
    detector's box, `experiments.pipeline.station_workspace`). The scripted user clicks only such objects, and a
    scene ends when none is left on the table ("nothing left in the workspace"). An object dropped or pushed beside
    the bin, or rolled beyond the camera's view, stays on the table, so its scene is not cleared, but nobody asks the
    robot for it."""
    from experiments.pipeline import station_workspace

    box = np.asarray(station_workspace(scenario)).reshape(3, 2)

    def reachable(p_W: np.ndarray) -> bool:
        return classify(p_W) == "table" and bool(np.all((box[:, 0] <= p_W) & (p_W <= box[:, 1])))

    return reachable


def judge(report, before: dict, after: dict, positions: dict, target: str | None) -> tuple[str, str, str | None]:
    """(outcome 'success' / 'failure', reason, the object the grasp was on) of one controller report
    (`planning.pick.AttemptReport`). before / after: object states; positions: name -> position before the
    attempt; target: the object the user asked for (Click-and-Grasp), else None."""
    grasped = None
    if report.grasp is not None and positions:
        centre = report.grasp.centre
        grasped = min(positions, key=lambda n: float(np.linalg.norm(positions[n] - centre)))
    if report.outcome != "released":
        return "failure", report.reason or "failed", grasped
    new_in_bin = [n for n in after if after[n] == "bin" and before.get(n) != "bin"]
    if target is not None:
        if target in new_in_bin:
            return "success", "", target
        if new_in_bin:
            return "failure", "wrong object", new_in_bin[0]
        return "failure", "object dropped outside the bin", grasped
    if new_in_bin:
        return "success", "", new_in_bin[0] if grasped not in new_in_bin else grasped
    return "failure", "object dropped outside the bin", grasped


def knocked_off(before: dict, after: dict) -> list[str]:
    """The objects that left the table during the attempt."""
    return sorted(n for n in after if after[n] == "off" and before.get(n) != "off")


def nothing_in_workspace(states: dict[str, str], positions: dict[str, np.ndarray], reachable) -> str:
    """The stop reason of a scene whose objects left on the table all lie outside the workspace (`reachable`, from
    `reachable_in`), or "" when one is inside it or none is left. The robot is charged no attempt for them (its
    detector would rightly find nothing); they leave the scene uncleared."""
    left = [n for n, s in states.items() if s == "table"]
    if not left or any(reachable(positions[n]) for n in left):
        return ""
    return f"nothing left in the workspace ({len(left)} object{'s' * (len(left) != 1)} on the table outside it)"


def nothing_to_click(click, judged: int, states: dict[str, str]) -> str:
    """The stop reason of a Click-and-Grasp scene whose scripted user, asked for the next attempt (number `judged`),
    saw no object left to click (`ClickState.label` -1), or "" when it clicked one or has not been asked yet. The
    scene then ends without charging the robot an attempt it was given no target for."""
    if click.attempt != judged or click.label >= 0:
        return ""
    left = sum(s == "table" for s in states.values())
    return f"nothing left to click ({left} object{'s' * (left != 1)} on the table, none visible inside the workspace)"


def stop_after_attempt(states: dict[str, str], positions: dict[str, np.ndarray], reachable, failures_in_a_row: int,
                       judged: int, max_failures_in_a_row: int, max_attempts: int) -> str:
    """Why the scene stops after its latest judged attempt, or "": the table cleared, nothing left in the
    workspace, too many failures in a row, or the attempt limit."""
    if not any(s == "table" for s in states.values()):
        return "table cleared"
    if out_of_reach := nothing_in_workspace(states, positions, reachable):
        return out_of_reach
    if failures_in_a_row >= max_failures_in_a_row:
        return f"{failures_in_a_row} failures in a row"
    if judged >= max_attempts:
        return f"attempt limit ({max_attempts})"
    return ""
