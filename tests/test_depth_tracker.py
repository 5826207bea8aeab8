"""DepthTracker on depth images ray cast with trimesh (no Drake renderer), 160x120 pixels.

The camera looks at a 6 x 4 x 10 cm box about 0.4 m away, from above and to the side (X_WC is not the
identity, so the world/camera conversions are exercised); pixels that miss the object see a wall at
1 m depth. The model is a plain stand-in (surface samples and normals), so no signed-distance grid is
baked for these tests.
"""

import types

import numpy as np
import pytest
import trimesh
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.sensors import CameraInfo, ImageDepth32F, ImageLabel16I

from vitadrake.backbones.contract import BackboneStatus
from vitadrake.backbones.depth_tracker import (
    DepthTracker,
    DepthTrackerParams,
    axis_turns,
    fibonacci_sphere,
    rotation_hypotheses,
)
from vitadrake.estimation.types import Reseed
from vitadrake.geometry.pose import pose_error

W, H = 160, 120
INFO = CameraInfo(W, H, np.pi / 4)
WALL_M = 1.0
BOX = trimesh.creation.box(extents=(0.06, 0.04, 0.10))


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> RigidTransform:
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return RigidTransform(RotationMatrix(np.column_stack([x, y, z])), np.asarray(eye, float))


X_WC = look_at(np.array([0.25, -0.25, 0.2]), [0.0, 0.0, 0.0])
X_WO0 = RigidTransform(RollPitchYaw(0.3, -0.2, 0.5), [0.0, 0.0, 0.0])


def render(poses_meshes, X_WC=X_WC, info=INFO):
    """(depth (H, W) float32, label (H, W) int16: 1 where the first mesh is the nearest hit)."""
    K = info.intrinsic_matrix()
    u, v = np.meshgrid(np.arange(info.width()), np.arange(info.height()))
    d_C = np.stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1], np.ones(u.size)], axis=1)
    R_WC = X_WC.rotation().matrix()
    d_W = d_C @ R_WC.T
    o_W = np.broadcast_to(X_WC.translation(), d_W.shape)
    depth = np.full(u.size, WALL_M)
    label = np.zeros(u.size, np.int16)
    for k, (X_WO, mesh) in enumerate(poses_meshes):
        m = mesh.copy()
        m.apply_transform(X_WO.GetAsMatrix4())
        locs, rays, _ = m.ray.intersects_location(o_W, d_W, multiple_hits=False)
        z = (locs - X_WC.translation()) @ R_WC[:, 2]
        closer = z < depth[rays]
        depth[rays[closer]] = z[closer]
        label[rays[closer]] = 1 if k == 0 else 2
    return depth.reshape(info.height(), info.width()).astype(np.float32), label.reshape(info.height(), info.width())


def depth_image(depth):
    image = ImageDepth32F(depth.shape[1], depth.shape[0])
    image.mutable_data[:, :, 0] = depth
    return image


def label_image(label):
    image = ImageLabel16I(label.shape[1], label.shape[0])
    image.mutable_data[:, :, 0] = label
    return image


@pytest.fixture(scope="module")
def box_stand_in():
    points, faces = trimesh.sample.sample_surface_even(BOX, 2048, seed=0)
    return types.SimpleNamespace(points_O=np.asarray(points), normals_O=BOX.face_normals[faces])


def make(model, **params):
    tracker = DepthTracker(model, INFO, 1 / 30, DepthTrackerParams(**params))
    context = tracker.CreateDefaultContext()
    tracker.GetInputPort("X_WC").FixValue(context, X_WC)
    return tracker, context


def step(tracker, context, depth, **inputs):
    """One frame: fix the inputs, run the frame update, store the new state (what the periodic event does)."""
    tracker.GetInputPort("depth_image").FixValue(context, depth_image(depth))
    for name, value in inputs.items():
        tracker.GetInputPort(name).FixValue(context, value)
    new = tracker.frame_update(context, tracker.backbone_state(context))
    context.get_mutable_abstract_state(tracker._state_index).set_value(new)
    return new


def moved(X, dt, dw):
    """X moved by dt (m, in W) and rotated by angle-axis dw (rad, in W) about its origin."""
    return RigidTransform(RotationMatrix(RollPitchYaw(dw)) @ X.rotation(), X.translation() + np.asarray(dt))


def add_s(X_est, X_true, points_O):
    """ADD-S against the surface: mean distance of the ground-truth-posed points to the estimated-posed
    box (the nearest point of the continuous surface, so that sampling does not bias it)."""
    p_W = points_O @ X_true.rotation().matrix().T + X_true.translation()
    X_OW = X_est.inverse()
    p_O = p_W @ X_OW.rotation().matrix().T + X_OW.translation()
    _, d, _ = trimesh.proximity.closest_point(BOX, p_O)
    return float(np.mean(d))


def test_rotation_hypotheses_are_rotations_turning_each_direction_to_the_camera():
    d = np.array([0.1, -0.2, 1.0])
    R = rotation_hypotheses(d, 20, 3)
    assert R.shape == (60, 3, 3)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    v = fibonacci_sphere(20)
    towards = -d / np.linalg.norm(d)
    assert np.allclose(np.einsum("kij,kj->ki", R.reshape(20, 3, 3, 3)[:, 0], v), towards)


def test_tracks_a_step_of_5mm_and_3_degrees(box_stand_in):
    tracker, ctx = make(box_stand_in)
    depth0, _ = render([(X_WO0, BOX)])
    s = step(tracker, ctx, depth0, initial_pose=X_WO0)
    assert s.status.state == "tracking" and s.source == "initial_pose"
    assert s.status.label == "depth_tracker" and not s.status.synthetic
    X1 = moved(X_WO0, [0.003, -0.003, 0.003], np.deg2rad([2.0, -2.0, 1.0]))
    dt0, dr0 = pose_error(X1, X_WO0)
    assert 0.005 <= dt0 < 0.0055 and np.deg2rad(2.9) < dr0 < np.deg2rad(3.2), (dt0, np.rad2deg(dr0))
    depth1, _ = render([(X1, BOX)])
    s = step(tracker, ctx, depth1)
    dt, dr = pose_error(s.X_WO, X1)
    assert s.status.state == "tracking" and s.source == "track"
    assert dt < 0.001 and dr < np.deg2rad(0.5), (dt, np.rad2deg(dr))
    assert s.status.confidence == pytest.approx(s.fitness) and s.fitness > 0.9
    # The output port publishes the latched state.
    assert pose_error(tracker.GetOutputPort("X_WO").Eval(ctx), s.X_WO) == (0.0, 0.0)


