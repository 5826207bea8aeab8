"""One episode: a scenario's station simulated end to end, its metrics, and the files ``vitadrake
simulate`` writes.

``run_episode(scenario, output_dir)`` builds the station (vitadrake.station), records the run in
Meshcat, simulates ``duration_s`` with a progress line, then computes from the per-frame log:

- ``visual`` / ``refined``: ADD-S AUC, ADD AUC (percent, thresholds 0..0.1 m) and mean position error
  (m) of the backbone's pose and of the estimator's output against the ground truth, over the frames
  that have a pose (a frame without one counts as an infinite error);
- ``task_success``: whether the object ended where the task says (see vitadrake.sim.tasks), with
  the numbers behind it, the deepest robot-object penetration seen (sampled every 5 plant steps), and
  ``reason``: why it failed, in words (None on success). A task whose arm motion could not be planned
  (``TaskPlan.failure``) is simulated with the robots at home and fails with check ``planned``; a System
  that raises mid-run ends the simulation there and fails it with check ``simulated``. Either way every
  file below is written;
- ``timing_ms``: per stage (the estimator's ``tactile``, ``feasibility``, ``refinement`` (refined frames
  only) and their per-frame ``total``; the ``backbone``'s update, which in simulation includes rendering
  the images it reads), median and 90th percentile over frames, ms;
- ``real_time_factor``: simulated over wall time of the simulation loop (building excluded);
- ``profile``: where that wall time went (:func:`profile_block`, ``PROFILE_BUCKETS``; always collected,
  printed by ``vitadrake simulate --profile``): Python-level timers around the Python systems (render,
  depth noise, backbone, estimator, taxels, logs, Meshcat view), ``plant_step`` the rest by difference.

Files in ``output_dir`` (written through a temporary name and renamed, so a crash never leaves half a
file): ``metrics.json``, ``trajectory.npz`` (per frame: ``time``, ``X_true``, ``X_visual``,
``X_refined`` as N x 4 x 4, ``feasible``, ``contact_ok``, ``penetration_ok``, ``kinematic_ok``,
``refined``, ``active_taxels``, ``backbone_state`` (an index into BACKBONE_STATES), ``pose_source``
(an index into ``pose_source_names``, vitadrake.estimation.types.POSE_SOURCES), ``constrained_directions``
(0..6), ``touch_sigma_min`` and ``visual_carried``, whether the visual pose was carried to its frame
by the hand that holds the object, vitadrake.estimation.visual_latency), ``recording.html`` (Meshcat's ``StaticHtml``, opening framed on the
workspace). metrics.json also counts the frames per pose source (``pose_sources``) and those whose
visual pose was carried to its frame (``visual_carried_frames``), and sums up how
well touch determined the pose (``touch``). With ``estimator.tactile_period_s`` set it also has
``tactile_rate`` (:func:`tactile_rate_metrics`): PE at every tactile step of the tactile-rate pose
against holding the last camera frame's pose, the carry's speed, and the step's wall and CPU time.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
from pydrake.systems.analysis import Simulator

from vitadrake.estimation.types import POSE_SOURCES
from vitadrake.eval.metrics import add_error, adds_errors, auc, position_error
from vitadrake.profiling import Profile
from vitadrake.estimation.tactile_rate import TICK_SOURCES
from vitadrake.station import EpisodeMonitor, STAGES, TactileRateMonitor, build_station, pose_from_vector
from vitadrake.user_errors import SIGTERM_INTERRUPT
from vitadrake.viz.recording import finish_recording, frame_workspace, start_recording, workspace_points

FIELD = {name: i for i, name in enumerate(EpisodeMonitor.FIELDS)}
TACTILE_FIELD = {name: i for i, name in enumerate(TactileRateMonitor.FIELDS)}
# The bar for physical contacts: robot-object penetration under 2 mm at every (sampled) step.
MAX_PENETRATION_M = 0.002
HELD_MAX_DISTANCE_M = 0.005     # the object counts as held when it touches (or is within this of) the hand
FELL_OFF_TABLE_M = 0.05         # its lowest point this far below the table's top: it has fallen off the table
DROP_M = 0.03                   # raised this far, then this far below the highest: it fell (``fall``)


def _poses(rows: np.ndarray, prefix: str) -> list:
    start = FIELD[f"{prefix}_0"]
    return [pose_from_vector(r[start:start + 12]) for r in rows]


def _matrices(poses) -> np.ndarray:
    return np.array([X.GetAsMatrix4() for X in poses]) if poses else np.zeros((0, 4, 4))


def pose_metrics(points_O: np.ndarray, estimates, truths) -> dict:
    adds = adds_errors(points_O, estimates, truths)
    add = [add_error(points_O, X, X_gt) for X, X_gt in zip(estimates, truths)]
    pe = [position_error(X, X_gt) for X, X_gt in zip(estimates, truths)]
    finite = [e for e in pe if np.isfinite(e)]
    return {"add_s_auc": auc(adds), "add_auc": auc(add), "pe_mean_m": float(np.mean(finite)) if finite else None,
            "frames_with_pose": len(finite)}


def print_progress(t: float, duration: float, started: float, stream=None, doing: str = "simulating",
                   of: str = "s sim") -> None:
    """The live progress line of a run ``t`` of ``duration`` s in (``started``: its perf_counter), e.g.
    ``simulating [###   ]  2.40/8.00 s sim,   3.1 s wall``; ``vitadrake replay`` is ``replaying`` ``s of
    session``."""
    stream = sys.stderr if stream is None else stream   # looked up now: a default would pin import time's
    done = min(1.0, t / duration) if duration > 0 else 1.0
    bar = "#" * int(30 * done)
    elapsed = time.perf_counter() - started
    stream.write(f"\r{doing} [{bar:<30}] {t:5.2f}/{duration:.2f} {of}, {elapsed:5.1f} s wall")
    stream.flush()


def _hand_distance(station, context, robot_name: str) -> float:
    """The distance from the first object to the named robot's hand now (negative: penetrating;
    inf: farther than HELD_MAX_DISTANCE_M)."""
    scene = station.scene
    plant = scene.plant
    robot = next(r for r in scene.robots if r.name == robot_name)
    hand_bodies = {int(b) for b in plant.GetBodyIndices(robot.hand_instance)}
    obj = int(scene.objects[0].body.index())
    query = scene.scene_graph.get_query_output_port().Eval(scene.scene_graph.GetMyContextFromRoot(context))
    inspector = query.inspector()
    closest = np.inf
    for pair in query.ComputeSignedDistancePairwiseClosestPoints(HELD_MAX_DISTANCE_M):
        bodies = {int(plant.GetBodyFromFrameId(inspector.GetFrameId(g)).index()) for g in (pair.id_A, pair.id_B)}
        if obj in bodies and bodies & hand_bodies:
            closest = min(closest, pair.distance)
    return float(closest)


def fall(rows: np.ndarray, times: np.ndarray, z_initial: float, phases=()) -> Optional[dict]:
    """Where the object, raised, came down again: None unless it rose at least ``DROP_M`` above where it
    started at some frame and ended at least ``DROP_M`` below the highest it rose. Else ``highest_m``
    (above its start) and ``highest_t_s``, ``fell_t_s`` (the first frame after that at least ``DROP_M``
    lower) and ``phase`` (the task's phase then, see ``TaskPlan.phases``)."""
    if len(rows) == 0:
        return None
    z = rows[:, FIELD["X_true_0"] + 11] - z_initial      # the translation's z (pose_from_vector's layout)
    top = int(np.nanargmax(z))
    if not (z[top] >= DROP_M and z[top] - z[-1] >= DROP_M):
        return None
    below = np.nonzero(z[top:] <= z[top] - DROP_M)[0]
    t_fell = float(times[top + below[0]])
    phase = next((name for name, t0, t1 in phases if t0 - 1e-9 <= t_fell <= t1 + 1e-9), "hold")
    return {"highest_m": float(z[top]), "highest_t_s": float(times[top]), "fell_t_s": t_fell, "phase": phase}


def task_outcome(station, context, rows: np.ndarray, penetration_rows: np.ndarray,
                 penetration_times: Optional[np.ndarray] = None, stopped: Optional[str] = None,
                 times: Optional[np.ndarray] = None) -> dict:
    """Whether the run did what its task says (see vitadrake.sim.tasks), the numbers behind it, and
    ``reason``: why it failed, in words (None on success). ``stopped``: why the simulation ended early.
    ``times``: the rows' sample times, with which a failed task says where a raised object fell
    (``fall``)."""
    expectation = station.plan.expectation
    X_initial = station.scene.objects[0].X_WO_initial
    X_last = pose_from_vector(rows[-1, FIELD["X_true_0"]:FIELD["X_true_0"] + 12]) if len(rows) else X_initial
    lift = float(X_last.translation()[2] - X_initial.translation()[2])
    fell = (fall(rows, times, float(X_initial.translation()[2]), station.plan.phases)
            if times is not None and len(times) == len(rows) else None)
    # Off the table: its lowest point ended below the table's top (the simulated world has no floor).
    lowest = float(np.min(X_last.multiply(np.asarray(station.object_model.mesh.vertices).T)[2]))
    off_table = bool(lowest < station.scene.table_top_z - FELL_OFF_TABLE_M)
    motion = float(np.linalg.norm(X_last.translation() - X_initial.translation()))
    distance = _hand_distance(station, context, expectation["robot"])
    held = bool(distance <= HELD_MAX_DISTANCE_M)
    # penetration_rows: the penetration log's samples (one column), taken between frames too.
    depths = penetration_rows[:, 0] if len(penetration_rows) else np.zeros(1)
    max_pen = float(np.nanmax(depths))
    when = (float(penetration_times[int(np.nanargmax(depths))])
            if penetration_times is not None and len(penetration_rows) else None)
    checks = {}
    if station.plan.failure is not None:
        checks["planned"] = False
    if stopped is not None:
        checks["simulated"] = False
    if "max_motion_m" in expectation:
        checks["object_still"] = motion <= expectation["max_motion_m"]
    if expectation.get("held"):
        checks["held"] = held
    if "released_by" in expectation:
        checks["released"] = _hand_distance(station, context, expectation["released_by"]) > HELD_MAX_DISTANCE_M
    if "min_lift_m" in expectation:
        checks["lifted"] = lift >= expectation["min_lift_m"]
    if "min_height_m" in expectation:
        checks["off_table"] = lift >= expectation["min_height_m"]
    success = bool(all(checks.values()))
    return {"task": expectation["task"], "robot": expectation["robot"], "success": success,
            # The giver's grasp (vitadrake.sim.grasps): family, approach, width across the pinch.
            "grasp": expectation.get("grasp"),
            # A handover's take: the taker's grasp under the object (None for other tasks).
            "take": expectation.get("take"),
            # A pick's carry: where the hand goes from the lifted pose (and, when the planned carry would
            # have brought the object to the arm, what was given up for this one; None for other tasks).
            "carry": expectation.get("carry"),
            "reason": None if success else _failure_reason(station, checks, expectation, stopped, lift, motion,
                                                           distance, fell, off_table),
            "checks": checks,
            # A raised object that came down again (``fall``): how high, and when and in which phase it fell.
            "fell": fell,
            "fell_off_table": off_table,
            "lift_m": lift, "motion_m": motion, "hand_distance_m": distance if np.isfinite(distance) else None,
            "max_penetration_m": max_pen, "max_penetration_time_s": when,
            "penetration_ok": max_pen < MAX_PENETRATION_M}


def _cm(length_m: float) -> str:
    return f"{round(100 * length_m, 1) + 0.0:.1f}"   # + 0.0: no "-0.0"


def _failure_reason(station, checks: dict, expectation: dict, stopped, lift: float, motion: float,
                    distance: float, fell: Optional[dict] = None, off_table: Optional[bool] = None) -> str:
    """The failed checks of ``task_outcome`` in words. A plan that could not be made, or a simulation
    that stopped, is the reason on its own: the other checks fail because of it. ``fell`` (``fall``):
    a raised object that came down is said to, so that a drop during the carry does not read as a lift
    that never happened. ``off_table``: its lowest point ended more than ``FELL_OFF_TABLE_M`` below the
    table's top (None: judged by ``lift`` alone, as far below where it started)."""
    if station.plan.failure is not None:
        return (f"no arm motion could be planned for the {expectation['task']} task (the robots stayed home and "
                f"the object where it stood): {station.plan.failure}")
    if stopped is not None:
        return stopped
    # An object that ends below the table's top has fallen off it (the simulated world has no floor, so
    # "it rose -250 cm" alone reads as a bug); one that started above the table and fell onto it has not.
    off = "; it fell off the table" if (lift < -FELL_OFF_TABLE_M if off_table is None else off_table) else ""
    words = {
        "held": f"not held: the object ended {'more than 5 mm' if not np.isfinite(distance) else f'{1000 * distance:.1f} mm'} "
                f"from the hand of robot {expectation['robot']!r} (held: within {1000 * HELD_MAX_DISTANCE_M:.0f} mm)",
        "lifted": f"not lifted: it rose {_cm(lift)} cm, the task needs "
                  f"{_cm(expectation.get('min_lift_m', 0))} cm{off}",
        "off_table": f"not off the table: it ended {_cm(lift)} cm above where it started, the task needs "
                     f"{_cm(expectation.get('min_height_m', 0))} cm{off}",
        "released": f"not released: it still touches the hand of robot {expectation.get('released_by')!r}",
        "object_still": f"moved: it moved {1000 * motion:.1f} mm, at most {1000 * expectation.get('max_motion_m', 0):.1f} "
                        "mm allowed",
    }
    reason = "; ".join(words.get(name, f"{name} failed") for name, ok in checks.items() if not ok)
    if fell is not None:
        reason += (f"; it was raised {_cm(fell['highest_m'])} cm (t = {fell['highest_t_s']:.2f} s) and fell "
                   f"at t = {fell['fell_t_s']:.2f} s, in the {fell['phase']} phase")
    return reason


def _listed(reason: str) -> str:
    """``reason`` as printed: a list of rejected grasps (vitadrake.sim.tasks' ``REJECTION_LISTS``: a
    dozen, some 2 kB on one line) one to a line."""
    from vitadrake.sim.tasks import REJECTION_LISTS

    for marker in REJECTION_LISTS:
        if marker in reason:
            head, rest = reason.split(marker, 1)
            return head + marker.rstrip() + "".join(f"\n  - {item}" for item in rest.split("; "))
    return reason


def _timing(rows: np.ndarray) -> dict:
    out = {}
    for stage in STAGES + ("backbone",):
        values = rows[:, FIELD[f"time_{stage}_ms"]]
        values = values[np.isfinite(values)]
        out[stage] = ({"median": float(np.median(values)), "p90": float(np.percentile(values, 90)),
                       "frames": int(len(values))} if len(values) else None)
    return out


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def run_episode(scenario, output_dir: Optional[str] = None, progress: bool = True, meshcat=None,
                record: bool = True, keep_on_interrupt: bool = False, notes: Optional[dict] = None) -> dict:
    """Simulates ``scenario`` and returns the metrics dict (also written to ``output_dir`` with the
    trajectory and the recording, when given), with ``notes`` (entries the caller adds, such as
    ``vitadrake simulate --object``'s ``object_frame``) in it. ``meshcat``: an existing Meshcat to use;
    None starts one when ``record`` or ``scenario.meshcat`` asks for it. ``metrics["interrupted"]``: whether a
    KeyboardInterrupt (Ctrl-C) cut the simulation short, which only ``keep_on_interrupt``
    (``vitadrake simulate``) lets happen: the simulation ends where it is, and the episode is reported
    and written up to then, its task failed saying so. Otherwise the interrupt propagates and nothing is
    written (an evaluation stops, and never records a cut episode as done)."""
    if meshcat is None and (record or scenario.meshcat):
        from pydrake.geometry import StartMeshcat

        meshcat = StartMeshcat()
        if scenario.meshcat:
            print(f"Meshcat: {meshcat.web_url()}", file=sys.stderr)
    built = time.perf_counter()
    station = build_station(scenario, meshcat=meshcat, progress=progress)
    build_s = time.perf_counter() - built
    simulator = Simulator(station.diagram)
    context = simulator.get_mutable_context()
    station.initialize_context(context)
    if meshcat is not None:
        frame_workspace(meshcat, station_workspace(station),
                        scenario.robots[0].X_WB.GetDeterministicValue().translation())
    if meshcat is not None and record:
        start_recording(meshcat, scenario.estimator.period_s)
    simulator.Initialize()
    duration = float(scenario.duration_s)
    profile = Profile()
    started = time.perf_counter()
    profile.start()
    t = 0.0
    step = max(0.1, scenario.estimator.period_s)
    stopped = None   # why the simulation stopped early: a failed task, never a traceback
    interrupted = False
    while t < duration - 1e-9:
        t = min(duration, t + step)
        try:
            simulator.AdvanceTo(t)
            if progress:
                print_progress(t, duration, started)
        except KeyboardInterrupt as error:
            if not keep_on_interrupt:
                raise
            interrupted = True
            # vitadrake simulate raises KeyboardInterrupt("SIGTERM") on a termination request.
            how = "SIGTERM" if error.args == SIGTERM_INTERRUPT else "Ctrl-C"
            stopped = f"the simulation was interrupted ({how}) at t = {context.get_time():.2f} s of {duration:g} s"
            break
        except Exception as error:  # noqa: BLE001 - a System that raises ends the episode, which is still reported
            stopped = f"the simulation stopped at t = {context.get_time():.2f} s: {type(error).__name__}: {error}"
            break
    wall = time.perf_counter() - started
    profile.stop()
    if progress:
        sys.stderr.write("\n")

    rows, times = frame_rows(station.estimation, context, scenario.estimator.period_s)
    penetration_log = station.estimation.penetration_log.FindLog(context)
    penetration_rows, penetration_times = penetration_log.data().T, penetration_log.sample_times()
    metrics = {
        "scenario": scenario.source_file,
        "task": scenario.task.name,
        "object": scenario.objects[0].name,
        **estimate_metrics(rows, station.object_model, station.estimation.backbone_name),
        "task_success": task_outcome(station, context, rows, penetration_rows, penetration_times, stopped, times),
        "sim_time_s": float(context.get_time()),
        "wall_time_s": wall,
        "build_time_s": build_s,
        "real_time_factor": float(context.get_time()) / wall if wall > 0 else None,
        "random_seed": int(scenario.random_seed),
        "interrupted": interrupted,
        **(notes or {}),
    }
    if station.estimation.tactile_log is not None:
        metrics["tactile_rate"] = tactile_rate_metrics(station.estimation.tactile_log.FindLog(context),
                                                       scenario.estimator.tactile_period_s, station.plan.phases)
    html = None
    if meshcat is not None and record:
        html = finish_recording(meshcat)
    metrics["profile"] = profile_block(profile, wall, float(context.get_time()),
                                       int(round(context.get_time() / scenario.plant_config.time_step)), build_s,
                                       time.perf_counter() - started - wall)
    if output_dir is not None:
        write_episode_files(output_dir, metrics, rows, times, html)
    return metrics


# The profile's buckets (vitadrake.profiling sections) in the order they are printed, with what each holds.
PROFILE_BUCKETS = {
    "plant_step": "MultibodyPlant discrete step: SAP solve, contact geometry and results; with the C++ systems "
                  "(trajectory sources, gains, log sinks, MeshcatVisualizer) and the Simulator's own work "
                  "(the simulation loop's wall time minus every Python bucket)",
    "render": "RgbdSensor rendering (VTK), timed around the evaluation of the camera's image ports",
    "depth_noise": "DepthNoise on the rendered depth",
    "backbone": "the backbone's frame update (DepthTracker: segmentation, ICP, fitness) without render and noise",
    "estimator": "the ViTa-Zero estimator's frame (tactile, robot cloud, feasibility, refinement, selection, "
                 "memory) without the simulated taxels it pulls",
    "sim_taxels": "ContactForceTaxels: readings from the plant's contact results",
    "ground_truth": "ObjectTruth: the objects' poses from the plant",
    "episode_log": "EpisodeMonitor rows and the penetration samples (Python calc only)",
    "meshcat_view": "EstimateView's drawing into the Meshcat recording",
}


def profile_block(profile: Profile, wall_s: float, sim_s: float, steps: int, build_s: float,
                  finish_s: float) -> dict:
    """metrics.json's ``profile``: where the simulation loop's wall time went (``buckets``, seconds and
    share of ``loop_wall_s``; see PROFILE_BUCKETS), plus building and finishing (metrics, recording).
    Python-level timers (vitadrake.profiling); ``plant_step`` is the remainder by difference."""
    buckets = profile.report(wall_s, remainder_name="plant_step")
    ordered = {name: buckets.pop(name) for name in PROFILE_BUCKETS if name in buckets}
    ordered.update(buckets)
    return {"loop_wall_s": float(wall_s), "sim_time_s": sim_s, "real_time_factor": sim_s / wall_s if wall_s > 0 else None,
            "plant_steps": int(steps), "build_s": float(build_s), "finish_s": float(finish_s),
            "timer": "python perf_counter around Python systems; plant_step by difference", "buckets": ordered}


def print_profile(metrics: dict, stream=sys.stdout) -> None:
    """The table ``vitadrake simulate --profile`` prints from metrics.json's ``profile`` block."""
    prof = metrics["profile"]
    stream.write(f"profile: {prof['loop_wall_s']:.2f} s wall for {prof['sim_time_s']:.2f} s simulated "
                 f"({prof['plant_steps']} plant steps), real-time factor {prof['real_time_factor']:.2f}; "
                 f"build {prof['build_s']:.2f} s, finish {prof['finish_s']:.2f} s\n")
    stream.write(f"{'bucket':<14}{'wall s':>9}{'share':>8}{'calls':>8}  what\n")
    for name, b in prof["buckets"].items():
        calls = "" if b["calls"] is None else str(b["calls"])
        what = PROFILE_BUCKETS.get(name, "")
        stream.write(f"{name:<14}{b['s']:>9.3f}{100 * b['share']:>7.1f}%{calls:>8}  {what[:70]}\n")


def station_workspace(station) -> np.ndarray:
    """Where a simulated station's work happens (for ``frame_workspace``): the tracked object where it
    stands and the first robot's hand (the one that grasps it) from the end of its approach on."""
    plan = station.plan
    t_from = next((start for name, start, _ in plan.phases if name != "approach"), 0.0)
    return workspace_points(station.scene.objects[0].X_WO_initial, station.object_model.center_O,
                            plan.waypoints if plan.name != "static" else (), station.scene.robots[0].name, t_from)


def _tactile_pe(rows: np.ndarray, prefix: str) -> np.ndarray:
    """Position error of each tactile-rate log row's ``prefix`` pose (X_tactile, X_camera), m."""
    start, truth = TACTILE_FIELD[f"{prefix}_0"] + 9, TACTILE_FIELD["X_true_0"] + 9
    return np.linalg.norm(rows[:, start:start + 3] - rows[:, truth:truth + 3], axis=1)


def tactile_rate_metrics(log, period_s: float, phases=()) -> dict:
    """metrics.json's ``tactile_rate`` (with ``estimator.tactile_period_s``): PE at every tactile step
    of the pose the estimator publishes (``pe_mean_m``) and of the last camera frame's pose held until
    the next (``hold_last_pe_mean_m``, the baseline), over the steps where both have a pose and the
    ground truth is known; the same over the ``carry`` phase (a pick's), with the object's speed there
    (from the ground truth at the steps: mean and max, m/s); the step's wall and CPU time (median, p90,
    ms; ``half_period``: the budget a step must stay within at p90) and
    how the steps got their pose (``sources``: TICK_SOURCES, and ``from_camera``: steps that took a
    newly latched camera frame)."""
    rows, times = log.data().T, log.sample_times()
    keep = times > 0.5 * period_s                                  # t = 0: nothing latched yet
    rows, times = rows[keep], times[keep]
    truth = rows[:, TACTILE_FIELD["X_true_0"]:TACTILE_FIELD["X_true_0"] + 12] if len(rows) else np.zeros((0, 12))
    usable = (np.all(np.isfinite(truth), axis=1) & (rows[:, TACTILE_FIELD["tactile_valid"]] > 0.5)
              & (rows[:, TACTILE_FIELD["camera_valid"]] > 0.5)) if len(rows) else np.zeros(0, dtype=bool)
    pe, hold = _tactile_pe(rows, "X_tactile"), _tactile_pe(rows, "X_camera")
    p_true = truth[:, 9:12]
    speed = np.r_[np.linalg.norm(np.diff(p_true, axis=0), axis=1) / np.diff(times), np.nan] if len(rows) > 1 \
        else np.full(len(rows), np.nan)

    def mean(values, where):
        return float(np.mean(values[where])) if np.any(where) else None

    out = {"period_s": float(period_s), "ticks": int(np.sum(usable)),
           "pe_mean_m": mean(pe, usable), "hold_last_pe_mean_m": mean(hold, usable)}
    carry = next(((t0, t1) for name, t0, t1 in phases if name == "carry"), None)
    if carry is not None:
        during = usable & (times >= carry[0]) & (times <= carry[1])
        out["carry"] = {"t_s": [float(carry[0]), float(carry[1])], "ticks": int(np.sum(during)),
                        "pe_mean_m": mean(pe, during), "hold_last_pe_mean_m": mean(hold, during),
                        "speed_mean_m_per_s": mean(speed, during & np.isfinite(speed)),
                        "speed_max_m_per_s": float(np.nanmax(speed[during])) if np.any(during & np.isfinite(speed))
                        else None}
    wall = rows[:, TACTILE_FIELD["step_ms"]] if len(rows) else np.zeros(0)
    cpu = rows[:, TACTILE_FIELD["step_cpu_ms"]] if len(rows) else np.zeros(0)
    out["step_ms"] = ({"median": float(np.median(wall)), "p90": float(np.percentile(wall, 90)),
                       "cpu_median": float(np.median(cpu)), "cpu_p90": float(np.percentile(cpu, 90)),
                       "ticks": int(len(wall)), "half_period": 500.0 * period_s}
                      if len(wall) else None)
    codes = rows[:, TACTILE_FIELD["source"]].astype(int) if len(rows) else np.zeros(0, dtype=int)
    out["sources"] = {name: int(np.sum(codes == i)) for i, name in enumerate(TICK_SOURCES)}
    out["from_camera"] = int(np.sum(rows[:, TACTILE_FIELD["from_camera"]] > 0.5)) if len(rows) else 0
    return out


def frame_rows(estimation, context, period_s: float) -> tuple:
    """(rows, times) of the episode log of ``estimation`` (a vitadrake.station.Estimation) in
    ``context``, one row per frame (``EpisodeMonitor.FIELDS``), without the t = 0 row (nothing is
    latched yet)."""
    log = estimation.monitor_log.FindLog(context)
    rows, times = log.data().T, log.sample_times()
    keep = times > 0.5 * period_s
    return rows[keep], times[keep]


def _frame_poses(rows: np.ndarray) -> tuple:
    truths, visuals, refineds = _poses(rows, "X_true"), _poses(rows, "X_visual"), _poses(rows, "X_refined")
    valid = rows[:, FIELD["pose_valid"]] > 0.5
    none = pose_from_vector(np.full(12, np.nan))
    return truths, [X if ok else none for X, ok in zip(visuals, valid)], [X if ok else none for X, ok in zip(refineds, valid)]


def estimate_metrics(rows: np.ndarray, object_model, backbone_name: str) -> dict:
    """The estimate's part of metrics.json: ``backbone``, ``frames``, ``visual`` / ``refined`` pose
    metrics (None without ground truth: a hardware or replayed run), ``refined_frames``, ``timing_ms``."""
    truths, visuals, refineds = _frame_poses(rows)
    has_truth = bool(len(rows)) and bool(np.all(np.isfinite(rows[:, FIELD["X_true_0"]:FIELD["X_true_0"] + 12])))
    points_O = object_model.points_O
    return {
        "backbone": backbone_name,
        "backbone_synthetic": backbone_name == "synthetic",
        "frames": int(len(rows)),
        "visual": pose_metrics(points_O, visuals, truths) if has_truth else None,
        "refined": pose_metrics(points_O, refineds, truths) if has_truth else None,
        "refined_frames": int(np.sum(rows[:, FIELD["refined"]] > 0.5)),
        "visual_carried_frames": int(np.sum(rows[:, FIELD["visual_carried"]] > 0.5)),
        "pose_sources": pose_source_counts(rows),
        "touch": touch_summary(rows),
        "first_registration": first_registration(points_O, visuals, truths) if has_truth else None,
        "timing_ms": _timing(rows),
    }


def first_registration(points_O: np.ndarray, visuals, truths) -> Optional[dict]:
    """The backbone's first pose of the episode (its registration from the first frame) against the
    truth: ``frame`` (index into the episode's frames), translation error (m), rotation error (deg),
    ADD and ADD-S (m; ADD-S is the figure for a symmetric object). None if the backbone never gave one."""
    for k, (X, X_gt) in enumerate(zip(visuals, truths)):
        if np.all(np.isfinite(X.GetAsMatrix4())):
            R_error = X.rotation().inverse().multiply(X_gt.rotation())
            angle = R_error.ToAngleAxis().angle()
            return {"frame": k, "translation_error_m": position_error(X, X_gt),
                    "rotation_error_deg": float(np.degrees(angle)),
                    "add_m": add_error(points_O, X, X_gt), "add_s_m": float(adds_errors(points_O, [X], [X_gt])[0])}
    return None


def pose_source_counts(rows: np.ndarray) -> dict:
    """Frames per pose source (every name of POSE_SOURCES, zeros included)."""
    codes = rows[:, FIELD["pose_source"]].astype(int) if len(rows) else np.zeros(0, dtype=int)
    return {name: int(np.sum(codes == i)) for i, name in enumerate(POSE_SOURCES)}


def touch_summary(rows: np.ndarray) -> dict:
    """How well touch determined the output pose: frames per number of constrained directions (0..6)
    among the frames with active taxels, and the median smallest singular value over them."""
    touched = rows[:, FIELD["active_taxels"]] > 0 if len(rows) else np.zeros(0, dtype=bool)
    directions = rows[touched, FIELD["constrained_directions"]].astype(int)
    sigma = rows[touched, FIELD["touch_sigma_min"]]
    return {"frames_with_contact": int(np.sum(touched)),
            "constrained_directions": {str(k): int(np.sum(directions == k)) for k in range(7)},
            "sigma_min_median": float(np.median(sigma)) if len(sigma) else None}


def write_episode_files(output_dir, metrics: dict, rows: np.ndarray, times: np.ndarray, html: Optional[str] = None) -> None:
    """Writes ``metrics.json``, ``trajectory.npz`` and (given ``html``) ``recording.html`` into
    ``output_dir`` (see the module docstring), each through a temporary name."""
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    truths, visuals, refineds = _frame_poses(rows)
    _write_atomic(out / "metrics.json", lambda p: p.write_text(json.dumps(metrics, indent=2) + "\n"))
    flags = {name: rows[:, FIELD[name]] > 0.5 for name in
             ("feasible", "contact_ok", "penetration_ok", "kinematic_ok", "refined", "pose_valid", "visual_carried")}

    def write_npz(p):
        with open(p, "wb") as f:
            np.savez_compressed(f, time=times, X_true=_matrices(truths), X_visual=_matrices(visuals),
                                X_refined=_matrices(refineds), active_taxels=rows[:, FIELD["active_taxels"]].astype(int),
                                backbone_state=rows[:, FIELD["backbone_state"]].astype(int),
                                pose_source=rows[:, FIELD["pose_source"]].astype(int),
                                pose_source_names=np.array(POSE_SOURCES),
                                constrained_directions=rows[:, FIELD["constrained_directions"]].astype(int),
                                touch_sigma_min=rows[:, FIELD["touch_sigma_min"]], **flags)
    _write_atomic(out / "trajectory.npz", write_npz)
    if html is not None:
        _write_atomic(out / "recording.html", lambda p: p.write_text(html))


def print_summary(metrics: dict, stream=None) -> None:
    """The table ``vitadrake simulate`` prints: visual vs refined ADD-S AUC, ADD AUC, mean PE (after
    ``--compare`` the backbone alone first), and the task's outcome with its reason (``stream``:
    default the sys.stdout of the call)."""
    stream = sys.stdout if stream is None else stream
    label = metrics["backbone"] + (" (synthetic: ground truth + noise)" if metrics.get("backbone_synthetic") else "")
    rows = [("visual: " + label, metrics["visual"]), ("refined: vitadrake", metrics["refined"])]
    if metrics.get("visual_only") and metrics["visual_only"].get("add_s_auc") is not None:
        # simulate --compare: the same episode with the backbone alone (never reseeded) first.
        rows.insert(0, ("backbone alone: " + metrics["backbone"], metrics["visual_only"]))
    if metrics["visual"] is None:
        stream.write("no ground truth in this run: accuracy cannot be measured\n")
        rows = []
    width = max([44] + [len(name) for name, _ in rows])
    if rows:
        stream.write(f"{'':{width}s} {'ADD-S AUC':>10s} {'ADD AUC':>9s} {'PE mean (mm)':>13s}\n")
    for name, m in rows:
        pe = "n/a" if m["pe_mean_m"] is None else f"{1000 * m['pe_mean_m']:.1f}"
        stream.write(f"{name:{width}s} {m['add_s_auc']:10.1f} {m['add_auc']:9.1f} {pe:>13s}\n")
    sources = metrics.get("pose_sources")
    if sources:
        stream.write("pose source per frame: " + ", ".join(f"{k} {v}" for k, v in sources.items() if v) + "\n")
    task = metrics.get("task_success")
    if task is None:
        stream.write(f"{metrics['frames']} frames, {metrics['refined_frames']} refined\n")
        return
    stream.write(f"task {task['task']}: {'succeeded' if task['success'] else 'FAILED'} {task['checks']}, lift "
                 f"{_cm(task['lift_m'])} cm, deepest hand-object penetration "
                 f"{1000 * task['max_penetration_m']:.2f} mm\n")
    if task.get("reason"):
        stream.write(f"why: {_listed(task['reason'])}\n")
    stream.write(f"{metrics['frames']} frames, {metrics['refined_frames']} refined; real-time factor "
                 f"{metrics['real_time_factor']:.2f}\n")
