"""vitadrake.robot_mask: the robots' pixels, from a label image or rendered from the joint angles.

* In simulation, the mask rendered from the robot positions the front end reports, at its camera's
  X_WC and intrinsics, is the mask the camera's own label image gives (the hardware and replay front
  ends render it so, from the measured or recorded joints).
* ``margin_px`` grows the mask by that many pixels; labels of other bodies are left out.
* Joint angles that are not finite give an empty mask, not a wrong one or a stopped Diagram.
"""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource
from pydrake.systems.sensors import CameraInfo, ImageLabel16I

from vitadrake.paths import diagrams_dir
from vitadrake.robot_mask import RobotMask, add_rendered_robot_mask
from vitadrake.scenario import load_scenario
from vitadrake.station import robot_model_of


def _eval(port, context):
    return np.array(port.Eval(port.get_system().GetMyContextFromRoot(context)).data[:, :, 0])


def test_the_rendered_mask_is_the_simulated_cameras_label_mask():
    from vitadrake.sim.front_end import add_sim_front_end

    scenario = load_scenario(diagrams_dir() / "sim_grasp.yaml", None, None)
    builder = DiagramBuilder()
    robot_model = robot_model_of(scenario)
    sim = add_sim_front_end(builder, scenario, robot_model)
    ports = sim.ports
    rendered = add_rendered_robot_mask(builder, robot_model, ports.robot_positions, ports.camera_info, ports.X_WC,
                                       margin_px=0, name="rendered_robot_mask")
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(1.5)   # the hand above the object, coming down on it
    context = simulator.get_context()
    from_labels = _eval(ports.robot_mask, context) > 0
    from_joints = _eval(rendered, context) > 0
    assert from_labels.sum() > 2000   # the hand and the arm are in view
    # Measured: identical. The object can hide part of the hand from the camera, which only the label
    # image knows, so the rendered mask may hold a few more pixels, never fewer.
    assert (from_labels & ~from_joints).sum() == 0
    assert (from_joints & ~from_labels).sum() <= 0.01 * from_labels.sum()


def test_margin_grows_the_mask_and_other_labels_are_left_out():
    builder = DiagramBuilder()
    label = ImageLabel16I(20, 10)
    label.mutable_data[:, :, 0] = 0
    label.mutable_data[5, 8, 0] = 7     # a robot body's pixel
    label.mutable_data[2, 15, 0] = 3    # another body's (the object's, say)
    from pydrake.common.value import AbstractValue
    from pydrake.systems.primitives import ConstantValueSource

    source = builder.AddSystem(ConstantValueSource(AbstractValue.Make(label)))
    masks = []
    for margin in (0, 2):
        mask = builder.AddSystem(RobotMask(20, 10, [7, 9], margin_px=margin))
        builder.Connect(source.get_output_port(), mask.get_input_port(0))
        masks.append(mask.get_output_port(0))
    context = builder.Build().CreateDefaultContext()
    exact, grown = (_eval(port, context) for port in masks)
    assert exact.sum() == 1 and exact[5, 8] == 1
    assert grown.sum() == 25 and grown[3:8, 6:11].all()   # a 5 x 5 square about the pixel
    with pytest.raises(ValueError, match="margin_px"):
        RobotMask(20, 10, [7], margin_px=-1)


def test_joints_that_are_not_finite_give_an_empty_mask():
    scenario = load_scenario(diagrams_dir() / "hardware.yaml", None, None)
    robot_model = robot_model_of(scenario)
    q = robot_model.default_positions()
    info = CameraInfo(160, 120, np.pi / 2)
    # Looking down at the right arm's base from 1.5 m above it.
    X_WC = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0.2, 0.0, 1.5])
    masks = []
    for positions in (q, np.full_like(q, np.nan)):
        builder = DiagramBuilder()
        source = builder.AddSystem(ConstantVectorSource(positions))
        port = add_rendered_robot_mask(builder, robot_model, source.get_output_port(), info, X_WC)
        masks.append(_eval(port, builder.Build().CreateDefaultContext()))
    assert masks[0].sum() > 500
    assert masks[1].sum() == 0
