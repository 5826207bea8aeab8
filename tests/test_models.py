"""The model files vitadrake ships (models/): hands, arm, objects, their descriptors and taxel layouts.

The files are written by models/make_models.py. When the manufacturer's Ability Hand folder is present
(/work/shared/data/psyonic_ability_hand or $VITADRAKE_PSYONIC_DIR), the hands are also compared with the
manufacturer's URDF: joint frames and fsrN taxel frames, forward kinematics done here with numpy.
"""

from __future__ import annotations

import logging
import math
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import JointActuatorIndex, JointIndex, RevoluteJoint
from pydrake.systems.framework import DiagramBuilder

from vitadrake.geometry import four_bar
from vitadrake.geometry.descriptions import (
    load_arm_description,
    load_hand_description,
    load_object_description,
)
from vitadrake.geometry.mesh_io import load_mesh
from vitadrake.geometry.taxel_layout import load_taxel_layout
from vitadrake.paths import models_dir

MODELS = models_dir()
SIDES = ("right", "left")
FINGERS = ("index", "middle", "ring", "pinky")
COMMAND_ORDER = ["index_q1", "middle_q1", "ring_q1", "pinky_q1", "thumb_q2", "thumb_q1"]
OBJECTS = ("camera", "eyedrop", "mug", "box", "spray_nozzle", "tape_roll", "tin", "bottle", "stapler", "can",
           "soap_bar", "block")
UR5E_JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
               "wrist_3_joint"]
MX = np.diag([-1.0, 1.0, 1.0])
MZ = np.diag([1.0, 1.0, -1.0])
MANUFACTURER_DIR = Path(os.environ.get("VITADRAKE_PSYONIC_DIR", "/work/shared/data/psyonic_ability_hand"))
# Our taxels sit on the skin of the collision primitives; the manufacturer's fsrN origins are the sensor
# elements 2-6 mm under the skin (measured against the manufacturer's own hull meshes), so our positions
# are those origins moved outwards along the pad normal by 2.2-5.1 mm.
MANUFACTURER_TAXEL_TOL_M = 0.006


def hand_desc(side):
    return load_hand_description(MODELS / "hands" / f"ability_hand_{side}.yaml")


def _drake_warnings(caplog):
    return [r.getMessage() for r in caplog.records if r.name.startswith("drake") and r.levelno >= logging.WARNING]


class _Hand:
    """A hand welded to the world at the identity, in a discrete SAP plant with its SceneGraph."""

    def __init__(self, side):
        self.desc = hand_desc(side)
        self.layout = load_taxel_layout(self.desc.taxels_path())
        builder = DiagramBuilder()
        self.plant, self.scene_graph = AddMultibodyPlant(
            MultibodyPlantConfig(time_step=0.001, discrete_contact_approximation="sap"), builder)
        Parser(self.plant).AddModels(str(self.desc.model_path()))
        self.plant.WeldFrames(self.plant.world_frame(), self.plant.GetFrameByName(self.desc.base_frame))
        self.plant.Finalize()
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()
        self.plant_context = self.plant.GetMyContextFromRoot(self.context)

    def set_q(self, q1_fingers=0.0, thumb_rotator=0.0, thumb_flexor=0.0):
        for finger in FINGERS:
            self.plant.GetJointByName(f"{finger}_q1").set_angle(self.plant_context, q1_fingers)
            self.plant.GetJointByName(f"{finger}_q2").set_angle(self.plant_context, four_bar.distal_angle(q1_fingers))
        self.plant.GetJointByName("thumb_q1").set_angle(self.plant_context, thumb_rotator)
        self.plant.GetJointByName("thumb_q2").set_angle(self.plant_context, thumb_flexor)

    def X_WB(self, body_name) -> RigidTransform:
        return self.plant.EvalBodyPoseInWorld(self.plant_context, self.plant.GetBodyByName(body_name))

    def taxels_W(self):
        p, n = [], []
        for t in self.layout.taxels:
            X = self.X_WB(t.frame)
            p.append(X.multiply(np.array(t.position)))
            n.append(X.rotation().multiply(np.array(t.normal)))
        return np.array(p), np.array(n)

    def query(self):
        return self.scene_graph.get_query_output_port().Eval(self.scene_graph.GetMyContextFromRoot(self.context))

    def distances(self, p_W, threshold=0.05):
        """{body name: (signed distance, gradient)} of the nearest geometry of each body within threshold."""
        qo = self.query()
        inspector = qo.inspector()
        out = {}
        for r in qo.ComputeSignedDistanceToPoint(p_W, threshold):
            body = self.plant.GetBodyFromFrameId(inspector.GetFrameId(r.id_G)).name()
            if body not in out or r.distance < out[body][0]:
                out[body] = (r.distance, np.array(r.grad_W).ravel())
        return out


