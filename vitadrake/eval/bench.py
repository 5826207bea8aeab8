"""``vitadrake bench``: times the estimator's stages on a fixed, seeded set of realistic cases.

Cases are constructed grasps (vitadrake.eval.cases) of the shipped mug (a non-convex mesh of more
than 2000 triangles with a 4 mm wall and a handle): five fingers with six taxels each (30), 3 to 12
of them active, a robot cloud of several thousand points, and a visual pose perturbed by 1 cm and 5
degrees from the truth. Reported per stage: median and 90th percentile in milliseconds, with the
machine. ``refinement_on_a_table``: the same solves, each timed beside its ``refinement``, with the mug
standing on a table (the support plane, ``RefinerParams.support_plane_z_m``, at its lowest point at
the true pose): the cost of the table's points at a grasp's onset. The robustness figure is the
share of 200 seeded starts (1 cm, 5 degrees around the true pose of one grasp) that the refiner brings
within 2 mm and 2 degrees of the truth.

The whole estimator per camera frame (``estimator_frame``): the ``VitaZeroEstimator`` Diagram on each
case, with the case's fingers as a rigid robot (``write_case_robot``) and its taxel readings; a first
frame at the true pose (feasible: it fills the frame memory), then the timed frame at the perturbed
pose, which the checker rejects and the refiner repairs with the previous frame in memory, as a
tracked frame in an episode. Timed from outside (one Simulator step over the frame's update, the
Drake framework included), with the stage times the frame reports (``tactile``, ``feasibility``,
``refinement``) and ``other`` (robot point cloud, pose selection, frame memory, framework) = total
minus those. ``frame_share``: each stage's sum over the frames divided by the totals' sum (they add up
to 1). ``tactile_rate_step``: the tactile-rate pose's step between camera frames
(vitadrake.estimation.tactile_rate, :func:`time_tactile_rate_step`), every 5 ms on each case with the
hand carrying the object at 0.6 m/s: wall time median and p90 (and this thread's CPU time, which a
loaded machine does not inflate), how many steps needed a repair, and whether p90 is within half the
period. ``share``: the estimator's time per camera frame with the tactile rate on, the frame's stages
and the steps between frames (``steps_per_frame`` times the mean step), adding up to 1.

The backbone stage times one ``DepthTracker`` tracking step (its defaults) on rendered 320x240 depth
(with the simulated camera's noise) of the mug standing upside down on a table, the two moving 1 mm and
0.5 degrees a frame, 60 cm from the camera, and reports the tracker's median position error alongside;
on the same frames, the same step with ``exclude_robot`` leaving out a finger-wide stripe
(``depth_tracker_exclude_robot_320x240``) and with the supporting plane kept
(``depth_tracker_plane_kept_320x240``: ``support_plane_ring_px`` 0, what dropping it costs). The cost
of the option's mask on hardware and in replay, the robots' model rendered from the joints
(vitadrake.robot_mask), is ``robot_mask_render_320x240``: both arms and hands of
diagrams/hardware_virtual.yaml through its camera. (In simulation the mask comes from the camera's label
image, whose render the option makes happen on every frame instead of the first only.)
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from vitadrake.paths import model_path

ROBUSTNESS_STARTS = 200
# _time_depth_tracker: a mask registration timed every this many of its 60 frames.
REGISTRATION_EVERY = 12
ROBUSTNESS_TRANSLATION_M = 0.01
ROBUSTNESS_ROTATION_DEG = 5.0
SUCCESS_TRANSLATION_M = 0.002
SUCCESS_ROTATION_DEG = 2.0


def machine_description() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "system": platform.platform()}


def _stats(samples_ms: list[float]) -> dict:
    a = np.asarray(samples_ms, dtype=float)
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)), "n": int(len(a))}


def _progress(label: str, done: int, total: int) -> None:
    """Progress on stderr: a live counter on a terminal, a line every tenth of the way in a log."""
    if sys.stderr.isatty():
        end = "\n" if done == total else ""
        print(f"\r{label}: {done}/{total}", end=end, file=sys.stderr, flush=True)
    elif done == total or done % max(1, total // 10) == 0:
        print(f"{label}: {done}/{total}", file=sys.stderr, flush=True)


def robustness(model, params=None, starts: int = ROBUSTNESS_STARTS, seed: int = 0, case_seed: int = 1,
               progress: bool = False) -> dict:
    """Share of seeded perturbed starts around one grasp that refine to within 2 mm / 2 degrees.

    The constructed grasp's taxels are ideal points on the surface, so the refiner runs its point
    sensing model here (no contact patches, no penetration tolerance: the truth is then the energy's
    minimum) whatever ``params`` says: the figure measures how reliably the solve converges."""
    import dataclasses

    from vitadrake.estimation.refinement import RefinerParams, refine_pose
    from vitadrake.eval.cases import make_grasp_case, perturb_pose
    from vitadrake.geometry.pose import pose_error

    params = dataclasses.replace(params or RefinerParams(), taxel_patch_radius_m=0.0, penetration_tolerance_m=0.0)
    case = make_grasp_case(model, seed=case_seed)
    a = case.active_indices
    rng = np.random.default_rng(seed)
    hits, times, errors = 0, [], []
    for k in range(starts):
        X0 = perturb_pose(case.X_WO_true, rng, ROBUSTNESS_TRANSLATION_M, np.radians(ROBUSTNESS_ROTATION_DEG),
                          model.center_O)
        result = refine_pose(model, X0, case.p_WS[a], case.n_WS[a], case.p_WR, params)
        dt, angle = pose_error(result.X_WO, case.X_WO_true)
        hits += dt <= SUCCESS_TRANSLATION_M and angle <= np.radians(SUCCESS_ROTATION_DEG)
        times.append(result.time_ms)
        errors.append((dt, angle))
        if progress:
            _progress("robustness", k + 1, starts)
    errors = np.array(errors)
    return {"success_rate": hits / starts, "starts": starts, "active_taxels": int(len(a)),
            "median_translation_error_m": float(np.median(errors[:, 0])),
            "median_rotation_error_deg": float(np.degrees(np.median(errors[:, 1]))), "time": _stats(times)}


def _time_depth_noise(seed: int, frames: int = 60) -> list[float]:
    """Per-frame time of the simulated camera's depth noise model on a 320x240 scene-like image."""
    from pydrake.systems.sensors import ImageDepth32F

    from vitadrake.sim.depth_noise import DepthNoise, DepthNoiseParams

    system = DepthNoise(320, 240, DepthNoiseParams(seed=seed))
    context = system.CreateDefaultContext()
    image = ImageDepth32F(320, 240)
    z = np.full((240, 320), 1.2, dtype=np.float32)
    z[80:180, 110:230] = 0.6   # an object in front of a wall
    z[:30] = np.inf            # beyond range
    image.mutable_data[:, :, 0] = z
    system.get_input_port(0).FixValue(context, image)
    times = []
    for k in range(frames):
        context.SetTime(k / 30.0)
        start = time.perf_counter()
        system.get_output_port(0).Eval(context)
        times.append((time.perf_counter() - start) * 1e3)
    return times


