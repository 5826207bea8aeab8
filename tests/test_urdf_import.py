"""Importing PSYONIC's published Ability Hand URDFs (reference data in the sibling shared/ folder).

The manufacturer's files are read where they are, never copied; everything the import writes goes to a
temporary VITADRAKE_CACHE.
"""

import logging
import os
import re
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import vitadrake

_DEFAULT_SHARED_DATA = Path(vitadrake.__file__).resolve().parents[2] / "shared" / "data"


def _find_hand_data():
    base = Path(os.environ.get("VITADRAKE_SHARED_DATA") or _DEFAULT_SHARED_DATA)
    for folder in (base / "psyonic_ability_hand", base):
        if (folder / "ability_hand_right_large.urdf").is_file():
            return folder
    return None


HAND_DATA = _find_hand_data()
if HAND_DATA is None:
    pytest.skip(
        "PSYONIC Ability Hand reference data not found (expected shared/data/psyonic_ability_hand beside "
        "the repository, or set VITADRAKE_SHARED_DATA to the shared/data folder)",
        allow_module_level=True,
    )

from pydrake.geometry import Convex, Role  # noqa: E402
from pydrake.math import RigidTransform, RollPitchYaw  # noqa: E402
from pydrake.multibody.parsing import Parser  # noqa: E402
from pydrake.multibody.plant import (  # noqa: E402
    AddMultibodyPlant, DiscreteContactApproximation, MultibodyPlant, MultibodyPlantConfig)
from pydrake.systems.framework import DiagramBuilder  # noqa: E402

from vitadrake.geometry import urdf_import  # noqa: E402
from vitadrake.geometry.descriptions import load_hand_description  # noqa: E402
from vitadrake.geometry.taxel_layout import load_taxel_layout  # noqa: E402
from vitadrake.geometry.urdf_import import (  # noqa: E402
    UrdfImportWarning, UrdfRepairWarning, import_hand_urdf)

RIGHT = HAND_DATA / "ability_hand_right_large.urdf"
LEFT = HAND_DATA / "ability_hand_left_large.urdf"
FINGERS = ("index", "middle", "ring", "pinky")


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    path = tmp_path_factory.mktemp("vitadrake_cache")
    mp.setenv("VITADRAKE_CACHE", str(path))
    yield path
    mp.undo()


@pytest.fixture(scope="module")
def imported(cache):
    """Both hands imported once (STL conversion is the slow part): side -> (description, warnings, s)."""
    out = {}
    for side, path in (("right", RIGHT), ("left", LEFT)):
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            description = import_hand_urdf(path)
        out[side] = (description, caught, time.perf_counter() - t0)
    return out


def _build(description, time_step):
    builder = DiagramBuilder()
    config = MultibodyPlantConfig(time_step=time_step)
    if time_step > 0:
        config.discrete_contact_approximation = "sap"
    plant, scene_graph = AddMultibodyPlant(config, builder)
    Parser(plant).AddModels(str(description.model_path()))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName(description.base_frame))
    plant.Finalize()
    diagram = builder.Build()
    return diagram, plant, scene_graph


def _taxel_parent_body(plant, frame):
    body = frame.body()
    for index in plant.GetJointIndices():
        joint = plant.get_joint(index)
        if joint.child_body().index() == body.index():
            return joint.parent_body()
    raise AssertionError(f"no joint has {body.name()} as child")


def _write(tmp_path, text, name="hand.urdf"):
    path = tmp_path / name
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------------ the real files

@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("time_step", [0.0, 0.001])
def test_loads_in_drake_without_warnings(imported, side, time_step, caplog):
    description = imported[side][0]
    assert description.name == "ability_hand"  # the robot name of both published files
    assert Path(description.source_dir).parent == urdf_import.cache_dir() / "urdf"
    with caplog.at_level(logging.WARNING, logger="drake"):
        _, plant, scene_graph = _build(description, time_step)
    assert [r.getMessage() for r in caplog.records if r.name.startswith("drake")] == []
    assert plant.num_positions() == 10
    # Every mesh of the patched file is an OBJ with normals, by absolute path.
    text = description.model_path().read_text()
    meshes = re.findall(r'<mesh filename="([^"]+)"', text)
    source = RIGHT if side == "right" else LEFT
    assert len(meshes) == source.read_text().count("<mesh ") == 23
    # The collision meshes are the manufacturer's hulls: declared convex, Drake sees Convex shapes.
    assert text.count("<drake:declare_convex />") == source.read_text().count("<collision ") == 11
    inspector = scene_graph.model_inspector()
    shapes = [inspector.GetShape(g) for g in inspector.GetAllGeometryIds(Role.kProximity)]
    assert len(shapes) == 11 and all(isinstance(shape, Convex) for shape in shapes)
    for mesh in meshes:
        assert Path(mesh).is_absolute() and mesh.endswith(".obj") and Path(mesh).is_file()
        assert "\nvn " in Path(mesh).read_text()