@pytest.fixture(scope="module")
def hands():
    return {side: _Hand(side) for side in SIDES}


# ------------------------------------------------------------------------------------------ descriptors


def test_every_descriptor_loads_and_its_files_exist():
    for side in SIDES:
        d = hand_desc(side)
        assert d.name == f"ability_hand_{side}"
        assert d.model_path().is_file() and d.taxels_path().is_file()
        assert d.base_frame == "base"
        assert d.actuated_joints == COMMAND_ORDER
        assert [(c.joint, c.driver, c.coupling) for c in d.coupled_joints] == [
            (f"{f}_q2", f"{f}_q1", "ability_four_bar") for f in FINGERS]
    arm = load_arm_description(MODELS / "arms" / "ur5e.yaml")
    assert arm.model_path().is_file()
    assert (arm.base_frame, arm.flange_frame, arm.joints) == ("base_link", "flange", UR5E_JOINTS)
    for name in OBJECTS:
        obj = load_object_description(MODELS / "objects" / name / f"{name}.yaml")
        assert obj.name == name and obj.mass > 0 and obj.scale == 1.0
        assert obj.mesh_path().suffix == ".obj" and obj.mesh_path().is_file()


# ------------------------------------------------------------------------------------------ hands


@pytest.mark.parametrize("side", SIDES)
def test_hand_parses_without_warnings(side, caplog):
    caplog.set_level(logging.WARNING)
    for config in (MultibodyPlantConfig(time_step=0.001, discrete_contact_approximation="sap"),
                   MultibodyPlantConfig(time_step=0.0)):
        builder = DiagramBuilder()
        plant, _ = AddMultibodyPlant(config, builder)
        Parser(plant).AddModels(str(hand_desc(side).model_path()))
        plant.Finalize()
        assert plant.num_bodies() == 1 + 11
    assert _drake_warnings(caplog) == []


@pytest.mark.parametrize("side", SIDES)
def test_hand_joints_limits_actuators_and_mimics(side, hands):
    plant = hands[side].plant
    revolute = {}
    for i in range(plant.num_joints()):
        j = plant.get_joint(JointIndex(i))
        if isinstance(j, RevoluteJoint):
            revolute[j.name()] = j
    expected = {f"{f}_{q}" for f in FINGERS for q in ("q1", "q2")} | {"thumb_q1", "thumb_q2"}
    assert set(revolute) == expected
    for f in FINGERS:
        j1, j2 = revolute[f"{f}_q1"], revolute[f"{f}_q2"]
        assert (j1.parent_body().name(), j1.child_body().name()) == ("base", f"{f}_L1")
        assert (j2.parent_body().name(), j2.child_body().name()) == (f"{f}_L1", f"{f}_L2")
        assert (j1.position_lower_limit(), j1.position_upper_limit()) == pytest.approx((0.0, 1.74))
        assert (j2.position_lower_limit(), j2.position_upper_limit()) == pytest.approx((0.0, 1.844))
        # the exact coupling stays inside the distal joint's limits over the proximal range
        assert four_bar.distal_angle(1.74) <= j2.position_upper_limit()
    t1, t2 = revolute["thumb_q1"], revolute["thumb_q2"]
    assert (t1.parent_body().name(), t1.child_body().name()) == ("base", "thumb_L1")
    assert (t2.parent_body().name(), t2.child_body().name()) == ("thumb_L1", "thumb_L2")
    assert (t1.position_lower_limit(), t1.position_upper_limit()) == pytest.approx((-1.74, 0.0))
    assert (t2.position_lower_limit(), t2.position_upper_limit()) == pytest.approx((0.0, 1.74))
    for j in revolute.values():
        np.testing.assert_allclose(j.revolute_axis(), [0, 0, 1])
    actuated = [plant.get_joint_actuator(JointActuatorIndex(i)).joint().name() for i in range(plant.num_actuators())]
    assert actuated == COMMAND_ORDER
    assert plant.num_constraints() == 4  # one mimic (coupler constraint) per finger


