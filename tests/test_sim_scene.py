"""vitadrake.sim.scene: the simulated plant of a scenario (table, robots, free objects)."""

import numpy as np
import pytest
import trimesh
from pydrake.common.schema import Transform
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from vitadrake.geometry.robot_model import RobotModel, RobotSpec
from vitadrake.scenario import ObjectConfig, RobotConfig, Scenario, load_scenario, resolve_path
from vitadrake.sim.scene import build_scene, convex_decomposition

MIMIC = 1.05851325
# The default scenario's mug, put on the table in front of the robot (Scenario's own default pose, the
# identity, has the mug half inside the table and is rejected: see test_object_inside_table_raises).
MUG_ON_TABLE = ("{objects: [{name: mug, description: models/objects/mug/mug.yaml, "
                "X_WO_initial: {translation: [0.5, 0.2, 0.0476]}}]}")


def _build(scenario):
    builder = DiagramBuilder()
    scene = build_scene(scenario, builder)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    return scene, diagram, context


def _hold(scene, plant_context):
    for instance in scene.robot_instances():
        scene.plant.get_desired_state_input_port(instance).FixValue(
            plant_context, scene.hold_desired_state(plant_context, instance))


def _max_penetration(scene, diagram_context, name_prefix):
    query = scene.scene_graph.get_query_output_port().Eval(scene.scene_graph.GetMyContextFromRoot(diagram_context))
    inspector = query.inspector()
    depths = [p.depth for p in query.ComputePointPairPenetration()
              if any(inspector.GetName(g).startswith(name_prefix) for g in (p.id_A, p.id_B))]
    return max(depths, default=0.0)


@pytest.fixture(scope="module")
def default_scene():
    return _build(load_scenario(scenario_text=MUG_ON_TABLE))


def test_default_scenario_builds_with_objects_as_the_only_free_bodies(default_scene):
    scene, diagram, context = default_scene
    plant = scene.plant
    assert plant.is_finalized() and plant.time_step() > 0
    free = plant.GetFloatingBaseBodies()
    assert free == {o.body.index() for o in scene.objects}
    assert [o.name for o in scene.objects] == ["mug"]
    assert sorted(scene.model_instances) == ["mug", "robot_arm", "robot_hand"]
    mug = scene.objects[0]
    assert mug.mass == pytest.approx(0.3)
    assert plant.get_body(mug.body.index()).default_mass() == pytest.approx(0.3)
    assert len(mug.collision_pieces) > 1
    assert len(plant.GetCollisionGeometriesForBody(mug.body)) == len(mug.collision_pieces)
    # Arm (6 from the URDF) and hand (its 6 motors; the 4 mimic-coupled distal joints stay unactuated).
    assert plant.num_actuators() == 12
    for instance in scene.robot_instances():
        for index in plant.GetJointActuatorIndices(instance):
            assert plant.get_joint_actuator(index).has_controller()
    # The default context already holds the initial pose.
    X = plant.GetFreeBodyPose(plant.GetMyContextFromRoot(context), mug.body)
    np.testing.assert_allclose(X.translation(), [0.5, 0.2, 0.0476])
    assert _max_penetration(scene, context, "") == 0.0


