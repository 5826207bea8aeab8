"""Session logs: SessionRecorder -> MCAP -> SessionLog round trip, bit for bit (the estimator's inputs
and each frame's estimate: pose, pose source, touch singular values); a valid MCAP for other readers; truncated files (cut at any byte, or a recording killed with SIGKILL) keep every flushed
frame; clear errors for files that are not logs; an existing log is never overwritten."""

import base64
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.sensors import (
    CameraInfo,
    ImageDepth32F,
    ImageLabel16I,
    ImageRgba8U,
)

from vitadrake.backbones.contract import nan_pose
from vitadrake.estimation.types import POSE_SOURCES, FrameResult
from vitadrake.replay import (
    FrameEstimate,
    LogPlayer,
    SessionLog,
    SessionLogError,
    SessionLogWriter,
    SessionRecorder,
    TruncatedLogWarning,
)
from vitadrake.replay import log_format as lf

W, H = 32, 24
PERIOD = 0.05
JOINTS = tuple(f"joint_{i}" for i in range(7))
TAXELS = 30
CAMERA = CameraInfo(W, H, 0.9)
SCENARIO = "scenario:\n  name: round trip  # ünïcode, 'quotes', \"and\" tabs\t\n  values: [1, 2.5e-300]\n"
METADATA = {"operator": "test", "notes": ["a", 1, 2.5]}


def expected_frame(k: int) -> dict:
    """Frame k's inputs: every value differs per frame; depth holds NaN, +-inf, 0, -0 and a subnormal."""
    rng = np.random.default_rng(k)
    depth = rng.uniform(0.2, 3.0, (H, W, 1)).astype(np.float32)
    depth.reshape(-1)[:6] = [np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-45]
    taxels = rng.integers(0, 4096, TAXELS).astype(float)
    taxels[k % TAXELS] = np.nan   # a reading the hand did not deliver
    return {
        "color": rng.integers(0, 256, (H, W, 4), dtype=np.uint8),
        "depth": depth,
        "label": rng.integers(-1, 32767, (H, W, 1)).astype(np.int16),
        "X_WC": RigidTransform(RollPitchYaw(0.1 * k, -0.7, 1 / 3), [k / 7, -1e-17 * k, 1.0 + k]),
        "q": rng.normal(size=len(JOINTS)) / 3,
        "taxels": taxels,
        # The estimator's output: every pose source in turn, 0..6 constrained directions, a visual pose
        # that is sometimes missing (NaN).
        "estimate": FrameEstimate(
            pose_source=POSE_SOURCES[k % len(POSE_SOURCES)], constrained_directions=k % 7,
            touch_singular_values=np.sort(rng.uniform(0.0, 0.3, 6))[::-1], pose_valid=k % 5 != 4,
            refined=k % 5 == 1, X_WO=RigidTransform(RollPitchYaw(0.3, 0.1 * k, -1 / 7), [0.5, k / 3, 1e-300]),
            X_WO_visual=nan_pose() if k % 3 == 0 else RigidTransform(RollPitchYaw(0.2, 0.1 * k, 0.0), [0.5, k, 0.1])),
    }


def frame_result(e: FrameEstimate) -> FrameResult:
    """The estimator's FrameResult that carries estimate ``e``."""
    return FrameResult(X_WO_visual=e.X_WO_visual, X_WO_refined=e.X_WO, pose_valid=e.pose_valid, refined=e.refined,
                       pose_source=e.pose_source, constrained_directions=e.constrained_directions,
                       touch_singular_values=e.touch_singular_values)


class FrameSource(LeafSystem):
    """Outputs expected_frame(k) at times in [k period, (k + 1) period): a pure function of time."""

    def __init__(self, period=PERIOD):
        super().__init__()
        self.period = period
        time_only = {self.time_ticket()}

        def image(name, cls, key):
            def calc(context, output):
                output.get_mutable_value().mutable_data[:] = self._at(context)[key]
            self.DeclareAbstractOutputPort(name, lambda: AbstractValue.Make(cls(W, H)), calc,
                                           prerequisites_of_calc=time_only)

        image("color_image", ImageRgba8U, "color")
        image("depth_image", ImageDepth32F, "depth")
        image("label_image", ImageLabel16I, "label")
        self.DeclareAbstractOutputPort("X_WC", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(self._at(c)["X_WC"]), prerequisites_of_calc=time_only)
        self.DeclareVectorOutputPort("robot_positions", len(JOINTS), lambda c, o: o.SetFromVector(self._at(c)["q"]),
                                     prerequisites_of_calc=time_only)
        self.DeclareVectorOutputPort("taxel_values", TAXELS, lambda c, o: o.SetFromVector(self._at(c)["taxels"]),
                                     prerequisites_of_calc=time_only)

    def _at(self, context):
        return expected_frame(int(np.floor(context.get_time() / self.period + 1e-6)))


