"""The backbone port contract, CallableBackbone, and SyntheticBackbone's error model."""

import dataclasses

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.common.yaml import yaml_load_typed
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource
from pydrake.systems.sensors import (
    CameraInfo,
    ImageDepth32F,
    ImageLabel16I,
    ImageRgba8U,
)

from vitadrake.backbones.contract import (
    BACKBONE_STATES,
    INPUT_PORTS,
    BackboneStatus,
    CallableBackbone,
    nan_pose,
)
from vitadrake.backbones.synthetic import SyntheticBackbone, SyntheticBackboneParams
from vitadrake.estimation.types import Reseed
from vitadrake.geometry.pose import is_valid_pose, pose_error, rotation_log

PERIOD = 0.1
X_TRUE = RigidTransform(RollPitchYaw(0.3, -0.2, 1.1), [0.5, -0.1, 0.3])
EXACT = SyntheticBackboneParams(translation_sigma_m=0.0, rotation_sigma_rad=0.0, drift_translation_sigma_m=0.0,
                                drift_rotation_sigma_rad=0.0)


def moving_truth(k: int) -> RigidTransform:
    return RigidTransform(RollPitchYaw(0.3 + 0.02 * k, -0.2, 1.1 - 0.01 * k), [0.5 + 0.003 * k, -0.1, 0.3])


def label_image(n_object_pixels: int, label: int = 1, size=(16, 16)) -> ImageLabel16I:
    image = ImageLabel16I(*size)
    flat = np.zeros(size[0] * size[1], dtype=np.int16)
    flat[:n_object_pixels] = label
    image.mutable_data[:, :, 0] = flat.reshape(size[1], size[0])
    return image


def run(backbone, n_frames, inputs, simulator=None):
    """Run ``n_frames`` frames; ``inputs(k, context)`` fixes the inputs of frame k before it is processed.
    Returns (simulator, [(X_WO matrix, BackboneStatus)] per frame)."""
    simulator = simulator or Simulator(backbone)
    context = simulator.get_mutable_context()
    k0 = int(np.floor(context.get_time() / PERIOD)) + 1 if context.get_time() > 0 else 0  # next frame
    out = []
    for k in range(k0, k0 + n_frames):
        inputs(k, context)
        simulator.AdvanceTo((k + 0.5) * PERIOD)
        out.append((backbone.GetOutputPort("X_WO").Eval(context).GetAsMatrix4().copy(),
                    backbone.GetOutputPort("status").Eval(context)))
    return simulator, out


def fix(backbone, context, **values):
    for name, value in values.items():
        backbone.GetInputPort(name).FixValue(context, value)


def with_truth(backbone, truth=lambda k: X_TRUE, **more):
    """An inputs(k, context) that fixes X_WO_true = truth(k) and each more[name](k) (skipped when None)."""
    def inputs(k, context):
        fix(backbone, context, X_WO_true=truth(k))
        for name, f in more.items():
            value = f(k)
            if value is not None:
                fix(backbone, context, **{name: value})
    return inputs


# ---- contract -----------------------------------------------------------------------------------------

def test_synthetic_backbone_declares_the_contract_ports():
    b = SyntheticBackbone(EXACT, PERIOD)
    names = {b.get_input_port(i).get_name() for i in range(b.num_input_ports())}
    assert names == set(INPUT_PORTS) | {"occlusion"}
    assert {b.get_output_port(i).get_name() for i in range(b.num_output_ports())} == {"X_WO", "status"}


def test_status_rejects_unknown_states():
    assert BackboneStatus().state in BACKBONE_STATES
    with pytest.raises(ValueError, match="state"):
        BackboneStatus(state="confused")


def _toy_model(calls):
    """A toy model: registers at 1 m in front of the camera, then moves 1 cm along x each frame; its
    confidence is the mean depth (the test feeds 0.8 m). Returns no pose when the depth is all zero."""
    def toy(color, depth, K, X_CO_previous):
        calls.append((color.shape, color.dtype, depth.shape, K.copy(), X_CO_previous))
        if not np.any(depth > 0):
            return None, 0.0
        if X_CO_previous is None:
            return RigidTransform([0.0, 0.0, 1.0]), float(depth.mean())
        return (RigidTransform([0.01, 0.0, 0.0]) @ X_CO_previous).GetAsMatrix4(), float(depth.mean())
    return toy