def test_robot_position_selection_matches_robot_model_order():
    scenario = Scenario(
        robots=[RobotConfig(name="right", X_WB=Transform(RigidTransform([0.0, -0.4, 0.0]))),
                RobotConfig(name="left", arm="", hand="models/hands/ability_hand_left.yaml",
                            X_WB=Transform(RigidTransform(RollPitchYaw(0.2, 0.1, 0.3), [0.6, 0.5, 0.4])))],
        objects=[ObjectConfig(name="box", description="models/objects/box/box.yaml",
                              X_WO_initial=Transform(RigidTransform([0.5, 0.0, 0.0251])))])   # on the table
    scene, _, context = _build(scenario)
    specs = [RobotSpec.from_files(resolve_path(scenario, r.hand), resolve_path(scenario, r.arm) if r.arm else None,
                                  X_WB=r.X_WB.GetDeterministicValue(), X_FH=r.X_FH.GetDeterministicValue(),
                                  name=r.name)
             for r in scenario.robots]
    model = RobotModel(specs, point_spacing=0.02)
    assert scene.robot_position_names == model.position_names()
    plant = scene.plant
    names = plant.GetPositionNames(add_model_instance_prefix=True)
    assert [names[i] for i in scene.robot_position_indices] == model.position_names()
    # Independent check: the same q gives the same fingertip pose in both plants.
    rng = np.random.default_rng(0)
    plant_context = plant.GetMyMutableContextFromRoot(context)
    q = plant.GetPositions(plant_context)
    q_robot = rng.uniform(-0.5, 0.5, model.num_positions())
    q[scene.robot_position_indices] = q_robot
    plant.SetPositions(plant_context, q)
    np.testing.assert_array_equal(scene.robot_positions(plant_context), q_robot)
    model.plant.SetPositions(model._context, q_robot)
    for name in ("right_hand", "left_hand"):
        body = plant.GetBodyByName("index_L2", plant.GetModelInstanceByName(name))
        other = model.plant.GetBodyByName("index_L2", model.plant.GetModelInstanceByName(name))
        X_a = plant.EvalBodyPoseInWorld(plant_context, body)
        X_b = model.plant.EvalBodyPoseInWorld(model._context, other)
        np.testing.assert_allclose(X_a.GetAsMatrix4(), X_b.GetAsMatrix4(), atol=1e-12)
    # Velocities follow the same joints.
    v_names = plant.GetVelocityNames(add_model_instance_prefix=True)
    assert [v_names[i][:-2] for i in scene.robot_velocity_indices] == [n[:-2] for n in model.position_names()]


@pytest.mark.parametrize("name, half_height, pieces", [("box", 0.025, 1), ("mug", 0.0475, 16)])
def test_object_dropped_on_table_comes_to_rest_without_falling_through(name, half_height, pieces):
    # The box (one convex piece) rests through hydroelastic contact, the mug (16 pieces) through point
    # contact of its pieces (build_scene's object_contact="auto").
    drop = 0.02
    scenario = Scenario(
        robots=[RobotConfig(name="robot", arm="", X_WB=Transform(RigidTransform([-0.6, 0.6, 0.3])))],
        objects=[ObjectConfig(name=name, description=f"models/objects/{name}/{name}.yaml",
                              X_WO_initial=Transform(RigidTransform(RollPitchYaw(0.0, 0.0, 0.4),
                                                                    [0.3, 0.1, half_height + drop])))])
    scene, diagram, context = _build(scenario)
    plant = scene.plant
    plant_context = plant.GetMyMutableContextFromRoot(context)
    _hold(scene, plant_context)
    box = scene.objects[0].body
    assert len(scene.objects[0].collision_pieces) == pieces
    simulator = Simulator(diagram, context)
    simulator.AdvanceTo(1.0)
    X = plant.GetFreeBodyPose(plant_context, box)
    V = plant.EvalBodySpatialVelocityInWorld(plant_context, box)
    assert np.linalg.norm(V.translational()) < 0.01 and np.linalg.norm(V.rotational()) < 0.1
    assert half_height - 0.002 < X.translation()[2] < half_height + 0.001
    np.testing.assert_allclose(X.translation()[:2], [0.3, 0.1], atol=0.005)
    assert abs(X.rotation().matrix()[2, 2]) > 0.999  # still flat
    assert _max_penetration(scene, context, name) < 0.002


def test_unsupported_contact_model_and_contact_mode_raise():
    with pytest.raises(ValueError, match=r"plant_config\.contact_model"):
        build_scene(load_scenario(scenario_text="{plant_config: {contact_model: hydroelastic}}"), DiagramBuilder())
    with pytest.raises(ValueError, match=r"plant_config\.time_step"):
        build_scene(load_scenario(scenario_text="{plant_config: {time_step: 0.0}}"), DiagramBuilder())
    with pytest.raises(ValueError, match="object_contact"):
        build_scene(load_scenario(scenario_text=MUG_ON_TABLE), DiagramBuilder(), object_contact="soft")