def _time_depth_tracker(model, seed: int, frames: int = 60) -> tuple[list[float], ...]:
    """Per-frame time of one DepthTracker tracking step at 320x240, and its position error (m), on
    rendered depth of ``model`` standing upside down on a table (a 40 cm slab on its top, behind it from
    the camera), the two moving 1 mm and 0.5 degrees a frame 60 cm in front of the camera, with the
    simulated camera's depth noise; and, on the same frame, the time of the same step leaving out a robot
    mask (``exclude_robot``: a 24-pixel stripe across the object, a finger) and with the supporting plane
    kept (``support_plane_ring_px`` 0); every ``REGISTRATION_EVERY``-th frame, the time of a
    registration from the object's mask (``register_from_mask``; the mask: the depth points in front of
    the table's face) and its ADD-S. Returns (times, errors, times excluding the finger, times with the
    plane kept, registration times, registration ADD-S errors)."""
    from pydrake.geometry import (Box, ClippingRange, DepthRange, DepthRenderCamera, MakeRenderEngineVtk, Mesh,
                                  RenderCameraCore, RenderEngineVtkParams, SceneGraph)
    from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
    from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
    from pydrake.multibody.tree import SpatialInertia
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.sensors import CameraInfo

    from vitadrake.backbones.depth_tracker import DepthTracker, DepthTrackerParams, backproject
    from vitadrake.eval.metrics import adds_errors
    from vitadrake.geometry.pinhole import centred_from_rendered
    from vitadrake.sim.depth_noise import DepthNoiseParams, add_depth_noise

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.0), builder)
    scene_graph.AddRenderer("bench", MakeRenderEngineVtk(RenderEngineVtkParams()))
    body = plant.AddRigidBody("object", SpatialInertia.SolidSphereWithMass(0.1, 0.05))
    plant.RegisterVisualGeometry(body, RigidTransform(), Mesh(str(model.obj_path)), "object", np.ones(4))
    # The table the object stands on moves with it: the tracker always sees an object on its support. The
    # camera looks along the object's +z (at the mug's base), so the object stands upside down, on its
    # top (the mug on its rim), and the table is behind it.
    top_z = float(np.max(model.points_O[:, 2]))
    plant.RegisterVisualGeometry(body, RigidTransform([0.0, 0.0, top_z + 0.005]), Box(0.4, 0.4, 0.01), "table",
                                 np.ones(4))
    plant.Finalize()
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context, sg_context = plant.GetMyMutableContextFromRoot(context), scene_graph.GetMyContextFromRoot(context)
    info = CameraInfo(320, 240, 240.0, 240.0, 159.5, 119.5)
    camera = DepthRenderCamera(RenderCameraCore("bench", info, ClippingRange(0.05, 3.0), RigidTransform()),
                               DepthRange(0.1, 3.0))
    measured = centred_from_rendered(info)   # the rendered images' intrinsics, pixel centres at integers
    tracker = DepthTracker(model, measured)
    plane_kept = DepthTracker(model, measured, params=DepthTrackerParams(support_plane_ring_px=0))
    noise = DepthNoiseParams(seed=seed)
    rng = np.random.default_rng(seed)
    X_CO = RigidTransform(RollPitchYaw(0.3, -0.4, 0.2), [0.0, 0.0, 0.6])
    X_track = X_CO
    finger = np.zeros((240, 320), dtype=bool)
    finger[:, 148:172] = True
    times, errors, excluding, kept, registration_ms, registration_adds = [], [], [], [], [], []
    for k in range(frames):
        step = RigidTransform(RollPitchYaw(*np.radians(0.5) * rng.standard_normal(3)), 0.001 * rng.standard_normal(3))
        X_CO = X_CO @ step
        plant.SetFreeBodyPose(plant_context, body, X_CO)   # the camera frame is the world frame here
        query = scene_graph.get_query_output_port().Eval(sg_context)
        z = np.array(query.RenderDepthImage(camera, SceneGraph.world_frame_id(), RigidTransform()).data[:, :, 0])
        z = add_depth_noise(z, noise, k / 30.0)
        # The three steps from the same pose on the same frame, each first in turn (later ones find warm
        # caches).
        steps = [(tracker, None, times), (tracker, finger, excluding), (plane_kept, None, kept)]
        for system, excluded, out in steps[k % 3:] + steps[:k % 3]:
            start = time.perf_counter()
            result = system.track(z, X_track, excluded=excluded)
            out.append((time.perf_counter() - start) * 1e3)
            if out is times:   # the tracked pose is the default step's
                fit = result
        X_track = RigidTransform(RotationMatrix(fit.R), fit.t)
        errors.append(float(np.linalg.norm(X_track.translation() - X_CO.translation())))
        if k % REGISTRATION_EVERY == 0:
            # The object's mask: the measured depth points (the noise drops some to 0) more than 3 mm in
            # front of the table's face (z_O = top_z).
            v, u = np.mgrid[0:240, 0:320]
            with np.errstate(invalid="ignore"):   # the pixels with no depth (0, inf) are left out below
                p_C = backproject(u.ravel(), v.ravel(), z.ravel(), np.array(measured.intrinsic_matrix()))
                z_O = X_CO.inverse().multiply(p_C.T)[2].reshape(z.shape)
                mask = (z > tracker.params.min_depth_m) & (z_O < top_z - 0.003)
            start = time.perf_counter()
            registered = tracker.register_from_mask(z, mask)
            registration_ms.append((time.perf_counter() - start) * 1e3)
            X_registered = RigidTransform(RotationMatrix(registered.R), registered.t)
            registration_adds.append(float(adds_errors(model.points_O, [X_registered], [X_CO])[0]))
    return times, errors, excluding, kept, registration_ms, registration_adds


