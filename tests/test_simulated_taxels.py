"""SimulatedTaxels on a generated test hand pressing on the 6 x 4 x 10 cm box.

The test hand: a base box welded to the world and a "pad" link on a prismatic joint along x. The pad
is a staircase of small boxes, one step per taxel, each taxel on the +x face of its step (normal +x),
so one placement of the object gives every pressing depth at once. The box object is placed with its
-x face on the plane x = 0 of W; taxel k's rigid surface is at x = STEPS[k] (q = 0).
"""

import dataclasses

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource, ConstantVectorSource
from pydrake.common.value import AbstractValue

from conftest import BOX_EXTENTS
from vitadrake.estimation.tactile_sensor import active_taxels
from vitadrake.hardware.ability_hand_protocol import fsr_counts_from_contact_force
from vitadrake.geometry.descriptions import HandDescription
from vitadrake.geometry.robot_model import RobotModel, RobotSpec
from vitadrake.geometry.taxel_layout import TaxelLayout, TaxelSpec, save_taxel_layout
from vitadrake.sim.simulated_taxels import (SimulatedTaxelParams, SimulatedTaxels, pressing_depths,
                                            taxel_readings)

THRESHOLD = 150.0
K_SKIN = SimulatedTaxelParams().skin_stiffness_n_per_m   # N/m


def counts_at(compression_m):
    """The noise-free reading of a skin compression: PSYONIC's conversion inverted at K_SKIN x compression."""
    return float(np.rint(np.clip(fsr_counts_from_contact_force(K_SKIN * compression_m), 0, 4095)))


# x of each taxel's rigid pad surface (q = 0); the object's face is at x = 0.
STEPS = {
    "saturated": 0.003,    # 3 mm into the object: 4.5 mm of skin compression -> clipped at 4095
    "pressed": 0.001,      # pressed 1 mm in
    "touching": 0.0,       # resting on the rigid surface (what a rigid contact solver gives)
    "light": -0.001,       # 1 mm short: the skin is squeezed by 0.5 mm
    "near": -0.002,        # 2 mm away: the skin does not reach
    "away": -0.005,        # 5 mm away
}
NAMES = list(STEPS)
ACTIVE = {"saturated", "pressed", "touching", "light"}
Z = np.linspace(-0.03, 0.03, len(STEPS))   # well inside the box face (its z half-extent is 5 cm)
X_WO = RigidTransform([BOX_EXTENTS[0] / 2, 0.0, 0.0])   # box -x face on x = 0


def _box(xyz, size):
    return (f'<collision><origin xyz="{xyz[0]} {xyz[1]} {xyz[2]}"/>'
            f'<geometry><box size="{size[0]} {size[1]} {size[2]}"/></geometry></collision>')


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    d = tmp_path_factory.mktemp("test_hand")
    steps = "".join(_box((x - 0.005, 0.0, z), (0.01, 0.02, 0.01)) for x, z in zip(STEPS.values(), Z))
    (d / "hand.urdf").write_text(f"""<?xml version="1.0"?>
<robot name="test_hand">
  <link name="base">
    <inertial><mass value="0.1"/><inertia ixx="1e-4" iyy="1e-4" izz="1e-4" ixy="0" ixz="0" iyz="0"/></inertial>
    {_box((-0.03, 0.0, 0.0), (0.01, 0.02, 0.08))}
  </link>
  <link name="pad">
    <inertial><mass value="0.05"/><inertia ixx="1e-5" iyy="1e-5" izz="1e-5" ixy="0" ixz="0" iyz="0"/></inertial>
    {steps}
  </link>
  <joint name="slide" type="prismatic">
    <parent link="base"/><child link="pad"/><axis xyz="1 0 0"/>
    <limit lower="-0.05" upper="0.05" effort="10" velocity="1"/>
  </joint>
</robot>
""")
    layout = TaxelLayout(sensor="test", units="raw_12bit", taxels=[
        TaxelSpec(name=name, frame="pad", position=[x, 0.0, float(z)], normal=[1.0, 0.0, 0.0], threshold=THRESHOLD)
        for (name, x), z in zip(STEPS.items(), Z)])
    save_taxel_layout(layout, d / "taxels.yaml")
    hand = HandDescription(name="test_hand", model="hand.urdf", taxels="taxels.yaml", base_frame="base",
                           actuated_joints=["slide"], source_dir=str(d))
    return RobotModel([RobotSpec(hand=hand)], point_spacing=0.005)


Q0 = np.zeros(1)


def _system(robot, box_model, **kwargs):
    return SimulatedTaxels(robot, [box_model], SimulatedTaxelParams(**kwargs))