def test_drake_warnings_are_captured(tmp_path, caplog):
    # The test above relies on Drake's log reaching caplog: check that it does, on a file Drake warns about.
    path = _write(tmp_path, """<robot name="r"><link name="a"/><link name="b">
        <inertial><mass value="1"/><inertia ixx="1e-4" iyy="1e-4" izz="1e-4" ixy="0" ixz="0" iyz="0"/></inertial></link>
        <joint name="j" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
        <limit lower="0" upper="1"/><dynamics damping="0" friction="0.1"/></joint></robot>""")
    with caplog.at_level(logging.WARNING, logger="drake"):
        plant = MultibodyPlant(0.0)
        Parser(plant).AddModels(str(path))
    assert any("friction" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("side", ["right", "left"])
def test_taxels_in_order_and_in_plant(imported, side):
    description = imported[side][0]
    layout = load_taxel_layout(description.taxels_path())
    assert layout.names == [f"fsr{i}" for i in range(30)]
    assert [t.frame for t in layout.taxels] == [f"fsr{i}" for i in range(30)]
    np.testing.assert_array_equal(layout.positions(), np.zeros((30, 3)))
    np.testing.assert_array_equal(layout.normals(), np.tile([0.0, 0.0, 1.0], (30, 1)))
    np.testing.assert_array_equal(layout.thresholds, np.full(30, 150.0))
    _, plant, _ = _build(description, 0.0)
    distal = [f"{finger}_L2" for finger in FINGERS for _ in range(6)] + ["thumb_L2"] * 6
    for taxel, link in zip(layout.taxels, distal):
        assert plant.HasFrameNamed(taxel.frame)
        assert _taxel_parent_body(plant, plant.GetFrameByName(taxel.frame)).name() == link


@pytest.mark.parametrize("side", ["right", "left"])
def test_taxel_normals_point_out_of_the_distal_hull(imported, side):
    """+z of each fsr frame is the pad's outward normal: checked against the distal link's collision hull
    (the manufacturer's *-hull.STL), with Drake's exact signed distance, at a bent hand pose."""
    description = imported[side][0]
    layout = load_taxel_layout(description.taxels_path())
    diagram, plant, scene_graph = _build(description, 0.0)
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyContextFromRoot(context)
    q = {"index_q1": 0.5, "middle_q1": 0.8, "ring_q1": 1.1, "pinky_q1": 1.4, "thumb_q1": -0.9, "thumb_q2": 0.7}
    for coupled in description.coupled_joints:
        q[coupled.joint] = float(coupled.coupling.split(":")[1]) * q[coupled.driver]
    for joint, value in q.items():
        plant.GetJointByName(joint).set_angle(plant_context, value)
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    inspector = query.inspector()

    def distance_to(geometries, p_W):
        hits = [d for d in query.ComputeSignedDistanceToPoint(p_W, threshold=1.0) if d.id_G in geometries]
        assert len(hits) == 1
        return hits[0]

    for taxel in layout.taxels:
        frame = plant.GetFrameByName(taxel.frame)
        body = _taxel_parent_body(plant, frame)
        geometries = set(inspector.GetGeometries(plant.GetBodyFrameIdOrThrow(body.index()), Role.kProximity))
        assert len(geometries) == 1
        assert "hull" in Path(inspector.GetShape(next(iter(geometries))).source().path()).name
        X_WF = plant.CalcRelativeTransform(plant_context, plant.world_frame(), frame)
        p_W = X_WF @ np.asarray(taxel.position)
        n_W = X_WF.rotation() @ np.asarray(taxel.normal)
        here = distance_to(geometries, p_W)
        # The frame origin is under the skin, a few millimetres inside the hull ...
        assert -0.007 < here.distance < 0, (taxel.name, here.distance)
        # ... and the normal points the way the distance to the surface shrinks fastest ...
        assert float(np.dot(here.grad_W, n_W)) > 0.85, taxel.name
        # (and of the six axis directions of the frame, +z is the one: it is how the normal was found)
        axes_W = np.hstack([X_WF.rotation().matrix(), -X_WF.rotation().matrix()])  # +x +y +z -x -y -z
        assert int(np.argmax(here.grad_W @ axes_W)) == 2, taxel.name
        # ... and leads out of the hull within a centimetre, while the opposite way stays inside.
        assert distance_to(geometries, p_W + 0.01 * n_W).distance > 0, taxel.name
        assert distance_to(geometries, p_W - 0.002 * n_W).distance < here.distance, taxel.name


def test_rrpy_slip_is_read_as_rpy(imported):
    caught = imported["right"][1]
    slips = [w for w in caught if issubclass(w.category, UrdfRepairWarning) and "rrpy" in str(w.message)]
    assert len(slips) == 1
    message = str(slips[0].message)
    assert RIGHT.name in message and "fsr29" in message
    assert not any("rrpy" in str(w.message) for w in imported["left"][1])
    # Raised again on a (cached) re-import, as a user would see it.
    with pytest.warns(UrdfRepairWarning) as record:
        import_hand_urdf(RIGHT)
    assert [w for w in record if re.search(r"ability_hand_right_large\.urdf.*joint 'fsr29'.*'rrpy'", str(w.message))]

    _, plant, _ = _build(imported["right"][0], 0.0)
    context = plant.CreateDefaultContext()
    X_L2F = plant.CalcRelativeTransform(context, plant.GetFrameByName("thumb_L2"), plant.GetFrameByName("fsr29"))
    expected = RigidTransform(RollPitchYaw(-1.39339, 0.19354, -0.40280), [0.05591, 0.02160, 0.00558])
    assert X_L2F.IsNearlyEqualTo(expected, 1e-12)
    assert "rrpy" not in imported["right"][0].model_path().read_text().split("-->", 1)[1]


@pytest.mark.parametrize("side", ["right", "left"])
def test_mimic_joints_recorded_and_kept(imported, side):
    description = imported[side][0]
    assert [(c.joint, c.driver, c.coupling) for c in description.coupled_joints] == [
        (f"{finger}_q2", f"{finger}_q1", "linear:1.05851325") for finger in FINGERS]
    assert description.actuated_joints == ["index_q1", "middle_q1", "ring_q1", "pinky_q1", "thumb_q2", "thumb_q1"]
    assert description.base_frame == "base"
    assert description.model_path().read_text().count("<mimic ") == 4
    _, plant, _ = _build(description, 0.001)  # discrete SAP: the mimics become coupler constraints
    assert plant.num_constraints() == 4
    # The descriptor written beside the model says the same.
    on_disk = load_hand_description(Path(description.source_dir) / description.model.replace(".urdf", "_hand.yaml"))
    assert on_disk.coupled_joints == description.coupled_joints
    assert on_disk.model_path() == description.model_path()


def test_joint_friction_dropped_with_warning(imported):
    caught = imported["left"][1]
    friction = [w for w in caught if issubclass(w.category, UrdfRepairWarning) and "friction" in str(w.message)]
    assert len(friction) == 1 and LEFT.name in str(friction[0].message)
    text = imported["left"][0].model_path().read_text()
    assert 'friction="' not in text and text.count('damping="0.001"') == 10


def test_second_import_hits_the_cache(imported, monkeypatch):
    description, _, _ = imported["right"]
    files = [description.model_path(), description.taxels_path()]
    mtimes = [f.stat().st_mtime_ns for f in files]

    def no_conversion(*args, **kwargs):
        raise AssertionError("a cached import converted a mesh")

    monkeypatch.setattr(urdf_import, "drake_obj_path", no_conversion)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UrdfImportWarning)
        again = import_hand_urdf(RIGHT)
    assert again == description
    assert [f.stat().st_mtime_ns for f in files] == mtimes
    # Other options make another folder.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UrdfImportWarning)
        monkeypatch.undo()
        other = import_hand_urdf(RIGHT, threshold=300.0, name="ability_hand_right")
    assert other.source_dir != description.source_dir
    assert other.name == "ability_hand_right"
    assert load_taxel_layout(other.taxels_path()).thresholds[0] == 300.0
    plant = MultibodyPlant(0.0)
    (instance,) = Parser(plant).AddModels(str(other.model_path()))
    assert plant.GetModelInstanceName(instance) == "ability_hand_right"