def test_callable_backbone_wraps_a_model():
    calls = []
    info = CameraInfo(8, 6, np.pi / 3)
    b = CallableBackbone(_toy_model(calls), info, PERIOD, label="toy")
    X_WC = RigidTransform(RollPitchYaw(-2.0, 0.0, 1.5), [1.0, 0.2, 0.6])
    depth = ImageDepth32F(8, 6)
    depth.mutable_data[:] = 0.8
    empty_depth = ImageDepth32F(8, 6)
    reseed_X = RigidTransform(RollPitchYaw(0.0, 0.1, 0.0), [0.4, 0.0, 0.1])

    def inputs(k, context):
        fix(b, context, color_image=ImageRgba8U(8, 6), X_WC=X_WC,
            depth_image=empty_depth if k == 3 else depth,
            reseed_pose=Reseed(valid=(k == 5), X_WO=reseed_X))
    _, out = run(b, 7, inputs)
    shape, dtype, dshape, K, prev = calls[0]
    assert shape == (6, 8, 3) and dtype == np.uint8 and dshape == (6, 8)
    np.testing.assert_array_equal(K, info.intrinsic_matrix())
    assert prev is None
    X0 = X_WC @ RigidTransform([0.0, 0.0, 1.0])
    np.testing.assert_allclose(out[0][0], X0.GetAsMatrix4(), atol=1e-12)
    assert out[0][1].state == "tracking" and out[0][1].label == "toy" and not out[0][1].synthetic
    assert out[0][1].confidence == pytest.approx(0.8)
    # Frame 1 tracks from frame 0's pose, handed over in the camera frame.
    np.testing.assert_allclose(calls[1][4].GetAsMatrix4(), RigidTransform([0, 0, 1.0]).GetAsMatrix4(), atol=1e-12)
    np.testing.assert_allclose(out[1][0], (X_WC @ RigidTransform([0.01, 0.0, 1.0])).GetAsMatrix4(), atol=1e-12)
    # Frame 3: no pose -> lost, output frozen; frame 4 registers from scratch again.
    assert out[3][1].state == "lost" and out[3][1].confidence == 0.0
    np.testing.assert_array_equal(out[3][0], out[2][0])
    assert calls[4][4] is None and out[4][1].state == "tracking"
    # Frame 5: the estimator's reseed pose is what the model tracks from.
    np.testing.assert_allclose(calls[5][4].GetAsMatrix4(), (X_WC.inverse() @ reseed_X).GetAsMatrix4(), atol=1e-12)
    np.testing.assert_allclose(out[5][0], (X_WC @ RigidTransform([0.01, 0, 0]) @ X_WC.inverse() @ reseed_X)
                               .GetAsMatrix4(), atol=1e-12)
    assert [s.frame for _, s in out] == list(range(1, 8))


def test_callable_backbone_uses_the_initial_pose_and_checks_image_sizes():
    calls = []
    b = CallableBackbone(_toy_model(calls), CameraInfo(8, 6, np.pi / 3), PERIOD)
    depth = ImageDepth32F(8, 6)
    depth.mutable_data[:] = 0.5
    X_init = RigidTransform([0.1, 0.2, 0.9])
    _, out = run(b, 1, lambda k, c: fix(b, c, color_image=ImageRgba8U(8, 6), depth_image=depth,
                                         initial_pose=X_init))
    np.testing.assert_allclose(calls[0][4].GetAsMatrix4(), X_init.GetAsMatrix4())  # X_WC unconnected: identity
    assert out[0][1].label == "toy"
    b2 = CallableBackbone(_toy_model([]), CameraInfo(8, 6, np.pi / 3), PERIOD)
    with pytest.raises(ValueError, match="color_image is 4x4"):
        run(b2, 1, lambda k, c: fix(b2, c, color_image=ImageRgba8U(4, 4), depth_image=depth))
    with pytest.raises(TypeError):
        CallableBackbone("not callable", CameraInfo(8, 6, np.pi / 3), PERIOD)


# ---- synthetic: the error model -----------------------------------------------------------------------