def _read(system, q=Q0, poses=(X_WO,), t=0.0):
    context = system.CreateDefaultContext()
    context.SetTime(t)
    system.get_input_port(0).FixValue(context, np.asarray(q, dtype=float))
    system.get_input_port(1).FixValue(context, list(poses))
    return system.get_output_port(0).Eval(context)


def test_ports(robot, box_model):
    s = _system(robot, box_model)
    assert s.get_input_port(0).get_name() == "robot_positions" and s.get_input_port(0).size() == 1
    assert s.get_input_port(1).get_name() == "object_poses"
    assert s.get_output_port(0).get_name() == "taxel_values" and s.get_output_port(0).size() == len(STEPS)


def test_defaults_against_threshold():
    """The default reading model: 1 mm pressed reads well above the layout threshold, 2 mm away below; the
    threshold (150 counts, 0.43 N) is crossed at ~0.21 mm of skin compression."""
    p = SimulatedTaxelParams()
    assert counts_at(0.001 + p.pad_compliance_m) > THRESHOLD + 10 * p.noise_counts
    assert counts_at(max(0.0, p.pad_compliance_m - 0.002)) + 4 * p.noise_counts < THRESHOLD
    assert counts_at(0.000214) < THRESHOLD <= counts_at(0.000216)


def test_noise_free_readings(robot, box_model):
    v = dict(zip(NAMES, _read(_system(robot, box_model, enabled=False))))
    # Exact: the inverted conversion of stiffness x (skin thickness + how far the rigid surface is in),
    # clipped, integer. 5 N, 3 N, 1 N: 4096 f / (12.1591 - f) counts.
    assert v["saturated"] == 4095
    assert v["pressed"] == pytest.approx(2861, abs=20)
    assert v["touching"] == pytest.approx(1342, abs=20)
    assert v["light"] == pytest.approx(367, abs=20)
    assert v["near"] == 0 and v["away"] == 0
    assert v["saturated"] >= v["pressed"] > v["touching"] > v["light"] > v["near"] >= v["away"]


def test_noisy_readings_and_active_set(robot, box_model):
    system = _system(robot, box_model)
    for k in range(10):
        values = _read(system, t=k / 30.0)
        assert np.all(values == np.rint(values)), "readings are integers"
        assert values.min() >= 0 and values.max() <= 4095
        v = dict(zip(NAMES, values))
        assert v["saturated"] >= v["pressed"] > v["touching"] > v["light"] > v["near"]
        assert v["near"] < 5 * 15 and v["away"] < 5 * 15, "no contact reads the noise floor, near 0"
        result = active_taxels(robot, values, Q0)
        assert result.valid
        assert {NAMES[i] for i in result.indices} == ACTIVE
        np.testing.assert_allclose(result.p_WS[:, 0], [STEPS[n] for n in NAMES if n in ACTIVE])


def test_noise_determinism(robot, box_model):
    system = _system(robot, box_model, seed=7)
    a, b = _read(system, t=0.1), _read(system, t=0.1)
    np.testing.assert_array_equal(a, b)
    # Times that round to the same frame share the noise; the next frame has new noise.
    np.testing.assert_array_equal(a, _read(system, t=0.1 + 0.01))
    c = _read(system, t=0.1 + 1 / 30.0)
    unsaturated = [NAMES.index(n) for n in ("pressed", "touching", "light")]
    assert np.any(a[unsaturated] != c[unsaturated])
    # Another seed, other noise; a fresh system with the same seed, the same noise.
    assert np.any(_read(_system(robot, box_model, seed=8), t=0.1)[unsaturated] != a[unsaturated])
    np.testing.assert_array_equal(_read(_system(robot, box_model, seed=7), t=0.1), a)
    # A cloned context reads the same.
    context = system.CreateDefaultContext()
    context.SetTime(0.5)
    system.get_input_port(0).FixValue(context, Q0)
    system.get_input_port(1).FixValue(context, [X_WO])
    np.testing.assert_array_equal(system.get_output_port(0).Eval(context.Clone()),
                                  system.get_output_port(0).Eval(context))
    # Noise is Gaussian around the exact reading, with the configured spread.
    exact = taxel_readings(np.full(2000, 0.001), SimulatedTaxelParams(enabled=False))
    noisy = taxel_readings(np.full(2000, 0.001), SimulatedTaxelParams(), t=1.0)
    assert exact[0] == counts_at(0.001) == 806 and abs(noisy.mean() - 806.3) < 2.0 and 13.5 < noisy.std() < 16.5