def test_hand_urdf_mimic_multiplier():
    for side in SIDES:
        root = ET.parse(hand_desc(side).model_path()).getroot()
        mimics = {j.get("name"): j.find("mimic") for j in root.findall("joint") if j.find("mimic") is not None}
        assert sorted(mimics) == sorted(f"{f}_q2" for f in FINGERS)
        for name, m in mimics.items():
            assert m.get("joint") == name.replace("_q2", "_q1")
            assert float(m.get("multiplier")) == four_bar.LINEAR_STANDIN_MULTIPLIER


@pytest.mark.parametrize("side", SIDES)
def test_hand_mass_and_inertias(side, hands):
    plant, ctx = hands[side].plant, hands[side].plant_context
    total = 0.0
    for name in ["base"] + [f"{f}_L{k}" for f in FINGERS + ("thumb",) for k in (1, 2)]:
        body = plant.GetBodyByName(name)
        M = body.CalcSpatialInertiaInBodyFrame(ctx)
        assert M.get_mass() > 0 and M.IsPhysicallyValid(), name
        total += M.get_mass()
    assert 0.4 < total < 0.6


@pytest.mark.parametrize("side", SIDES)
def test_taxels_in_fsr_order_on_their_distal_links(side, hands):
    layout = hands[side].layout
    assert layout.names == [f"fsr{i}" for i in range(30)]
    frames = [t.frame for t in layout.taxels]
    assert frames == [f"{f}_L2" for f in FINGERS + ("thumb",) for _ in range(6)]
    for t in layout.taxels:
        assert hands[side].plant.HasBodyNamed(t.frame)
        assert t.threshold == 150
    assert layout.sensor == "psyonic_fsr" and layout.units == "raw_12bit"


FLEXED = dict(q1_fingers=1.0, thumb_rotator=-1.0, thumb_flexor=0.8)


@pytest.mark.parametrize("side", SIDES)
@pytest.mark.parametrize("q", [dict(), FLEXED], ids=["open", "flexed"])
def test_taxels_lie_on_the_collision_surface_with_outward_normals(side, q, hands):
    hand = hands[side]
    hand.set_q(**q)
    p_W, n_W = hand.taxels_W()
    for t, p, n in zip(hand.layout.taxels, p_W, n_W):
        own = hand.distances(p)[t.frame]
        assert abs(own[0]) < 1e-4, f"{t.name}: {own[0] * 1e3:.3f} mm from {t.frame}'s collision surface"
        # the outward normal agrees with the surface's: the gradient of the signed distance
        assert np.dot(own[1], n) > 0.6, f"{t.name}: normal {n} vs surface gradient {own[1]}"
        # 1 mm out along the normal is outside the own link (and, with the hand open, outside every
        # part of the hand: flexed fingers close up to within a millimetre of each other); 1 mm in is
        # inside the own link
        outside = hand.distances(p + 1e-3 * n)
        assert outside[t.frame][0] == pytest.approx(1e-3, abs=0.2e-3), t.name
        if not q:
            assert min(d for d, _ in outside.values()) > 0.5e-3, t.name
        assert hand.distances(p - 1e-3 * n)[t.frame][0] < -0.5e-3, t.name


