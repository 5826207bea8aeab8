"""RobotModel on the manufacturer's Ability Hand (PSYONIC's right-hand URDF, imported with import_hand_urdf).

The reference data lives beside the repository in shared/data/psyonic_ability_hand; without it these
tests are skipped. Each check compares RobotModel against Drake directly: the plant's own frame poses
for the taxels, and an independently built plant's SceneGraph for the point cloud.
"""

import dataclasses
import warnings
from pathlib import Path

import numpy as np
import pytest

import vitadrake

HAND_DATA = Path(vitadrake.__file__).parents[2] / "shared" / "data" / "psyonic_ability_hand"
RIGHT = HAND_DATA / "ability_hand_right_large.urdf"
if not RIGHT.is_file():
    pytest.skip(f"PSYONIC Ability Hand reference data not found: expected {RIGHT} (the shared/data folder "
                "beside the repository)", allow_module_level=True)

from pydrake.math import RigidTransform, RollPitchYaw  # noqa: E402
from pydrake.multibody.parsing import Parser  # noqa: E402
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig  # noqa: E402
from pydrake.systems.framework import DiagramBuilder  # noqa: E402

from vitadrake.geometry.descriptions import CoupledJoint  # noqa: E402
from vitadrake.geometry.pose import transform_points  # noqa: E402
from vitadrake.geometry.robot_model import RobotModel, RobotSpec  # noqa: E402
from vitadrake.geometry.urdf_import import UrdfRepairWarning, import_hand_urdf  # noqa: E402

X_WB = RigidTransform(RollPitchYaw(0.3, -0.2, 1.0), [0.1, -0.2, 0.5])
JOINTS = ["index_q1", "index_q2", "middle_q1", "middle_q2", "ring_q1", "ring_q2", "pinky_q1", "pinky_q2",
          "thumb_q1", "thumb_q2"]
MIMIC = 1.05851325
# A bent hand (distal joints follow the URDF's mimic multiplier).
Q_BENT = np.array([0.8, 0.8 * MIMIC, 0.3, 0.3 * MIMIC, 1.2, 1.2 * MIMIC, 0.5, 0.5 * MIMIC, -0.9, 0.7])


@pytest.fixture(scope="module")
def hand():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UrdfRepairWarning)  # fsr29's rrpy, joint friction: tested elsewhere
        return import_hand_urdf(RIGHT)


@pytest.fixture(scope="module")
def model(hand):
    return RobotModel([RobotSpec(hand=hand, X_WB=X_WB)], point_spacing=0.004)


@pytest.fixture(scope="module")
def model_at_origin(hand):
    return RobotModel([RobotSpec(hand=hand)], point_spacing=0.004)


@pytest.fixture(scope="module")
def reference(hand):
    """An independent plant of the same file, welded at X_WB: (plant, scene_graph, diagram context)."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.0), builder)
    Parser(plant).AddModels(str(hand.model_path()))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName(hand.base_frame), X_WB)
    plant.Finalize()
    diagram = builder.Build()
    return plant, scene_graph, diagram.CreateDefaultContext()


def _set(plant, context, q):
    for name, value in zip(JOINTS, q):
        plant.GetJointByName(name).set_angle(context, value)


def _nearest_geometry(reference, q, points_W):
    """Per point: |signed distance| to the nearest collision geometry, that geometry's body name, and the
    gap to the second nearest geometry, from the reference plant's SceneGraph at q."""
    plant, scene_graph, context = reference
    _set(plant, plant.GetMyMutableContextFromRoot(context), q)
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    inspector = query.inspector()
    distance, body, gap = [], [], []
    for p in points_W:
        hits = sorted(query.ComputeSignedDistanceToPoint(p, threshold=0.05), key=lambda h: abs(h.distance))
        distance.append(abs(hits[0].distance))
        body.append(plant.GetBodyFromFrameId(inspector.GetFrameId(hits[0].id_G)).name())
        gap.append(abs(hits[1].distance) - abs(hits[0].distance) if len(hits) > 1 else np.inf)
    return np.array(distance), np.array(body), np.array(gap)


# ------------------------------------------------------------------ sizes, order, taxels

def test_sizes_and_order(model):
    assert model.num_positions() == 10
    assert model.position_names() == [f"robot0_hand_{j}_q" for j in JOINTS]
    np.testing.assert_array_equal(model.default_positions(), np.zeros(10))
    assert model.num_taxels() == 30
    assert model.taxels.names == [f"ability_hand/fsr{i}" for i in range(30)]


def test_taxels_at_zero_are_the_plants_fsr_frames(model):
    plant = model.plant
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, np.zeros(10))
    p_WS, n_WS = model.taxels_W(np.zeros(10))
    assert p_WS.shape == n_WS.shape == (30, 3)
    for i in range(30):
        X_WF = plant.CalcRelativeTransform(context, plant.world_frame(),
                                           plant.GetFrameByName(f"fsr{i}", model.hand_instances[0]))
        np.testing.assert_allclose(p_WS[i], X_WF.translation(), atol=1e-12, err_msg=f"fsr{i}")
        np.testing.assert_allclose(n_WS[i], X_WF.rotation().matrix()[:, 2], atol=1e-12, err_msg=f"fsr{i}")