def test_zero_noise_reproduces_ground_truth_exactly():
    b = SyntheticBackbone(EXACT, PERIOD)
    assert b.GetOutputPort("status").Eval(b.CreateDefaultContext()).state == "not_initialized"
    assert not is_valid_pose(b.GetOutputPort("X_WO").Eval(b.CreateDefaultContext()))  # NaN before frame 0
    _, out = run(b, 20, with_truth(b, moving_truth))
    for k, (X, status) in enumerate(out):
        np.testing.assert_array_equal(X, moving_truth(k).GetAsMatrix4())
        assert status.state == "tracking" and status.confidence == 1.0
        assert "synthetic" in status.label and status.synthetic


def test_noise_statistics_match_the_sigmas():
    params = dataclasses.replace(EXACT, translation_sigma_m=0.003, rotation_sigma_rad=0.02, seed=7)
    b = SyntheticBackbone(params, PERIOD)
    _, out = run(b, 600, with_truth(b))
    dt = np.array([X[:3, 3] - X_TRUE.translation() for X, _ in out])
    dw = np.array([rotation_log(X_TRUE.rotation().matrix().T @ X[:3, :3]) for X, _ in out])  # in O
    np.testing.assert_allclose(dt.std(axis=0), 0.003, rtol=0.15)
    np.testing.assert_allclose(dw.std(axis=0), 0.02, rtol=0.15)
    assert np.all(np.abs(dt.mean(axis=0)) < 0.0006) and np.all(np.abs(dw.mean(axis=0)) < 0.004)
    # Fresh noise every frame: consecutive errors are uncorrelated (no drift here).
    assert abs(np.corrcoef(dt[:-1, 0], dt[1:, 0])[0, 1]) < 0.15


def test_drift_accumulates_while_tracking():
    params = dataclasses.replace(EXACT, drift_translation_sigma_m=0.001, drift_rotation_sigma_rad=0.004)
    errors = []
    for seed in range(40):
        b = SyntheticBackbone(dataclasses.replace(params, seed=seed), PERIOD)
        _, out = run(b, 81, with_truth(b, moving_truth))
        errors.append([pose_error(RigidTransform(X), moving_truth(k)) for k, (X, _) in enumerate(out)])
    errors = np.array(errors)  # (seed, frame, [m, rad])
    rms = np.sqrt((errors ** 2).mean(axis=0))
    assert np.all(errors[:, 0] == 0.0)          # registration is exact; drift starts after it
    assert np.all(rms[5] < rms[20]) and np.all(rms[20] < rms[80])  # grows over frames
    assert rms[80, 0] > 2.5 * rms[5, 0] and rms[80, 1] > 2.5 * rms[5, 1]
    # A 3-D random walk of n steps: rms distance sigma * sqrt(3 n).
    assert rms[80, 0] == pytest.approx(0.001 * np.sqrt(3 * 80), rel=0.3)
    assert rms[80, 1] == pytest.approx(0.004 * np.sqrt(3 * 80), rel=0.3)


def occlusion_schedule(visible_until, hidden_until, n_full=100):
    """Label pixel counts: the full object until frame ``visible_until``, none until ``hidden_until``,
    then the full object again."""
    return lambda k: label_image(n_full if (k < visible_until or k >= hidden_until) else 0)


def test_full_occlusion_loses_track_and_freezes_then_recovers():
    params = dataclasses.replace(EXACT, drift_translation_sigma_m=0.0005)
    for seed in range(8):
        b = SyntheticBackbone(dataclasses.replace(params, seed=seed), PERIOD)
        _, out = run(b, 40, with_truth(b, moving_truth, label_image=occlusion_schedule(5, 25)))
        states = [s.state for _, s in out]
        assert states[:5] == ["tracking"] * 5
        assert out[4][1].confidence == 1.0
        lost_at = states.index("lost")
        assert 5 <= lost_at <= 5 + 10, (seed, states)   # per-frame loss probability 0.5 when hidden
        assert all(s == "lost" for s in states[lost_at:25])
        for X, status in out[lost_at:25]:                # frozen at the last tracked pose
            np.testing.assert_array_equal(X, out[lost_at - 1][0])
            assert status.confidence == 0.0
        # Visible again from frame 25: re-registered after recover_frames (3) well-visible frames.
        assert states[25:27] == ["lost", "lost"] and states[27:] == ["tracking"] * 13
        np.testing.assert_array_equal(out[27][0], moving_truth(27).GetAsMatrix4())  # drift restarts at zero