def test_left_hand_is_the_mirror_image_of_the_right(hands):
    """Same q, both at the identity: every signed distance of the left hand at M_x p equals the
    right hand's at p, and every link frame is X_W,left = M_x X_W,right M_L."""
    right, left = hands["right"], hands["left"]
    rng = np.random.default_rng(7)
    link_mirror = {"base": MX, **{f"{f}_L{k}": MZ for f in FINGERS + ("thumb",) for k in (1, 2)}}
    for q in (dict(), FLEXED, dict(q1_fingers=0.4, thumb_rotator=-1.6, thumb_flexor=0.3)):
        right.set_q(**q)
        left.set_q(**q)
        for name, M in link_mirror.items():
            Xr, Xl = right.X_WB(name).GetAsMatrix4(), left.X_WB(name).GetAsMatrix4()
            np.testing.assert_allclose(Xl[:3, :3], MX @ Xr[:3, :3] @ M, atol=1e-9, err_msg=name)
            np.testing.assert_allclose(Xl[:3, 3], MX @ Xr[:3, 3], atol=1e-12, err_msg=name)
        points = rng.uniform([-0.07, -0.06, -0.01], [0.07, 0.05, 0.2], size=(150, 3))
        for p in points:
            dr = right.distances(p, 0.02)
            dl = left.distances(MX @ p, 0.02)
            assert sorted(dr) == sorted(dl)
            for body in dr:
                assert dl[body][0] == pytest.approx(dr[body][0], abs=1e-9)


