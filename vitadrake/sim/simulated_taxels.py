"""SimulatedTaxels: raw 12-bit taxel readings from the simulator's ground-truth object poses.

Reading model
-------------
A layout's taxel point ``p_WS`` sits on the skin of the hand's *rigid* collision geometry, its normal
``n_WS`` pointing out of the pad (see taxel_layout.py). A real fingertip pad is covered by a soft skin
that the rigid simulation does not model: an object resting on the collision surface (signed distance
about 0, as a rigid contact solver keeps it) has squeezed that skin. So each taxel reads how far the
object intrudes past the pad's *undeformed* skin surface, which lies ``pad_compliance_m`` (the skin
thickness, default 1.5 mm) outside the taxel point along its normal::

    depth = max(0, -phi(p_WS + pad_compliance_m * n_WS))          # skin compression, metres
    force = skin_stiffness_n_per_m * depth                         # contact force on the pad, N
    value = round(clip(counts(force) + noise, 0, 4095))

where ``counts`` inverts PSYONIC's own FSR conversion
(vitadrake.hardware.ability_hand_protocol.fsr_counts_from_contact_force, as ContactForceTaxels does),
so a threshold in counts means the same force here and on the hand.

``phi`` is the object's signed distance (negative inside; ObjectModel.signed_distance, evaluated in
each object's frame from the ground-truth ``X_WO``); with several objects a taxel reads the deepest
one. Only objects count: the hand touching itself gives no reading (the paper assumes no
self-contact). ``noise`` is Gaussian with standard deviation ``noise_counts``; at zero depth the
readings are that noise floor clipped at 0, i.e. near 0. The result is quantized to integers, as the
Ability Hand's 12-bit FSR readings are. ``pad_compliance_m = 0`` reads the penetration of the rigid
geometry itself.

With the defaults (skin stiffness 2000 N/m, compliance 1.5 mm, noise 15 counts) against the layouts'
threshold of 150 counts (0.43 N): a taxel touching the object (3 N) reads about 1342, one pressed 1 mm
in (5 N) about 2861, and a taxel crosses the threshold when the object comes within 1.29 mm of its
rigid surface (0.21 mm of skin compression); a taxel 2 mm away reads the noise floor, below 150 by ten
standard deviations. The reading saturates at 4095 (6.08 N: 3.04 mm of compression, 1.54 mm into the
rigid pad). (Before the maker's conversion this model read 1e6 counts per metre: 1500 touching, 2500
pressed, 150 at 0.15 mm.)

Determinism: the noise of a frame is drawn from ``np.random.default_rng([seed, frame_index])`` with
``frame_index = round(t / period_s)``, so the output is a pure function of the Context (time and
inputs); a cloned or replayed Context gives the same readings, and each frame gets fresh noise.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, LeafSystem

from vitadrake.geometry.object_model import ObjectModel
from vitadrake.geometry.pose import check_pose, transform_points
from vitadrake.geometry.robot_model import RobotModel
from vitadrake.hardware.ability_hand_protocol import fsr_counts_from_contact_force

MAX_READING = 4095.0   # 12-bit


@dataclasses.dataclass
class SimulatedTaxelParams:
    skin_stiffness_n_per_m: float = 2000.0   # contact force per metre of skin compression
    pad_compliance_m: float = 0.0015    # skin thickness outside the rigid pad surface, metres
    noise_counts: float = 15.0          # standard deviation of the Gaussian reading noise, counts
    seed: int = 0                       # noise seed (non-negative)
    period_s: float = 1.0 / 30.0        # frame period: the noise changes once per frame
    enabled: bool = True                # the noise model: False gives the exact noise-free readings

    def validate(self) -> None:
        if not (np.isfinite(self.skin_stiffness_n_per_m) and self.skin_stiffness_n_per_m > 0):
            raise ValueError(f"SimulatedTaxelParams.skin_stiffness_n_per_m must be finite and positive, got "
                             f"{self.skin_stiffness_n_per_m}")
        if not (np.isfinite(self.pad_compliance_m) and self.pad_compliance_m >= 0):
            raise ValueError(f"SimulatedTaxelParams.pad_compliance_m must be finite and >= 0, got "
                             f"{self.pad_compliance_m}")
        if not (np.isfinite(self.noise_counts) and self.noise_counts >= 0):
            raise ValueError(f"SimulatedTaxelParams.noise_counts must be finite and >= 0, got {self.noise_counts}")
        if not (isinstance(self.seed, (int, np.integer)) and self.seed >= 0):
            raise ValueError(f"SimulatedTaxelParams.seed must be a non-negative integer, got {self.seed!r}")
        if not (np.isfinite(self.period_s) and self.period_s > 0):
            raise ValueError(f"SimulatedTaxelParams.period_s must be positive, got {self.period_s}")


def frame_index(t: float, period_s: float) -> int:
    """The camera/sensor frame a time belongs to: ``round(t / period_s)``."""
    return int(round(t / period_s))


def pressing_depths(robot: RobotModel, objects: Sequence[ObjectModel], q, X_WOs: Sequence[RigidTransform],
                    pad_compliance_m: float) -> np.ndarray:
    """Skin compression (metres, >= 0) of every taxel at joint positions ``q`` with the objects at
    ``X_WOs``: ``max(0, -phi(p_WS + pad_compliance_m * n_WS))``, the deepest over the objects."""
    p_WS, n_WS = robot.taxels_W(q)
    p_W = p_WS + pad_compliance_m * n_WS
    depth = np.zeros(len(p_W))
    for model, X_WO in zip(objects, X_WOs):
        p_O = transform_points(X_WO.inverse(), p_W)
        # Only points that can be inside the object need a lookup: those within the origin-centred
        # sphere around the mesh.
        near = np.einsum("ij,ij->i", p_O, p_O) <= model.radius**2
        if near.any():
            phi, _ = model.signed_distance(p_O[near])
            depth[near] = np.maximum(depth[near], -phi)
    return depth


def noisy_readings(counts: np.ndarray, noise_counts: float, seed: int, period_s: float, t: float) -> np.ndarray:
    """Raw integer readings (as floats) from noise-free ``counts`` at time ``t``: plus Gaussian noise of
    ``noise_counts`` drawn from ``default_rng([seed, frame_index(t, period_s)])``, quantized and clipped
    to 12 bits."""
    value = np.asarray(counts, dtype=float)
    if noise_counts > 0:
        rng = np.random.default_rng([int(seed), frame_index(t, period_s)])
        value = value + noise_counts * rng.standard_normal(len(value))
    return np.rint(np.clip(value, 0.0, MAX_READING))


def taxel_readings(depth: np.ndarray, params: SimulatedTaxelParams, t: float = 0.0) -> np.ndarray:
    """Raw integer readings (as floats) from skin compressions ``depth`` at time ``t``."""
    force = params.skin_stiffness_n_per_m * np.asarray(depth, dtype=float)
    return noisy_readings(fsr_counts_from_contact_force(force),
                          params.noise_counts if params.enabled else 0.0, params.seed, params.period_s, t)


class SimulatedTaxels(LeafSystem):
    """Inputs ``robot_positions`` (the robot plant's positions, RobotModel order) and ``object_poses``
    (abstract: a list of ground-truth ``RigidTransform`` X_WO, one per object model, in order); output
    ``taxel_values`` (one raw 12-bit reading per taxel, hands in order, each in its layout's order).
    See the module docstring for the reading model. Stateless: the output is a function of the
    Context's time and inputs."""

    def __init__(self, robot_model: RobotModel, object_models: Sequence[ObjectModel],
                 params: SimulatedTaxelParams | None = None):
        super().__init__()
        params = dataclasses.replace(params) if params is not None else SimulatedTaxelParams()
        params.validate()
        object_models = list(object_models)
        if not object_models:
            raise ValueError("SimulatedTaxels needs at least one object model")
        self._robot = robot_model
        self._objects = object_models
        self._params = params
        self.DeclareVectorInputPort("robot_positions", robot_model.num_positions())
        self.DeclareAbstractInputPort("object_poses",
                                      AbstractValue.Make([RigidTransform() for _ in object_models]))
        self.DeclareVectorOutputPort("taxel_values", robot_model.num_taxels(), self._calc)

    @property
    def params(self) -> SimulatedTaxelParams:
        return dataclasses.replace(self._params)

    def _object_poses(self, context) -> list:
        poses = self.get_input_port(1).Eval(context)
        if isinstance(poses, RigidTransform):
            poses = [poses]
        try:
            poses = list(poses)
        except TypeError:
            raise ValueError(f"object_poses: expected a list of {len(self._objects)} RigidTransform X_WO, got "
                             f"{type(poses).__name__}") from None
        if len(poses) != len(self._objects):
            raise ValueError(f"object_poses: expected {len(self._objects)} poses (one per object: "
                             f"{[m.name for m in self._objects]}), got {len(poses)}")
        return [check_pose(X, f"object_poses[{i}] ({m.name})") for i, (X, m) in
                enumerate(zip(poses, self._objects))]

    def _calc(self, context, output: BasicVector):
        q = self._robot.check_positions(self.get_input_port(0).Eval(context), "robot_positions")
        depth = pressing_depths(self._robot, self._objects, q, self._object_poses(context),
                                self._params.pad_compliance_m)
        output.SetFromVector(taxel_readings(depth, self._params, context.get_time()))