class TickEstimator(LeafSystem):
    """An estimator as Drake runs the real one (FrameMemory): every PERIOD an unrestricted update computes
    the estimate from the inputs it reads then -- expected_frame(k)'s estimate for frame k's joint angles
    -- and ``frame_result`` outputs it from state until the next tick."""

    def __init__(self, period=PERIOD):
        super().__init__()
        known = {bits(expected_frame(k)["q"]): k for k in range(130)}
        q = self.DeclareVectorInputPort("robot_positions", len(JOINTS))
        index = self.DeclareAbstractState(AbstractValue.Make(FrameResult()))

        def tick(context, state):
            k = known[bits(np.array(q.Eval(context)))]
            state.get_mutable_abstract_state(index).set_value(frame_result(expected_frame(k)["estimate"]))

        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, tick)
        self.DeclareAbstractOutputPort("frame_result", lambda: AbstractValue.Make(FrameResult()),
                                       lambda c, o: o.set_value(c.get_abstract_state(index).get_value()),
                                       prerequisites_of_calc={self.all_state_ticket()})


PORTS = ("color_image", "depth_image", "label_image", "X_WC", "robot_positions", "taxel_values")


def record(path, frames: int, label_image: bool = True, estimate: bool = True, **writer_args) -> SessionLogWriter:
    """Records ``frames`` frames from a FrameSource (and a TickEstimator of them) through a SessionRecorder
    in a Simulator. A tick's frame is written one period later, with its estimate: the Simulator runs to
    ``frames`` periods."""
    builder = DiagramBuilder()
    source = builder.AddSystem(FrameSource())
    estimator = builder.AddSystem(TickEstimator())
    builder.Connect(source.GetOutputPort("robot_positions"), estimator.GetInputPort("robot_positions"))
    writer = SessionLogWriter(path, **writer_args)
    recorder = builder.AddSystem(SessionRecorder(writer, PERIOD, CAMERA, JOINTS, TAXELS, SCENARIO,
                                                 label_image=label_image, metadata=METADATA, estimate=estimate))
    for name in PORTS:
        if name != "label_image" or label_image:
            builder.Connect(source.GetOutputPort(name), recorder.GetInputPort(name))
    if estimate:
        builder.Connect(estimator.GetOutputPort("frame_result"), recorder.GetInputPort("frame_result"))
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(frames * PERIOD)
    recorder.close()
    return writer


def bits(a) -> bytes:
    return np.ascontiguousarray(a).tobytes()


def assert_frame_is(frame, k: int, label_image: bool = True, estimate: bool = True):
    e = expected_frame(k)
    assert frame.index == k
    assert bits(frame.color) == bits(e["color"])
    assert frame.depth.dtype == np.float32 and bits(frame.depth) == bits(e["depth"])   # NaN, -0, inf too
    if label_image:
        assert frame.label.dtype == np.int16 and bits(frame.label) == bits(e["label"])
    else:
        assert frame.label is None
    assert bits(frame.X_WC.GetAsMatrix4()) == bits(e["X_WC"].GetAsMatrix4())
    assert bits(frame.robot_positions) == bits(e["q"])
    assert_taxels_are(frame.taxel_values, e["taxels"])
    if estimate:
        assert_estimate_is(frame.estimate, e["estimate"])
    else:
        assert frame.estimate is None


def assert_estimate_is(got, expected):
    assert (got.pose_source, got.constrained_directions, got.pose_valid, got.refined) == (
        expected.pose_source, expected.constrained_directions, expected.pose_valid, expected.refined)
    assert bits(got.touch_singular_values) == bits(expected.touch_singular_values)
    assert bits(got.X_WO.GetAsMatrix4()) == bits(expected.X_WO.GetAsMatrix4())
    np.testing.assert_array_equal(got.X_WO_visual.GetAsMatrix4(), expected.X_WO_visual.GetAsMatrix4())  # NaN too