def test_robots_hold_their_initial_pose(default_scene):
    scene, diagram, _ = default_scene
    plant = scene.plant
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    arm = plant.GetModelInstanceByName("robot_arm")
    hand = plant.GetModelInstanceByName("robot_hand")
    pose = {"shoulder_lift_joint": -1.2, "elbow_joint": 1.4, "wrist_1_joint": -0.6, "wrist_2_joint": 0.5}
    for name, angle in pose.items():
        plant.GetJointByName(name, arm).set_angle(plant_context, angle)
    for finger, q1 in (("index", 0.6), ("middle", 0.4), ("ring", 0.3), ("pinky", 0.2)):
        plant.GetJointByName(f"{finger}_q1", hand).set_angle(plant_context, q1)
        plant.GetJointByName(f"{finger}_q2", hand).set_angle(plant_context, MIMIC * q1)
    plant.GetJointByName("thumb_q1", hand).set_angle(plant_context, -0.8)
    plant.GetJointByName("thumb_q2", hand).set_angle(plant_context, 0.3)
    q0 = scene.robot_positions(plant_context)
    _hold(scene, plant_context)
    simulator = Simulator(diagram, context)
    simulator.AdvanceTo(0.5)
    error = np.degrees(np.abs(scene.robot_positions(plant_context) - q0))
    assert error.max() < 1.0, dict(zip(scene.robot_position_names, error.round(3)))


def test_curled_hand_does_not_collide_with_itself_or_its_arm(default_scene):
    scene, diagram, _ = default_scene
    plant = scene.plant
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    hand = plant.GetModelInstanceByName("robot_hand")
    for finger in ("index", "middle", "ring", "pinky"):
        plant.GetJointByName(f"{finger}_q1", hand).set_angle(plant_context, 1.74)
        plant.GetJointByName(f"{finger}_q2", hand).set_angle(plant_context, 1.84)
    plant.GetJointByName("thumb_q2", hand).set_angle(plant_context, 1.74)
    query = scene.scene_graph.get_query_output_port().Eval(scene.scene_graph.GetMyContextFromRoot(context))
    robot_bodies = {plant.get_body(b).index() for i in scene.robot_instances() for b in plant.GetBodyIndices(i)}
    for pair in query.ComputePointPairPenetration():
        bodies = {plant.GetBodyFromFrameId(query.inspector().GetFrameId(g)).index() for g in (pair.id_A, pair.id_B)}
        assert not bodies <= robot_bodies, bodies


def test_random_initial_pose_is_drawn_with_the_seed():
    text = ("{objects: [{name: box, description: models/objects/box/box.yaml, X_WO_initial: {translation: "
            "!UniformVector {min: [0.4, -0.1, 0.03], max: [0.6, 0.1, 0.05]}}}], random_seed: %d}")
    poses = []
    for seed in (1, 1, 2):
        scene, _, context = _build(load_scenario(scenario_text=text % seed))
        X = scene.plant.GetFreeBodyPose(scene.plant.GetMyContextFromRoot(context), scene.objects[0].body)
        np.testing.assert_allclose(X.translation(), scene.objects[0].X_WO_initial.translation())
        assert 0.4 <= X.translation()[0] <= 0.6 and 0.03 <= X.translation()[2] <= 0.05
        poses.append(X.translation())
    np.testing.assert_array_equal(poses[0], poses[1])
    assert not np.allclose(poses[0], poses[2])
    # set_initial_object_poses puts a moved object back.
    plant_context = scene.plant.GetMyMutableContextFromRoot(context)
    scene.plant.SetFreeBodyPose(plant_context, scene.objects[0].body, RigidTransform([0, 0, 1.0]))
    scene.set_initial_object_poses(plant_context)
    np.testing.assert_allclose(scene.plant.GetFreeBodyPose(plant_context, scene.objects[0].body).translation(),
                               poses[2])


def test_object_inside_the_table_raises():
    # The mug at the identity pose has its lower half inside the table.
    inside = load_scenario(scenario_text="{objects: [{name: mug, description: models/objects/mug/mug.yaml}]}")
    with pytest.raises(ValueError, match=r"objects\[0\]\.X_WO_initial.*table"):
        build_scene(inside, DiagramBuilder())
    build_scene(Scenario(), DiagramBuilder())  # the default scenario's mug stands on the table
    with pytest.raises(ValueError, match=r"objects\[0\]\.X_WO_initial"):
        build_scene(load_scenario(scenario_text="{objects: [{name: box, description: models/objects/box/box.yaml, "
                                                "X_WO_initial: {translation: [0.5, 0, 0.02]}}]}"), DiagramBuilder())


