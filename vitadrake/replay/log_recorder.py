"""SessionRecorder: a LeafSystem that records the estimator's inputs (and its output) into a session log.

Inputs (named like the estimator's and the backbone's inputs, so a front end's outputs fan out to both):

* ``color_image`` (ImageRgba8U), ``depth_image`` (ImageDepth32F, metres);
* ``label_image`` (ImageLabel16I), only when built with ``label_image=True``;
* ``X_WC`` (abstract RigidTransform): the camera pose; unconnected means identity, as for a backbone;
* ``robot_positions`` (vector, one entry per joint name, plant order);
* ``taxel_values`` (vector, ``taxel_count`` raw readings);
* ``frame_result`` (abstract FrameResult, the estimator's output), only when built with
  ``estimate=True``: recorded as the frame's estimate (its pose, pose source and how well touch
  determines it; see log_format.FrameEstimate).

One frame per tick of the estimator, which updates every ``period_s`` (first at ``offset_s``). Drake
handles an instant's publish events before its update events, and every update at an instant reads the
state from before them; so the estimator's result of a tick is first seen one period later. The
recorder follows that: at each tick an unrestricted update latches the inputs -- what the estimator
reads at that tick -- with the tick's time, and the periodic publish one period
later (before the next latch) writes them as one frame, stamped with the tick's time, with the
estimator's ``frame_result`` then: the estimate computed from those very inputs. So frame k of the log
is tick k, its inputs and its estimate (the episode log's row sampled at the same publish instant), and
a log holds exactly the ticks whose results were published: a Simulator stopped at a tick's instant has
written every earlier tick and none of the one due then (whose inputs are not latched yet).

The constructor writes the log's static messages (scenario text, camera calibration, joint names,
taxel count, metadata). The writer is an I/O resource owned by the System (like a serial port); the
latched frame is the System's state. Call :meth:`close` (or the writer's) after the run.
"""

import dataclasses
from collections.abc import Iterable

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

from vitadrake.estimation.types import FrameResult
from vitadrake.replay.log_format import FrameEstimate
from vitadrake.replay.log_writer import SessionLogWriter


@dataclasses.dataclass
class LatchedFrame:
    """The inputs a tick read, waiting for its estimate (the recorder's state; None before the first
    tick). Images as arrays: Drake images cannot be Python state."""

    time_s: float
    color: np.ndarray
    depth: np.ndarray
    label: np.ndarray | None
    X_WC: RigidTransform
    robot_positions: np.ndarray
    taxel_values: np.ndarray


class SessionRecorder(LeafSystem):
    def __init__(self, writer: SessionLogWriter, period_s: float, camera_info: CameraInfo,
                 joint_names: Iterable[str], taxel_count: int, scenario_text: str = "", *,
                 label_image: bool = False, metadata: dict | None = None, offset_s: float = 0.0,
                 estimate: bool = False):
        super().__init__()
        if not period_s > 0:
            raise ValueError(f"SessionRecorder period_s must be positive, got {period_s}")
        joint_names = tuple(joint_names)
        self._writer = writer
        self.period_s = float(period_s)
        self._color = self.DeclareAbstractInputPort("color_image", AbstractValue.Make(ImageRgba8U()))
        self._depth = self.DeclareAbstractInputPort("depth_image", AbstractValue.Make(ImageDepth32F()))
        self._label = (self.DeclareAbstractInputPort("label_image", AbstractValue.Make(ImageLabel16I()))
                       if label_image else None)
        self._X_WC = self.DeclareAbstractInputPort("X_WC", AbstractValue.Make(RigidTransform()))
        self._q = self.DeclareVectorInputPort("robot_positions", len(joint_names))
        self._taxels = self.DeclareVectorInputPort("taxel_values", int(taxel_count))
        self._result = (self.DeclareAbstractInputPort("frame_result", AbstractValue.Make(FrameResult()))
                        if estimate else None)
        self._latched = self.DeclareAbstractState(AbstractValue.Make(None))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, offset_s, self._latch)
        # At each tick's instant, before its latch (Drake's order at an instant), the previous tick's
        # frame is written: its estimate is out by then. The same period and offset as the latch, so
        # that the two fall on the very same instants (offset_s + period_s as the publish's offset would
        # give times an ulp away from the ticks', some after them); at the first tick nothing is latched.
        self.DeclarePeriodicPublishEvent(period_s, offset_s, self._record)
        writer.write_header(scenario_text, camera_info, joint_names, taxel_count, label_image=label_image,
                            period_s=period_s, metadata=metadata, estimate=estimate)
        self.set_name("session_recorder")

    @property
    def writer(self) -> SessionLogWriter:
        return self._writer

    def _latch(self, context, state):
        X_WC = RigidTransform(self._X_WC.Eval(context)) if self._X_WC.HasValue(context) else RigidTransform()
        state.get_mutable_abstract_state(self._latched).set_value(LatchedFrame(
            context.get_time(), np.array(self._color.Eval(context).data),
            np.array(self._depth.Eval(context).data),
            np.array(self._label.Eval(context).data) if self._label is not None else None, X_WC,
            np.array(self._q.Eval(context)), np.array(self._taxels.Eval(context))))

    def _record(self, context):
        frame: LatchedFrame | None = context.get_abstract_state(self._latched).get_value()
        if frame is None:   # no tick yet: the first tick's instant (or before it)
            return
        self._writer.write_frame(
            frame.time_s, frame.color, frame.depth, frame.X_WC, frame.robot_positions, frame.taxel_values,
            label_image=frame.label,
            estimate=FrameEstimate.from_result(self._result.Eval(context)) if self._result is not None else None)

    def close(self) -> None:
        """Closes the log (summary and footer); the recorder records nothing afterwards."""
        self._writer.close()