def _time_robot_mask(seed: int, frames: int = 60) -> tuple[list[float], float]:
    """Per-frame time of the robots' mask rendered from the joints (vitadrake.robot_mask, what the
    hardware and replay front ends give ``exclude_robot``), for diagrams/hardware_virtual.yaml's two arms
    and hands seen by its 320x240 camera, the joints moved by up to 0.05 rad a frame; and the mean share
    of the image the mask covers."""
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource

    from vitadrake.paths import diagrams_dir
    from vitadrake.robot_mask import add_rendered_robot_mask
    from vitadrake.scenario import load_scenario
    from vitadrake.station import robot_model_of

    scenario = load_scenario(diagrams_dir() / "hardware_virtual.yaml", None, None)
    robot_model = robot_model_of(scenario)
    color_camera, _ = scenario.cameras[0].MakeCameras()
    X_WC = scenario.cameras[0].X_PB.GetDeterministicValue() @ color_camera.core().sensor_pose_in_camera_body()
    builder = DiagramBuilder()
    q0 = robot_model.default_positions()
    source = builder.AddSystem(ConstantVectorSource(q0))
    mask = add_rendered_robot_mask(builder, robot_model, source.get_output_port(), color_camera.core().intrinsics(),
                                   X_WC)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    source_context, mask_context = source.GetMyMutableContextFromRoot(context), mask.get_system().GetMyContextFromRoot(context)
    rng = np.random.default_rng(seed)
    mask.Eval(mask_context)   # warm-up: the render engine's first image builds its pipeline
    times, shares = [], []
    for _ in range(frames):
        source.get_mutable_source_value(source_context).SetFromVector(q0 + rng.uniform(-0.05, 0.05, q0.size))
        start = time.perf_counter()
        image = mask.Eval(mask_context)
        times.append((time.perf_counter() - start) * 1e3)
        shares.append(float(np.mean(image.data > 0)))
    return times, float(np.mean(shares))


