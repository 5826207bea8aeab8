"""SyntheticBackbone: ground truth plus a documented error model, for controlled studies only.

It stands in for a visual tracker (FoundationPose-like: register once, then track) when the question is
what the estimator does with a given kind of visual error, not how good a perception model is. It
reads the ground-truth pose ``X_WO_true`` (the only backbone allowed to), so its status always says
so: ``label`` is ``"synthetic"`` and ``synthetic`` is True. Its ports follow
:mod:`vitadrake.backbones.contract`, plus an optional ``label_image`` and an optional ``occlusion``
(vector of size 1, the occluded share in [0, 1], used only when no label image is connected).

Error model (each frame, once every ``period_s``; all draws from ``np.random.default_rng([seed, k])``
for frame index ``k``, always in the same order, so the output is a function of the inputs, the seed
and the frame index):

The tracker's error is a pose ``X_OD`` in the object frame (the tracked pose is
``X_WO_true * X_OD``), and the published pose is ``X_WO = X_WO_true * X_OD * X_noise``.

1. **Per-frame noise** ``X_noise = [exp(w), t]``: every component of ``w`` (rad) and ``t`` (m, in the
   object frame, isotropic so the same in W) Gaussian with ``rotation_sigma_rad`` and
   ``translation_sigma_m`` (defaults 0.01 rad, 2 mm). Fresh every frame, never accumulated.
2. **Drift**, a random walk that accumulates while tracking: each tracked frame
   ``X_OD <- X_OD * [exp(w_d), t_d]`` with per-component Gaussian steps of ``drift_rotation_sigma_rad``
   and ``drift_translation_sigma_m`` (defaults 0.002 rad, 0.5 mm a frame: after n frames the drift's
   standard deviation is sqrt(n) times that, about 9 mm and 2 degrees after 10 s at 30 Hz).
3. **Occluded share** ``s`` in [0, 1]. With a label image: ``n`` = pixels equal to ``object_label``
   now; the reference ``n_ref`` is the largest ``n`` seen so far (the first sighting sets it; a less
   occluded or nearer view raises it), and ``s = 1 - n / n_ref`` (``s = 1`` before the object was
   ever seen with ``min_visible_pixels``). Without a label image: the ``occlusion`` input, clipped to
   [0, 1], or 0 when that is unconnected too.
4. **Loss of track**: while tracking, the per-frame probability of losing track is
   ``loss_probability_full_occlusion * clip((s - loss_onset_occlusion) / (1 - loss_onset_occlusion), 0, 1)``
   (defaults 0.5 and 0.5: no loss while at least half the object is visible, one frame in two when
   it is hidden completely). A lost tracker's output stays frozen at its last tracked pose, its
   status is "lost" with confidence 0, until **re-registration**: the visible share ``1 - s`` is at
   least ``recover_visible_share`` (0.7) for ``recover_frames`` (3) consecutive frames; then the drift
   restarts from zero (a fresh registration from the mask).
5. **Symmetric flips**: while tracking, with probability ``flip_probability`` a frame (default 0, an
   opt-in: a symmetry is a property of the object) the tracker locks onto a symmetric pose:
   ``X_OD <- X_OD * [R(symmetry_axis_O, symmetry_angle_rad), 0]`` (default pi about the object's z axis
   through its origin). The flip persists, as a real tracker's does.
6. **Reseeding**: when ``reseed_pose.valid`` the tracker continues from that pose, taken as the object's
   pose now: ``X_OD = X_WO_true^-1 * X_reseed`` (drift restarts from it); a lost tracker that is
   reseeded is tracking again. Likewise ``initial_pose`` (when connected and finite) replaces the
   first registration.
7. **First frame**: registration happens on the first frame the object is seen (always, without a
   label image), with ``X_OD`` the identity; until then the status is "not_initialized" and
   ``X_WO`` is NaN.

Confidence while tracking: ``1 - s``. With every sigma, probability 0 the output is the ground truth
exactly. State (in the Context, one abstract value): the published pose, the drift ``X_OD``, the
status (lost flag, frame index), the count of consecutive well-visible frames while lost, the
reference pixel count and the last occluded share.
"""

import copy
import dataclasses
from typing import List, Optional

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import BasicVector

from vitadrake.backbones.contract import (
    BackboneBase,
    BackboneState,
    BackboneStatus,
    nan_pose,
)
from vitadrake.geometry.pose import rotation_exp

LABEL = "synthetic"