def test_partial_occlusion_measures_the_share_of_the_first_view():
    b = SyntheticBackbone(EXACT, PERIOD)
    counts = [80, 100, 60, 30]  # the reference is the largest count seen: 100 from frame 1 on
    _, out = run(b, 4, with_truth(b, label_image=lambda k: label_image(counts[k])))
    assert [s.confidence for _, s in out[:3]] == pytest.approx([1.0, 1.0, 0.6])
    assert out[3][1].state in ("tracking", "lost")
    # Too few pixels (below min_visible_pixels) from the start: never registered, no pose.
    b = SyntheticBackbone(EXACT, PERIOD)
    _, out = run(b, 3, with_truth(b, label_image=lambda k: label_image(5)))
    assert all(s.state == "not_initialized" for _, s in out)
    assert not is_valid_pose(RigidTransform(out[-1][0]))


def test_partial_visibility_below_the_threshold_does_not_recover():
    params = dataclasses.replace(EXACT, loss_probability_full_occlusion=1.0)
    b = SyntheticBackbone(params, PERIOD)
    counts = [100, 0] + [50] * 10 + [90] * 3
    _, out = run(b, len(counts), with_truth(b, label_image=lambda k: label_image(counts[k])))
    states = [s.state for _, s in out]
    assert states[1] == "lost" and all(s == "lost" for s in states[1:14]) and states[14] == "tracking"


def test_occlusion_input_when_no_label_image():
    b = SyntheticBackbone(dataclasses.replace(EXACT, seed=2), PERIOD)
    _, out = run(b, 60, with_truth(b, occlusion=lambda k: [0.0]))
    assert all(s.state == "tracking" for _, s in out)
    b = SyntheticBackbone(dataclasses.replace(EXACT, seed=2), PERIOD)
    _, out = run(b, 15, with_truth(b, occlusion=lambda k: [0.0 if k < 3 else 1.0]))
    assert "lost" in [s.state for _, s in out]
    assert out[2][1].confidence == 1.0


def test_symmetric_flip_rotates_about_the_configured_axis():
    params = dataclasses.replace(EXACT, flip_probability=1.0)
    b = SyntheticBackbone(params, PERIOD)
    _, out = run(b, 3, with_truth(b))
    flip = RigidTransform(RotationMatrix.MakeZRotation(np.pi), np.zeros(3))
    np.testing.assert_allclose(out[0][0], X_TRUE.GetAsMatrix4(), atol=1e-12)          # registration
    np.testing.assert_allclose(out[1][0], (X_TRUE @ flip).GetAsMatrix4(), atol=1e-12)  # flipped
    np.testing.assert_allclose(out[2][0], X_TRUE.GetAsMatrix4(), atol=1e-12)          # flipped back


def test_reseeding_moves_the_tracked_pose_to_the_reseed_pose():
    X_reseed = RigidTransform(RollPitchYaw(0.3, -0.15, 1.0), [0.52, -0.11, 0.31])
    b = SyntheticBackbone(EXACT, PERIOD)
    _, out = run(b, 8, with_truth(b, moving_truth, reseed_pose=lambda k: Reseed(valid=(k == 3), X_WO=X_reseed)))
    for k in range(3):
        np.testing.assert_array_equal(out[k][0], moving_truth(k).GetAsMatrix4())
    np.testing.assert_allclose(out[3][0], X_reseed.GetAsMatrix4(), atol=1e-12)
    # Afterwards it tracks the object's motion from the reseed pose (the offset is kept).
    offset = moving_truth(3).inverse() @ X_reseed
    for k in range(4, 8):
        np.testing.assert_allclose(out[k][0], (moving_truth(k) @ offset).GetAsMatrix4(), atol=1e-12)
    # A lost tracker that is reseeded tracks again.
    b = SyntheticBackbone(dataclasses.replace(EXACT, loss_probability_full_occlusion=1.0), PERIOD)
    _, out = run(b, 4, with_truth(b, label_image=lambda k: label_image(100 if k == 0 else 0),
                                  reseed_pose=lambda k: Reseed(valid=(k == 3), X_WO=X_reseed)))
    assert [s.state for _, s in out] == ["tracking", "lost", "lost", "tracking"]
    np.testing.assert_allclose(out[3][0], X_reseed.GetAsMatrix4(), atol=1e-12)