def test_slow_motion_over_ten_frames_stays_accurate(box_stand_in):
    tracker, ctx = make(box_stand_in)
    X = X_WO0
    step(tracker, ctx, render([(X, BOX)])[0], initial_pose=X)
    errors = []
    for k in range(10):
        X = moved(X, [0.002, 0.001 * np.cos(k), -0.0015], np.deg2rad([1.0, 0.5, -1.0]))
        s = step(tracker, ctx, render([(X, BOX)])[0])
        assert s.status.state == "tracking"
        errors.append(pose_error(s.X_WO, X))
    assert max(e[0] for e in errors) < 0.0015 and max(e[1] for e in errors) < np.deg2rad(1.0), errors
    assert s.status.frame == 11


def test_lost_when_the_object_leaves_the_depth_image_and_pose_freezes(box_stand_in):
    tracker, ctx = make(box_stand_in)
    depth, label = render([(X_WO0, BOX)])
    s = step(tracker, ctx, depth, initial_pose=X_WO0)
    assert s.status.state == "tracking"
    tracked = s.X_WO
    gone = depth.copy()
    gone[label == 1] = WALL_M  # the object's pixels now see the wall far behind
    for _ in range(3):
        s = step(tracker, ctx, gone)
        assert s.status.state == "lost" and s.status.confidence == 0.0
        assert s.fitness < 0.1
        # Frozen: the same pose (pose_error's arccos turns a rounding-level difference into ~1e-8 rad).
        np.testing.assert_array_equal(s.X_WO.translation(), tracked.translation())
        assert pose_error(s.X_WO, tracked)[1] < 1e-6
    # The object comes back where it was: re-registration from the frozen pose resumes tracking.
    s = step(tracker, ctx, depth)
    assert s.status.state == "tracking" and s.source == "last_pose"


def in_view_share(model, X_WO, X_WC=X_WC, info=INFO, min_facing_cos=0.3):
    """The share of the model's camera-facing points whose projections land inside the image."""
    X_CO = (X_WC.inverse() @ X_WO).GetAsMatrix4()
    p_C = model.points_O @ X_CO[:3, :3].T + X_CO[:3, 3]
    n_C = model.normals_O @ X_CO[:3, :3].T
    front = -np.sum(n_C * p_C, axis=1) / np.linalg.norm(p_C, axis=1) >= min_facing_cos
    K = info.intrinsic_matrix()
    u = np.rint(K[0, 0] * p_C[:, 0] / p_C[:, 2] + K[0, 2])
    v = np.rint(K[1, 1] * p_C[:, 1] / p_C[:, 2] + K[1, 2])
    inside = front & (u >= 0) & (u < info.width()) & (v >= 0) & (v < info.height())
    return inside.sum() / front.sum()


@pytest.mark.parametrize("min_in_view_share", [0.5, 0.0])
def test_an_object_leaving_the_image_is_lost_but_one_cut_by_its_edge_where_it_stands_is_tracked(
        box_stand_in, min_in_view_share):
    """Cut by the image's edge where it stands (a third of its camera-facing surface in the image), the
    box is registered and tracked. Tracked whole, then reseeded where only a sliver is left in the image
    (the sliver matches the depth: fitness > 0.8), it is lost: less than half of the most of it tracked
    is in view (with min_in_view_share 0 the sliver says "tracking")."""
    right_C = X_WC.rotation().matrix()[:, 0]

    def at(shift):
        X_WO = RigidTransform(X_WO0.rotation(), X_WO0.translation() + shift * right_C)
        return X_WO, render([(X_WO, BOX)])[0], in_view_share(box_stand_in, X_WO)

    X_cut, depth_cut, share_cut = at(0.225)
    assert 0.3 < share_cut < 0.45, share_cut
    tracker, ctx = make(box_stand_in, min_in_view_share=min_in_view_share)
    for k in range(3):
        s = step(tracker, ctx, depth_cut, **({"initial_pose": X_cut} if k == 0 else {}))
        assert s.status.state == "tracking" and s.fitness > 0.8, s
    assert s.in_view == pytest.approx(share_cut, abs=0.02) and s.in_view_reference == s.in_view

    X_sliver, depth_sliver, share_sliver = at(0.247)
    assert share_sliver < 0.2, share_sliver
    tracker, ctx = make(box_stand_in, min_in_view_share=min_in_view_share)
    s = step(tracker, ctx, render([(X_WO0, BOX)])[0], initial_pose=X_WO0)
    assert s.status.state == "tracking" and s.in_view_reference == 1.0, s
    s = step(tracker, ctx, depth_sliver, reseed_pose=Reseed(valid=True, X_WO=X_sliver))
    assert s.fitness > 0.8 and s.in_view == pytest.approx(share_sliver, abs=0.02), s
    assert s.status.state == ("lost" if min_in_view_share > 0 else "tracking"), s


def test_lost_when_an_occluder_covers_the_object(box_stand_in):
    tracker, ctx = make(box_stand_in)
    depth, _ = render([(X_WO0, BOX)])
    step(tracker, ctx, depth, initial_pose=X_WO0)
    # A "hand": a plate 8 cm in front of the object, between it and the camera, covering it.
    plate = trimesh.creation.box(extents=(0.2, 0.2, 0.01))
    R_WC = X_WC.rotation().matrix()
    X_WP = RigidTransform(X_WC.rotation(), X_WO0.translation() - 0.08 * R_WC[:, 2])
    half, _ = render([(X_WO0, BOX), (RigidTransform(X_WP.rotation(), X_WP.translation() + 0.1 * R_WC[:, 0]),
                                     plate)])
    s = step(tracker, ctx, half)  # half covered: the visible half still vouches for the pose
    assert s.status.state == "tracking", s
    covered, label = render([(X_WO0, BOX), (X_WP, plate)])
    assert not (label == 1).any()
    s = step(tracker, ctx, covered)
    assert s.status.state == "lost" and s.fitness < 0.5