# The estimator stages a frame reports (FrameResult.timings_ms) and the rest of the frame's wall time.
FRAME_STAGES = ("tactile", "feasibility", "refinement")
TACTILE_RATE_STAGE = "tactile_rate_step"


TACTILE_RATE_PERIOD_S = 0.005            # the step timed: every 5 ms (sim_fast_carry's)
TACTILE_RATE_SPEED_M_PER_S = 0.6          # the hand's motion between steps: a fast carry
TACTILE_RATE_TURN_RAD_PER_S = 0.5


def time_tactile_rate_step(model, cases, period_s: float = 1.0 / 30.0,
                           tactile_period_s: float = TACTILE_RATE_PERIOD_S) -> dict:
    """The estimator's tactile-rate step (vitadrake.estimation.tactile_rate) on ``cases``
    (``(GraspCase, X_WO_perturbed)`` pairs): per case, the camera frame's pose at the true pose, then
    the steps until the next camera frame, the hand carrying the object at 0.6 m/s and 0.5 rad/s. Each
    step timed: the tactile sensor (thresholds and forward kinematics of the taxels) and the robot
    cloud at the step's joint angles (the step's own: the points near the object), the carry, the
    check and, when the check fails, the repair.
    Returns ``{"wall_ms": [...], "cpu_ms": [...], "refined": count}`` (cpu: this thread's CPU time)."""
    import tempfile

    from pydrake.math import RigidTransform, RollPitchYaw

    from vitadrake.estimation.feasibility import FeasibilityParams
    from vitadrake.estimation.frame_memory import remember
    from vitadrake.estimation.refinement import RefinerParams
    from vitadrake.estimation.tactile_rate import TactileTick, step_cloud_W, tactile_step
    from vitadrake.estimation.tactile_sensor import active_taxels
    from vitadrake.estimation.types import ActiveTaxels, FrameMemory, FrameResult, RobotCloud
    from vitadrake.eval.cases import CASE_TACTILE, write_case_robot
    from vitadrake.geometry.pose import transform_points
    from vitadrake.geometry.robot_model import RobotModel, RobotSpec

    steps = max(1, int(np.floor(period_s / tactile_period_s + 1e-9)))   # the steps before the next frame
    params, feasibility = RefinerParams(), FeasibilityParams()
    wall, cpu, refined = [], [], 0
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory(prefix="vitadrake_bench_rate_") as folder:
        for k, (case, _) in enumerate(cases):
            robot = RobotModel([RobotSpec(hand=write_case_robot(case, Path(folder) / f"case{k}"))])
            q = robot.default_positions()
            frame_taxels = active_taxels(robot, case.taxel_values, q, CASE_TACTILE)
            camera = remember(model, FrameResult(X_WO_refined=case.X_WO_true, pose_valid=True,
                                                 active_taxels=frame_taxels, pose_source="repaired_by_touch"),
                              FrameMemory())
            direction = rng.standard_normal(3)
            axis = rng.standard_normal(3)
            v = TACTILE_RATE_SPEED_M_PER_S * direction / np.linalg.norm(direction)
            w = TACTILE_RATE_TURN_RAD_PER_S * axis / np.linalg.norm(axis)
            tick = TactileTick()
            for j in range(1, steps + 1):
                t = j * tactile_period_s
                motion = RigidTransform(RollPitchYaw(*(w * t)), v * t)   # the hand since the camera frame
                start, start_cpu = time.perf_counter(), time.thread_time()
                taxels = active_taxels(robot, case.taxel_values, q, CASE_TACTILE)
                # The step's own cloud (about the object, which the hand carries: in the hand's
                # unmoved frame it stays at the true pose), then moved with the hand.
                p_WR = step_cloud_W(robot, model, q, case.X_WO_true)
                moved = ActiveTaxels(indices=taxels.indices, p_WS=transform_points(motion, taxels.p_WS),
                                     n_WS=taxels.n_WS @ motion.rotation().matrix().T)
                tick = tactile_step(model, moved, RobotCloud(p_WR=transform_points(motion, p_WR)), camera, tick,
                                    params, feasibility)
                wall.append((time.perf_counter() - start) * 1e3)
                cpu.append((time.thread_time() - start_cpu) * 1e3)
                refined += tick.source == "refined"
    return {"wall_ms": wall, "cpu_ms": cpu, "refined": refined, "steps_per_frame": period_s / tactile_period_s,
            "period_s": tactile_period_s}


