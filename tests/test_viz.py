"""EstimateView draws the estimator's frames in Meshcat and records them."""

import re

import numpy as np
import pytest
from conftest import assert_not_blank, screenshot_of
from pydrake.geometry import Meshcat
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource
from pydrake.common.value import AbstractValue

from vitadrake.estimation.estimator import EstimatorParams, VitaZeroEstimator
from vitadrake.estimation.feasibility import FeasibilityParams
from vitadrake.estimation.pose_source import PoseSource
from vitadrake.eval.cases import make_grasp_case, perturb_pose, write_case_robot
from vitadrake.geometry.robot_model import RobotModel, RobotSpec
from vitadrake.estimation.types import POSE_SOURCES
from vitadrake.viz.estimate_view import SOURCE_RGBA, EstimateView, verdict_of

PERIOD = 0.1


@pytest.fixture(scope="module")
def meshcat():
    return Meshcat()


@pytest.fixture(scope="module")
def recorded(mug_model, meshcat, tmp_path_factory):
    """Three frames (feasible, drifted and refined, NaN and held) recorded to a static HTML page."""
    case = make_grasp_case(mug_model, seed=3)
    robot = RobotModel([RobotSpec(hand=write_case_robot(case, tmp_path_factory.mktemp("case_robot")))])
    nan_pose = RigidTransform()
    nan_pose.set_translation([np.nan, 0, 0])
    drifted = perturb_pose(case.X_WO_true, np.random.default_rng(3), 0.008, np.radians(3), mug_model.center_O)
    poses = [case.X_WO_true, drifted, nan_pose]
    params = EstimatorParams(period_s=PERIOD, feasibility=FeasibilityParams(contact_threshold_m=0.003))
    builder = DiagramBuilder()
    estimator = builder.AddSystem(VitaZeroEstimator(mug_model, robot, params))
    source = builder.AddSystem(PoseSource(np.arange(3) * PERIOD, poses))
    view = builder.AddSystem(EstimateView(meshcat, mug_model, PERIOD))
    truth = builder.AddSystem(ConstantValueSource(AbstractValue.Make(case.X_WO_true)))
    builder.Connect(source.get_output_port(), estimator.GetInputPort("X_WO_visual"))
    builder.Connect(estimator.GetOutputPort("frame_result"), view.GetInputPort("frame_result"))
    builder.Connect(truth.get_output_port(), view.GetInputPort("X_WO_true"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    est_context = estimator.GetMyContextFromRoot(context)
    estimator.fix_robot_inputs(est_context, case.taxel_values)
    meshcat.StartRecording(frames_per_second=1.0 / PERIOD)
    simulator = Simulator(diagram, context)
    verdicts = []
    for k in range(3):
        simulator.AdvanceTo(k * PERIOD + PERIOD / 2)
        result = estimator.GetOutputPort("frame_result").Eval(est_context)
        verdicts.append((verdict_of(result), result.pose_source))
    meshcat.StopRecording()
    meshcat.PublishRecording()
    html = tmp_path_factory.mktemp("viz") / "recording.html"
    html.write_text(meshcat.StaticHtml())
    return verdicts, html


def test_verdicts_follow_the_frames(recorded, meshcat):
    verdicts, _ = recorded
    assert [v for v, _ in verdicts] == ["feasible", "refined", "held"]
    assert [s for _, s in verdicts] == ["vision", "repaired_by_touch", "last_good_pose"]
    for path in ("visual", "refined", "truth", "taxels/0") + tuple(f"verdict/{s}" for s in SOURCE_RGBA):
        assert meshcat.HasPath(f"/vitadrake/{path}")
    # One marker colour per pose source.
    assert set(SOURCE_RGBA) == set(POSE_SOURCES)
    assert len({(c.r(), c.g(), c.b()) for c in SOURCE_RGBA.values()}) == len(SOURCE_RGBA)


def test_recording_is_a_static_page_with_the_animation(recorded):
    _, html = recorded
    text = html.read_text()
    assert "animation" in text.lower()                  # the recording is in the page ...
    assert not re.search(r"<script[^>]+src=[\"']https?://", text)   # ... and the page needs no network


def test_the_recording_shows_each_frames_pose_source(recorded):
    """recording.html's animation holds, per frame, which pose-source marker is visible: the one of
    the frame's pose source, and only it (decoded from the page's embedded Meshcat commands)."""
    import base64

    import msgpack

    verdicts, html = recorded
    commands = [msgpack.unpackb(base64.b64decode(data), raw=False) for data in
                re.findall(r"data:application/octet-binary;base64,([A-Za-z0-9+/=]+)", html.read_text())]
    animation = next(c for c in commands if c.get("type") == "set_animation")
    shown = {}   # animation frame -> the sources whose marker is visible
    for track in animation["animations"]:
        source = track["path"].rsplit("/", 1)[-1]
        if "/verdict/" not in track["path"]:
            continue
        for clip in track["clip"]["tracks"]:
            if clip["name"] == ".visible":
                for key in clip["keys"]:
                    if key["value"]:
                        shown.setdefault(int(round(key["time"])), set()).add(source)
    # The view draws at each frame's instant, where Drake publishes before the estimator's update: the
    # marker at frame k is the pose source of the result latched at frame k - 1 (as trajectory.npz's row
    # at that time), drawn with the pose it belongs to; frame 0 has none yet.
    assert [shown.get(k) for k in range(3)] == [{"none"}] + [{s} for _, s in verdicts[:2]]
    assert verdicts[1][1] == "repaired_by_touch"


def test_recording_renders_in_a_browser(recorded, tmp_path):
    """Headless Chromium renders the recording to a picture that is not blank."""
    _, html = recorded
    pixels = screenshot_of(html, tmp_path)
    assert pixels.shape[:2] == (480, 640)
    assert_not_blank(pixels)


def test_a_session_recording_opens_on_where_the_object_starts():
    """``vitadrake run`` and ``replay`` have no plan: their recording opens framed on the object's start,
    from the side away from the robot, near enough to tell the poses apart."""
    from types import SimpleNamespace

    import msgpack

    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario
    from vitadrake.viz.recording import frame_where_the_object_starts

    scenario = load_scenario(diagrams_dir() / "hardware_virtual.yaml")
    meshcat = Meshcat()
    camera = "/Cameras/default/rotated/<object>"
    assert meshcat._GetPackedProperty(camera, "position") == b""   # Meshcat's default view until framed
    frame_where_the_object_starts(meshcat, scenario, SimpleNamespace(center_O=np.zeros(3)))
    x, y, z = msgpack.unpackb(meshcat._GetPackedProperty(camera, "position"))["value"]
    p_WC = np.array([x, -z, y])   # three.js's y-up frame of the camera's parent back to Drake's z-up W
    p_WO = scenario.objects[0].X_WO_initial.Mean().translation()
    p_WB = scenario.robots[0].X_WB.Mean().translation()
    assert 0.15 < np.linalg.norm(p_WC - p_WO) < 0.6
    assert np.linalg.norm((p_WC - p_WB)[:2]) > np.linalg.norm((p_WO - p_WB)[:2])   # beyond the object
    assert p_WC[2] > p_WO[2]                                                         # looking down on it
