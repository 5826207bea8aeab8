"""ContactForceTaxels: raw 12-bit taxel readings from the simulator's contact forces on the fingertips.

Reading model
-------------
A real fingertip's force-sensing resistors sit under a silicone skin that spreads a contact's load
over its neighbours. Rigid point contact, in turn, puts a pad's contact at its edges and corners
whenever the pad meets a face at a slight angle, millimetres from every taxel centre, so reading the
geometry at the six taxel points misses most real grasps (that is SimulatedTaxels' "penetration"
model). Here every point contact between a taxel-carrying body and an object contributes its normal
force ``f`` (N) to the taxels *of that body*, shared by a Gaussian kernel of the distance ``d`` from the
contact point to each taxel centre (``spread_m``, the skin's spreading length)::

    w_k = exp(-d_k^2 / (2 spread_m^2)),   f_k += f * w_k / sum_j w_j      (j over the body's taxels)

so the body's taxels together read the whole force. A contact farther than ``reach_m`` from every
taxel of its body (the back of a finger, the base of a phalanx) reads nothing. Each taxel then reads
``round(clip(counts(f_k) + noise, 0, 4095))`` with Gaussian noise of ``noise_counts`` (the same
frame-indexed noise as SimulatedTaxels, so readings are a pure function of the Context), where
``counts`` inverts PSYONIC's own FSR conversion
(vitadrake.hardware.ability_hand_protocol.fsr_counts_from_contact_force: the force the maker's client
reads above an unloaded sensor), so a threshold in counts means the same force here and on the hand.

``counts(f) = 4096 f / (12.1591 - f)``: about 337 counts per newton near 0 and nearly linear up to
~1 N (this model read a linear 400 counts per newton before), a 0.43 N touch crosses the shipped
layouts' threshold of 150 counts, 1 N reads 367, 3 N 1342, and 6.08 N saturates. Defaults: spread 4 mm, reach 12 mm, noise 15 counts.
Only objects count: the hand touching itself, the table or the other hand reads nothing, as the paper
assumes.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from vitadrake.geometry.robot_model import RobotModel
from vitadrake.hardware.ability_hand_protocol import fsr_counts_from_contact_force
from vitadrake.profiling import section
from vitadrake.sim.simulated_taxels import MAX_READING, noisy_readings


@dataclasses.dataclass
class ContactForceTaxelParams:
    spread_m: float = 0.004            # Gaussian spreading length of a contact's load over the skin
    reach_m: float = 0.012             # a contact farther than this from every taxel of its body reads nothing
    noise_counts: float = 15.0         # standard deviation of the Gaussian reading noise, counts
    seed: int = 0                      # noise seed (non-negative)
    period_s: float = 1.0 / 30.0       # frame period: the noise changes once per frame
    enabled: bool = True               # the noise model: False gives the exact noise-free readings

    def validate(self) -> None:
        for name in ("spread_m", "reach_m", "period_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"ContactForceTaxelParams.{name} must be finite and positive, got {value}")
        if not (np.isfinite(self.noise_counts) and self.noise_counts >= 0):
            raise ValueError(f"ContactForceTaxelParams.noise_counts must be finite and >= 0, got {self.noise_counts}")
        if not (isinstance(self.seed, (int, np.integer)) and self.seed >= 0):
            raise ValueError(f"ContactForceTaxelParams.seed must be a non-negative integer, got {self.seed!r}")


def distribute_forces(p_WS: np.ndarray, taxel_body: np.ndarray, p_WC: np.ndarray, f_C: np.ndarray,
                      contact_body: np.ndarray, spread_m: float, reach_m: float) -> np.ndarray:
    """Force on each taxel (N): contact ``c`` at ``p_WC[c]`` with normal force ``f_C[c]`` on body
    ``contact_body[c]`` shared among the taxels whose ``taxel_body`` is that body (see the module
    docstring). Bodies are any hashable ids; arrays: p_WS (n, 3), p_WC (m, 3), f_C (m,)."""
    forces = np.zeros(len(p_WS))
    taxel_body = np.asarray(taxel_body)
    for c in range(len(p_WC)):
        on_body = np.flatnonzero(taxel_body == contact_body[c])
        if not len(on_body):
            continue
        d2 = np.sum((p_WS[on_body] - p_WC[c]) ** 2, axis=1)
        if d2.min() > reach_m**2:
            continue
        w = np.exp(-0.5 * d2 / spread_m**2)
        forces[on_body] += f_C[c] * w / w.sum()
    return forces


class ContactForceTaxels(LeafSystem):
    """Inputs ``robot_positions`` (RobotModel order) and ``contact_results`` (the simulated plant's
    ContactResults); output ``taxel_values`` (one raw 12-bit reading per taxel, hands in order).

    ``taxel_bodies``: for each taxel of ``robot_model``, the simulated plant's BodyIndex of the body it
    sits on; ``object_bodies``: the plant's BodyIndex of every object. Stateless."""

    def __init__(self, robot_model: RobotModel, taxel_bodies: Sequence[int], object_bodies: Sequence[int],
                 contact_results_model, params: ContactForceTaxelParams | None = None):
        super().__init__()
        params = dataclasses.replace(params) if params is not None else ContactForceTaxelParams()
        params.validate()
        if len(taxel_bodies) != robot_model.num_taxels():
            raise ValueError(f"ContactForceTaxels: {len(taxel_bodies)} taxel bodies given for "
                             f"{robot_model.num_taxels()} taxels")
        self._robot = robot_model
        self._taxel_bodies = np.asarray([int(b) for b in taxel_bodies])
        self._objects = {int(b) for b in object_bodies}
        self._params = params
        self.DeclareVectorInputPort("robot_positions", robot_model.num_positions())
        self.DeclareAbstractInputPort("contact_results", AbstractValue.Make(contact_results_model))
        self.DeclareVectorOutputPort("taxel_values", robot_model.num_taxels(), self._calc)

    @property
    def params(self) -> ContactForceTaxelParams:
        return dataclasses.replace(self._params)

    def taxel_forces(self, context) -> np.ndarray:
        """The normal force on each taxel now, N."""
        q = self._robot.check_positions(self.get_input_port(0).Eval(context), "robot_positions")
        results = self.get_input_port(1).Eval(context)
        points, forces, bodies = [], [], []
        taxel_set = set(self._taxel_bodies.tolist())
        for k in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(k)
            a, b = int(info.bodyA_index()), int(info.bodyB_index())
            if a in taxel_set and b in self._objects:
                body = a
            elif b in taxel_set and a in self._objects:
                body = b
            else:
                continue
            normal = np.asarray(info.point_pair().nhat_BA_W)
            points.append(np.asarray(info.contact_point()))
            forces.append(abs(float(np.dot(np.asarray(info.contact_force()), normal))))
            bodies.append(body)
        if not points:
            return np.zeros(len(self._taxel_bodies))
        p_WS, _ = self._robot.taxels_W(q)   # the simulated distal joints are already in q
        return distribute_forces(p_WS, self._taxel_bodies, np.array(points), np.array(forces), np.array(bodies),
                                 self._params.spread_m, self._params.reach_m)

    def _calc(self, context, output: BasicVector):
        with section("sim_taxels"):
            p = self._params
            counts = fsr_counts_from_contact_force(self.taxel_forces(context))
            output.SetFromVector(noisy_readings(counts, p.noise_counts if p.enabled else 0.0, p.seed, p.period_s,
                                                context.get_time()))


__all__ = ["ContactForceTaxelParams", "ContactForceTaxels", "distribute_forces", "MAX_READING"]