def test_noise_off_is_exact(robot, box_model):
    a = _read(_system(robot, box_model, enabled=False), t=0.0)
    b = _read(_system(robot, box_model, enabled=False), t=1.234)
    c = _read(_system(robot, box_model, noise_counts=0.0), t=0.5)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    depth = pressing_depths(robot, [box_model], Q0, [X_WO], SimulatedTaxelParams().pad_compliance_m)
    np.testing.assert_array_equal(a, [counts_at(d) for d in depth])


def test_clipping(robot, box_model):
    # Pushed 2 cm into the box, everything saturates whatever the noise.
    np.testing.assert_array_equal(_read(_system(robot, box_model, noise_counts=50.0), q=[0.02]), 4095)
    # Pulled 2 cm back, the readings are the noise floor clipped at 0: never negative, about half exactly 0.
    s = _system(robot, box_model, noise_counts=50.0)
    values = np.concatenate([_read(s, q=[-0.02], t=k / 30.0) for k in range(50)])
    assert values.min() == 0.0 and 0.4 < np.mean(values == 0.0) < 0.6
    assert values.max() < 5 * 50.0


def test_follows_joint_positions_and_object_pose(robot, box_model):
    s = _system(robot, box_model, enabled=False)
    base = _read(s)
    moved = _read(s, q=[0.0005])   # the pad slides 0.5 mm towards the box
    i = NAMES.index("touching")
    assert moved[i] == pytest.approx(counts_at(0.002), abs=20) and base[i] == pytest.approx(counts_at(0.0015), abs=20)
    # Moving the object instead: 0.5 mm towards the hand is the same.
    X = RigidTransform(X_WO.translation() - [0.0005, 0, 0])
    np.testing.assert_allclose(_read(s, poses=[X]), moved, atol=20)
    # A rotated box whose face is far away touches nothing.
    X_far = RigidTransform(RollPitchYaw(0.0, 0.0, np.pi / 2), [0.2, 0.0, 0.0])
    np.testing.assert_array_equal(_read(s, poses=[X_far]), 0.0)


def test_several_objects_deepest_wins(robot, box_model):
    s = SimulatedTaxels(robot, [box_model, box_model], SimulatedTaxelParams(enabled=False))
    far = RigidTransform([1.0, 0.0, 0.0])
    closer = RigidTransform(X_WO.translation() - [0.0005, 0, 0])
    np.testing.assert_array_equal(_read(s, poses=[far, X_WO]), _read(s, poses=[X_WO, far]))
    np.testing.assert_array_equal(_read(s, poses=[X_WO, closer]), _read(s, poses=[closer, far]))


def test_bad_inputs(robot, box_model):
    s = _system(robot, box_model)
    with pytest.raises(ValueError, match="object_poses: expected 1 poses"):
        _read(s, poses=[X_WO, X_WO])
    with pytest.raises(ValueError, match="robot_positions"):
        _read(s, q=[np.nan])
    with pytest.raises(ValueError, match="period_s"):
        SimulatedTaxelParams(period_s=0.0).validate()
    with pytest.raises(ValueError, match="skin_stiffness_n_per_m"):
        SimulatedTaxels(robot, [box_model], SimulatedTaxelParams(skin_stiffness_n_per_m=0.0))
    with pytest.raises(ValueError, match="seed"):
        SimulatedTaxels(robot, [box_model], SimulatedTaxelParams(seed=-1))
    with pytest.raises(ValueError, match="at least one object"):
        SimulatedTaxels(robot, [], SimulatedTaxelParams())


def test_in_a_diagram(robot, box_model):
    builder = DiagramBuilder()
    taxels = builder.AddNamedSystem("taxels", _system(robot, box_model))
    q = builder.AddSystem(ConstantVectorSource(Q0))
    poses = builder.AddSystem(ConstantValueSource(AbstractValue.Make([X_WO])))
    builder.Connect(q.get_output_port(), taxels.GetInputPort("robot_positions"))
    builder.Connect(poses.get_output_port(), taxels.GetInputPort("object_poses"))
    builder.ExportOutput(taxels.GetOutputPort("taxel_values"), "taxel_values")
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(0.2)
    context = simulator.get_context()
    values = diagram.GetOutputPort("taxel_values").Eval(context)
    np.testing.assert_array_equal(values, _read(taxels, t=context.get_time()))
    assert {NAMES[i] for i in active_taxels(robot, values, Q0).indices} == ACTIVE
    # The params are a copy: changing the caller's object does not change the system.
    p = SimulatedTaxelParams()
    s = SimulatedTaxels(robot, [box_model], p)
    p.enabled = False
    assert s.params.enabled and dataclasses.asdict(s.params) == dataclasses.asdict(SimulatedTaxelParams())