def test_left_taxels_mirror_the_right_ones_except_the_manufacturers_thumb_layout(hands):
    """Finger taxels: the mirror image of the right's, with the two sides of each pad swapped
    (fsr0<->fsr2, fsr3<->fsr4 per finger), because the manufacturer keeps the same pad pattern in each
    distal link's frame and the left link frames are mirrored through their x-y plane. Thumb taxels
    follow the manufacturer's left file, a translated (not mirrored) copy of the right pattern: they stay
    within 8 mm of the mirrored right ones."""
    right, left = hands["right"], hands["left"]
    right.set_q(**FLEXED)
    left.set_q(**FLEXED)
    pr, nr = right.taxels_W()
    pl, nl = left.taxels_W()
    swap = {0: 2, 1: 1, 2: 0, 3: 4, 4: 3, 5: 5}
    for i in range(24):
        j = 6 * (i // 6) + swap[i % 6]
        # (the manufacturer's pairs are symmetric to its rounding: 0.01 mm, and rpy 3.14 for pi)
        np.testing.assert_allclose(pl[j], MX @ pr[i], atol=2e-5)
        np.testing.assert_allclose(nl[j], MX @ nr[i], atol=3e-3)
    mirrored = (MX @ pr[24:].T).T
    nearest = np.min(np.linalg.norm(mirrored[:, None, :] - pl[None, 24:, :], axis=2), axis=1)
    assert np.all(nearest < 0.008)


def test_collision_and_visual_geometry_are_primitives():
    allowed = {"box", "cylinder", "capsule", "sphere"}
    for path in [hand_desc(s).model_path() for s in SIDES] + [MODELS / "arms" / "ur5e.urdf"]:
        root = ET.parse(path).getroot()
        for link in root.findall("link"):
            for role in ("collision", "visual"):
                for el in link.findall(role):
                    (geom,) = list(el.find("geometry"))
                    assert geom.tag in allowed, (path.name, link.get("name"), geom.tag)
        assert root.findall(".//mesh") == []


# ------------------------------------------------------------------------------------------ manufacturer


def _mfr_origin(el):
    o = el.find("origin")
    xyz = [float(v) for v in (o.get("xyz") or "0 0 0").split()]
    rpy_text = o.get("rpy") if o.get("rpy") is not None else o.get("rrpy")  # fsr29 of the right file
    rpy = [float(v) for v in (rpy_text or "0 0 0").split()]
    return RigidTransform(RotationMatrix(RollPitchYaw(rpy)), xyz)


class _ManufacturerHand:
    """FK of the manufacturer's URDF done here: joint origins, revolute about the joint's axis."""

    def __init__(self, path):
        root = ET.parse(path).getroot()
        self.joints = {}
        for j in root.findall("joint"):
            axis = j.find("axis")
            self.joints[j.find("child").get("link")] = dict(
                name=j.get("name"), parent=j.find("parent").get("link"), type=j.get("type"), X=_mfr_origin(j),
                axis=np.array([float(v) for v in axis.get("xyz").split()]) if axis is not None else None)

    def X_W(self, link, q):
        X = RigidTransform()
        chain = []
        while link in self.joints:
            chain.append(self.joints[link])
            link = self.joints[link]["parent"]
        for j in reversed(chain):
            X = X.multiply(j["X"])
            if j["type"] == "revolute":
                X = X.multiply(RigidTransform(RotationMatrix(AngleAxis(q.get(j["name"], 0.0), j["axis"])), [0, 0, 0]))
        return X


def _q_dict(q1_fingers=0.0, thumb_rotator=0.0, thumb_flexor=0.0):
    q = {"thumb_q1": thumb_rotator, "thumb_q2": thumb_flexor}
    for f in FINGERS:
        q[f"{f}_q1"] = q1_fingers
        q[f"{f}_q2"] = four_bar.distal_angle(q1_fingers)
    return q


needs_manufacturer = pytest.mark.skipif(
    not MANUFACTURER_DIR.is_dir(),
    reason=f"manufacturer's Ability Hand URDF folder {MANUFACTURER_DIR} is absent "
           "(set VITADRAKE_PSYONIC_DIR to compare with it)")


@needs_manufacturer
@pytest.mark.parametrize("side", SIDES)
@pytest.mark.parametrize("q", [dict(), FLEXED, dict(q1_fingers=1.74, thumb_rotator=-1.74, thumb_flexor=1.74)],
                         ids=["open", "flexed", "closed"])
def test_taxels_agree_with_manufacturer_fsr_frames(side, q, hands):
    mfr = _ManufacturerHand(MANUFACTURER_DIR / f"ability_hand_{side}_large.urdf")
    hand = hands[side]
    hand.set_q(**q)
    p_W, n_W = hand.taxels_W()
    qd = _q_dict(**q)
    for i, (p, n) in enumerate(zip(p_W, n_W)):
        X = mfr.X_W(f"fsr{i}", qd)
        gap = np.linalg.norm(p - X.translation())
        assert gap < MANUFACTURER_TAXEL_TOL_M, f"fsr{i}: {gap * 1e3:.2f} mm from the manufacturer's frame"
        # our point is the manufacturer's origin moved outwards along the pad normal (the normals agree
        # to the 6 decimals of our file; the left file's rpy are rounded to 3 decimals, ours are exact
        # mirrors of the right file's)
        np.testing.assert_allclose(n, X.rotation().col(2), atol=2e-5 if side == "right" else 5e-3)
        assert np.dot(p - X.translation(), n) > 0.99 * gap


@needs_manufacturer
@pytest.mark.parametrize("side", SIDES)
def test_link_frames_agree_with_manufacturer(side, hands):
    """Same joint origins/axes, so the same q puts every link where the manufacturer's model does
    (the left file rounds its rpy to 3 decimals; ours is the exact mirror of the right file)."""
    mfr = _ManufacturerHand(MANUFACTURER_DIR / f"ability_hand_{side}_large.urdf")
    hand = hands[side]
    tol_p, tol_R = (1e-9, 1e-9) if side == "right" else (2e-4, 3e-3)
    for q in (dict(), FLEXED):
        hand.set_q(**q)
        for link in [f"{f}_L{k}" for f in FINGERS + ("thumb",) for k in (1, 2)]:
            X = mfr.X_W(link, _q_dict(**q))
            ours = hand.X_WB(link)
            assert np.linalg.norm(ours.translation() - X.translation()) < tol_p, link
            assert np.abs(ours.rotation().matrix() - X.rotation().matrix()).max() < tol_R, link
        for j in mfr.joints.values():
            if j["type"] == "revolute":
                np.testing.assert_allclose(j["axis"], [0, 0, 1])


# ------------------------------------------------------------------------------------------ UR5e


def _dh(d, a, alpha, theta):
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]])


def ur5e_dh_fk(q):
    d = [0.1625, 0, 0, 0.1333, 0.0997, 0.0996]
    a = [0, -0.425, -0.3922, 0, 0, 0]
    alpha = [math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0]
    T = np.eye(4)
    for i in range(6):
        T = T @ _dh(d[i], a[i], alpha[i], q[i])
    return T