def test_initial_pose_replaces_registration_and_nan_means_none():
    X_init = RigidTransform(RollPitchYaw(0.3, -0.2, 1.0), [0.49, -0.1, 0.32])
    b = SyntheticBackbone(EXACT, PERIOD)
    _, out = run(b, 2, with_truth(b, initial_pose=lambda k: X_init))
    np.testing.assert_allclose(out[0][0], X_init.GetAsMatrix4(), atol=1e-12)
    np.testing.assert_allclose(out[1][0], X_init.GetAsMatrix4(), atol=1e-12)
    b = SyntheticBackbone(EXACT, PERIOD)
    _, out = run(b, 1, with_truth(b, initial_pose=lambda k: nan_pose()))
    np.testing.assert_array_equal(out[0][0], X_TRUE.GetAsMatrix4())


FULL = SyntheticBackboneParams(flip_probability=0.05, seed=11)


def full_inputs(b):
    return with_truth(b, moving_truth, label_image=lambda k: label_image(100 if (k // 7) % 2 == 0 else 10),
                      reseed_pose=lambda k: Reseed(valid=(k % 9 == 4), X_WO=moving_truth(k)))


def test_same_seed_same_outputs_and_cloned_contexts_replay():
    runs = []
    for _ in range(2):
        b = SyntheticBackbone(FULL, PERIOD)
        runs.append(run(b, 40, full_inputs(b))[1])
    for (Xa, sa), (Xb, sb) in zip(*runs, strict=True):
        np.testing.assert_array_equal(Xa, Xb)
        assert sa == sb
    assert {s.state for _, s in runs[0]} == {"tracking", "lost"}
    b = SyntheticBackbone(dataclasses.replace(FULL, seed=12), PERIOD)
    other = run(b, 40, full_inputs(b))[1]
    assert not np.array_equal(other[5][0], runs[0][5][0])
    # Clone mid-run; both the original and the clone then produce the same continuation.
    b = SyntheticBackbone(FULL, PERIOD)
    simulator, _ = run(b, 20, full_inputs(b))
    clone = simulator.get_context().Clone()
    _, rest = run(b, 20, full_inputs(b), simulator)
    _, replay = run(b, 20, full_inputs(b), Simulator(b, clone))
    for (Xa, sa), (Xb, sb), (Xc, sc) in zip(rest, replay, runs[0][20:], strict=True):
        np.testing.assert_array_equal(Xa, Xb)
        np.testing.assert_array_equal(Xa, Xc)
        assert sa == sb == sc


def test_params_load_from_yaml_and_are_validated():
    p = yaml_load_typed(schema=SyntheticBackboneParams,
                        data="{translation_sigma_m: 0.01, symmetry_axis_O: [1, 0, 0], seed: 3, recover_frames: 5}")
    assert p.translation_sigma_m == 0.01 and p.symmetry_axis_O == [1.0, 0.0, 0.0] and p.seed == 3
    assert p.recover_frames == 5 and p.rotation_sigma_rad == SyntheticBackboneParams().rotation_sigma_rad
    for bad, field in [({"translation_sigma_m": -1.0}, "translation_sigma_m"),
                       ({"flip_probability": 2.0}, "flip_probability"),
                       ({"loss_onset_occlusion": 1.0}, "loss_onset_occlusion"),
                       ({"symmetry_axis_O": [0.0, 0.0, 0.0]}, "symmetry_axis_O"),
                       ({"recover_frames": 0}, "recover_frames"),
                       ({"seed": -1}, "seed")]:
        with pytest.raises(ValueError, match=field):
            SyntheticBackbone(dataclasses.replace(SyntheticBackboneParams(), **bad), PERIOD)
    with pytest.raises(ValueError, match="period_s"):
        SyntheticBackbone(SyntheticBackboneParams(), 0.0)


def test_missing_ground_truth_is_an_error_naming_the_port():
    b = SyntheticBackbone(EXACT, PERIOD)
    with pytest.raises(RuntimeError, match="X_WO_true"):
        Simulator(b).AdvanceTo(PERIOD / 2)


# ---- in a Diagram, in the loop with the estimator -------------------------------------------------------

def test_in_a_diagram_with_the_estimator_reseeding_it(mug_model, tmp_path_factory):
    from vitadrake.estimation.estimator import EstimatorParams, VitaZeroEstimator
    from vitadrake.estimation.feasibility import FeasibilityParams
    from vitadrake.estimation.refinement import RefinerParams
    from vitadrake.eval.cases import make_grasp_case, perturb_pose, write_case_robot
    from vitadrake.geometry.robot_model import RobotModel, RobotSpec

    case = make_grasp_case(mug_model, seed=3)
    robot = RobotModel([RobotSpec(hand=write_case_robot(case, tmp_path_factory.mktemp("case_robot")))])
    X_off = perturb_pose(case.X_WO_true, np.random.default_rng(3), 0.008, np.radians(3), mug_model.center_O)

    builder = DiagramBuilder()
    # The paper's loop, reseeding on every repair: off by default (RefinerParams.reseed_repairs), on
    # here, where the loop is what is tested.
    estimator = builder.AddSystem(VitaZeroEstimator(mug_model, robot, EstimatorParams(
        period_s=PERIOD, feasibility=FeasibilityParams(contact_threshold_m=0.003),
        refiner=RefinerParams(reseed_repairs=True, reseed_min_sigma=0.0))))
    backbone = builder.AddSystem(SyntheticBackbone(EXACT, PERIOD))
    truth = builder.AddSystem(ConstantValueSource(AbstractValue.Make(case.X_WO_true)))
    initial = builder.AddSystem(ConstantValueSource(AbstractValue.Make(X_off)))
    builder.Connect(truth.get_output_port(), backbone.GetInputPort("X_WO_true"))
    builder.Connect(initial.get_output_port(), backbone.GetInputPort("initial_pose"))
    builder.Connect(backbone.GetOutputPort("X_WO"), estimator.GetInputPort("X_WO_visual"))
    builder.Connect(estimator.GetOutputPort("reseed_pose"), backbone.GetInputPort("reseed_pose"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    est_context = estimator.GetMyContextFromRoot(context)
    estimator.fix_robot_inputs(est_context, case.taxel_values)
    simulator = Simulator(diagram, context)
    bb_context = backbone.GetMyContextFromRoot(context)
    poses, results = [], []
    for k in range(4):
        simulator.AdvanceTo((k + 0.5) * PERIOD)
        poses.append(RigidTransform(backbone.GetOutputPort("X_WO").Eval(bb_context)))  # Eval gives the cache entry
        results.append(estimator.GetOutputPort("frame_result").Eval(est_context))
        assert backbone.GetOutputPort("status").Eval(bb_context).synthetic
    # Frame 0: the backbone starts from the (infeasible) initial pose. Both outputs are latched, so the
    # estimator sees no pose on frame 0, sees the initial pose on frame 1 and refines it; on frame 2 the
    # backbone tracks from the refined pose, which is closer to the truth, and the estimator accepts it.
    np.testing.assert_allclose(poses[0].GetAsMatrix4(), X_off.GetAsMatrix4(), atol=1e-12)
    np.testing.assert_allclose(poses[1].GetAsMatrix4(), X_off.GetAsMatrix4(), atol=1e-12)
    assert not results[0].pose_valid and results[1].refined
    np.testing.assert_allclose(poses[2].GetAsMatrix4(), results[1].X_WO_refined.GetAsMatrix4(), atol=1e-9)
    assert pose_error(poses[2], case.X_WO_true)[0] < pose_error(X_off, case.X_WO_true)[0]
    assert not results[3].refined and results[3].feasibility.feasible


def test_params_from_a_scenario_backbone_config():
    from vitadrake.backbones.synthetic import params_from_backbone_config
    from vitadrake.scenario import BackboneConfig

    config = BackboneConfig(name="synthetic", parameters={"translation_sigma_m": "1e-3", "recover_frames": 4.0,
                                                          "symmetry_axis_O": "0, 1, 0"})
    p = params_from_backbone_config(config, seed=5)
    assert p.translation_sigma_m == 1e-3 and p.recover_frames == 4 and isinstance(p.recover_frames, int)
    assert p.symmetry_axis_O == [0.0, 1.0, 0.0] and p.seed == 5
    with pytest.raises(ValueError, match="backbone.parameters.translation_noise_m"):
        params_from_backbone_config(BackboneConfig(parameters={"translation_noise_m": 0.01}))
    with pytest.raises(ValueError, match="recover_frames"):
        params_from_backbone_config(BackboneConfig(parameters={"recover_frames": 2.5}))
    with pytest.raises(ValueError, match="symmetry_axis_O"):
        params_from_backbone_config(BackboneConfig(parameters={"symmetry_axis_O": "z"}))
