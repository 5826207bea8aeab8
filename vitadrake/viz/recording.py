"""A Meshcat recording of a run, the same way for every runner (simulate, run, replay), opening framed
on the workspace."""

import numpy as np


def start_recording(meshcat, period_s: float) -> None:
    """Records every frame (``period_s`` apart) while still drawing live."""
    meshcat.StartRecording(frames_per_second=1.0 / period_s, set_visualizations_while_recording=True)


def finish_recording(meshcat) -> str:
    """Stops the recording, publishes it to the live page and returns it as a self-contained HTML page
    (``Meshcat.StaticHtml``, what ``recording.html`` holds)."""
    meshcat.StopRecording()
    meshcat.PublishRecording()
    return meshcat.StaticHtml()


# The Meshcat camera's vertical field of view (three.js default of meshcat), rad.
_FIELD_OF_VIEW_RAD = np.radians(75.0)
# Where the camera looks from: from the far side of the work from the robot (so the arm is behind
# the hand, not in front of it), turned this far about the vertical and this high.
_VIEW_AZIMUTH_RAD = np.radians(35.0)
_VIEW_ELEVATION_RAD = np.radians(35.0)


def frame_workspace(meshcat, points_W, robot_base_W=(0.0, 0.0, 0.0), min_radius_m: float = 0.1,
                    margin: float = 1.0) -> None:
    """Points Meshcat's camera (and so a recording's opening view) at the sphere around ``points_W``
    (N x 3: e.g. where the object and the hand go), from the side away from ``robot_base_W`` and
    close enough that the sphere fills the view. (Meshcat's default view shows the whole floor with
    the robot a few pixels tall.)"""
    p = np.asarray(points_W, dtype=float).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) == 0:
        return
    lo, hi = p.min(axis=0), p.max(axis=0)
    center = 0.5 * (lo + hi)
    radius = max(min_radius_m, 0.5 * float(np.linalg.norm(hi - lo))) * margin
    distance = radius / np.sin(0.5 * _FIELD_OF_VIEW_RAD)
    away = center[:2] - np.asarray(robot_base_W, dtype=float)[:2]
    heading = np.arctan2(away[1], away[0]) + _VIEW_AZIMUTH_RAD if np.linalg.norm(away) > 1e-6 else 0.0
    direction = np.array([np.cos(heading) * np.cos(_VIEW_ELEVATION_RAD),
                          np.sin(heading) * np.cos(_VIEW_ELEVATION_RAD), np.sin(_VIEW_ELEVATION_RAD)])
    meshcat.SetCameraPose(center + distance * direction, center)


def workspace_points(X_WO_initial, center_O, waypoints=(), robot: str | None = None, t_from: float = 0.0):
    """The points ``frame_workspace`` frames for a task: where the object's centre goes. It stands at
    ``X_WO_initial`` and, when the plan's ``waypoints`` are given, rides with the hand of ``robot``
    from its waypoint at ``t_from`` (the grasp) on."""
    c_W = X_WO_initial @ np.asarray(center_O, dtype=float)
    points = [c_W]
    held = [w for w in waypoints if w.t >= t_from - 1e-9 and robot in w.X_WH]
    if held:
        X_HW = held[0].X_WH[robot].inverse()
        points += [(w.X_WH[robot] @ X_HW) @ c_W for w in held]
    return np.array(points)


def frame_where_the_object_starts(meshcat, scenario, object_model) -> None:
    """``frame_workspace`` for a session, which has no plan (``vitadrake run`` and ``replay``): where the
    tracked object starts, with room for the hand around it, seen from the side away from the robot."""
    frame_workspace(meshcat, [scenario.objects[0].X_WO_initial.Mean() @ object_model.center_O],
                    scenario.robots[0].X_WB.Mean().translation(), min_radius_m=0.15)