@pytest.fixture(scope="module")
def ur5e():
    arm = load_arm_description(MODELS / "arms" / "ur5e.yaml")
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(str(arm.model_path()))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName(arm.base_frame))
    plant.Finalize()
    return arm, plant


def test_ur5e_parses_without_warnings(caplog):
    caplog.set_level(logging.WARNING)
    plant = MultibodyPlant(0.001)
    Parser(plant).AddModels(str(MODELS / "arms" / "ur5e.urdf"))
    plant.Finalize()
    assert _drake_warnings(caplog) == []


def test_ur5e_joints_limits_masses(ur5e):
    arm, plant = ur5e
    ctx = plant.CreateDefaultContext()
    names = [plant.get_joint_actuator(JointActuatorIndex(i)).joint().name() for i in range(plant.num_actuators())]
    assert names == arm.joints == UR5E_JOINTS
    for n in UR5E_JOINTS:
        j = plant.GetJointByName(n)
        assert isinstance(j, RevoluteJoint)
        # The elbow turns +-pi (beyond, the forearm folds into the upper arm), the others +-2 pi.
        limit = math.pi if n == "elbow_joint" else 2 * math.pi
        assert (j.position_lower_limit(), j.position_upper_limit()) == pytest.approx((-limit, limit))
        assert (j.velocity_lower_limit(), j.velocity_upper_limit()) == pytest.approx((-math.pi, math.pi))
    masses = [plant.GetBodyByName(b).default_mass() for b in
              ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")]
    assert masses == pytest.approx([3.761, 8.058, 2.846, 1.37, 1.3, 0.365])
    for b in ("base_link", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link",
              "wrist_3_link"):
        assert plant.GetBodyByName(b).CalcSpatialInertiaInBodyFrame(ctx).IsPhysicallyValid(), b


def test_ur5e_flange_pose_equals_dh_forward_kinematics(ur5e):
    arm, plant = ur5e
    ctx = plant.CreateDefaultContext()
    base, flange = plant.GetFrameByName(arm.base_frame), plant.GetFrameByName(arm.flange_frame)
    joints = [plant.GetJointByName(n) for n in arm.joints]
    rng = np.random.default_rng(3)
    configs = [np.zeros(6), np.array([0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0])]
    configs += list(rng.uniform(-2 * math.pi, 2 * math.pi, size=(20, 6)))
    for q in configs:
        for j, v in zip(joints, q):
            j.set_angle(ctx, v)
        X = plant.CalcRelativeTransform(ctx, base, flange).GetAsMatrix4()
        np.testing.assert_allclose(X, ur5e_dh_fk(q), atol=1e-9)
    # at q = 0 the flange is at (a2 + a3, -(d4 + d6), d1 - d5) (the classic UR zero pose)
    for j in joints:
        j.set_angle(ctx, 0.0)
    X = plant.CalcRelativeTransform(ctx, base, flange)
    np.testing.assert_allclose(X.translation(), [-0.8172, -0.2329, 0.0628], atol=1e-12)


# ------------------------------------------------------------------------------------------ objects


@pytest.fixture(scope="module")
def meshes():
    return {n: load_mesh(load_object_description(MODELS / "objects" / n / f"{n}.yaml").mesh_path(),
                         require_watertight=True) for n in OBJECTS}


@pytest.mark.parametrize("name", OBJECTS)
def test_object_mesh_is_a_watertight_everyday_size_solid(name, meshes):
    mesh = meshes[name]
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert len(mesh.split(only_watertight=False)) == 1  # a single connected surface
    assert 0.02 <= mesh.extents.max() <= 0.15, mesh.extents     # 2 to 15 cm (the small block: 38 mm)
    assert mesh.extents.min() >= 0.02, mesh.extents
    # the origin is inside the bounding box: the centre of the bounding box or the base centre
    lo, hi = mesh.bounds
    assert np.all(lo <= 1e-9) and np.all(hi >= -1e-9)
    on_axis = abs(lo[1] + hi[1]) < 1e-6  # each object is centred in y (all are mirror-symmetric in y)
    assert on_axis and (abs(lo[0] + hi[0]) < 1e-6 or abs(lo[2]) < 1e-9 or abs(lo[2] + hi[2]) < 1e-6)
    path = MODELS / "objects" / name / f"{name}.obj"
    assert path.stat().st_size < 1_000_000
    text = path.read_text()
    assert "\nvn " in text  # Drake's renderer needs vertex normals


def test_objects_that_should_be_non_convex_are(meshes):
    for name in ("camera", "mug", "spray_nozzle", "tape_roll"):
        m = meshes[name]
        assert m.volume < 0.9 * m.convex_hull.volume, name


def test_mug_has_a_4mm_wall_an_open_top_and_a_round_body(meshes):
    mug = meshes["mug"]
    bottom = mug.bounds[0][2]
    # Round, not coarsely faceted (what its triangles are for, whatever their number): at 72 bearings away
    # from the handle, the outer wall is within 0.2 mm of its 40 mm radius.
    bearings = np.radians(np.arange(60.0, 300.0, 240.0 / 72))
    outward = np.column_stack([np.cos(bearings), np.sin(bearings), np.zeros_like(bearings)])
    origins = outward * 0.06 + [0.0, 0.0, bottom + 0.05]
    locs, idx, _ = mug.ray.intersects_location(origins, -outward, multiple_hits=False)
    assert len(idx) == len(bearings)
    radii = np.linalg.norm(locs[:, :2], axis=1)
    assert np.all(np.abs(radii - 0.04) < 2e-4), (radii.min(), radii.max())
    # horizontally from the axis, away from the handle (-x) and sideways: inner wall, then outer wall
    origins = np.array([[0.0, 0.0, bottom + h] for h in (0.03, 0.05, 0.07)])
    for direction in ([-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]):
        dirs = np.tile(direction, (len(origins), 1))
        locs, idx, _ = mug.ray.intersects_location(origins, dirs, multiple_hits=True)
        for k in range(len(origins)):
            r = np.sort(np.linalg.norm(locs[idx == k][:, :2], axis=1))
            assert len(r) == 2, r
            assert r[1] - r[0] == pytest.approx(0.004, abs=2e-4)
    # open top: straight down the axis from above, the first hit is the inside of the bottom
    locs, _, _ = mug.ray.intersects_location([[0, 0, 0.2]], [[0, 0, -1.0]], multiple_hits=True)
    assert locs[:, 2].max() - bottom == pytest.approx(0.006, abs=1e-4)


def test_objects_load_into_drake_as_meshes():
    from pydrake.geometry import CalcVolume, Mesh

    for name in OBJECTS:
        path = MODELS / "objects" / name / f"{name}.obj"
        assert CalcVolume(Mesh(str(path))) == pytest.approx(load_mesh(path).volume, rel=1e-6)


# ------------------------------------------------------------------------------------------ generator


# The libraries whose output the generator's files depend on (booleans, mass properties, OBJ writing).
GENERATOR_LIBRARIES = ("manifold3d", "trimesh", "numpy", "scipy")


def _versions_unlike_the_lock():
    """The generator's libraries installed at other versions than .ci/constraints.txt pins, as text."""
    import re
    from importlib.metadata import version

    lock_file = Path(__file__).resolve().parents[1] / ".ci" / "constraints.txt"
    lock = dict(re.findall(r"^([A-Za-z0-9_.\-]+)==(\S+)", lock_file.read_text(), re.M))
    return [f"{name} {version(name)} (lock: {lock.get(name)})" for name in GENERATOR_LIBRARIES
            if version(name) != lock.get(name)]


def test_generated_files_are_up_to_date():
    pytest.importorskip("manifold3d", reason="models/make_models.py needs manifold3d (a generator-only dependency)")
    unlike = _versions_unlike_the_lock()
    if unlike:  # the committed files are what the lock's versions write; others may tessellate differently
        pytest.skip("the models are generated under .ci/constraints.txt; installed: " + ", ".join(unlike))
    script = Path(__file__).resolve().parents[1] / "models" / "make_models.py"
    result = subprocess.run([sys.executable, str(script), "--check", "--out", str(MODELS)], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
