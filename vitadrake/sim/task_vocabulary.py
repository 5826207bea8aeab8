"""The words a scenario's task section may use: the scripted tasks' parameters with their defaults, and
the grasp families. Kept apart from the task scripts (vitadrake.sim.tasks) and the grasp planner
(vitadrake.sim.grasps), which need the robots' plant code, so that checking a scenario
(vitadrake.scenario.validate_scenario) needs neither, and imports nothing that imports it back."""

from __future__ import annotations

from typing import Sequence

import numpy as np

# The grasp families, in their rank order (vitadrake.sim.grasps, whose docstring says what each is).
GRASP_FAMILIES = ("top_pinch", "tilted_pinch", "edge_pinch", "power_wrap", "hole_pinch", "side_pinch")


def check_families(families: Sequence[str], field: str = "task.grasp") -> tuple:
    """``families`` as a tuple, each one of ``GRASP_FAMILIES`` (ValueError naming ``field`` otherwise)."""
    families = tuple(families)
    for name in families:
        if name not in GRASP_FAMILIES:
            raise ValueError(f"scenario field '{field}': {name!r} is not a grasp family; known: "
                             f"auto, {', '.join(GRASP_FAMILIES)}")
    return families


# The grasp's own numbers, settable per task in the scenario (defaults: GraspParams).
GRASP_PARAMETERS = {"finger_close_rad": 1.2, "thumb_flex_rad": 0.5, "thumb_rotation_rad": -1.6, "clearance_m": 0.0,
                    "center_x_m": -0.015, "near_side_z_m": 0.079, "wrap_close_rad": 1.7}
TASK_PARAMETERS = {
    "grasp": {"approach_s": 2.5, "close_s": 1.0, **GRASP_PARAMETERS},
    "pick": {"approach_s": 2.5, "close_s": 1.0, "lift_height_m": 0.18, "lift_s": 1.5, "carry_m": 0.15,
             "carry_s": 1.5, "return_s": 0.0, "return_turn_deg": 0.0, "min_lift_m": 0.15, **GRASP_PARAMETERS},
    "handover": {"approach_s": 2.5, "close_s": 1.0, "lift_s": 1.5, "meet_height_m": 0.30, "meet_forward_m": 0.45,
                 "taker_clearance_m": 0.01, "stage_back_m": 0.12, "release_s": 0.7, "withdraw_s": 1.0, "withdraw_m": 0.10,
                 "min_height_m": 0.10, **GRASP_PARAMETERS},
    "static": {},
}
# Lengths that cannot be negative: the heights the task reaches and checks, and how far the hands back off.
NON_NEGATIVE_PARAMETERS = ("lift_height_m", "min_lift_m", "meet_height_m", "min_height_m", "stage_back_m",
                           "withdraw_m")


def task_parameters(task) -> dict:
    """The task's parameters: its defaults overridden by ``task.parameters`` (unknown names: ValueError
    naming the field and listing the known ones)."""
    if task.name not in TASK_PARAMETERS:
        raise ValueError(f"scenario field 'task.name': {task.name!r} has no script; scripted tasks: "
                         f"{', '.join(TASK_PARAMETERS)}")
    known = TASK_PARAMETERS[task.name]
    out = dict(known)
    for key, value in task.parameters.items():
        field = f"scenario field 'task.parameters.{key}'"
        if key not in known:
            raise ValueError(f"{field}: unknown to the {task.name} task; known: {', '.join(known) or 'none'}")
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{field}: expected a number, got {value!r}") from None
        if not np.isfinite(number):
            raise ValueError(f"{field}: must be finite, got {number}")
        # Durations: a phase of zero or negative length would jump the arm (or run the script backwards);
        # return_s 0 is the off switch. Heights and distances the task checks against are >= 0.
        if key.endswith("_s") and not (number >= 0 if key == "return_s" else number > 0):
            raise ValueError(f"{field}: a duration must be {'>= 0 (0: off)' if key == 'return_s' else '> 0'} s, "
                             f"got {number}")
        if key in NON_NEGATIVE_PARAMETERS and number < 0:
            raise ValueError(f"{field}: must be >= 0 m, got {number}")
        # A turn beyond a half turn is the same turn the other way round; the return's slerp takes the short way.
        if key == "return_turn_deg" and not -180.0 < number < 180.0:
            raise ValueError(f"{field}: must be between -180 and 180 degrees (exclusive), got {number}")
        out[key] = number
    return out
