"""ContactForceTaxels' reading model: each contact's normal force shared among its fingertip's taxels.

The System itself runs inside the simulated station (tests/test_station.py checks that the taxels feel
a held object); here the sharing rule and the readings are checked on hand-made numbers.
"""

import numpy as np
import pytest

from vitadrake.hardware import ability_hand_protocol as ahp
from vitadrake.sim.contact_force_taxels import ContactForceTaxelParams, distribute_forces
from vitadrake.sim.simulated_taxels import noisy_readings

# Two fingertips ("a", "b"), three taxels each, 5 mm apart along x.
P_WS = np.array([[0.000, 0, 0], [0.005, 0, 0], [0.010, 0, 0],
                 [0.000, 0.1, 0], [0.005, 0.1, 0], [0.010, 0.1, 0]])
BODY = np.array(["a", "a", "a", "b", "b", "b"])
SPREAD, REACH = 0.004, 0.012


def test_a_contact_on_a_taxel_loads_it_most_and_its_fingertip_carries_the_whole_force():
    f = distribute_forces(P_WS, BODY, np.array([[0.0, 0.0, 0.0]]), np.array([2.0]), np.array(["a"]), SPREAD, REACH)
    assert f[:3].sum() == pytest.approx(2.0)
    assert f[0] > f[1] > f[2] > 0
    np.testing.assert_array_equal(f[3:], 0.0)          # the other fingertip feels nothing
    # The Gaussian share, by hand: weights 1, exp(-0.5 (5/4)^2), exp(-0.5 (10/4)^2).
    w = np.exp(-0.5 * (np.array([0.0, 0.005, 0.010]) / SPREAD) ** 2)
    np.testing.assert_allclose(f[:3], 2.0 * w / w.sum())


def test_contacts_add_up_and_stay_on_their_own_fingertip():
    p = np.array([[0.005, 0.0, 0.0], [0.005, 0.1, 0.0], [0.005, 0.0, 0.001]])
    f = distribute_forces(P_WS, BODY, p, np.array([1.0, 3.0, 0.5]), np.array(["a", "b", "a"]), SPREAD, REACH)
    assert f[:3].sum() == pytest.approx(1.5) and f[3:].sum() == pytest.approx(3.0)
    assert f[1] == max(f[:3]) and f[4] == max(f[3:])


def test_a_contact_far_from_every_taxel_or_on_a_body_without_taxels_reads_nothing():
    far = np.array([[0.005, 0.0, REACH + 0.002]])            # the back of the finger
    assert not distribute_forces(P_WS, BODY, far, np.array([5.0]), np.array(["a"]), SPREAD, REACH).any()
    palm = np.array([[0.0, 0.0, 0.0]])
    assert not distribute_forces(P_WS, BODY, palm, np.array([5.0]), np.array(["palm"]), SPREAD, REACH).any()


def test_readings_are_12_bit_integers_with_frame_indexed_noise():
    params = ContactForceTaxelParams()
    counts = ahp.fsr_counts_from_contact_force(np.array([0.0, 0.5, 1.0, 20.0]))
    r1 = noisy_readings(counts, params.noise_counts, seed=3, period_s=1 / 30, t=1.0)
    r2 = noisy_readings(counts, params.noise_counts, seed=3, period_s=1 / 30, t=1.0 + 1e-4)   # same frame
    r3 = noisy_readings(counts, params.noise_counts, seed=3, period_s=1 / 30, t=1.1)          # next frames
    np.testing.assert_array_equal(r1, r2)
    assert not np.array_equal(r1, r3)
    assert np.all(r1 == np.rint(r1)) and r1.min() >= 0 and r1[-1] == 4095      # 20 N saturates
    # 0.5 N reads ~176 counts (4096 f / (12.1591 - f)): above the shipped layouts' threshold of 150.
    assert abs(r1[1] - 176) < 5 * params.noise_counts
    np.testing.assert_array_equal(noisy_readings(counts, 0.0, 0, 1 / 30, 0.0), np.minimum(np.rint(counts), 4095))


def test_a_threshold_in_counts_is_the_same_force_in_simulation_and_on_the_hand():
    # The simulated reading of a force, read back by PSYONIC's conversion (the driver's fsr_force, less
    # the 0.88 N it gives an unloaded sensor), is that force: the layouts' 150 counts is 0.43 N either way.
    forces = np.array([0.0, 0.05, 0.2, 0.4295, 1.0, 3.0, 6.0])
    readings = noisy_readings(ahp.fsr_counts_from_contact_force(forces), 0.0, 0, 1 / 30, 0.0)
    np.testing.assert_allclose(ahp.fsr_force_n(readings) - np.where(readings > 0, ahp.FSR_C2, 0.0), forces,
                               atol=0.5 * 12.1591 / 4096 * 1.5**2)   # half a count at 6 N
    assert noisy_readings(ahp.fsr_counts_from_contact_force([0.4295]), 0.0, 0, 1 / 30, 0.0)[0] == 150
    assert noisy_readings(ahp.fsr_counts_from_contact_force([0.42]), 0.0, 0, 1 / 30, 0.0)[0] < 150
    assert ahp.fsr_force_n(150) == pytest.approx(1.308, abs=1e-3)   # what the driver's fsr_force reads there


@pytest.mark.parametrize("side", ["left", "right"])
def test_the_shipped_layouts_state_each_threshold_in_counts_with_its_force(side):
    import re

    from vitadrake.geometry.taxel_layout import load_taxel_layout
    from vitadrake.paths import models_dir

    path = models_dir() / "hands" / f"ability_hand_{side}_taxels.yaml"
    stated = re.findall(r"threshold: ([0-9.]+)\}  # ([0-9.]+) N \(([0-9.]+) N\)", path.read_text())
    layout = load_taxel_layout(path)
    assert len(stated) == len(layout.taxels) == 30
    for taxel, (counts, contact_n, converted_n) in zip(layout.taxels, stated):
        assert taxel.threshold == float(counts) == 150
        assert contact_n == f"{ahp.fsr_contact_force_n(taxel.threshold):.3f}" == "0.430"
        assert converted_n == f"{ahp.fsr_force_n(taxel.threshold):.3f}"
        # and the simulated taxels cross it at that force
        assert noisy_readings(ahp.fsr_counts_from_contact_force([float(contact_n)]), 0.0, 0, 1, 0.0)[0] == 150


@pytest.mark.parametrize("field, value", [("spread_m", -1.0), ("reach_m", np.inf),
                                          ("noise_counts", -1.0), ("seed", -2)])
def test_bad_parameters_are_named(field, value):
    with pytest.raises(ValueError, match=field):
        ContactForceTaxelParams(**{field: value}).validate()