@dataclasses.dataclass
class SyntheticBackboneParams:
    """The error model of :class:`SyntheticBackbone` (see its module docstring). Units: m, rad."""

    translation_sigma_m: float = 0.002          # per-frame noise, each component
    rotation_sigma_rad: float = 0.01            # per-frame noise, each angle-axis component
    drift_translation_sigma_m: float = 0.0005   # random-walk step a tracked frame, each component
    drift_rotation_sigma_rad: float = 0.002     # random-walk step a tracked frame, each component
    object_label: int = 1                       # the object's value in the label image (its RenderLabel)
    min_visible_pixels: int = 20                # fewer label pixels than this: the object is not seen
    loss_onset_occlusion: float = 0.5           # occluded share below which track is never lost, [0, 1)
    loss_probability_full_occlusion: float = 0.5  # per-frame loss probability when fully occluded
    recover_visible_share: float = 0.7          # visible share needed for re-registration
    recover_frames: int = 3                     # ... for this many consecutive frames
    flip_probability: float = 0.0               # per tracked frame
    symmetry_axis_O: List[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 1.0])
    symmetry_angle_rad: float = float(np.pi)
    seed: int = 0

    def validate(self) -> None:
        for name in ("translation_sigma_m", "rotation_sigma_rad", "drift_translation_sigma_m",
                     "drift_rotation_sigma_rad"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"SyntheticBackboneParams.{name} must be finite and >= 0, got {v}")
        for name in ("loss_probability_full_occlusion", "recover_visible_share", "flip_probability"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"SyntheticBackboneParams.{name} must be within [0, 1], got {v}")
        if not (0.0 <= self.loss_onset_occlusion < 1.0):
            raise ValueError(f"SyntheticBackboneParams.loss_onset_occlusion must be within [0, 1), "
                             f"got {self.loss_onset_occlusion}")
        if not (-32768 <= int(self.object_label) <= 32767):
            raise ValueError(f"SyntheticBackboneParams.object_label must fit an int16 label image, "
                             f"got {self.object_label}")
        for name in ("min_visible_pixels", "recover_frames"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= 1):
                raise ValueError(f"SyntheticBackboneParams.{name} must be an integer >= 1, got {v!r}")
        axis = np.asarray(self.symmetry_axis_O, dtype=float)
        if axis.shape != (3,) or not np.all(np.isfinite(axis)) or np.linalg.norm(axis) < 1e-9:
            raise ValueError(f"SyntheticBackboneParams.symmetry_axis_O must be a finite non-zero 3-vector, "
                             f"got {self.symmetry_axis_O}")
        if not np.isfinite(self.symmetry_angle_rad):
            raise ValueError(f"SyntheticBackboneParams.symmetry_angle_rad must be finite, got {self.symmetry_angle_rad}")
        if not (isinstance(self.seed, (int, np.integer)) and self.seed >= 0):
            raise ValueError(f"SyntheticBackboneParams.seed must be a non-negative integer, got {self.seed!r}")

    def loss_probability(self, occluded_share: float) -> float:
        """Per-frame probability of losing track at occluded share ``s``."""
        ramp = (occluded_share - self.loss_onset_occlusion) / (1.0 - self.loss_onset_occlusion)
        return float(self.loss_probability_full_occlusion * np.clip(ramp, 0.0, 1.0))


@dataclasses.dataclass
class SyntheticTrackerState(BackboneState):
    """What the synthetic tracker remembers (in the Context)."""

    X_OD: RigidTransform = dataclasses.field(default_factory=RigidTransform)  # error; tracked = X_WO_true * X_OD
    frames_visible: int = 0          # consecutive frames with visible share >= recover_visible_share, while lost
    reference_pixels: int = 0        # n_ref: the object's largest label pixel count seen so far
    occluded_share: float = 0.0      # s of the last frame


def _step(rng_w: np.ndarray, rng_t: np.ndarray) -> RigidTransform:
    return RigidTransform(RotationMatrix(rotation_exp(rng_w)), rng_t)