def test_folder_appears_complete_or_not_at_all(imported):
    folder = Path(imported["right"][0].source_dir)
    assert sorted(p.name for p in folder.iterdir()) == [
        "ability_hand_right_large.urdf", "ability_hand_right_large_hand.yaml", "ability_hand_right_large_taxels.yaml"]
    assert not [p for p in folder.parent.iterdir() if p.name.startswith(".")]  # no temp folders left behind


# ------------------------------------------------------------------------------- small synthetic files

TIP_STL = HAND_DATA / "models" / "idx-F2-hull.STL"
THUMB_STL = HAND_DATA / "models" / "thumb-F1.STL"

_INERTIAL = '<inertial><mass value="0.01"/><inertia ixx="1e-6" iyy="1e-6" izz="1e-6" ixy="0" ixz="0" iyz="0"/></inertial>'


def _small_urdf(mesh_filename, extra_origin_attribute=""):
    return f"""<?xml version="1.0"?>
<robot name="tiny_hand">
  <link name="palm">{_INERTIAL}
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><mesh filename="{mesh_filename}"/></geometry></visual>
  </link>
  <link name="tip">{_INERTIAL}
    <collision name="tip_hull"><origin xyz="0 0 0" rpy="0 0 0" {extra_origin_attribute}/>
      <geometry><mesh filename="file://{TIP_STL}"/></geometry></collision>
  </link>
  <link name="tip2">{_INERTIAL}</link>
  <joint name="q1" type="revolute"><parent link="palm"/><child link="tip"/><axis xyz="0 0 1"/>
    <limit lower="0" upper="1" effort="1" velocity="1"/></joint>
  <joint name="q2" type="revolute"><parent link="tip"/><child link="tip2"/><axis xyz="0 0 1"/>
    <limit lower="0" upper="1" effort="1" velocity="1"/><mimic joint="q1" multiplier="2" offset="0.1"/></joint>
  <link name="pad10"/><joint name="pad10" type="fixed"><parent link="tip"/><child link="pad10"/></joint>
  <link name="pad2"/><joint name="pad2" type="fixed"><parent link="tip"/><child link="pad2"/></joint>
  <link name="pad3"/><joint name="pad3" type="fixed"><parent link="tip"/><child link="pad3"/></joint>
</robot>
"""