def test_missing_and_volumeless_meshes_raise_naming_the_field(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"objects\[0\]\.mesh"):
        build_scene(Scenario(objects=[ObjectConfig(name="x", mesh=str(tmp_path / "missing.obj"))]), DiagramBuilder())
    descriptor = tmp_path / "ghost.yaml"
    descriptor.write_text("name: ghost\nmesh: ghost.obj\nmass: 0.1\n")
    with pytest.raises(FileNotFoundError, match=r"objects\[0\]\.description.*ghost\.obj"):
        build_scene(Scenario(objects=[ObjectConfig(name="x", description=str(descriptor))]), DiagramBuilder())
    box = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    # An open box (no lid) encloses no volume.
    open_box = trimesh.Trimesh(box.vertices, box.faces[box.face_normals[:, 2] < 0.5])
    # A closed box turned inside out (every face's winding reversed): its volume is negative.
    inside_out = box.copy()
    inside_out.invert()
    # One face turned: watertight, a positive volume, but the winding is not consistent.
    one_turned = trimesh.Trimesh(box.vertices, np.vstack([box.faces[:1, ::-1], box.faces[1:]]), process=False)
    cases = [("open", open_box, r"'.*open\.obj' is not watertight"),
             ("inside_out", inside_out, r"'.*inside_out\.obj' has its triangles facing inwards"),
             ("one_turned", one_turned, r"'.*one_turned\.obj' has inconsistent face winding")]
    for name, mesh, message in cases:
        path = tmp_path / f"{name}.obj"
        mesh.export(str(path))
        with pytest.raises(ValueError, match=r"objects\[0\]\.mesh.*" + message):
            build_scene(Scenario(objects=[ObjectConfig(name="x", mesh=str(path),
                                                       X_WO_initial=Transform(RigidTransform([0.5, 0, 0.2])))]),
                        DiagramBuilder())


def _inside_convex(piece: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    hull = piece.convex_hull
    distances = points @ hull.face_normals.T - np.sum(hull.face_normals * hull.triangles[:, 0], axis=1)
    return np.all(distances <= 0.0, axis=1)


def test_mug_decomposition_keeps_the_handle_hole_open(default_scene):
    scene, _, _ = default_scene
    mug = trimesh.load(str(scene.objects[0].mesh_path), force="mesh")
    pieces = [trimesh.load(str(p), force="mesh") for p in convex_decomposition(mug)]
    assert [str(p) for p in convex_decomposition(mug)] == [str(p) for p in scene.objects[0].collision_pieces]
    assert len(pieces) > 1
    # The handle (on +x, from the wall at x = 0.04 to x = 0.0795) surrounds a hole around x = 0.055 at
    # mid-height; the cup's cavity is open around its axis.
    hole = np.array([[0.054, 0.0, 0.0], [0.054, 0.0, 0.003], [0.054, 0.0, -0.003]])
    cavity = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.03], [0.02, 0.0, 0.01]])
    points = np.vstack([hole, cavity])
    assert not mug.contains(points).any()
    assert _inside_convex(mug, points).all()  # the convex hull would fill them
    for piece in pieces:
        assert not _inside_convex(piece, points).any()
    # The pieces cover the mug: most points inside the mesh lie in some piece, and the rest (where V-HACD's
    # shrink-wrap pulls a piece a little under the surface) within 1 mm of one.
    box = np.random.default_rng(0).uniform(mug.bounds[0], mug.bounds[1], (1500, 3))
    inside = box[mug.contains(box)]
    assert len(inside) > 100
    covered = np.any([_inside_convex(p, inside) for p in pieces], axis=0)
    assert covered.mean() > 0.8
    if not covered.all():
        gaps = np.min([-trimesh.proximity.signed_distance(p.convex_hull, inside[~covered]) for p in pieces], axis=0)
        assert gaps.max() < 0.001, gaps.max()