def test_taxels_follow_the_joints(model, reference):
    plant, _, context = reference
    plant_context = plant.GetMyMutableContextFromRoot(context)
    _set(plant, plant_context, Q_BENT)
    p_WS, n_WS = model.taxels_W(Q_BENT)
    for i in range(30):
        X_WF = plant.CalcRelativeTransform(plant_context, plant.world_frame(), plant.GetFrameByName(f"fsr{i}"))
        np.testing.assert_allclose(p_WS[i], X_WF.translation(), atol=1e-12, err_msg=f"fsr{i}")
        np.testing.assert_allclose(n_WS[i], X_WF.rotation().matrix()[:, 2], atol=1e-12, err_msg=f"fsr{i}")
    # Bending only the index finger moves taxels 0-5 and no other.
    q = np.zeros(10)
    q[:2] = Q_BENT[:2]
    moved = np.linalg.norm(model.taxels_W(q)[0] - model.taxels_W(np.zeros(10))[0], axis=1)
    assert np.all(moved[:6] > 0.01) and np.all(moved[6:] == 0)


@pytest.mark.parametrize("q", [np.zeros(10), Q_BENT], ids=["zero", "bent"])
def test_taxels_and_points_move_with_the_base_pose(model, model_at_origin, q):
    p_WS, n_WS = model.taxels_W(q)
    p_BS, n_BS = model_at_origin.taxels_W(q)
    np.testing.assert_allclose(p_WS, transform_points(X_WB, p_BS), atol=1e-12)
    np.testing.assert_allclose(n_WS, n_BS @ X_WB.rotation().matrix().T, atol=1e-12)
    assert np.min(np.linalg.norm(p_WS - p_BS, axis=1)) > 0.1  # the base pose is not a no-op
    np.testing.assert_allclose(model.robot_points_W(q), transform_points(X_WB, model_at_origin.robot_points_W(q)),
                               atol=1e-12)


# ------------------------------------------------------------------ the robot point cloud

def test_robot_points_lie_on_the_collision_geometry(model, reference):
    assert model.num_points >= 1000
    points = model.robot_points_W(Q_BENT)
    assert points.shape == (model.num_points, 3) and np.all(np.isfinite(points))
    distance, body, _ = _nearest_geometry(reference, Q_BENT, points)
    # Samples of the hull surfaces, evened out on a 4 mm voxel grid (a voxel's average sits a little
    # inside a curved surface): on the surface to a fraction of the spacing.
    assert distance.max() < 0.002, distance.max()
    assert np.percentile(distance, 90) < 0.0005
    # Every collision body is covered, each by a share of points that grows with its size.
    plant = reference[0]
    collision_bodies = {plant.get_body(i).name() for i in plant.GetBodyIndices(plant.GetModelInstanceByName(
        "ability_hand")) if plant.GetCollisionGeometriesForBody(plant.get_body(i))}
    assert len(collision_bodies) == 11
    counts = {name: int(np.sum(body == name)) for name in collision_bodies}
    assert min(counts.values()) >= 50, counts
    assert counts["base"] > 500, counts


def test_robot_points_move_rigidly_with_their_body(model, reference):
    q0 = np.zeros(10)
    q1 = q0.copy()
    q1[:2] = [0.8, 0.8 * MIMIC]  # bend the index finger only
    P0, P1 = model.robot_points_W(q0), model.robot_points_W(q1)
    _, body, gap = _nearest_geometry(reference, q0, P0)
    clear = gap > 0.001  # points not near two geometries: their body is known from the geometry alone
    assert clear.mean() > 0.9
    R0, t0 = model.body_poses(q0)
    R1, t1 = model.body_poses(q1)
    index = {b.name(): i for i, b in enumerate(model.bodies)}
    for name in np.unique(body[clear]):
        i, sel = index[name], clear & (body == name)
        predicted = ((P0[sel] - t0[i]) @ R0[i]) @ R1[i].T + t1[i]  # the body's own motion
        np.testing.assert_allclose(P1[sel], predicted, atol=1e-12, err_msg=name)
    moved = np.linalg.norm(P1 - P0, axis=1)
    distal, palm = clear & (body == "index_L2"), clear & (body == "base")
    assert distal.sum() > 50 and palm.sum() > 500
    assert np.all(moved[distal] > 0.01)
    assert np.all(moved[palm] == 0)
    for finger in ("middle", "ring", "pinky", "thumb"):
        assert np.all(moved[clear & np.char.startswith(body, finger)] == 0)


# ------------------------------------------------------------------ input checks