def test_reseed_jumps_to_the_reseed_pose(box_stand_in):
    tracker, ctx = make(box_stand_in)
    step(tracker, ctx, render([(X_WO0, BOX)])[0], initial_pose=X_WO0)
    X_B = moved(X_WO0, [0.04, 0.0, -0.03], np.deg2rad([0.0, 0.0, 25.0]))
    depth_B, _ = render([(X_B, BOX)])
    s = step(tracker, ctx, depth_B, reseed_pose=Reseed(valid=True, X_WO=X_B))
    dt, dr = pose_error(s.X_WO, X_B)
    assert s.status.state == "tracking" and s.source == "reseed"
    assert dt < 0.001 and dr < np.deg2rad(0.5)
    # A reseed the depth does not confirm still moves the output there, as "lost".
    X_far = moved(X_WO0, [0.3, 0.0, 0.0], [0.0, 0.0, 0.0])
    s = step(tracker, ctx, depth_B, reseed_pose=Reseed(valid=True, X_WO=X_far))
    assert s.status.state == "lost" and pose_error(s.X_WO, X_far) == (0.0, 0.0)


def test_registers_from_a_mask_without_initial_pose(box_stand_in):
    tracker, ctx = make(box_stand_in)
    X_true = RigidTransform(RollPitchYaw(1.1, 0.4, -0.7), [0.01, -0.005, 0.02])
    depth, label = render([(X_true, BOX)])
    s = step(tracker, ctx, depth, object_mask=label_image(label))
    assert s.status.state == "tracking" and s.source == "mask"
    assert add_s(s.X_WO, X_true, box_stand_in.points_O[::4]) < 0.003


def test_registers_from_the_label_image_when_allowed(box_stand_in):
    tracker, ctx = make(box_stand_in, use_label_image=True, object_label=1)
    X_true = RigidTransform(RollPitchYaw(-0.4, 0.9, 2.0), [-0.01, 0.01, 0.0])
    depth, label = render([(X_true, BOX)])
    s = step(tracker, ctx, depth, label_image=label_image(label))
    assert s.status.state == "tracking" and s.source == "mask"
    assert add_s(s.X_WO, X_true, box_stand_in.points_O[::4]) < 0.003


def test_without_pose_or_mask_stays_not_initialized(box_stand_in):
    tracker, ctx = make(box_stand_in)
    assert not tracker.HasInputPort("label_image")
    s = step(tracker, ctx, render([(X_WO0, BOX)])[0])
    assert s.status == BackboneStatus("not_initialized", 0.0, "depth_tracker", False, 1)
    assert np.isnan(s.X_WO.translation()).all()


def test_wrong_image_size_names_the_expected_size(box_stand_in):
    tracker, ctx = make(box_stand_in)
    with pytest.raises(ValueError, match=r"80x60.*expects 160x120"):
        step(tracker, ctx, np.ones((60, 80), np.float32))
    tracker.GetInputPort("depth_image").FixValue(ctx, depth_image(np.ones((H, W), np.float32)))
    tracker.GetInputPort("object_mask").FixValue(ctx, label_image(np.ones((60, 80), np.int16)))
    with pytest.raises(ValueError, match=r"object_mask is 80x60.*expects 160x120"):
        tracker.frame_update(ctx, tracker.backbone_state(ctx))


def test_bad_params_and_model_are_rejected(box_stand_in):
    with pytest.raises(ValueError, match="lost_fitness"):
        DepthTracker(box_stand_in, INFO, params=DepthTrackerParams(lost_fitness=1.5))
    for bad in (-0.01, float("nan")):
        with pytest.raises(ValueError, match="registration_support_tolerance_m must be non-negative"):
            DepthTracker(box_stand_in, INFO, params=DepthTrackerParams(registration_support_tolerance_m=bad))
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"registration_tie must be within \[0, 1\]"):
            DepthTracker(box_stand_in, INFO, params=DepthTrackerParams(registration_tie=bad))
    with pytest.raises(ValueError, match="registration_turns must be true or false, got 'yes'"):
        DepthTracker(box_stand_in, INFO, params=DepthTrackerParams(registration_turns="yes"))
    for bad in (0.0, -2.0, float("inf")):
        with pytest.raises(ValueError, match="registration_turn_z must be positive and finite"):
            DepthTracker(box_stand_in, INFO, params=DepthTrackerParams(registration_turn_z=bad))
    with pytest.raises(ValueError, match="points_O and normals_O"):
        DepthTracker(types.SimpleNamespace(points_O=np.zeros((5, 3)), normals_O=np.zeros((5, 3))), INFO)
    with pytest.raises(ValueError, match="all one point"):
        DepthTracker(types.SimpleNamespace(points_O=np.ones((20, 3)), normals_O=np.ones((20, 3))), INFO)


def test_tracks_a_cylinder_up_to_its_axis_symmetry():
    cylinder = trimesh.creation.cylinder(radius=0.03, height=0.09, sections=32)
    points, faces = trimesh.sample.sample_surface_even(cylinder, 2048, seed=0)
    model = types.SimpleNamespace(points_O=np.asarray(points), normals_O=cylinder.face_normals[faces])
    tracker, ctx = make(model)
    X = X_WO0
    step(tracker, ctx, render([(X, cylinder)])[0], initial_pose=X)
    for k in range(4):
        X = moved(X, [0.002, -0.002, 0.001], np.deg2rad([1.0, -1.0, 0.5]))
        s = step(tracker, ctx, render([(X, cylinder)])[0])
        assert s.status.state == "tracking"
        axis_est, axis_true = s.X_WO.rotation().matrix()[:, 2], X.rotation().matrix()[:, 2]
        assert np.linalg.norm(s.X_WO.translation() - X.translation()) < 0.0015
        assert np.arccos(min(1.0, abs(axis_est @ axis_true))) < np.deg2rad(1.0)