def assert_taxels_are(values, expected):
    # NaN is written as "NaN" (its payload bits are not kept): compare NaN positions and the rest's bits.
    values = np.asarray(values)
    np.testing.assert_array_equal(np.isnan(values), np.isnan(expected))
    finite = ~np.isnan(expected)
    assert bits(values[finite]) == bits(expected[finite])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("logs") / "session.mcap"
    record(path, 12)
    return path


def test_round_trip_through_the_recorder_is_bit_identical(recorded):
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # a complete log opens without a truncation warning
        log = SessionLog(recorded)
    assert not log.truncated and log.incomplete_frames == 0
    assert len(log) == 12 and log.format_version == lf.FORMAT_VERSION == 3
    for k, frame in enumerate(log):
        assert_frame_is(frame, k)
        assert frame.time_s == k * PERIOD   # Drake's periodic event times, exactly
        assert np.isfinite(frame.host_time_s)
    assert list(log.frame_times_s) == [k * PERIOD for k in range(12)]
    assert log.scenario_text == SCENARIO
    assert log.metadata == METADATA
    assert log.joint_names == JOINTS and log.taxel_count == TAXELS and log.has_label_image and log.has_estimate
    # Every pose source made the trip; the estimates read without the images agree with the frames'.
    assert [e.pose_source for e in log.estimates] == [POSE_SOURCES[k % len(POSE_SOURCES)] for k in range(12)]
    for k, estimate in enumerate(log.estimates):
        assert_estimate_is(estimate, expected_frame(k)["estimate"])
    assert log.period_s == PERIOD and log.end_time_s == 11 * PERIOD
    assert bits(log.X_WC.GetAsMatrix4()) == bits(expected_frame(0)["X_WC"].GetAsMatrix4())
    K = np.array(CAMERA.intrinsic_matrix())
    assert (log.camera_info.width(), log.camera_info.height()) == (W, H)
    assert bits(np.array(log.camera_info.intrinsic_matrix())) == bits(K)
    # The Drake images a front end outputs carry the same pixels.
    assert bits(log.frame(3).depth_image().data) == bits(expected_frame(3)["depth"])
    assert bits(log.frame(3).label_image().data) == bits(expected_frame(3)["label"])


@pytest.mark.parametrize("period, ticks", [(PERIOD, 6), (1 / 30, 100)])
def test_a_frame_carries_the_estimate_of_its_own_inputs_and_the_log_holds_the_published_ticks(tmp_path, period,
                                                                                               ticks):
    """Frame k holds tick k's inputs and the estimate computed from them at tick k (Drake publishes an
    instant before updating at it: a tick's result is seen one period later, when the frame is written).
    Stopped at any time, the log holds exactly the ticks an episode log sampled at the frame instants
    has rows for: no frame 0 with a placeholder estimate, no last frame whose tick never ran. (At 30 Hz
    over 100 frames: period + k period is not always (k + 1) period in floating point.)"""

    class Rows(LeafSystem):   # what an episode log (VectorLogSink at the frame instants) samples
        def __init__(self):
            super().__init__()
            self.rows = []
            result = self.DeclareAbstractInputPort("frame_result", AbstractValue.Make(FrameResult()))
            self.DeclarePeriodicPublishEvent(period, 0.0, lambda c: self.rows.append(
                (c.get_time(), result.Eval(c).pose_source, result.Eval(c).constrained_directions)))

    for n, stop in enumerate((ticks * period, (ticks + 0.5) * period, ticks * period - 1e-4, 0.5 * period)):
        builder = DiagramBuilder()
        source = builder.AddSystem(FrameSource(period))
        estimator = builder.AddSystem(TickEstimator(period))
        rows = builder.AddSystem(Rows())
        path = tmp_path / f"stop{n}.mcap"
        recorder = builder.AddSystem(SessionRecorder(SessionLogWriter(path), period, CAMERA, JOINTS, TAXELS,
                                                     estimate=True))
        for name in PORTS:
            if name != "label_image":
                builder.Connect(source.GetOutputPort(name), recorder.GetInputPort(name))
        builder.Connect(source.GetOutputPort("robot_positions"), estimator.GetInputPort("robot_positions"))
        for system in (recorder, rows):
            builder.Connect(estimator.GetOutputPort("frame_result"), system.GetInputPort("frame_result"))
        Simulator(builder.Build()).AdvanceTo(stop)
        recorder.close()
        log = SessionLog(path)
        published = [(source, directions) for time, source, directions in rows.rows if time > 0.5 * period]
        assert [(e.pose_source, e.constrained_directions) for e in log.estimates] == published, stop
        assert len(log) == int(stop / period + 1e-9), stop
        for k, frame in enumerate(log):
            assert_frame_is(frame, k, label_image=False)   # frame k's inputs and tick k's estimate
            assert frame.time_s == k * period