def test_package_and_file_uris_unknown_attribute_numeric_order(tmp_path, caplog):
    package = tmp_path / "some_download"
    (package / "urdf").mkdir(parents=True)
    (package / "meshes").mkdir()
    (package / "package.xml").write_text("<package><name>tiny_hand_description</name></package>")
    (package / "meshes" / "palm.stl").symlink_to(THUMB_STL)
    path = _write(package / "urdf", _small_urdf("package://tiny_hand_description/meshes/palm.stl", 'foo="1"'))
    with pytest.warns(UrdfImportWarning) as record:
        description = import_hand_urdf(path, taxel_link_pattern=r"^pad(\d+)$", threshold=7)
    assert [w for w in record if issubclass(w.category, UrdfRepairWarning)
            and re.search(r"hand\.urdf.*link 'tip' collision 'tip_hull'.*'foo'", str(w.message))]
    assert any(issubclass(w.category, UrdfImportWarning) and "not consecutive" in str(w.message) for w in record)
    layout = load_taxel_layout(description.taxels_path())
    assert layout.names == ["pad2", "pad3", "pad10"]  # by number, not by text or file order
    assert description.name == "tiny_hand" and description.base_frame == "palm"
    assert description.actuated_joints == ["q1"]  # no Ability Hand joints: the non-mimic revolute ones
    assert [(c.joint, c.driver, c.coupling) for c in description.coupled_joints] == [("q2", "q1", "linear:2.0:0.1")]
    text = description.model_path().read_text()
    assert "foo=" not in text and "package://" not in text and "file://" not in text
    with caplog.at_level(logging.WARNING, logger="drake"):
        plant = MultibodyPlant(0.001)
        plant.set_discrete_contact_approximation(DiscreteContactApproximation.kSap)
        Parser(plant).AddModels(str(description.model_path()))
        plant.Finalize()
    assert not [r for r in caplog.records if r.name.startswith("drake")]


# ------------------------------------------------------------------------------------------ bad inputs

def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no_such_hand\.urdf"):
        import_hand_urdf(tmp_path / "no_such_hand.urdf")


def test_malformed_xml(tmp_path):
    path = _write(tmp_path, '<robot name="r"><link name="a"></robot>', "broken.urdf")
    with pytest.raises(ValueError, match=r"broken\.urdf.*not well-formed XML"):
        import_hand_urdf(path)


def test_not_a_urdf(tmp_path):
    path = _write(tmp_path, '<sdf version="1.7"><model name="m"/></sdf>', "model.sdf")
    with pytest.raises(ValueError, match=r"model\.sdf.*not a URDF.*<sdf>"):
        import_hand_urdf(path)


def test_no_taxel_links(tmp_path):
    path = _write(tmp_path, f'<robot name="r"><link name="palm">{_INERTIAL}</link></robot>', "no_taxels.urdf")
    with pytest.raises(ValueError, match=r"no_taxels\.urdf.*fsr\(\\d\+\)\$"):
        import_hand_urdf(path)


def test_missing_mesh(tmp_path):
    path = _write(tmp_path, _small_urdf("meshes/gone.STL"), "missing_mesh.urdf")
    with pytest.raises(FileNotFoundError, match=r"missing_mesh\.urdf.*link 'palm'.*meshes/gone\.STL"):
        import_hand_urdf(path, taxel_link_pattern=r"pad(\d+)$")


def test_unresolvable_package(tmp_path):
    path = _write(tmp_path, _small_urdf("package://nowhere/meshes/palm.stl"), "pkg.urdf")
    with pytest.raises(FileNotFoundError, match=r"pkg\.urdf.*link 'palm'.*package://nowhere/meshes/palm\.stl"):
        import_hand_urdf(path, taxel_link_pattern=r"pad(\d+)$")
