"""Bad input gets an error naming the input and what was expected."""

import numpy as np
import pytest
from pydrake.math import RigidTransform

from vitadrake.estimation.feasibility import check_feasibility
from vitadrake.estimation.refinement import refine_pose
from vitadrake.geometry.descriptions import HandDescription, load_hand_description, load_object_description
from vitadrake.geometry.object_model import ObjectModel
from vitadrake.geometry.robot_model import RobotModel, RobotSpec
from vitadrake.geometry.taxel_layout import TaxelLayout, TaxelSpec, load_taxel_layout, save_taxel_layout

NAN_POSE = RigidTransform()
NAN_POSE.set_translation([np.nan, 0.0, 0.0])


def test_nan_pose_is_named(box_model):
    with pytest.raises(ValueError, match=r"X_WO.*non-finite"):
        check_feasibility(box_model, NAN_POSE, np.zeros((0, 3)), [], np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"X_WO \(visual pose\).*non-finite"):
        refine_pose(box_model, NAN_POSE, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))


def test_wrong_point_arrays_are_named(box_model):
    with pytest.raises(ValueError, match=r"p_WS .*N x 3.*\(4,\)"):
        refine_pose(box_model, RigidTransform(), np.zeros(4), np.zeros(4), np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"n_WS .*one normal per taxel"):
        refine_pose(box_model, RigidTransform(), np.zeros((2, 3)), np.zeros((1, 3)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"p_WR .*finite"):
        refine_pose(box_model, RigidTransform(), np.zeros((0, 3)), np.zeros((0, 3)), np.full((2, 3), np.inf))
    with pytest.raises(ValueError, match=r"active_indices.*one index per active taxel"):
        check_feasibility(box_model, RigidTransform(), np.zeros((2, 3)), [0], np.zeros((0, 3)))


def test_missing_files_are_named(tmp_path):
    for loader in (load_hand_description, load_object_description, load_taxel_layout):
        with pytest.raises(FileNotFoundError, match="nowhere.yaml"):
            loader(tmp_path / "nowhere.yaml")
    with pytest.raises(FileNotFoundError, match="nowhere.obj"):
        ObjectModel.from_mesh(tmp_path / "nowhere.obj")


def test_empty_or_mistyped_layouts_are_named(tmp_path):
    path = tmp_path / "empty.yaml"
    path.write_text("sensor: x\ntaxels: []\n")
    with pytest.raises(ValueError, match=r"empty.yaml.*'taxels' is empty"):
        load_taxel_layout(path)
    path.write_text("sensor: x\ntaxels:\n- {name: a, frame: f, normall: [0, 0, 1]}\n")
    with pytest.raises(RuntimeError, match="normall"):
        load_taxel_layout(path)
    path.write_text("taxels:\n- {name: a, frame: f, normal: [0, 0, 2]}\n")
    with pytest.raises(ValueError, match=r"taxel 'a' 'normal' must be a unit 3-vector"):
        load_taxel_layout(path)


def test_unknown_taxel_frame_is_named(tmp_path):
    urdf = tmp_path / "hand.urdf"
    urdf.write_text('<?xml version="1.0"?><robot name="pad"><link name="base">'
                    '<collision><geometry><box size="0.02 0.02 0.02"/></geometry></collision></link></robot>')
    layout = tmp_path / "taxels.yaml"
    save_taxel_layout(TaxelLayout(sensor="x", taxels=[TaxelSpec(name="t0", frame="fingertip")]), layout)
    hand = HandDescription(name="pad", model="hand.urdf", taxels="taxels.yaml", base_frame="base",
                           source_dir=str(tmp_path))
    with pytest.raises(ValueError, match=r"taxel 't0' of hand 'pad': frame 'fingertip' is not in the hand model"):
        RobotModel([RobotSpec(hand=hand)])
    with pytest.raises(FileNotFoundError, match="missing.urdf"):
        RobotModel([RobotSpec(hand=HandDescription(name="pad", model="missing.urdf", taxels="taxels.yaml",
                                                   source_dir=str(tmp_path)))])
