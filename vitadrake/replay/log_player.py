"""LogPlayer: a front end that plays a session log back into a Diagram.

Output ports are named like the inputs of the estimator and the backbone, so the player takes the
place of the simulated scene or the hardware:

* ``color_image`` (ImageRgba8U), ``depth_image`` (ImageDepth32F, metres);
* ``label_image`` (ImageLabel16I), only when the log recorded label images;
* ``X_WC`` (abstract RigidTransform), ``robot_positions`` (vector, the log's joint names),
  ``taxel_values`` (vector, the log's taxel count).

At time t every output is the last recorded frame with ``time_s <= t + time_tolerance_s`` (the first
frame before it). That is a pure function of the Context's time and the log file: the System has no
state and no Python attribute changes during a run, so cloned contexts and repeated runs give the same
outputs. The tolerance (1 ns by default, the log's timestamp resolution) absorbs the last-bit
differences between the recorded event times and a replaying Simulator's, which are computed
separately. The log's memo of recently decoded chunks makes a replay in time order read each chunk
once; it never changes a value.

To replay as fast as possible: advance a Simulator (target real-time rate 0, Drake's default) to
``player.replay_end_time_s``, one period after the last frame. Estimator and backbone events at the
recorded period (``player.period_s``) then see every frame once, and the results of the last frame's
tick are published at that instant (Drake publishes an instant before it updates at it, so a tick's
result is seen one period later, as in the live run: the episode log's rows and the recorder's frames
are written then); the tick due at that instant, which has no frame, is not run.
"""

from pathlib import Path

from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageDepth32F, ImageLabel16I, ImageRgba8U

from vitadrake.replay import log_format as lf
from vitadrake.replay.log_reader import SessionLog


class LogPlayer(LeafSystem):
    def __init__(self, log: SessionLog | str | Path, time_tolerance_s: float = 1e-9):
        super().__init__()
        self._log = log if isinstance(log, SessionLog) else SessionLog(log)
        if len(self._log) == 0:
            raise ValueError(f"LogPlayer: session log {self._log.path} has no complete frame to play")
        if not time_tolerance_s >= 0:
            raise ValueError(f"LogPlayer time_tolerance_s must be >= 0, got {time_tolerance_s}")
        self._tolerance_s = float(time_tolerance_s)
        first = self._log.frame(0)
        time_only = {self.time_ticket()}
        images = [("color_image", lf.TOPIC_COLOR, ImageRgba8U, "color"),
                  ("depth_image", lf.TOPIC_DEPTH, ImageDepth32F, "depth")]
        if self._log.has_label_image:
            images.append(("label_image", lf.TOPIC_LABEL, ImageLabel16I, "label"))
        for name, topic, cls, field in images:
            h, w = getattr(first, field).shape[:2]
            self.DeclareAbstractOutputPort(
                name, lambda cls=cls, w=w, h=h: AbstractValue.Make(cls(w, h)),
                lambda context, output, field=field: self._calc_image(context, output, field),
                prerequisites_of_calc=time_only)
        self.DeclareAbstractOutputPort("X_WC", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(self.frame_at(c.get_time()).X_WC),
                                       prerequisites_of_calc=time_only)
        self.DeclareVectorOutputPort("robot_positions", len(self._log.joint_names),
                                     lambda c, o: o.SetFromVector(self.frame_at(c.get_time()).robot_positions),
                                     prerequisites_of_calc=time_only)
        self.DeclareVectorOutputPort("taxel_values", self._log.taxel_count,
                                     lambda c, o: o.SetFromVector(self.frame_at(c.get_time()).taxel_values),
                                     prerequisites_of_calc=time_only)
        self.set_name("log_player")

    # -- what the lead needs to run a replay ---------------------------------------------------------
    @property
    def log(self) -> SessionLog:
        return self._log

    @property
    def start_time_s(self) -> float:
        return self._log.start_time_s

    @property
    def end_time_s(self) -> float:
        """Time of the last frame (a replay advances to ``replay_end_time_s``, one period later, for
        that frame's result to be published)."""
        return self._log.end_time_s

    @property
    def replay_end_time_s(self) -> float:
        """One period after the last frame (the time of the tick after it, exactly as Drake computes
        periodic event times from t = 0): advance a replay to it, and every frame's tick has run and
        been published."""
        period, end = self.period_s, self.end_time_s
        k = round(end / period)
        return (k + 1) * period if k * period == end else end + period

    @property
    def duration_s(self) -> float:
        return self._log.duration_s

    @property
    def period_s(self) -> float:
        """The recorded frame period (s): run the estimator and the backbone at it."""
        return self._log.period_s if self._log.period_s is not None else 1.0 / 30.0

    @property
    def camera_info(self):
        return self._log.camera_info

    def frame_index_at(self, t: float) -> int:
        """Position (time order) of the frame played at time ``t``."""
        return self._log.index_at(t, self._tolerance_s)

    def frame_at(self, t: float):
        """The :class:`~vitadrake.replay.log_reader.LogFrame` played at time ``t``."""
        return self._log.frame(self.frame_index_at(t))

    def _calc_image(self, context, output, field: str) -> None:
        pixels = getattr(self.frame_at(context.get_time()), field)
        image = output.get_mutable_value()
        h, w = pixels.shape[:2]
        if (image.width(), image.height()) != (w, h):
            image.resize(w, h)
        image.mutable_data[:] = pixels