def time_estimator_frames(model, cases, period_s: float = 1.0 / 30.0, progress: bool = True) -> dict:
    """The whole ``VitaZeroEstimator`` per camera frame on ``cases`` (see the module docstring)."""
    import tempfile

    from pydrake.systems.analysis import Simulator

    from vitadrake.estimation.estimator import EstimatorParams, VitaZeroEstimator
    from vitadrake.eval.cases import CASE_TACTILE, write_case_robot
    from vitadrake.geometry.robot_model import RobotModel, RobotSpec

    totals, stages, refined = [], {s: [] for s in FRAME_STAGES}, 0
    with tempfile.TemporaryDirectory(prefix="vitadrake_bench_") as folder:
        for k, (case, X0) in enumerate(cases):
            robot = RobotModel([RobotSpec(hand=write_case_robot(case, Path(folder) / f"case{k}"))])
            estimator = VitaZeroEstimator(model, robot, EstimatorParams(period_s=period_s, tactile=CASE_TACTILE))
            context = estimator.CreateDefaultContext()
            estimator.fix_robot_inputs(context, case.taxel_values)
            pose = estimator.GetInputPort("X_WO_visual")
            simulator = Simulator(estimator, context)
            pose.FixValue(context, case.X_WO_true)
            simulator.AdvanceTo(0.5 * period_s)             # frame 0 at the true pose: fills the memory
            pose.FixValue(context, X0)
            start = time.perf_counter()
            simulator.AdvanceTo(1.5 * period_s)             # the timed frame, at t = period_s
            totals.append((time.perf_counter() - start) * 1e3)
            result = estimator.GetOutputPort("frame_result").Eval(context)
            refined += bool(result.refined)
            for s in FRAME_STAGES:
                stages[s].append(float(result.timings_ms.get(s, 0.0)))
            if progress:
                _progress("estimator frames", k + 1, len(cases))
    total_sum = float(np.sum(totals))
    frame_share = {s: float(np.sum(v)) / total_sum for s, v in stages.items()}
    frame_share["other"] = max(0.0, 1.0 - sum(frame_share.values()))
    rate = time_tactile_rate_step(model, cases, period_s)
    # Per camera frame with the tactile rate on: the frame's stages plus the steps between frames.
    steps_sum = float(np.mean(rate["wall_ms"])) * rate["steps_per_frame"] * len(totals)
    share = {s: v * total_sum / (total_sum + steps_sum) for s, v in frame_share.items()}
    share[TACTILE_RATE_STAGE] = steps_sum / (total_sum + steps_sum)
    refined_ms = [v for v in stages["refinement"] if v > 0]          # the refined frames' refinement
    other = np.maximum(np.asarray(totals) - np.sum([stages[s] for s in FRAME_STAGES], axis=0), 0.0)
    step = _stats(rate["wall_ms"])
    cpu = _stats(rate["cpu_ms"])
    step.update({"cpu_median_ms": cpu["median_ms"], "cpu_p90_ms": cpu["p90_ms"], "refined": rate["refined"],
                 "period_s": rate["period_s"], "steps_per_frame": rate["steps_per_frame"],
                 "p90_within_half_period": step["p90_ms"] <= 500.0 * rate["period_s"]})
    return {"frames": len(totals), "refined_frames": refined, "total": _stats(totals),
            "stages": {"tactile": _stats(stages["tactile"]), "feasibility": _stats(stages["feasibility"]),
                       "refinement": _stats(refined_ms) if refined_ms else None, "other": _stats(other)},
            "share": share, "frame_share": frame_share, TACTILE_RATE_STAGE: step}