def test_check_positions_errors(model):
    np.testing.assert_array_equal(model.check_positions(Q_BENT), Q_BENT)
    with pytest.raises(ValueError, match=r"^robot_positions: expected 10 joint positions.*got 9"):
        model.check_positions(np.zeros(9))
    with pytest.raises(ValueError, match=r"^q_measured: expected 10 .*got 11"):
        model.check_positions(np.zeros(11), name="q_measured")
    q = Q_BENT.copy()
    q[3] = np.nan
    with pytest.raises(ValueError, match=r"^robot_positions: .*finite.*robot0_hand_middle_q2_q"):
        model.check_positions(q)
    q[3] = np.inf
    with pytest.raises(ValueError, match=r"^hand_q: .*finite"):
        model.check_positions(q, name="hand_q")
    # Every query at q goes through the check.
    for query in (model.taxels_W, model.robot_points_W, model.body_poses):
        with pytest.raises(ValueError, match="expected 10"):
            query(np.zeros(12))


# ------------------------------------------------------------------ two hands

def test_two_hands_in_one_model(hand, model, model_at_origin):
    X_WB2 = RigidTransform(RollPitchYaw(0.0, 0.5, -2.0), [-0.4, 0.3, 0.2])
    both = RobotModel([RobotSpec(hand=hand, X_WB=X_WB, name="first"),
                       RobotSpec(hand=hand, X_WB=X_WB2, name="second")], point_spacing=0.004)
    assert both.num_positions() == 20
    assert both.position_names() == ([f"first_hand_{j}_q" for j in JOINTS]
                                     + [f"second_hand_{j}_q" for j in JOINTS])
    assert both.num_taxels() == 60
    assert both.taxels.names == [f"first/fsr{i}" for i in range(30)] + [f"second/fsr{i}" for i in range(30)]
    # Taxel order: the first hand's 30 (its own layout order), then the second hand's.
    q = np.concatenate([Q_BENT, np.zeros(10)])
    p_WS, _ = both.taxels_W(q)
    np.testing.assert_allclose(p_WS[:30], model.taxels_W(Q_BENT)[0], atol=1e-12)
    np.testing.assert_allclose(p_WS[30:], transform_points(X_WB2, model_at_origin.taxels_W(np.zeros(10))[0]),
                               atol=1e-12)
    # The same hand twice (its own random samples, so counts differ slightly).
    assert both.num_points == pytest.approx(2 * model.num_points, rel=0.05)
    with pytest.raises(ValueError, match="expected 20"):
        both.taxels_W(Q_BENT)


def test_couplings_fill_in_the_distal_joints(model, hand):
    """A device reports the driving joints; apply_couplings sets each distal joint from its driver by the
    hand's coupling (here the manufacturer's mimic multiplier), and leaves the other joints alone."""
    q = np.array([0.8, 0.0, 0.3, 0.0, 1.2, 0.0, 0.5, 0.0, -0.9, 0.7])
    np.testing.assert_allclose(model.apply_couplings(q), Q_BENT, atol=1e-12)
    broken = dataclasses.replace(hand, coupled_joints=[CoupledJoint("index_q2", "index_q1", "cubic:2")])
    with pytest.raises(ValueError, match=r"coupling 'cubic:2' of joint 'index_q2' is unknown"):
        RobotModel([RobotSpec(hand=broken)])
    missing = dataclasses.replace(hand, coupled_joints=[CoupledJoint("index_q3", "index_q1", "linear:1")])
    with pytest.raises(ValueError, match=r"coupled joint 'index_q3' is not in its model"):
        RobotModel([RobotSpec(hand=missing)])


def test_each_hands_palm_is_the_body_its_taxels_hang_from(hand, model):
    """The palm (what carries a held pose, RobotModel.palm_poses_W) of the Ability Hand is its base:
    the nearest body every fingertip's taxels descend from. It stays put while the fingers close,
    and each of two hands has its own."""
    assert [b.name() for b in model.palm_bodies()] == [hand.base_frame]
    open_, closed = model.palm_poses_W(np.zeros(10)), model.palm_poses_W(Q_BENT)
    np.testing.assert_allclose(open_, closed, atol=1e-12)
    np.testing.assert_allclose(open_[0], X_WB.GetAsMatrix4(), atol=1e-12)
    # The fingertips' taxels do move as the fingers close.
    assert np.linalg.norm(model.taxels_W(Q_BENT)[0] - model.taxels_W(np.zeros(10))[0], axis=1).max() > 0.02
    X_WB2 = RigidTransform(RollPitchYaw(0.0, 0.5, -2.0), [-0.4, 0.3, 0.2])
    both = RobotModel([RobotSpec(hand=hand, X_WB=X_WB, name="first"),
                       RobotSpec(hand=hand, X_WB=X_WB2, name="second")], point_spacing=0.004)
    palms = both.palm_poses_W(np.zeros(20))
    np.testing.assert_allclose(palms[1], X_WB2.GetAsMatrix4(), atol=1e-12)
    assert list(both.taxels.hand) == [0] * 30 + [1] * 30
