"""Which taxels count as contacts: over their thresholds, and the peaks of the readings on each link."""

import numpy as np
import pytest

from vitadrake.estimation.tactile_sensor import TactileParams, active_taxels, reading_peaks
from vitadrake.geometry.descriptions import load_hand_description
from vitadrake.geometry.robot_model import RobotModel, RobotSpec
from vitadrake.paths import diagrams_dir, model_path
from vitadrake.scenario import load_scenario, validate_scenario


def test_a_taxel_outread_by_a_near_one_on_its_link_is_its_spill():
    # Link 0: taxels 12.8 mm apart (the bracket's index fingertip: 4095 beside 1256), and one 30 mm from
    # the first (17.2 mm from the second, which is the first's spill) with its own contact; link 1: two
    # saturated taxels side by side, and one below its neighbours.
    body = np.array([0, 0, 0, 1, 1, 1])
    p_BT = np.array([[0, 0, 0], [0.0128, 0, 0], [0.030, 0, 0], [0, 0, 0], [0.01, 0, 0], [0.02, 0, 0]])
    values = np.array([4095.0, 1256.0, 900.0, 4095.0, 4095.0, 2000.0])
    over = np.arange(6)
    assert reading_peaks(values, body, p_BT, over, 0.025).tolist() == [0, 2, 3, 4]
    # Off: every taxel over its threshold, the paper's model.
    assert reading_peaks(values, body, p_BT, over, 0.0).tolist() == over.tolist()
    # A taxel under its threshold is no one's peak and suppresses nothing: without taxel 0, taxel 1 is a
    # peak and taxel 2 its spill.
    assert reading_peaks(values, body, p_BT, np.array([1, 2, 5]), 0.025).tolist() == [1, 5]
    assert reading_peaks(values, body, p_BT, np.array([2, 4, 5]), 0.025).tolist() == [2, 4]


def test_the_ability_hands_taxels_on_one_fingertip_and_on_two_fingers():
    hand = load_hand_description(model_path("hands/ability_hand_right.yaml"))
    robot = RobotModel([RobotSpec(hand=hand)])
    q = robot.default_positions()
    values = np.zeros(robot.num_taxels())
    values[[2, 5, 11]] = [1256.0, 4095.0, 3000.0]   # index fsr2 and fsr5 (13.2 mm apart), middle fsr11
    taxels = active_taxels(robot, values, q)
    # Every taxel over its threshold is active; fsr2 is not a peak: fsr5 beside it reads more.
    assert taxels.indices.tolist() == [2, 5, 11] and taxels.peak.tolist() == [False, True, True]
    assert taxels.peaks().tolist() == [False, True, True]
    off = active_taxels(robot, values, q, TactileParams(spill_radius_m=0.0))
    assert off.indices.tolist() == [2, 5, 11] and off.peak.tolist() == [True, True, True]


@pytest.mark.parametrize("value", ["-0.01", ".nan"])
def test_a_bad_spill_radius_is_refused_naming_the_field(value):
    scenario = load_scenario(diagrams_dir() / "sim_grasp.yaml",
                             scenario_text=f"{{estimator: {{tactile: {{spill_radius_m: {value}}}}}}}")
    with pytest.raises(ValueError, match=r"'estimator\.tactile\.spill_radius_m': expected a distance in metres"):
        validate_scenario(scenario)