def test_without_label_images_or_estimates(tmp_path):
    record(tmp_path / "nolabel.mcap", 3, label_image=False, estimate=False)
    log = SessionLog(tmp_path / "nolabel.mcap")
    assert not log.has_label_image and not log.has_estimate and len(log) == 3
    assert log.estimates == [None] * 3
    for k, frame in enumerate(log):
        assert_frame_is(frame, k, label_image=False, estimate=False)


def test_the_log_is_a_valid_mcap_for_third_party_readers(recorded):
    with open(recorded, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes   # closed cleanly: summary and index
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == set(lf.STATIC_TOPICS + lf.FRAME_TOPICS)
        for topic, channel in topics.items():
            schema = summary.schemas[channel.schema_id]
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            assert schema.name == lf.TOPIC_SCHEMAS[topic]
            assert json.loads(schema.data)["title"] == schema.name
        for topic in (lf.TOPIC_COLOR, lf.TOPIC_DEPTH, lf.TOPIC_CALIBRATION, lf.TOPIC_TF):
            assert topics[topic].topic and summary.schemas[topics[topic].schema_id].name.startswith("foxglove.")
        assert summary.statistics.message_count == 3 + 12 * 8
        # A Foxglove RawImage as any JSON reader sees it: base64 little-endian float32 metres.
        depth = [json.loads(m.data) for _, c, m in reader.iter_messages(topics=[lf.TOPIC_DEPTH])]
        # The estimate as any JSON reader sees it: the pose source by name, one message a frame.
        estimates = [json.loads(m.data) for _, c, m in reader.iter_messages(topics=[lf.TOPIC_ESTIMATE])]
    assert len(depth) == 12
    m = depth[4]
    assert (m["width"], m["height"], m["encoding"], m["step"]) == (W, H, "32FC1", 4 * W)
    assert base64.b64decode(m["data"]) == bits(expected_frame(4)["depth"].astype("<f4"))
    assert m["timestamp"] == {"sec": 0, "nsec": 200_000_000}
    assert len(estimates) == 12
    e = estimates[6]
    assert (e["frame"], e["pose_source"], e["constrained_directions"], e["refined"]) == (6, "repaired_by_touch", 6, True)
    assert e["touch_singular_values"] == expected_frame(6)["estimate"].touch_singular_values.tolist()
    assert estimates[3]["X_WO_visual"] == ["NaN"] * 12 + [0.0, 0.0, 0.0, 1.0]   # no visual pose: NaN
    schema = json.loads(lf.schema_bytes("vitadrake.Estimate"))
    assert schema["properties"]["pose_source"]["enum"] == list(POSE_SOURCES)


def test_a_log_cut_at_any_byte_keeps_every_flushed_frame(tmp_path):
    path = tmp_path / "full.mcap"
    flushes = []   # (file size, frames flushed) after every flush
    frame_bytes = W * H * 10 * 4 // 3
    record(path, 10, chunk_size_bytes=3 * frame_bytes,
           on_flush=lambda n: flushes.append((os.path.getsize(path), n)))
    assert len(flushes) >= 3 and flushes[-1][1] < 10   # several chunks; the last frames wait for close()
    data = path.read_bytes()
    boundaries = [size for size, _ in flushes]
    cuts = sorted({boundaries[0] - 1, *boundaries, boundaries[1] + 1, (boundaries[1] + boundaries[2]) // 2,
                   len(data) - 1, len(data) - 30, 9, 100})
    for cut in cuts:
        part = tmp_path / f"cut_{cut}.mcap"
        part.write_bytes(data[:cut])
        if cut < 200:   # inside the MCAP header or the static chunk: no vitadrake channel to read
            with pytest.raises(SessionLogError, match=rf"{part}.*no vitadrake channels.*cut before its first chunk"):
                SessionLog(part)
            continue
        # A flush writes a chunk and then its message indexes: a cut between the two keeps the chunk.
        at_least = max((n for size, n in flushes if size <= cut), default=0)
        at_most = min((n for size, n in flushes if size >= cut), default=10)
        if cut >= boundaries[-1] + 1:
            at_least, at_most = flushes[-1][1], 10   # only close()'s last chunk, summary or footer is cut
        if cut >= len(data) - 30:
            at_least = 10   # only the summary or footer is missing: all data is there
        with pytest.warns(TruncatedLogWarning, match=r"truncated.*recovered \d+ complete frames"):
            log = SessionLog(part)
        assert log.truncated and at_least <= len(log) <= at_most, cut
        if cut in boundaries:
            assert len(log) == at_least
        for k, frame in enumerate(log):
            assert_frame_is(frame, k)


def test_a_corrupt_chunk_in_a_complete_log_is_skipped_and_later_chunks_are_read(tmp_path):
    """One byte flipped inside a middle chunk (a bad disk sector): that chunk's frames are dropped,
    named by the chunk's byte offset, and every frame of the later chunks is kept, bit for bit. A corrupt
    first chunk (which holds the session's header) is said to be that, not a recording cut short."""
    from vitadrake.replay import CorruptLogWarning

    path = tmp_path / "full.mcap"
    frame_bytes = W * H * 10 * 4 // 3
    record(path, 10, chunk_size_bytes=3 * frame_bytes)
    chunks = SessionLog(path)._chunks   # (body offset, length) of every chunk, the static one first
    assert len(chunks) >= 4
    data = bytearray(path.read_bytes())
    offset, length = chunks[1]
    data[offset + length // 2] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.warns(CorruptLogWarning, match=rf"1 corrupt chunk at byte {offset - 9} skipped"):
        log = SessionLog(bad)
    assert not log.truncated and log.corrupt_chunks == [offset - 9]
    kept = [frame.index for frame in log]
    assert 0 < len(kept) < 10 and kept[-1] == 9   # the frames after the corrupt chunk are there
    for frame in log:
        assert_frame_is(frame, frame.index)
    data = bytearray(path.read_bytes())
    offset, length = chunks[0]
    data[offset + length // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    with pytest.raises(SessionLogError, match=rf"its first chunk \(at byte {offset - 9}\) is corrupt"):
        SessionLog(bad, warn=False)


CHILD = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    import test_replay_log as t
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from vitadrake.replay import SessionLogWriter, SessionRecorder

    def report(n):
        print(n, flush=True)

    builder = DiagramBuilder()
    source = builder.AddSystem(t.FrameSource())
    writer = SessionLogWriter({path!r}, chunk_size_bytes=20000, flush_interval_s=1e6, on_flush=report)
    recorder = builder.AddSystem(SessionRecorder(writer, t.PERIOD, t.CAMERA, t.JOINTS, t.TAXELS, t.SCENARIO,
                                                 label_image=True))
    for name in t.PORTS:
        builder.Connect(source.GetOutputPort(name), recorder.GetInputPort(name))
    Simulator(builder.Build()).AdvanceTo(1e6)   # records until killed
""")


def test_a_recording_killed_with_sigkill_keeps_every_flushed_frame(tmp_path):
    path = tmp_path / "killed.mcap"
    script = CHILD.format(tests=str(Path(__file__).parent), path=str(path))
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                             env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    reported = []
    watchdog = threading.Timer(60.0, child.kill)   # a child that never flushes must not hang the test
    watchdog.start()
    try:
        for line in child.stdout:
            reported.append(int(line))
            if reported[-1] >= 6:
                break
    finally:
        child.send_signal(signal.SIGKILL)   # no clean-up runs: no summary, no footer
        rest, _ = child.communicate(timeout=30)
        watchdog.cancel()
    reported += [int(n) for n in rest.split()]
    assert child.returncode == -signal.SIGKILL
    flushed = max(reported)
    assert flushed >= 6, reported
    with pytest.warns(TruncatedLogWarning, match="recovered"):
        log = SessionLog(path)
    assert log.truncated and len(log) >= flushed
    assert log.scenario_text == SCENARIO
    for k, frame in enumerate(log):
        assert_frame_is(frame, k, estimate=False)
        assert frame.time_s == k * PERIOD


def test_files_that_are_not_session_logs_give_errors_naming_them(tmp_path):
    missing = tmp_path / "missing.mcap"
    with pytest.raises(FileNotFoundError, match="missing.mcap"):
        SessionLog(missing)
    for name, content in (("notes.mcap", b"this is not an MCAP file\n" * 10), ("empty.mcap", b"")):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(SessionLogError, match=rf"{name} is not an MCAP file"):
            SessionLog(tmp_path / name)
    other = tmp_path / "other.mcap"   # a valid MCAP with someone else's topics
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("x", "jsonschema", b"{}")
        w.add_message(w.register_channel("/chatter", "json", schema), log_time=0, data=b"{}", publish_time=0)
        w.finish()
    with pytest.raises(SessionLogError, match="other.mcap is an MCAP file but has no vitadrake channels"):
        SessionLog(other)


def test_the_writer_never_overwrites_a_log_unless_told(recorded, tmp_path):
    before = recorded.read_bytes()
    with pytest.raises(FileExistsError, match=str(recorded)):
        SessionLogWriter(recorded)
    assert recorded.read_bytes() == before
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(before)
    record(copy, 2, overwrite=True)
    assert len(SessionLog(copy)) == 2


def test_a_bad_frame_is_refused_whole(tmp_path):
    path = tmp_path / "bad.mcap"
    with SessionLogWriter(path) as writer:
        writer.write_header(SCENARIO, CAMERA, JOINTS, TAXELS)
        e = expected_frame(0)
        writer.write_frame(0.1, e["color"], e["depth"], e["X_WC"], e["q"], e["taxels"])
        with pytest.raises(ValueError, match="taxel_values has 29 values, expected 30"):
            writer.write_frame(0.1, e["color"], e["depth"], e["X_WC"], e["q"], e["taxels"][:-1])
        with pytest.raises(ValueError, match="depth is 16x24"):
            writer.write_frame(0.1, e["color"], e["depth"][:, :16], e["X_WC"], e["q"], e["taxels"])
        with pytest.raises(ValueError, match="comes before the previous frame"):
            writer.write_frame(0.05, e["color"], e["depth"], e["X_WC"], e["q"], e["taxels"])
        with pytest.raises(ValueError, match="without label images"):
            writer.write_frame(0.1, e["color"], e["depth"], e["X_WC"], e["q"], e["taxels"], label_image=e["label"])
        with pytest.raises(ValueError, match="without the estimate"):
            writer.write_frame(0.1, e["color"], e["depth"], e["X_WC"], e["q"], e["taxels"], estimate=e["estimate"])
    log = SessionLog(path)
    assert len(log) == 1 and not log.truncated
    assert_frame_is(log.frame(0), 0, label_image=False, estimate=False)


def test_a_bad_estimate_is_refused_naming_the_field(tmp_path):
    import dataclasses

    path = tmp_path / "bad_estimate.mcap"
    with SessionLogWriter(path) as writer:
        writer.write_header(SCENARIO, CAMERA, JOINTS, TAXELS, estimate=True)
        e = expected_frame(0)
        frame = (0.1, e["color"], e["depth"], e["X_WC"], e["q"], e["taxels"])
        with pytest.raises(ValueError, match="records the estimate: frame 0 has none"):
            writer.write_frame(*frame)
        for change, message in (({"pose_source": "guess"}, "estimate.pose_source 'guess' is not one of vision"),
                                ({"constrained_directions": 7}, "estimate.constrained_directions must be an integer 0..6"),
                                ({"touch_singular_values": np.zeros(3)}, "estimate.touch_singular_values must hold 6")):
            with pytest.raises(ValueError, match=message):
                writer.write_frame(*frame, estimate=dataclasses.replace(e["estimate"], **change))
        writer.write_frame(*frame, estimate=e["estimate"])
    log = SessionLog(path)
    assert len(log) == 1 and log.has_estimate
    assert_frame_is(log.frame(0), 0, label_image=False)


# -- LogPlayer ------------------------------------------------------------------------------------------

def assert_outputs_are(player, context, k: int, label_image: bool = True):
    e = expected_frame(k)
    out = {name: player.GetOutputPort(name).Eval(context) for name in PORTS if name != "label_image" or label_image}
    assert bits(out["color_image"].data) == bits(e["color"])
    assert bits(out["depth_image"].data) == bits(e["depth"])
    if label_image:
        assert bits(out["label_image"].data) == bits(e["label"])
    assert bits(out["X_WC"].GetAsMatrix4()) == bits(e["X_WC"].GetAsMatrix4())
    assert bits(out["robot_positions"]) == bits(e["q"])
    assert_taxels_are(out["taxel_values"], e["taxels"])


@pytest.fixture(scope="module")
def player(recorded):
    return LogPlayer(recorded)


def test_player_outputs_the_last_frame_at_or_before_the_time(player):
    assert {player.get_output_port(i).get_name() for i in range(player.num_output_ports())} == set(PORTS)
    assert player.num_input_ports() == 0
    assert (player.start_time_s, player.end_time_s, player.period_s) == (0.0, 11 * PERIOD, PERIOD)
    assert player.replay_end_time_s == 12 * PERIOD   # exactly the time Drake gives the tick after the last
    context = player.CreateDefaultContext()
    for t, k in ((0.0, 0), (3 * PERIOD, 3), (3.5 * PERIOD, 3), (4 * PERIOD - 1e-6, 3),
                 (4 * PERIOD - 1e-12, 4),   # within the 1 ns tolerance of frame 4's time
                 (11 * PERIOD, 11), (100.0, 11)):
        context.SetTime(t)
        assert player.frame_index_at(t) == k
        assert_outputs_are(player, context, k)
    # A cloned context gives the same outputs (the player has no state: only the time matters).
    context.SetTime(7 * PERIOD)
    clone = context.Clone()
    assert_outputs_are(player, clone, 7)
    assert_outputs_are(player, context, 7)


def test_player_without_label_images_and_an_empty_log(tmp_path):
    record(tmp_path / "nolabel.mcap", 2, label_image=False)
    player = LogPlayer(tmp_path / "nolabel.mcap")
    assert not player.HasOutputPort("label_image")
    with SessionLogWriter(tmp_path / "empty.mcap") as writer:
        writer.write_header(SCENARIO, CAMERA, JOINTS, TAXELS)
    with pytest.raises(ValueError, match="empty.mcap has no complete frame"):
        LogPlayer(tmp_path / "empty.mcap")


def replay_into_recorder(player, path):
    """Plays a log into a SessionRecorder (as fast as possible) and a CallableBackbone (the port contract)."""
    from vitadrake.backbones.contract import CallableBackbone

    seen = []

    def model(color, depth, K, X_CO_previous):   # records what the backbone was given
        seen.append((bits(color), bits(depth)))
        return RigidTransform(), 1.0

    builder = DiagramBuilder()
    builder.AddSystem(player)
    recorder = builder.AddSystem(SessionRecorder(SessionLogWriter(path), player.period_s, player.camera_info,
                                                 player.log.joint_names, player.log.taxel_count,
                                                 player.log.scenario_text, label_image=True))
    backbone = builder.AddSystem(CallableBackbone(model, player.camera_info, player.period_s))
    for name in PORTS:
        builder.Connect(player.GetOutputPort(name), recorder.GetInputPort(name))
    for name in ("color_image", "depth_image", "X_WC"):
        builder.Connect(player.GetOutputPort(name), backbone.GetInputPort(name))
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(player.replay_end_time_s)   # one period past the last frame: its tick is written
    recorder.close()
    return seen


def test_replaying_a_log_reproduces_it_and_two_replays_agree(player, tmp_path, recorded):
    seen = replay_into_recorder(player, tmp_path / "replay1.mcap")
    seen2 = replay_into_recorder(LogPlayer(recorded), tmp_path / "replay2.mcap")
    assert seen == seen2 and len(seen) == 12
    for k, (color, depth) in enumerate(seen):
        assert color == bits(expected_frame(k)["color"][:, :, :3]) and depth == bits(expected_frame(k)["depth"])
    original = SessionLog(recorded)
    for path in (tmp_path / "replay1.mcap", tmp_path / "replay2.mcap"):
        replayed = SessionLog(path)
        assert len(replayed) == 12 and replayed.scenario_text == SCENARIO
        assert list(replayed.frame_times_s) == list(original.frame_times_s)
        for k, frame in enumerate(replayed):
            assert_frame_is(frame, k, estimate=False)   # this replay records the inputs only