class SyntheticBackbone(BackboneBase):
    """Ground truth plus the error model of the module docstring. Inputs: ``X_WO_true`` (required),
    ``label_image``, ``occlusion``, ``initial_pose``, ``reseed_pose`` (optional; the contract's
    ``color_image``, ``depth_image`` and ``X_WC`` are declared and never read). Outputs ``X_WO``,
    ``status`` (label "synthetic", synthetic True)."""

    def __init__(self, params: Optional[SyntheticBackboneParams] = None, period_s: float = 1.0 / 30.0,
                 offset_s: float = 0.0):
        params = copy.deepcopy(params) if params is not None else SyntheticBackboneParams()
        params.validate()
        self.params = params
        axis = np.asarray(params.symmetry_axis_O, dtype=float)
        self._X_flip = RigidTransform(RotationMatrix(rotation_exp(axis / np.linalg.norm(axis)
                                                                  * params.symmetry_angle_rad)), np.zeros(3))
        initial = SyntheticTrackerState(status=BackboneStatus(label=LABEL, synthetic=True))
        super().__init__(period_s, initial, label_image=True, ground_truth=True, offset_s=offset_s)
        self._occlusion_port = self.DeclareVectorInputPort("occlusion", BasicVector(1))
        self.set_name("synthetic_backbone")

    def occluded_share(self, context, reference_pixels: int):
        """(occluded share s, updated reference pixel count, seen) for this frame."""
        p = self.params
        label_port = self.inputs["label_image"]
        if label_port.HasValue(context):
            n = int(np.count_nonzero(label_port.Eval(context).data == p.object_label))
            seen = n >= p.min_visible_pixels
            ref = max(reference_pixels, n) if seen else reference_pixels
            s = 1.0 - n / ref if ref > 0 else 1.0
            return float(np.clip(s, 0.0, 1.0)), ref, seen
        if self._occlusion_port.HasValue(context):
            s = float(self._occlusion_port.Eval(context)[0])
            s = float(np.clip(s, 0.0, 1.0)) if np.isfinite(s) else 1.0
            return s, reference_pixels, s < 1.0
        return 0.0, reference_pixels, True

    def frame_update(self, context, state: SyntheticTrackerState) -> SyntheticTrackerState:
        p = self.params
        truth_port = self.inputs["X_WO_true"]
        if not truth_port.HasValue(context):
            raise RuntimeError("SyntheticBackbone: input 'X_WO_true' (ground truth) is not connected; the synthetic "
                               "backbone is made from it")
        X_true = truth_port.Eval(context)
        k = state.status.frame
        rng = np.random.default_rng([p.seed, k])
        # Every draw every frame, in a fixed order, whatever branch is taken.
        w_noise = rng.normal(0.0, 1.0, 3) * p.rotation_sigma_rad
        t_noise = rng.normal(0.0, 1.0, 3) * p.translation_sigma_m
        w_drift = rng.normal(0.0, 1.0, 3) * p.drift_rotation_sigma_rad
        t_drift = rng.normal(0.0, 1.0, 3) * p.drift_translation_sigma_m
        u_loss, u_flip = rng.uniform(size=2)

        s, ref, seen = self.occluded_share(context, state.reference_pixels)
        reseed = self.read_reseed(context)
        mode, X_OD, frames_visible = state.status.state, state.X_OD, state.frames_visible

        if reseed is not None:
            mode, X_OD, frames_visible = "tracking", X_true.inverse() @ reseed, 0
        elif mode == "not_initialized":
            initial = self.read_initial_pose(context)
            if initial is not None:
                mode, X_OD = "tracking", X_true.inverse() @ initial
            elif seen:
                mode, X_OD = "tracking", RigidTransform()
        elif mode == "tracking":
            X_OD = X_OD @ _step(w_drift, t_drift)
            if u_flip < p.flip_probability:
                X_OD = X_OD @ self._X_flip
            if u_loss < p.loss_probability(s):
                mode, frames_visible = "lost", 0
        else:  # lost
            frames_visible = frames_visible + 1 if (seen and 1.0 - s >= p.recover_visible_share) else 0
            if frames_visible >= p.recover_frames:
                mode, X_OD, frames_visible = "tracking", RigidTransform(), 0

        if mode == "tracking":
            X_WO = X_true @ X_OD @ _step(w_noise, t_noise)
            confidence = 1.0 - s
        else:  # lost: frozen at the last tracked pose; not initialized: no pose (NaN)
            X_WO = copy.deepcopy(state.X_WO) if mode == "lost" else nan_pose()
            confidence = 0.0
        return SyntheticTrackerState(
            X_WO=X_WO, status=BackboneStatus(mode, float(confidence), LABEL, True, k + 1),
            X_OD=X_OD, frames_visible=frames_visible, reference_pixels=ref, occluded_share=s)


def params_from_backbone_config(config, seed: int = 0) -> SyntheticBackboneParams:
    """SyntheticBackboneParams from a scenario's ``BackboneConfig`` (``backbone.parameters``): the names
    are the fields of :class:`SyntheticBackboneParams` (numbers; ``symmetry_axis_O`` as a string of three
    numbers, e.g. ``"0 0 1"``); ``seed`` is the scenario's ``random_seed`` (not a parameter). Unknown names
    are an error naming the field, never ignored."""
    fields = {f.name: f for f in dataclasses.fields(SyntheticBackboneParams) if f.name != "seed"}
    values = {}
    for key, value in config.parameters.items():
        where = f"scenario field 'backbone.parameters.{key}'"
        if key not in fields:
            raise ValueError(f"{where}: unknown to the synthetic backbone; known: {', '.join(fields)}")
        if key == "symmetry_axis_O":
            try:
                axis = [float(v) for v in str(value).replace(",", " ").strip("[] ").split()]
            except ValueError:
                axis = []
            if len(axis) != 3:
                raise ValueError(f"{where}: expected three numbers such as \"0 0 1\", got {value!r}")
            values[key] = axis
            continue
        number = config.number(key)
        if fields[key].type is int:
            if number != int(number):
                raise ValueError(f"{where}: expected an integer, got {value!r}")
            number = int(number)
        values[key] = number
    params = SyntheticBackboneParams(seed=int(seed), **values)
    params.validate()
    return params
