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

Every ``period_s`` (first at ``offset_s``) a periodic publish writes one frame at the Context's time.
The constructor writes the log's static messages (scenario text, camera calibration, joint names,
taxel count, metadata). The writer is an I/O resource owned by the System (like a serial port); the
System has no other mutable Python state. Call :meth:`close` (or the writer's) after the run.
"""

from collections.abc import Iterable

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
        self.DeclarePeriodicPublishEvent(period_s, offset_s, self._record)
        writer.write_header(scenario_text, camera_info, joint_names, taxel_count, label_image=label_image,
                            period_s=period_s, metadata=metadata, estimate=estimate)
        self.set_name("session_recorder")

    @property
    def writer(self) -> SessionLogWriter:
        return self._writer

    def _record(self, context):
        X_WC = self._X_WC.Eval(context) if self._X_WC.HasValue(context) else RigidTransform()
        self._writer.write_frame(
            context.get_time(), self._color.Eval(context), self._depth.Eval(context), X_WC,
            self._q.Eval(context), self._taxels.Eval(context),
            label_image=self._label.Eval(context) if self._label is not None else None,
            estimate=FrameEstimate.from_result(self._result.Eval(context)) if self._result is not None else None)

    def close(self) -> None:
        """Closes the log (summary and footer); the recorder records nothing afterwards."""
        self._writer.close()