def test_runs_on_its_periodic_event_in_a_simulator(box_stand_in):
    from pydrake.systems.analysis import Simulator

    tracker, ctx = make(box_stand_in)
    tracker.GetInputPort("depth_image").FixValue(ctx, depth_image(render([(X_WO0, BOX)])[0]))
    tracker.GetInputPort("initial_pose").FixValue(ctx, X_WO0)
    simulator = Simulator(tracker, ctx)
    simulator.AdvanceTo(1.5 / 30)  # events at t = 0 and 1/30
    status = tracker.GetOutputPort("status").Eval(ctx)
    assert status.state == "tracking" and status.frame == 2
    dt, dr = pose_error(tracker.GetOutputPort("X_WO").Eval(ctx), X_WO0)
    assert dt < 0.0005 and dr < np.deg2rad(0.2)


def test_params_from_backbone_config():
    from vitadrake.backbones.depth_tracker import params_from_backbone_config
    from vitadrake.scenario import BackboneConfig

    config = BackboneConfig(name="depth_tracker", parameters={"lost_fitness": 0.4, "icp_iterations": 10.0,
                                                               "use_label_image": "true", "gate_end_m": "4e-3"})
    p = params_from_backbone_config(config)
    assert p.lost_fitness == 0.4 and p.icp_iterations == 10 and p.use_label_image is True and p.gate_end_m == 0.004
    with pytest.raises(ValueError, match="backbone.parameters.nope"):
        params_from_backbone_config(BackboneConfig(name="depth_tracker", parameters={"nope": 1.0}))
    with pytest.raises(ValueError, match="expected an integer"):
        params_from_backbone_config(BackboneConfig(name="depth_tracker", parameters={"icp_iterations": 2.5}))
    with pytest.raises(ValueError, match=r"'backbone.parameters': .*support_plane_ring_px must be a non-negative "
                                         r"integer, got -5"):
        params_from_backbone_config(BackboneConfig(name="depth_tracker", parameters={"support_plane_ring_px": -5}))


def test_re_registers_from_the_mask_after_losing_track(box_stand_in):
    tracker, ctx = make(box_stand_in)
    depth, label = render([(X_WO0, BOX)])
    step(tracker, ctx, depth, initial_pose=X_WO0)
    gone = depth.copy()
    gone[label == 1] = WALL_M
    empty = label_image(np.zeros_like(label))
    assert step(tracker, ctx, gone, object_mask=empty).status.state == "lost"
    assert step(tracker, ctx, gone, object_mask=empty).status.state == "lost"  # an empty mask: nothing to register
    X_new = RigidTransform(RollPitchYaw(-0.8, 0.3, 1.2), [0.02, 0.03, -0.01])  # it reappears elsewhere
    depth_new, label_new = render([(X_new, BOX)])
    s = step(tracker, ctx, depth_new, object_mask=label_image(label_new))
    assert s.status.state == "tracking" and s.source == "mask"
    assert add_s(s.X_WO, X_new, box_stand_in.points_O[::4]) < 0.003


def _handle():
    handle = trimesh.creation.box(extents=(0.012, 0.014, 0.05))
    handle.apply_translation((0.036, 0.0, 0.012))
    return handle


@pytest.fixture(scope="module")
def mug_with_a_handle():
    """A cup (a closed cylinder) with a box handle on one side, above the middle: the handle is all that
    tells the cup's rotation about its axis."""
    mesh = trimesh.boolean.union([trimesh.creation.cylinder(radius=0.03, height=0.08, sections=48), _handle()],
                                 engine="manifold")
    points, faces = trimesh.sample.sample_surface_even(mesh, 2048, seed=0)
    return mesh, types.SimpleNamespace(points_O=np.asarray(points), normals_O=mesh.face_normals[faces])


def test_mask_recall_is_the_share_of_the_mask_the_silhouette_covers(mug_with_a_handle):
    mesh, model = mug_with_a_handle
    tracker, _ = make(model)
    X_true = RigidTransform(RollPitchYaw(0.15, -0.1, np.deg2rad(20.0)), [0.005, -0.005, 0.0])
    _, label = render([(X_true, mesh)])
    X_CO = X_WC.inverse() @ X_true
    R, t = X_CO.rotation().matrix()[None], X_CO.translation()[None]
    mask = label == 1
    at_truth = tracker.mask_recall(R, t, mask)[0]
    assert at_truth > 0.99
    # The cup turned half a turn about its axis: the handle's pixels (about 3% of this small mask)
    # are left uncovered.
    turned = X_WC.inverse() @ X_true @ RigidTransform(RollPitchYaw(0.0, 0.0, np.pi), [0.0, 0.0, 0.0])
    recall = tracker.mask_recall(turned.rotation().matrix()[None], turned.translation()[None], mask)[0]
    assert recall < at_truth - 0.02
    # Both at once (poses are batched), the same figures.
    both = tracker.mask_recall(np.concatenate([R, turned.rotation().matrix()[None]]),
                               np.concatenate([t, turned.translation()[None]]), mask)
    np.testing.assert_array_equal(both, [at_truth, recall])
    # Away from the mask: nothing covered; an empty mask constrains nothing.
    assert tracker.mask_recall(R, t + [0.3, 0.0, 0.0], mask)[0] == 0.0
    assert tracker.mask_recall(R, t, np.zeros_like(mask))[0] == 1.0