def test_commanded_finger_moves_and_its_mimic_joint_follows(default_scene):
    scene, diagram, _ = default_scene
    plant = scene.plant
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    hand = plant.GetModelInstanceByName("robot_hand")
    arm = plant.GetModelInstanceByName("robot_arm")
    plant.get_desired_state_input_port(arm).FixValue(plant_context, scene.hold_desired_state(plant_context, arm))
    x_d = scene.hold_desired_state(plant_context, hand)
    actuated = [plant.get_joint_actuator(i).joint().name() for i in plant.GetJointActuatorIndices(hand)]
    assert actuated == ["index_q1", "middle_q1", "ring_q1", "pinky_q1", "thumb_q2", "thumb_q1"]
    x_d[actuated.index("index_q1")] = 0.8
    plant.get_desired_state_input_port(hand).FixValue(plant_context, x_d)
    Simulator(diagram, context).AdvanceTo(0.5)
    q1 = plant.GetJointByName("index_q1", hand).get_angle(plant_context)
    q2 = plant.GetJointByName("index_q2", hand).get_angle(plant_context)
    assert abs(q1 - 0.8) < np.radians(1.0)
    assert abs(q2 - MIMIC * q1) < 1e-3


def test_empty_or_repeated_names_raise():
    with pytest.raises(ValueError, match=r"robots\[1\]\.name"):
        build_scene(Scenario(robots=[RobotConfig(name="a"), RobotConfig(name="a")]), DiagramBuilder())
    with pytest.raises(ValueError, match=r"objects\[0\]\.name"):
        build_scene(Scenario(objects=[ObjectConfig(name="", description="models/objects/box/box.yaml")]),
                    DiagramBuilder())


def test_convex_pieces_another_run_wrote_meanwhile_are_kept_not_deleted(tmp_path, monkeypatch):
    # Two runs decomposing one new mesh at once: the later one deleted the earlier one's pieces (which that
    # run may be reading) to put its own, identical ones in their place.
    from vitadrake.sim import scene

    monkeypatch.setenv("VITADRAKE_CACHE", str(tmp_path / "cache"))
    box = trimesh.creation.box(extents=(0.03, 0.04, 0.05))
    first = convex_decomposition(box)
    inode = first[0].stat().st_ino
    root = first[0].parent.parent
    again = scene._write_pieces(root, first[0].parent, first[0].parent.name, [box.convex_hull],
                                scene.DecompositionParams())
    assert again == first and first[0].stat().st_ino == inode
    assert sorted(p.name for p in root.iterdir()) == [first[0].parent.name]    # its temporary folder removed


def test_the_hull_of_a_fine_mesh_is_thinned_to_a_few_thousand_vertices(tmp_path, monkeypatch):
    # A scanned or CAD mesh: an ellipsoid of 81 920 faces simulated at 0.01 of real time, its collision
    # piece being its hull of all 40 962 vertices; thinned, its pick ran at 0.43.
    from vitadrake.sim.scene import MAX_HULL_VERTICES

    monkeypatch.setenv("VITADRAKE_CACHE", str(tmp_path / "cache"))
    fine = trimesh.creation.icosphere(subdivisions=5, radius=0.03)          # 10 242 vertices
    (piece,) = convex_decomposition(fine)
    thinned = trimesh.load(piece)
    assert len(thinned.vertices) <= MAX_HULL_VERTICES < len(fine.vertices)
    radii = np.linalg.norm(thinned.vertices, axis=1)
    assert np.all(radii <= 0.03 + 1e-6)                                       # its vertices are the sphere's
    # Its faces lie within a few tenths of a millimetre of the sphere.
    assert 0.03 - np.min(np.abs(thinned.face_normals @ np.zeros(3) - np.einsum(
        "ij,ij->i", thinned.face_normals, thinned.triangles_center))) < 0.0005
    # A coarser mesh's hull keeps every vertex.
    coarse = trimesh.creation.icosphere(subdivisions=3, radius=0.03)         # 642 vertices
    (piece,) = convex_decomposition(coarse)
    assert len(trimesh.load(piece).vertices) == len(coarse.vertices)
