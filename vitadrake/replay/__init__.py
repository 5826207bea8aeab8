"""Recording and replay of sessions as MCAP logs (readable in Foxglove).

* :mod:`~vitadrake.replay.log_format`: topics, schemas and the encoding of every message;
* :class:`SessionLogWriter`: the chunked MCAP writer (an interrupted run keeps every flushed frame);
* :class:`SessionLog`: reads a complete or truncated log;
* :class:`SessionRecorder`: LeafSystem recording the estimator's inputs (and its output) each frame;
* :class:`FrameEstimate`: a frame's recorded estimate (pose, pose source, how well touch determines it);
* :class:`LogPlayer`: LeafSystem front end playing a log back, a pure function of time.
"""

from vitadrake.replay.log_format import FrameEstimate
from vitadrake.replay.log_player import LogPlayer
from vitadrake.replay.log_reader import (
    CorruptLogWarning,
    LogFrame,
    SessionLog,
    SessionLogError,
    TruncatedLogWarning,
)
from vitadrake.replay.log_recorder import SessionRecorder
from vitadrake.replay.log_writer import SessionLogWriter

__all__ = ["CorruptLogWarning", "FrameEstimate", "LogFrame", "LogPlayer", "SessionLog", "SessionLogError", "SessionLogWriter", "SessionRecorder",
           "TruncatedLogWarning"]