def test_a_model_point_on_a_mask_pixel_without_depth_is_not_expected(mug_with_a_handle):
    # The camera loses a thin handle (all edge: DepthNoise drops it) while the mask still shows it.
    # Counted as unmatched, the handle's points made the truth score below the cup turned half a turn
    # (its handle off the mask, over the wall's depth); as "unmeasured" they are left out, and the
    # turned pose's handle still counts against it.
    from scipy.spatial import cKDTree

    mesh, model = mug_with_a_handle
    tracker, _ = make(model)
    X_true = RigidTransform(RollPitchYaw(0.15, -0.1, np.deg2rad(20.0)), [0.005, -0.005, 0.0])
    depth, label = render([(X_true, mesh)])
    handle_depth, _ = render([(X_true, _handle())])
    mask = label == 1
    handle_px = mask & (np.abs(handle_depth - depth) < 1e-4)
    assert handle_px.sum() > 50
    z = depth.astype(float)
    z[handle_px] = np.nan
    unmeasured = mask & ~np.isfinite(z)
    tree = cKDTree(tracker.mask_points(z, mask))
    X_CO = X_WC.inverse() @ X_true
    turned = X_CO @ RigidTransform(RollPitchYaw(0.0, 0.0, np.pi), [0.0, 0.0, 0.0])
    R = np.stack([X_CO.rotation().matrix(), turned.rotation().matrix()])
    t = np.stack([X_CO.translation(), turned.translation()])
    plain, _, expected_plain, _ = tracker.fitness(R, t, z, tree)
    fit, _, expected, _ = tracker.fitness(R, t, z, tree, unmeasured=unmeasured)
    assert plain[0] < plain[1]                            # the truth loses, counted unmatched
    assert fit[0] > 0.98 and fit[0] > fit[1] + 0.05       # the truth wins, left out
    assert expected[0] < expected_plain[0] - 50           # the handle's points, left out
    # With no unmeasured pixel, the same figures as without the argument.
    same = tracker.fitness(R, t, z, tree, unmeasured=np.zeros_like(mask))
    np.testing.assert_array_equal(same[0], plain)
    # A registration ranks its hypotheses so, but reports (and is accepted by) the fitness that tracking
    # holds every pose to, with the depthless pixels counted.
    registered = tracker.register_from_mask(z, mask)
    counted = tracker.fitness(registered.R[None], registered.t[None], z, tree)
    assert registered.fitness == pytest.approx(counted[0][0], abs=1e-12) and registered.expected == counted[2][0]
    left_out = tracker.fitness(registered.R[None], registered.t[None], z, tree, unmeasured=unmeasured)[0][0]
    assert registered.fitness < left_out - 0.02


def test_mask_recall_works_in_cells_when_the_points_lie_pixels_apart(mug_with_a_handle):
    # A narrow 320 x 240 view (the model's points ~4 pixels apart at this range): the recall runs on
    # cells of several pixels and still tells the truth from the cup turned half a turn.
    mesh, model = mug_with_a_handle
    info = CameraInfo(320, 240, np.pi / 10)
    tracker = DepthTracker(model, info, 1 / 30, DepthTrackerParams())
    X_true = RigidTransform(RollPitchYaw(0.15, -0.1, np.deg2rad(20.0)), [0.005, -0.005, 0.0])
    _, label = render([(X_true, mesh)], info=info)
    mask = label == 1
    X_CO = X_WC.inverse() @ X_true
    turned = X_CO @ RigidTransform(RollPitchYaw(0.0, 0.0, np.pi), [0.0, 0.0, 0.0])
    spacing_px = tracker._point_spacing_O * info.focal_x() / X_CO.translation()[2]
    assert spacing_px > 3.0                     # cells of 2 x 2 pixels
    recall = tracker.mask_recall(np.stack([X_CO.rotation().matrix(), turned.rotation().matrix()]),
                                 np.stack([X_CO.translation(), turned.translation()]), mask)
    assert recall[0] > 0.99 and recall[1] < recall[0] - 0.02, recall


def _open_bucket():
    """An open cylinder 120 mm across and 110 mm tall, 5 mm walls and a 6 mm bottom, its frame at its
    base centre."""
    outer = trimesh.creation.cylinder(radius=0.06, height=0.11, sections=64)
    inner = trimesh.creation.cylinder(radius=0.055, height=0.11, sections=64)
    inner.apply_translation((0.0, 0.0, 0.006))
    mesh = trimesh.boolean.difference([outer, inner], engine="manifold")
    mesh.apply_translation((0.0, 0.0, 0.055))
    return mesh


def test_view_weights_are_the_models_own_view_of_itself():
    # An open bucket seen from 62 degrees above the table: the inside of its bottom faces the camera,
    # but the near wall hides a part of it. Where the surface faces the camera squarely enough to be
    # measured (min_facing_cos), view_weights tells the points in view as ray casting the mesh does,
    # and facing the camera alone does not.
    mesh = _open_bucket()
    points, faces = trimesh.sample.sample_surface_even(mesh, 2048, seed=0)
    model = types.SimpleNamespace(points_O=np.asarray(points), normals_O=mesh.face_normals[faces])
    tracker, _ = make(model)
    X_WO = RigidTransform(RollPitchYaw(0.0, 0.0, 0.3), [0.0, 0.0, -0.05])
    X_CO = look_at(np.array([0.15, -0.15, 0.45]), [0.0, 0.0, 0.0]).inverse() @ X_WO
    R, t = X_CO.rotation().matrix(), X_CO.translation()
    weights = tracker.view_weights(R[None], t[None])[0]
    # The truth: a ray from the camera to each point first meets the mesh at that point.
    p_C = model.points_O @ R.T + t
    m = mesh.copy()
    m.apply_transform(X_CO.GetAsMatrix4())
    rays = p_C / np.linalg.norm(p_C, axis=1, keepdims=True)
    hits, index, _ = m.ray.intersects_location(np.zeros_like(rays), rays, multiple_hits=False)
    first = np.full(len(rays), np.inf)
    first[index] = np.linalg.norm(hits, axis=1)
    seen = first > np.linalg.norm(p_C, axis=1) - 0.002
    cos = -np.sum((model.normals_O @ R.T) * rays, axis=1)
    measured = cos >= DepthTrackerParams().min_facing_cos
    inside_bottom = (np.abs(model.points_O[:, 2] - 0.006) < 1e-4) & (model.normals_O[:, 2] > 0.99)
    assert (cos[inside_bottom] > 0).all() and 0.2 < seen[inside_bottom].mean() < 0.8
    in_view = weights > 0
    assert np.mean(in_view[measured] == seen[measured]) > 0.93, np.mean(in_view[measured] == seen[measured])
    assert np.mean((cos > 0)[measured] == seen[measured]) < 0.86
    # What the registration takes from it: the centroid of the surface in view, as the depth image
    # samples it. Facing the camera alone puts it 11 mm off, into the bucket.
    truth = seen * np.clip(cos, 0.0, None) / p_C[:, 2] ** 2
    centroid_O = truth @ model.points_O / truth.sum()
    assert np.linalg.norm(weights @ model.points_O / weights.sum() - centroid_O) < 0.004
    assert np.linalg.norm(model.points_O[cos > 0].mean(axis=0) - centroid_O) > 0.008
    # A point's weight is the share of the image its patch covers: cos over depth squared.
    np.testing.assert_allclose(weights[in_view], (cos / p_C[:, 2] ** 2)[in_view], rtol=1e-9)
    # Poses are batched: the same answer beside another pose.
    both = tracker.view_weights(np.stack([R, np.eye(3)]), np.stack([t, [0.0, 0.0, 0.5]]))
    np.testing.assert_allclose(both[0], weights, rtol=1e-12)


