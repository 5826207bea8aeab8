"""The visual pose's frame of latency, made up by the hand that holds the object.

The backbone and the estimator update at the same frame instants, and each update reads the other's
state as it was before that instant (backbones.contract). So a frame's ``X_WO_visual`` is the pose
from the previous frame's image, and a ``reseed_pose`` published on a frame is taken by the backbone,
on the next frame, as the object's pose then. While the object moves in the hand both are a frame's
motion wrong: measured on the pick of the twelve shipped objects (DepthTracker, seed 0), the visual
pose of a moving object was 4.0 mm (median) from the frame's true position and 0.3 mm from the
previous frame's; during the vision-loss scenes' faster carries a frame is about 1 cm.

A held object moves with the palm of the hand that holds it (``RobotModel.palm_poses_W``), and the
palm's pose is known at every frame from the joints. So:

* ``visual_pose_now``: the visual pose carried by the palm's motion from the last frame (the image's
  time) to this one, when that hand's taxels touch the object in both frames and vision itself shows
  the object moving with the palm (``moves_with_the_palm``);
* ``reseed_pose_ahead``: the pose for the backbone carried one frame ahead by the palm's motion over
  the last frame (constant velocity), when the hand touched it in both of the last two frames.

Where no hand holds the object (nothing touches it, or a different hand) the pose is left as it is:
an object on the table does not move with anything the estimator knows. A hardware camera's own
latency (exposure to the frame's arrival) is not made up here.
"""

import dataclasses
from typing import Optional

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from vitadrake.estimation.types import ActiveTaxels, FrameMemory
from vitadrake.geometry.pose import is_valid_pose


@dataclasses.dataclass
class VisualPoseNow:
    """The visual pose of this frame: ``X_WO`` carried to it by the holding hand's palm when ``carried``,
    else the backbone's pose unchanged."""

    X_WO: RigidTransform = dataclasses.field(default_factory=RigidTransform)
    carried: bool = False


def palm_motion(X_WH_then: np.ndarray, indices_then: np.ndarray, X_WH_now: np.ndarray, indices_now: np.ndarray,
                hands_now: np.ndarray) -> Optional[np.ndarray]:
    """The motion X_WH_now X_WH_then^-1 (4 x 4, in W) of the palm of the hand whose taxels are active
    both then and now (most of them, when two hands touch; ``hands_now`` is each active taxel's hand),
    or None when no taxel is active at both times or the palms are not known at both."""
    X_WH_then, X_WH_now = np.asarray(X_WH_then), np.asarray(X_WH_now)
    if not len(X_WH_now) or X_WH_then.shape != X_WH_now.shape or len(hands_now) != len(indices_now):
        return None
    common, now, _ = np.intersect1d(indices_now, indices_then, return_indices=True)
    if not len(common):
        return None
    hand = int(np.bincount(np.asarray(hands_now)[now]).argmax())
    return X_WH_now[hand] @ np.linalg.inv(X_WH_then[hand])


def last_frame_palm_motion(memory: FrameMemory) -> Optional[np.ndarray]:
    """The holding palm's motion over the last frame (``palm_motion`` from ``previous_X_WH`` to
    ``X_WH``), or None unless the hand touched the object in both of the last two frames."""
    if memory.taxels_frame != memory.frame or memory.previous_taxels_frame != memory.frame - 1:
        return None
    return palm_motion(memory.previous_X_WH, memory.previous_taxel_indices, memory.X_WH, memory.taxel_indices,
                       memory.hands)


def moves_with_the_palm(X_WO_visual: RigidTransform, memory: FrameMemory) -> bool:
    """Whether vision itself shows the object moving with the holding palm: its last motion (from the
    last frame's backbone pose, ``memory.X_WO_backbone``, to this one) is nearer the palm's motion over
    the same frame than to standing still. Why: a palm's motion is the object's only while it holds
    it; at the lift-off the palm rises millimetres before the fingers' grip takes the object along
    (measured: the camera object, 6 mm in two frames), and carried by it the pose rose off the table."""
    motion = last_frame_palm_motion(memory)
    if motion is None or not is_valid_pose(memory.X_WO_backbone):
        return False
    p_then, p_now = memory.X_WO_backbone.translation(), X_WO_visual.translation()
    p_carried = motion[:3, :3] @ p_then + motion[:3, 3]
    return bool(np.linalg.norm(p_now - p_carried) < np.linalg.norm(p_now - p_then))


def visual_pose_now(X_WO_visual: RigidTransform, taxels: ActiveTaxels, memory: FrameMemory) -> VisualPoseNow:
    """``X_WO_visual`` (the pose from the last frame's image) carried to this frame by the motion of the
    palm that holds the object since the last frame (``memory.X_WH``, latched then), when vision shows
    the object moving with that palm (``moves_with_the_palm``); unchanged when it does not, when no
    hand touched it in both frames, the last frame had no usable taxels, or the pose is not valid."""
    unchanged = VisualPoseNow(X_WO_visual, False)
    if not (is_valid_pose(X_WO_visual) and taxels.valid and len(taxels)) or memory.taxels_frame != memory.frame:
        return unchanged
    motion = palm_motion(memory.X_WH, memory.taxel_indices, taxels.X_WH, taxels.indices, taxels.hands)
    if motion is None or not moves_with_the_palm(X_WO_visual, memory):
        return unchanged
    return VisualPoseNow(RigidTransform(motion) @ X_WO_visual, True)


def reseed_pose_ahead(memory: FrameMemory) -> RigidTransform:
    """The pose for the backbone to take on the next frame: ``memory.X_WO`` carried one frame ahead by
    the holding palm's motion over the last frame (``last_frame_palm_motion``), or unchanged when the
    hand did not touch the object in both of the last two frames."""
    motion = last_frame_palm_motion(memory)
    return memory.X_WO if motion is None else RigidTransform(motion) @ memory.X_WO


class VisualLatency(LeafSystem):
    """Inputs ``X_WO_visual`` (the backbone's pose), ``active_taxels`` and ``memory``; outputs ``X_WO``
    (RigidTransform) and ``visual_pose_now`` (:class:`VisualPoseNow`): the visual pose carried to this
    frame (``visual_pose_now``), or passed through unchanged when ``enabled`` is False."""

    def __init__(self, enabled: bool = True):
        super().__init__()
        self._enabled = bool(enabled)
        self.DeclareAbstractInputPort("X_WO_visual", AbstractValue.Make(RigidTransform()))
        self.DeclareAbstractInputPort("active_taxels", AbstractValue.Make(ActiveTaxels()))
        self.DeclareAbstractInputPort("memory", AbstractValue.Make(FrameMemory()))
        self.DeclareAbstractOutputPort("visual_pose_now", lambda: AbstractValue.Make(VisualPoseNow()), self._calc)
        self.DeclareAbstractOutputPort("X_WO", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(self.get_output_port(0).Eval(c).X_WO))

    def _calc(self, context, output):
        X_WO = RigidTransform(self.get_input_port(0).Eval(context))   # a copy: port values are cache entries
        if not self._enabled:
            output.set_value(VisualPoseNow(X_WO, False))
            return
        output.set_value(visual_pose_now(X_WO, self.get_input_port(1).Eval(context), self.get_input_port(2).Eval(context)))
