"""The episode log scores each estimate against the truth of the instant it was computed for.

Drake handles an instant's publish events (a VectorLogSink's sampling) before its updates, so a row
sampled at t holds what the estimator latched at t - T. A stand-in estimator here latches the truth
itself as its "pose": with a moving object, every logged row must then show zero error, where pairing
it with the live truth would show the object's motion over one frame.
"""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantValueSource

from vitadrake.backbones.contract import BackboneStatus
from vitadrake.estimation.tactile_rate import TactileTick
from vitadrake.estimation.types import FrameResult
from vitadrake.station import EpisodeMonitor, TactileRateMonitor

SPEED = 0.5  # m/s along x


class MovingTruth(LeafSystem):
    def __init__(self):
        super().__init__()
        self.DeclareAbstractOutputPort("X_WO", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(RigidTransform([SPEED * c.get_time(), 0, 0])))


class LatchingEstimator(LeafSystem):
    """Latches, every period, a FrameResult whose pose is the truth at that instant."""

    def __init__(self, period_s):
        super().__init__()
        self.DeclareAbstractInputPort("X_WO_true", AbstractValue.Make(RigidTransform()))
        index = self.DeclareAbstractState(AbstractValue.Make(FrameResult()))

        def update(context, state):
            X = self.get_input_port(0).Eval(context)
            state.get_mutable_abstract_state(index).set_value(
                FrameResult(X_WO_visual=X, X_WO_refined=X, pose_valid=True))

        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, update)
        self.DeclareStateOutputPort("frame_result", index)
        self.DeclareAbstractOutputPort("X_WO_refined", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(c.get_abstract_state(index).get_value().X_WO_refined),
                                       prerequisites_of_calc={self.all_state_ticket()})


def _run(monitor, period_s, connect):
    from pydrake.systems.primitives import VectorLogSink

    builder = DiagramBuilder()
    truth = builder.AddSystem(MovingTruth())
    estimator = builder.AddSystem(LatchingEstimator(period_s))
    builder.Connect(truth.get_output_port(0), estimator.get_input_port(0))
    builder.AddSystem(monitor)
    connect(builder, truth, estimator)
    builder.Connect(truth.get_output_port(0), monitor.GetInputPort("X_WO_true"))
    log = builder.AddSystem(VectorLogSink(len(monitor.FIELDS), period_s))
    builder.Connect(monitor.get_output_port(0), log.get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(20 * period_s + 1e-9)
    data = log.FindLog(simulator.get_context())
    keep = data.sample_times() > 0.5 * period_s  # at t = 0 nothing is latched yet
    return data.data().T[keep], data.sample_times()[keep]


def test_frame_rows_pair_each_estimate_with_the_truth_it_was_computed_for():
    period = 1 / 30

    def connect(builder, truth, estimator):
        builder.Connect(estimator.GetOutputPort("frame_result"), monitor.GetInputPort("frame_result"))
        status = builder.AddSystem(ConstantValueSource(AbstractValue.Make(BackboneStatus())))
        builder.Connect(status.get_output_port(), monitor.GetInputPort("backbone_status"))

    monitor = EpisodeMonitor(period)
    rows, times = _run(monitor, period, connect)
    field = {name: i for i, name in enumerate(EpisodeMonitor.FIELDS)}
    x_true, x_refined = rows[:, field["X_true_9"]], rows[:, field["X_refined_9"]]
    assert len(rows) == 20
    np.testing.assert_allclose(x_refined, x_true, atol=1e-12)
    # ... which is the truth one frame before the sampling instant, not the live one.
    np.testing.assert_allclose(x_true, SPEED * (times - period), atol=1e-12)


def test_tactile_rows_pair_each_step_with_the_truth_it_was_computed_for():
    period = 0.005

    def connect(builder, truth, estimator):
        builder.Connect(estimator.GetOutputPort("X_WO_refined"), monitor.GetInputPort("X_WO_refined"))
        builder.Connect(estimator.GetOutputPort("frame_result"), monitor.GetInputPort("frame_result"))
        tick = builder.AddSystem(ConstantValueSource(AbstractValue.Make(TactileTick())))
        builder.Connect(tick.get_output_port(), monitor.GetInputPort("tactile_tick"))

    monitor = TactileRateMonitor(period)
    rows, times = _run(monitor, period, connect)
    field = {name: i for i, name in enumerate(TactileRateMonitor.FIELDS)}
    np.testing.assert_allclose(rows[:, field["X_tactile_9"]], rows[:, field["X_true_9"]], atol=1e-12)
    np.testing.assert_allclose(rows[:, field["X_true_9"]], SPEED * (times - period), atol=1e-12)


class ScriptedBackbone(LeafSystem):
    """Latches a status every period: lost on frames LOST_FRAMES, tracking otherwise (confidence = frame / 100)."""

    def __init__(self, period_s):
        super().__init__()
        index = self.DeclareAbstractState(AbstractValue.Make(BackboneStatus()))

        def update(context, state):
            frame = context.get_abstract_state(index).get_value().frame + 1
            state.get_mutable_abstract_state(index).set_value(BackboneStatus(
                state="lost" if frame in LOST_FRAMES else "tracking", confidence=frame / 100, frame=frame))

        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, update)
        self.DeclareStateOutputPort("status", index)


class SelectingEstimator(LeafSystem):
    """Latches, every period, a FrameResult as the pose selector would from the status it reads:
    held by touch while the backbone says lost, vision otherwise (``frame`` = the status's frame)."""

    def __init__(self, period_s):
        super().__init__()
        self.DeclareAbstractInputPort("visual_status", AbstractValue.Make(BackboneStatus()))
        index = self.DeclareAbstractState(AbstractValue.Make(FrameResult()))

        def update(context, state):
            status = self.get_input_port(0).Eval(context)
            state.get_mutable_abstract_state(index).set_value(FrameResult(
                pose_valid=True, frame=status.frame,
                pose_source="held_by_touch" if status.state == "lost" else "vision"))

        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, update)
        self.DeclareStateOutputPort("frame_result", index)


LOST_FRAMES = range(5, 9)


def test_frame_rows_show_the_backbone_status_the_rows_estimate_was_selected_with():
    # Read live, the status was the next frame's: rows said lost beside pose_source vision (and
    # tracking beside held_by_touch one frame after), which the pose selector cannot produce.
    from vitadrake.backbones.contract import BACKBONE_STATES
    from vitadrake.estimation.types import POSE_SOURCES

    period = 1 / 30
    monitor = EpisodeMonitor(period)

    def connect(builder, truth, estimator):
        backbone = builder.AddSystem(ScriptedBackbone(period))
        selecting = builder.AddSystem(SelectingEstimator(period))
        builder.Connect(backbone.GetOutputPort("status"), selecting.GetInputPort("visual_status"))
        builder.Connect(selecting.GetOutputPort("frame_result"), monitor.GetInputPort("frame_result"))
        builder.Connect(backbone.GetOutputPort("status"), monitor.GetInputPort("backbone_status"))

    rows, _ = _run(monitor, period, connect)
    field = {name: i for i, name in enumerate(EpisodeMonitor.FIELDS)}
    state = np.array(BACKBONE_STATES)[rows[:, field["backbone_state"]].astype(int)]
    source = np.array(POSE_SOURCES)[rows[:, field["pose_source"]].astype(int)]
    assert np.sum(state == "lost") == len(LOST_FRAMES)
    np.testing.assert_array_equal(state == "lost", source == "held_by_touch")
    # The confidence comes from the same status as the state.
    np.testing.assert_allclose(rows[state == "lost", field["backbone_confidence"]], np.array(LOST_FRAMES) / 100)