def test_an_open_bucket_on_the_table_is_registered_upright(tmp_path):
    # sim_static, the bucket where `vitadrake evaluate` draws it at seeds 2 and 4. Placed by its
    # camera-facing surface, whose centroid includes the hidden inside of its bottom, the registration
    # turned it upside down at both (translation error 110 mm: its frame is at its base).
    from vitadrake.eval.episode import run_episode
    from vitadrake.eval.evaluate import with_mesh_object
    from vitadrake.geometry.mesh_io import write_obj_with_normals
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario

    path = tmp_path / "bucket.obj"
    write_obj_with_normals(_open_bucket(), path)
    for seed in (2, 4):
        base = load_scenario(diagrams_dir() / "sim_static.yaml", scenario_text=f"{{random_seed: {seed}, duration_s: 0.1}}")
        report = run_episode(with_mesh_object(base, "bucket", path), str(tmp_path / f"out{seed}"), progress=False,
                             record=False)["first_registration"]
        assert report is not None and report["translation_error_m"] < 0.01, (seed, report)
        assert report["add_s_m"] < 0.005, (seed, report)


def test_a_hypothesis_is_scored_down_by_its_share_behind_the_plane_round_the_mask(box_stand_in):
    # The box standing on a table seen from above at an angle: the plane round its mask is the table's,
    # its normal towards the camera. At the truth no model point is behind it; sunk 5 cm into it, the
    # part below the table is; with the tolerance at 0 nothing is counted.
    table = trimesh.creation.box(extents=(1.0, 1.0, 0.02))
    table.apply_translation((0.0, 0.0, -0.061))                      # its top 1 mm under the box
    X_WO = RigidTransform(RollPitchYaw(0.0, 0.0, 0.4), [0.0, 0.0, 0.0])
    depth, label = render([(X_WO, BOX), (RigidTransform(), table)])
    tracker, _ = make(box_stand_in)
    n, p0 = tracker.plane_around(depth.astype(float), label == 1)
    n_W = X_WC.rotation().multiply(n)
    assert n_W[2] == pytest.approx(1.0, abs=0.02)                     # the table's normal, up
    assert X_WC.multiply(p0)[2] == pytest.approx(-0.051, abs=0.003)
    X_CO = X_WC.inverse() @ X_WO
    sunk = X_WC.inverse() @ RigidTransform(X_WO.rotation(), [0.0, 0.0, -0.05])
    R = np.stack([X_CO.rotation().matrix(), sunk.rotation().matrix()])
    t = np.stack([X_CO.translation(), sunk.translation()])
    behind = tracker.share_behind(R, t, (n, p0))
    assert behind[0] == 0.0 and 0.25 < behind[1] < 0.5               # the bottom 4 of its 10 cm, and its base
    off, _ = make(box_stand_in, registration_support_tolerance_m=0.0)
    np.testing.assert_array_equal(off.share_behind(R, t, (n, p0)), [0.0, 0.0])
    assert tracker.plane_around(depth.astype(float), np.zeros_like(label, dtype=bool)) is None


def test_the_support_plane_is_the_plane_most_points_lie_on():
    from vitadrake.backbones.depth_tracker import support_plane

    rng = np.random.default_rng(1)
    table = np.column_stack([rng.uniform(-0.2, 0.2, (600, 2)), np.full(600, 0.3)])   # z = 0.3, in C
    clutter = rng.uniform([-0.1, -0.1, 0.2], [0.1, 0.1, 0.29], (300, 3))
    points = np.vstack([table, clutter])
    n, p0 = support_plane(points)
    assert abs(n[2]) == pytest.approx(1.0, abs=1e-6) and p0[2] == pytest.approx(0.3, abs=1e-9)
    again = support_plane(points)
    np.testing.assert_array_equal(again[0], n)                       # a fixed seed: the same plane
    # No plane holds half of a ball's surface points, and too few points give none.
    ball = rng.normal(size=(800, 3))
    assert support_plane(0.05 * ball / np.linalg.norm(ball, axis=1, keepdims=True)) is None
    assert support_plane(table[:40]) is None


