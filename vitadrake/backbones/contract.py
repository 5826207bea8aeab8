"""The port contract every visual pose backbone follows, and the helpers that declare it.

A backbone is a LeafSystem that turns camera frames into an object pose ``X_WO`` for the estimator's
``X_WO_visual`` input (estimate on the first frame, track afterwards). Every backbone has the same
ports, so a scenario can swap one for another without rewiring the Diagram:

Inputs (a backbone evaluates only those it uses; unconnected ones are never read unless documented):

- ``color_image`` (``ImageRgba8U``) and ``depth_image`` (``ImageDepth32F``, metres): the camera frame.
- ``label_image`` (``ImageLabel16I``), **optional**: declared only by backbones that the scenario
  allows to see it (a simulated segmentation; a real camera has none).
- ``X_WC`` (abstract ``RigidTransform``): the camera pose in W, from calibration. Unconnected means
  identity (the camera frame is the world frame).
- ``initial_pose`` (abstract ``RigidTransform``), optional: a pose for the first frame in place of the
  backbone's own registration. A NaN pose (see :func:`nan_pose`) or an unconnected port means "none".
- ``reseed_pose`` (abstract :class:`~vitadrake.estimation.types.Reseed`): the estimator's refined pose;
  when ``valid``, the backbone continues tracking from ``X_WO`` (the loop of ViTa-Zero). Unconnected
  means never reseeded.
- ``X_WO_true`` (abstract ``RigidTransform``): ground truth. **Only the synthetic backbone** declares
  and connects it; the estimator never sees ground truth, and a real backbone never declares it.

Outputs (both depend on the backbone's state only, latched once per frame by a periodic unrestricted
update at ``period_s``, so they never form an algebraic loop with the estimator's ``reseed_pose``):

- ``X_WO`` (abstract ``RigidTransform``): the pose, NaN until the backbone has one.
- ``status`` (abstract :class:`BackboneStatus`): ``state`` in ``BACKBONE_STATES``, ``confidence``
  in [0, 1], ``label`` naming the backbone, ``synthetic`` (True when the pose is made from ground
  truth, so that no report can mistake a controlled study for a perception result), ``frame``, and
  ``time_ms``, the wall time the frame's update took (BackboneBase measures it).

Because both outputs are latched, a consumer updating at the same instants (the estimator's frame
memory) sees the backbone's pose of the previous update: one frame of latency, as with a real camera
pipeline. Likewise a reseed the estimator publishes on a frame is read here on the next frame, as the
object's pose then. The estimator makes both up for an object the hand holds
(vitadrake.estimation.visual_latency); a backbone takes its inputs as they come.

State: everything a backbone remembers lives in one abstract state value in the Context (a dataclass
with at least the fields ``X_WO`` and ``status``, see :class:`BackboneBase`), so contexts can be cloned
and replayed exactly. Python attributes of the System never change during a run.

Wrapping your own model
-----------------------
A model written as a Python callable ::

    def my_model(color, depth, K, X_CO_previous):
        # color: (H, W, 3) uint8 RGB; depth: (H, W) float32 metres (0 or inf: no data);
        # K: 3x3 intrinsic matrix; X_CO_previous: the pose to track from, in the camera frame
        # (RigidTransform), or None on the first frame (register from scratch).
        ...
        return X_CO, confidence   # RigidTransform or 4x4 array (None or NaN: no pose), float in [0, 1]

becomes a backbone with ``CallableBackbone(my_model, camera_info, period_s)``::

    backbone = builder.AddSystem(CallableBackbone(my_model, CameraInfo(640, 480, np.pi / 4), 1 / 30))
    builder.Connect(camera.GetOutputPort("color_image"), backbone.GetInputPort("color_image"))
    builder.Connect(camera.GetOutputPort("depth_image_32f"), backbone.GetInputPort("depth_image"))
    builder.Connect(backbone.GetOutputPort("X_WO"), estimator.GetInputPort("X_WO_visual"))
    builder.Connect(estimator.GetOutputPort("reseed_pose"), backbone.GetInputPort("reseed_pose"))

Poses cross the callable in the camera frame (what a network predicts) and the wrapper converts
with ``X_WC``: ``X_WO = X_WC * X_CO``. The previous pose it is given is, in order of preference, the
estimator's reseed pose (when valid), the callable's own last pose (while tracking), the
``initial_pose`` input (before the first pose), or None (register from scratch: the first frame
without an initial pose, or after losing track). The callable must be a pure function of its arguments (any memory it keeps outside the Context
breaks cloning and replay); a model that needs randomness must seed it from its inputs. A confidence
below ``min_confidence`` or a missing pose makes the status "lost" and the output stays at the last
pose (as a lost tracker's does); the next good pose makes it "tracking" again.

To write a backbone as a System instead, subclass :class:`BackboneBase`: give it a state dataclass
(``X_WO``, ``status`` and whatever else it remembers) and a ``frame_update(context, state) -> state``.
"""

import copy
import dataclasses
import time
from typing import Callable, Optional

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import (
    CameraInfo,
    ImageDepth32F,
    ImageLabel16I,
    ImageRgba8U,
)

