"""AbilityHandDriver against the virtual hand, through the real pyserial client."""

import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from vitadrake.geometry import four_bar
from vitadrake.hardware import ability_hand_protocol as ahp
from vitadrake.hardware.ability_hand_driver import JOINT_ORDER, AbilityHandDriver, joint_positions_from_actuated
from vitadrake.hardware.virtual.ability_hand import VirtualAbilityHand

START = (0.2, 0.4, 0.6, 0.8, 0.3, -0.5)
TARGET = [1.0, 1.0, 1.0, 1.0, 0.5, -0.2]


def run(hand, allow_motion, seconds=0.3):
    builder = DiagramBuilder()
    driver = builder.AddSystem(AbilityHandDriver(hand.port_path, allow_motion=allow_motion))
    command = builder.AddSystem(ConstantVectorSource(TARGET))
    builder.Connect(command.get_output_port(), driver.GetInputPort("position_command"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.set_target_realtime_rate(1.0)   # a device runs in real time
    simulator.AdvanceTo(seconds)
    context = driver.GetMyContextFromRoot(simulator.get_context())
    out = {name: driver.GetOutputPort(name).Eval(context) for name in ("actuated_positions", "joint_positions",
                                                                        "actuated_currents", "fsr", "fsr_force",
                                                                        "status")}
    driver.close()
    return out


def test_readings_arrive_unchanged_and_nothing_moves_by_default():
    with VirtualAbilityHand(initial_positions=START, allow_motion=True) as hand:
        out = run(hand, allow_motion=False)
        np.testing.assert_allclose(out["actuated_positions"], START, atol=math.radians(150) / 32767)
        np.testing.assert_array_equal(out["fsr"], hand.fsr_values())
        # the maker's conversion of the same counts; 0 counts read 0 N
        np.testing.assert_array_equal(out["fsr_force"], ahp.fsr_force_n(np.array(hand.fsr_values())))
        assert out["fsr_force"][-2] == 0.0 and out["fsr_force"][-1] == pytest.approx(ahp.FSR_FORCE_MAX_N)
        np.testing.assert_array_equal(out["actuated_currents"], 0.0)    # at rest
        np.testing.assert_allclose(hand.positions, START, atol=1e-9)   # read-only: the hand did not move
        assert out["status"].replies >= 10 and out["status"].bad_frames == 0
        assert hand.refused_motion_commands == 0 and hand.ignored_commands == {}
        assert (out["status"].hot_cold, out["status"].collision_replies) == (0, 0)


def test_the_collision_byte_is_reported():
    with VirtualAbilityHand(initial_positions=START, status=-7) as hand:
        status = run(hand, allow_motion=False, seconds=0.1)["status"]
    assert status.hot_cold == -7 and status.collision_replies == status.replies >= 3


def test_motion_only_when_allowed():
    with VirtualAbilityHand(initial_positions=START, allow_motion=True) as hand:
        run(hand, allow_motion=True, seconds=0.3)
        moved = np.asarray(hand.positions)
    assert np.all(np.abs(moved - START) > 0.05)


def test_distal_joints_follow_the_four_bar():
    q = joint_positions_from_actuated(START)
    assert q[JOINT_ORDER.index("index_q1")] == pytest.approx(0.2)
    assert q[JOINT_ORDER.index("index_q2")] == pytest.approx(float(four_bar.distal_angle(0.2)))
    assert q[JOINT_ORDER.index("thumb_q1")] == pytest.approx(-0.5)   # rotator
    assert q[JOINT_ORDER.index("thumb_q2")] == pytest.approx(0.3)    # flexor


def test_garbage_on_the_line_is_counted_not_fatal():
    class Noisy:
        """A serial port that puts garbage before each reply of the virtual hand."""

        def __init__(self, port):
            import serial

            self._s = serial.Serial(port, 460800, timeout=0)
            self.first = True

        def write(self, data):
            return self._s.write(data)

        @property
        def in_waiting(self):
            return self._s.in_waiting + (5 if self.first else 0)

        def read(self, n):
            if self.first:
                self.first = False
                return b"\x01\x02\x7e\x33\x44"
            return self._s.read(n)

        def close(self):
            self._s.close()

    with VirtualAbilityHand(initial_positions=START) as hand:
        builder = DiagramBuilder()
        driver = builder.AddSystem(AbilityHandDriver(Noisy(hand.port_path)))
        diagram = builder.Build()
        simulator = Simulator(diagram)
        simulator.set_target_realtime_rate(1.0)
        simulator.AdvanceTo(0.2)
        context = driver.GetMyContextFromRoot(simulator.get_context())
        status = driver.GetOutputPort("status").Eval(context)
        fsr = driver.GetOutputPort("fsr").Eval(context)
        driver.close()
        assert status.bad_frames >= 1 and status.replies >= 5
        np.testing.assert_array_equal(fsr, hand.fsr_values())


def test_period_must_keep_the_hand_in_api_mode():
    with pytest.raises(ValueError, match="API"):
        AbilityHandDriver(object(), period_s=0.5)