def test_the_segmentation_drops_the_table_under_a_thin_slab():
    """A 12 mm slab on a table: the segmentation's depth window (3 cm) takes in the table around it; with
    the supporting plane dropped, only the slab's own points are left."""
    slab = trimesh.creation.box(extents=(0.10, 0.06, 0.012))
    table = trimesh.creation.box(extents=(0.6, 0.6, 0.02))
    X_WS = RigidTransform(RotationMatrix.MakeZRotation(0.3), [0.0, 0.0, 0.006])
    depth, _ = render([(X_WS, slab), (RigidTransform([0.0, 0.0, -0.01]), table)])
    points, faces = trimesh.sample.sample_surface_even(slab, 2048, seed=0)
    model = types.SimpleNamespace(points_O=np.asarray(points), normals_O=slab.face_normals[faces])
    X_CS = X_WC.inverse() @ X_WS
    R, t = X_CS.rotation().matrix(), X_CS.translation()
    heights = {}
    for ring in (0, 20):
        tracker, _ = make(model, support_plane_ring_px=ring)
        p_C = tracker.segment(depth.astype(float), R, t)
        heights[ring] = (p_C @ X_WC.rotation().matrix().T + X_WC.translation())[:, 2]
    assert np.sum(heights[0] < 0.002) > 100                          # the table, taken for the slab
    assert np.all(heights[20] > 0.005) and np.sum(heights[20] > 0.011) > 100   # the slab's top stays
    with pytest.raises(ValueError, match="support_plane_ring_px"):
        DepthTrackerParams(support_plane_ring_px=-1).validate()


def test_a_15mm_slab_on_the_table_is_tracked_with_the_support_plane_dropped_by_default(tmp_path):
    """End to end on sim_static with the shipped parameters: the supporting plane is dropped (ring 20
    px). Without it (``support_plane_ring_px: 0``) the tracker loses the slab and takes it up again 22 cm
    away, sunk into the table (ADD-S AUC 52, this test fails); with it, it stays on the slab."""
    from vitadrake.eval.episode import run_episode
    from vitadrake.geometry.mesh_io import write_obj_with_normals
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario, with_object

    path = tmp_path / "slab.obj"
    write_obj_with_normals(trimesh.creation.box(extents=(0.10, 0.06, 0.015)), path)
    assert DepthTrackerParams().support_plane_ring_px == 20
    scenario = with_object(load_scenario(diagrams_dir() / "sim_static.yaml"), path)
    assert scenario.backbone.name == "depth_tracker" and not scenario.backbone.parameters
    metrics = run_episode(scenario, str(tmp_path / "out"), progress=False)
    assert metrics["visual"]["add_s_auc"] > 90.0, metrics["visual"]


def _finger_beside(X_WO):
    """A 2 x 2 x 8 cm "finger" 35 mm beside the box across the view, 1 cm nearer the camera: inside the
    box's dilated silhouette and depth window. (depth, robot mask as an ImageLabel16I, finger pixels)."""
    finger = trimesh.creation.box(extents=(0.02, 0.02, 0.08))
    R_WC = X_WC.rotation().matrix()
    X_WF = RigidTransform(X_WO.rotation(), X_WO.translation() + 0.035 * R_WC[:, 0] - 0.01 * R_WC[:, 2])
    depth, label = render([(X_WO, BOX), (X_WF, finger)])
    return depth, label_image((label == 2).astype(np.int16)), label == 2


def test_with_exclude_robot_the_robots_pixels_stay_out_of_the_segmentation_and_the_track(box_stand_in):
    """A finger beside the object: its depth points fall in the object's segmentation and ICP pulls the
    pose 15 mm onto it in five frames (measured); with ``exclude_robot`` and the finger's pixels as the
    robot mask, the segmentation holds only the box's surface and the pose stays within 1 mm."""
    depth, robot_mask, finger = _finger_beside(X_WO0)
    assert finger.sum() > 100
    X_CO = X_WC.inverse() @ X_WO0
    errors = {}
    for exclude in (False, True):
        tracker, ctx = make(box_stand_in, exclude_robot=exclude)
        P = tracker.segment(depth.astype(float), X_CO.rotation().matrix(), X_CO.translation(),
                            finger if exclude else None)
        _, off_surface, _ = trimesh.proximity.closest_point(BOX, (P - X_CO.translation()) @ X_CO.rotation().matrix())
        assert (np.sum(off_surface > 0.003) == 0) if exclude else (np.sum(off_surface > 0.003) > 100)
        clear, _ = render([(X_WO0, BOX)])
        step(tracker, ctx, clear, initial_pose=X_WO0, robot_mask=label_image(np.zeros((H, W), np.int16)))
        for _ in range(5):
            s = step(tracker, ctx, depth, robot_mask=robot_mask)
        assert s.status.state == "tracking"
        errors[exclude] = pose_error(s.X_WO, X_WO0)[0]
    assert errors[True] < 0.001 and errors[False] > 0.008, errors


def test_exclude_robot_is_on_by_default_and_the_option_is_read_from_the_scenario(box_stand_in):
    assert DepthTrackerParams().exclude_robot is True
    # The robot_mask input unconnected (a Diagram of one's own, no robot in view): nothing is left out.
    # (The station refuses a front end without a robot mask: tests/test_station.py.)
    tracker, ctx = make(box_stand_in, exclude_robot=True)
    depth, _ = render([(X_WO0, BOX)])
    s = step(tracker, ctx, depth, initial_pose=X_WO0)
    assert s.status.state == "tracking" and pose_error(s.X_WO, X_WO0)[0] < 0.002
    with pytest.raises(ValueError, match="exclude_robot"):
        DepthTrackerParams(exclude_robot="yes").validate()
    from vitadrake.backbones.depth_tracker import params_from_backbone_config
    from vitadrake.scenario import BackboneConfig

    config = BackboneConfig(name="depth_tracker", parameters={"exclude_robot": "false"})
    assert params_from_backbone_config(config).exclude_robot is False
    # Off, the mask port is never read: a mask of the wrong size (an error when read) changes nothing.
    wrong = label_image(np.zeros((2, 2), np.int16))
    tracker, ctx = make(box_stand_in, exclude_robot=True)
    with pytest.raises(ValueError, match="robot_mask"):
        step(tracker, ctx, depth, initial_pose=X_WO0, robot_mask=wrong)
    tracker, ctx = make(box_stand_in, exclude_robot=False)
    assert step(tracker, ctx, depth, initial_pose=X_WO0, robot_mask=wrong).status.state == "tracking"