from vitadrake.estimation.types import Reseed
from vitadrake.geometry.pose import as_matrix, is_valid_pose
from vitadrake.profiling import section

BACKBONE_STATES = ("not_initialized", "tracking", "lost")

INPUT_PORTS = ("color_image", "depth_image", "label_image", "X_WC", "initial_pose", "reseed_pose", "X_WO_true")
OUTPUT_PORTS = ("X_WO", "status")


@dataclasses.dataclass
class BackboneStatus:
    """What a backbone says about its own pose, published on its ``status`` port."""

    state: str = "not_initialized"   # one of BACKBONE_STATES
    confidence: float = 0.0          # 0..1 (0 unless tracking)
    label: str = ""                  # names the backbone; contains "synthetic" for ground-truth backbones
    synthetic: bool = False          # True: the pose is made from ground truth (controlled studies only)
    frame: int = 0                   # frames processed so far
    # Wall time of this frame's update, ms (set by BackboneBase). Left out of equality: two replays of a
    # Context give equal statuses, whatever the machine's load.
    time_ms: float = dataclasses.field(default=0.0, compare=False)

    def __post_init__(self):
        if self.state not in BACKBONE_STATES:
            raise ValueError(f"BackboneStatus.state must be one of {BACKBONE_STATES}, got {self.state!r}")


def nan_pose() -> RigidTransform:
    """The "no pose" value of pose ports: a RigidTransform whose rotation and translation are NaN."""
    M = np.full((4, 4), np.nan)
    M[3] = [0.0, 0.0, 0.0, 1.0]
    return RigidTransform(M)


def declare_backbone_inputs(system: LeafSystem, *, images: bool = True, label_image: bool = False,
                            ground_truth: bool = False) -> dict:
    """Declare the contract's input ports on ``system``; returns {name: InputPort}.

    Always: ``X_WC``, ``initial_pose``, ``reseed_pose``; with ``images``: ``color_image`` and
    ``depth_image``; with ``label_image``: ``label_image``; with ``ground_truth`` (synthetic backbones
    only): ``X_WO_true``."""
    ports = {}
    if images:
        ports["color_image"] = system.DeclareAbstractInputPort("color_image", AbstractValue.Make(ImageRgba8U()))
        ports["depth_image"] = system.DeclareAbstractInputPort("depth_image", AbstractValue.Make(ImageDepth32F()))
    if label_image:
        ports["label_image"] = system.DeclareAbstractInputPort("label_image", AbstractValue.Make(ImageLabel16I()))
    ports["X_WC"] = system.DeclareAbstractInputPort("X_WC", AbstractValue.Make(RigidTransform()))
    ports["initial_pose"] = system.DeclareAbstractInputPort("initial_pose", AbstractValue.Make(RigidTransform()))
    ports["reseed_pose"] = system.DeclareAbstractInputPort("reseed_pose", AbstractValue.Make(Reseed()))
    if ground_truth:
        ports["X_WO_true"] = system.DeclareAbstractInputPort("X_WO_true", AbstractValue.Make(RigidTransform()))
    return ports


def declare_backbone_outputs(system: LeafSystem, calc_X_WO, calc_status, prerequisites: set) -> dict:
    """Declare the contract's outputs ``X_WO`` and ``status``; ``calc_*(context) -> value``."""
    return {
        "X_WO": system.DeclareAbstractOutputPort(
            "X_WO", lambda: AbstractValue.Make(RigidTransform()),
            lambda c, o: o.set_value(calc_X_WO(c)), prerequisites_of_calc=prerequisites),
        "status": system.DeclareAbstractOutputPort(
            "status", lambda: AbstractValue.Make(BackboneStatus()),
            lambda c, o: o.set_value(calc_status(c)), prerequisites_of_calc=prerequisites),
    }


@dataclasses.dataclass
class BackboneState:
    """The least a backbone remembers: its latched pose and status (subclass it to add more)."""

    X_WO: RigidTransform = dataclasses.field(default_factory=nan_pose)
    status: BackboneStatus = dataclasses.field(default_factory=BackboneStatus)