def run_bench(output: str | None = None, n_cases: int = 60, seed: int = 0, starts: int = ROBUSTNESS_STARTS,
              as_json: bool = False) -> int:
    from vitadrake.estimation.feasibility import check_feasibility
    from vitadrake.estimation.refinement import RefinerParams, refine_pose
    from vitadrake.eval.cases import make_grasp_case, perturb_pose
    from vitadrake.geometry.object_model import load_object_model
    from vitadrake.geometry.pose import pose_error, transform_points

    if n_cases < 1 or starts < 1:
        print("vitadrake bench: --cases and --starts must be at least 1", file=sys.stderr)
        return 2
    mug = load_object_model(model_path("objects/mug/mug.yaml"))
    machine = machine_description()
    print(f"vitadrake bench on {machine['cpu']} ({machine['cores']} cores), object {mug.name!r} "
          f"({len(mug.mesh.faces)} triangles)", file=sys.stderr)
    rng = np.random.default_rng(seed)
    cases = []
    for k in range(n_cases):
        # Timing cases need 3-12 active taxels, not a pose they determine (that is the robustness case).
        case = make_grasp_case(mug, seed=seed * 1000 + k, max_active=int(rng.integers(3, 13)), min_information=0.0)
        X0 = perturb_pose(case.X_WO_true, rng, ROBUSTNESS_TRANSLATION_M, np.radians(ROBUSTNESS_ROTATION_DEG),
                          mug.center_O)
        cases.append((case, X0))
        _progress("building cases", k + 1, n_cases)
    params = RefinerParams()
    refine_pose(mug, cases[0][1], cases[0][0].p_WS[:3], cases[0][0].n_WS[:3], cases[0][0].p_WR, params)  # warm-up
    feas_ms, refine_ms, table_ms, improved = [], [], [], 0
    for k, (case, X0) in enumerate(cases):
        a = case.active_indices
        start = time.perf_counter()
        check_feasibility(mug, X0, case.p_WS[a], a, case.p_WR)
        feas_ms.append((time.perf_counter() - start) * 1e3)
        start = time.perf_counter()
        result = refine_pose(mug, X0, case.p_WS[a], case.n_WS[a], case.p_WR, params)
        refine_ms.append((time.perf_counter() - start) * 1e3)
        # The same solve with the mug standing on a table (its lowest point at the true pose on the
        # support plane), timed beside it: what the table's points cost a grasp's onset.
        table = dataclasses.replace(params, support_plane_z_m=float(transform_points(case.X_WO_true, mug.mesh.vertices)[:, 2].min()))
        start = time.perf_counter()
        refine_pose(mug, X0, case.p_WS[a], case.n_WS[a], case.p_WR, table)
        table_ms.append((time.perf_counter() - start) * 1e3)
        improved += pose_error(result.X_WO, case.X_WO_true)[0] < pose_error(X0, case.X_WO_true)[0]
        _progress("timing", k + 1, n_cases)
    frames = time_estimator_frames(mug, cases)
    robust = robustness(mug, params, starts=starts, seed=seed, progress=True)
    depth_ms = _time_depth_noise(seed)
    tracker_ms, tracker_error, excluding_ms, plane_kept_ms, registration_ms, registration_adds = \
        _time_depth_tracker(mug, seed)
    mask_ms, mask_share = _time_robot_mask(seed)
    report = {
        "machine": machine,
        "stages": {"feasibility": _stats(feas_ms), "refinement": _stats(refine_ms),
                   "refinement_on_a_table": _stats(table_ms),
                   "depth_noise_320x240": _stats(depth_ms), "depth_tracker_320x240": _stats(tracker_ms),
                   "depth_tracker_exclude_robot_320x240": _stats(excluding_ms),
                   "depth_tracker_plane_kept_320x240": _stats(plane_kept_ms),
                   "depth_tracker_registration_320x240": _stats(registration_ms),
                   "robot_mask_render_320x240": _stats(mask_ms)},
        "depth_tracker": {"frames": len(tracker_ms), "median_position_error_m": float(np.median(tracker_error)),
                          "registrations": len(registration_ms),
                          "registration_median_add_s_m": float(np.median(registration_adds))},
        "robot_mask": {"frames": len(mask_ms), "mean_image_share": mask_share},
        "cases": {"n": n_cases, "active_taxels": [int(c.active.sum()) for c, _ in cases],
                  "robot_points": int(np.median([len(c.p_WR) for c, _ in cases])),
                  "object_triangles": int(len(mug.mesh.faces)), "refinement_reduced_position_error": improved},
        "robustness": robust,
        "estimator_frame": frames,
    }
    if output:
        _write_json(Path(output), report)
    if as_json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"{'stage':<36}{'median ms':>11}{'p90 ms':>9}{'n':>6}")
    for name, s in report["stages"].items():
        print(f"{name:<36}{s['median_ms']:>11.3f}{s['p90_ms']:>9.3f}{s['n']:>6d}")
    print(f"whole estimator per camera frame ({frames['frames']} frames, {frames['refined_frames']} refined):")
    rows = [("estimator_frame", frames["total"], None)] + [(f"  {n}", s, frames["share"][n])
                                                           for n, s in frames["stages"].items()]
    for name, s, share in rows:
        figures = "" if s is None else f"{s['median_ms']:>11.3f}{s['p90_ms']:>9.3f}{s['n']:>6d}"
        print(f"{name:<36}{figures}" + ("" if share is None else f"   share {100 * share:5.1f}%"))
    rate = frames[TACTILE_RATE_STAGE]
    print(f"{TACTILE_RATE_STAGE:<36}{rate['median_ms']:>11.3f}{rate['p90_ms']:>9.3f}{rate['n']:>6d}   share "
          f"{100 * frames['share'][TACTILE_RATE_STAGE]:5.1f}% (every {1e3 * rate['period_s']:.0f} ms, "
          f"{rate['steps_per_frame']:.1f} a frame; cpu median {rate['cpu_median_ms']:.3f}, p90 {rate['cpu_p90_ms']:.3f} ms; "
          f"{rate['refined']} repaired)")
    print(f"robustness: {100 * robust['success_rate']:.1f}% of {robust['starts']} starts within "
          f"{SUCCESS_TRANSLATION_M * 1e3:.0f} mm / {SUCCESS_ROTATION_DEG:.0f} deg "
          f"(perturbed {ROBUSTNESS_TRANSLATION_M * 1e2:.0f} cm / {ROBUSTNESS_ROTATION_DEG:.0f} deg)")
    print(f"machine: {machine['cpu']}, {machine['cores']} cores, Python {machine['python']}")
    if output:
        print(f"wrote {output}")
    return 0


def _write_json(path: Path, report: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=2))
    tmp.replace(path)