def test_axis_turns_are_the_23_turns_of_the_cube_but_the_identity():
    S = axis_turns()
    assert S.shape == (23, 3, 3)
    assert np.allclose(S @ np.swapaxes(S, 1, 2), np.eye(3)) and np.allclose(np.linalg.det(S), 1.0)
    assert len({tuple(np.rint(M).astype(int).ravel()) for M in S}) == 23
    assert not any(np.allclose(M, np.eye(3)) for M in S)
    # Closed with the identity under composition: a group (the cube's 24 rotations).
    group = {tuple(np.rint(M).astype(int).ravel()) for M in np.concatenate([S, np.eye(3)[None]])}
    assert all(tuple(np.rint(A @ B).astype(int).ravel()) in group for A in S for B in S)


def registration_inputs(tracker, X_WO, mesh, seed, X_WC=X_WC, info=INFO):
    """What a registration from the mask works on, for ``mesh`` at ``X_WO`` ray cast with 2 mm depth
    noise quantized to 1 mm (the simulated cameras'): (z, mask, mask points P, unmeasured, plane)."""
    depth, label = render([(X_WO, mesh)], X_WC=X_WC, info=info)
    z, mask = depth.astype(float), label == 1
    z = np.round(z + np.random.default_rng(seed).normal(0.0, 0.002, z.shape), 3)
    return z, mask, tracker.mask_points(z, mask), mask & ~np.isfinite(z), tracker.plane_around(z, mask)


@pytest.fixture(scope="module")
def studded_block():
    """A 36 x 32 x 34 mm block with one stud 10 mm across and 4 mm proud, off the centre of its top: all
    but symmetric under a half turn about its vertical axis (the shipped toy block's shape)."""
    body = trimesh.creation.box(extents=(0.036, 0.032, 0.034))
    stud = trimesh.creation.cylinder(radius=0.005, height=0.006, sections=32)
    stud.apply_translation((0.008, 0.006, 0.017 + 0.001))
    mesh = trimesh.boolean.union([body, stud], engine="manifold")
    points, faces = trimesh.sample.sample_surface_even(mesh, 2048, seed=0)
    return mesh, types.SimpleNamespace(points_O=np.asarray(points), normals_O=mesh.face_normals[faces])


def test_a_registration_turned_half_round_by_a_stud_the_score_cannot_see_is_turned_back(studded_block):
    # The stud is about 3 depth pixels across here; the registration's score counts points within
    # inlier_distance_m (4 mm) and scores the block turned half round about as well as the truth. A turn
    # that scores within registration_tie replaces the pose when the depth points fit it closer (the
    # ICP's own cost) by more than registration_turn_z standard errors: best_turn takes the half turn
    # back to the truth.
    mesh, model = studded_block
    # As the simulated scenes see it: 320 x 240, 75 cm away.
    info = CameraInfo(320, 240, 240.0, 240.0, 159.5, 119.5)
    X_WC = look_at(np.array([0.53, -0.53, 0.2]), [0.0, 0.0, 0.0])
    tracker = DepthTracker(model, info, 1 / 30, DepthTrackerParams())
    X_true = RigidTransform(RollPitchYaw(0.0, 0.0, 0.4), [0.0, 0.0, 0.0])
    z, mask, P, unmeasured, plane = registration_inputs(tracker, X_true, mesh, 1, X_WC=X_WC, info=info)
    X_CO = X_WC.inverse() @ X_true
    centre = tracker._center_O
    half = RigidTransform(RotationMatrix.MakeZRotation(np.pi), centre - RotationMatrix.MakeZRotation(np.pi) @ centre)
    X_CO_turned = X_CO @ half
    fits = [tracker._refine_and_score(z, X.rotation().matrix()[None], X.translation()[None], P, "mask", unmeasured)
            for X in (X_CO, X_CO_turned)]
    assert np.rad2deg(pose_error(RigidTransform(RotationMatrix(fits[1].R), fits[1].t), X_CO)[1]) > 170
    scores = tracker._registration_scores(fits, P, mask, plane)
    assert abs(scores[0] - scores[1]) < tracker.params.registration_tie, scores   # the score cannot tell
    costs = tracker.icp_costs(np.array([f.R for f in fits]), np.array([f.t for f in fits]), P)
    gain = costs[1] - costs[0]
    assert gain.mean() > 2.0 * gain.std(ddof=1) / np.sqrt(len(P))   # closer, past the noise
    chosen = tracker.best_turn(fits[1], z, mask, P, unmeasured, plane)
    dt, dr = pose_error(RigidTransform(RotationMatrix(chosen.R), chosen.t), X_CO)
    assert dt < 0.002 and np.rad2deg(dr) < 3.0, (dt, np.rad2deg(dr))
    # And the whole registration from the mask lands there, with the turns on.
    registered = tracker.register_from_mask(z, mask)
    dt, dr = pose_error(RigidTransform(RotationMatrix(registered.R), registered.t), X_CO)
    assert dt < 0.002 and np.rad2deg(dr) < 3.0, (dt, np.rad2deg(dr))
    # A fit closer by less than registration_turn_z standard errors is noise: the turn is not taken.
    strict = DepthTracker(model, info, 1 / 30, DepthTrackerParams(registration_turn_z=1e3))
    kept = strict.best_turn(fits[1], z, mask, P, unmeasured, plane)
    assert kept is fits[1]


def test_a_turn_that_fits_a_symmetric_box_as_well_by_chance_is_not_taken(box_stand_in):
    # The box is symmetric under its half turns: the turns fit the depth as the pose does, but for the
    # noise. The closest of them by chance was taken (registration_turn_z tiny: this test fails).
    tracker = DepthTracker(box_stand_in, INFO, 1 / 30, DepthTrackerParams())
    z, mask, P, unmeasured, plane = registration_inputs(tracker, X_WO0, BOX, 0)
    X_CO = X_WC.inverse() @ X_WO0
    fit = tracker._refine_and_score(z, X_CO.rotation().matrix()[None], X_CO.translation()[None], P, "mask",
                                    unmeasured)
    assert tracker.best_turn(fit, z, mask, P, unmeasured, plane) is fit