class BackboneBase(LeafSystem):
    """A backbone whose memory is one abstract state value, updated once a frame.

    Declares the contract's inputs (see :func:`declare_backbone_inputs`), one abstract state holding
    ``initial_state`` (a :class:`BackboneState` or a subclass), a periodic unrestricted update every
    ``period_s`` (first at ``offset_s``) that replaces it with ``self.frame_update(context, state)``,
    and the outputs ``X_WO`` and ``status`` read from that state. ``frame_update`` must not mutate the
    state it is given; it returns a new one."""

    def __init__(self, period_s: float, initial_state: BackboneState, *, images: bool = True,
                 label_image: bool = False, ground_truth: bool = False, offset_s: float = 0.0):
        super().__init__()
        if not (np.isfinite(period_s) and period_s > 0):
            raise ValueError(f"backbone period_s must be positive and finite, got {period_s}")
        self.period_s = float(period_s)
        self.inputs = declare_backbone_inputs(self, images=images, label_image=label_image,
                                              ground_truth=ground_truth)
        self._state_index = self.DeclareAbstractState(AbstractValue.Make(initial_state))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, offset_s, self._on_frame)
        declare_backbone_outputs(self, lambda c: self.backbone_state(c).X_WO,
                                 lambda c: self.backbone_state(c).status, {self.all_state_ticket()})

    def backbone_state(self, context):
        """The backbone's current state value (do not mutate it)."""
        return context.get_abstract_state(self._state_index).get_value()

    def frame_update(self, context, state):  # pragma: no cover - abstract
        raise NotImplementedError

    def _on_frame(self, context, state):
        start = time.perf_counter()
        with section("backbone"):   # exclusive of the render and depth noise it triggers (vitadrake.profiling)
            new = self.frame_update(context, self.backbone_state(context))
        # The frame's cost travels with its status (the one field that is not a function of the inputs).
        new.status = dataclasses.replace(new.status, time_ms=1000.0 * (time.perf_counter() - start))
        state.get_mutable_abstract_state(self._state_index).set_value(new)

    # Readers of the optional inputs, shared by every backbone.
    def read_camera_pose(self, context) -> RigidTransform:
        """``X_WC``, identity when unconnected."""
        port = self.inputs["X_WC"]
        return port.Eval(context) if port.HasValue(context) else RigidTransform()

    def read_initial_pose(self, context) -> Optional[RigidTransform]:
        """``initial_pose``, or None when unconnected or not a finite pose (NaN means "none")."""
        port = self.inputs["initial_pose"]
        if not port.HasValue(context):
            return None
        X = port.Eval(context)
        return X if is_valid_pose(X) else None

    def read_reseed(self, context) -> Optional[RigidTransform]:
        """The reseed pose when ``reseed_pose`` is connected, valid and finite, else None."""
        port = self.inputs["reseed_pose"]
        if not port.HasValue(context):
            return None
        reseed = port.Eval(context)
        if not reseed.valid or not is_valid_pose(reseed.X_WO):
            return None
        return reseed.X_WO


def _as_pose(X) -> Optional[RigidTransform]:
    if X is None:
        return None
    try:
        M = as_matrix(X)
    except (ValueError, TypeError):
        return None
    return RigidTransform(M) if is_valid_pose(M) else None


class CallableBackbone(BackboneBase):
    """A backbone around a Python callable ``fn(color, depth, K, X_CO_previous) -> (X_CO, confidence)``
    (see the module docstring for the arguments, frames and rules). Status label: ``label`` (default:
    the callable's name); ``synthetic`` False."""

    def __init__(self, fn: Callable, camera_info: CameraInfo, period_s: float, *, label: Optional[str] = None,
                 min_confidence: float = 0.0, offset_s: float = 0.0):
        if not callable(fn):
            raise TypeError(f"CallableBackbone needs a callable, got {type(fn).__name__}")
        if not 0.0 <= min_confidence <= 1.0:
            raise ValueError(f"CallableBackbone min_confidence must be within [0, 1], got {min_confidence}")
        self._fn = fn
        self._K = np.array(camera_info.intrinsic_matrix(), dtype=float)
        self._size = (camera_info.width(), camera_info.height())
        self._label = label or getattr(fn, "__name__", type(fn).__name__)
        self._min_confidence = float(min_confidence)
        super().__init__(period_s, BackboneState(status=BackboneStatus(label=self._label)), offset_s=offset_s)
        self.set_name(f"callable_backbone_{self._label}")

    def frame_update(self, context, state: BackboneState) -> BackboneState:
        color = self.inputs["color_image"].Eval(context)
        depth = self.inputs["depth_image"].Eval(context)
        for name, image in (("color_image", color), ("depth_image", depth)):
            if (image.width(), image.height()) != self._size:
                raise ValueError(f"CallableBackbone {self._label}: {name} is {image.width()}x{image.height()}, "
                                 f"camera_info says {self._size[0]}x{self._size[1]}")
        X_WC = self.read_camera_pose(context)
        X_WO_prev = self.read_reseed(context)
        if X_WO_prev is None and state.status.state == "tracking":
            X_WO_prev = state.X_WO
        if X_WO_prev is None and state.status.state == "not_initialized":
            X_WO_prev = self.read_initial_pose(context)
        X_CO_prev = None if X_WO_prev is None else X_WC.inverse() @ X_WO_prev
        rgb = np.array(color.data[:, :, :3], dtype=np.uint8)
        z = np.array(depth.data[:, :, 0], dtype=np.float32)
        X_CO, confidence = self._fn(rgb, z, self._K.copy(), X_CO_prev)
        X_CO = _as_pose(X_CO)
        confidence = float(np.clip(confidence, 0.0, 1.0)) if np.isfinite(confidence) else 0.0
        frame = state.status.frame + 1
        if X_CO is None or confidence < self._min_confidence:
            lost = "not_initialized" if state.status.state == "not_initialized" else "lost"
            return BackboneState(X_WO=copy.deepcopy(state.X_WO),
                                 status=BackboneStatus(lost, 0.0, self._label, False, frame))
        return BackboneState(X_WO=X_WC @ X_CO, status=BackboneStatus("tracking", confidence, self._label, False, frame))
