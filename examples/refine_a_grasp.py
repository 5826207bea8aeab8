"""Run the ViTa-Zero estimator Diagram on a constructed grasp of the shipped mug.

A visual pose source drifts away from the truth and then loses the object (as a tracker does when the
hand covers it); the estimator checks each frame against the taxels and the hand's geometry and
repairs the infeasible ones. Prints visual and refined position error per frame.

    .venv/bin/python examples/refine_a_grasp.py
"""

import tempfile

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from vitadrake.estimation.estimator import EstimatorParams, VitaZeroEstimator
from vitadrake.estimation.feasibility import FeasibilityParams
from vitadrake.estimation.pose_source import PoseSource
from vitadrake.eval.cases import make_grasp_case, perturb_pose, write_case_robot
from vitadrake.geometry.object_model import load_object_model
from vitadrake.geometry.pose import pose_error
from vitadrake.geometry.robot_model import RobotModel, RobotSpec
from vitadrake.paths import model_path

PERIOD_S = 1.0 / 30.0
FRAMES = 12


def main() -> None:
    mug = load_object_model(model_path("objects/mug/mug.yaml"))
    case = make_grasp_case(mug, seed=0)
    # The grasp's fingers as a rigid robot with a 30-taxel layout (a real hand: RobotSpec.from_files).
    robot = RobotModel([RobotSpec(hand=write_case_robot(case, tempfile.mkdtemp(prefix="vitadrake_case_")))])
    rng = np.random.default_rng(0)
    # Visual poses: good, then drifting by 4 mm a frame, then lost 5 cm away.
    visual = [case.X_WO_true] * 2
    visual += [perturb_pose(case.X_WO_true, rng, 0.004 * k, np.radians(1.0 * k), mug.center_O) for k in range(1, 7)]
    visual += [perturb_pose(case.X_WO_true, rng, 0.05, np.radians(20), mug.center_O)] * (FRAMES - len(visual))

    # A tighter contact threshold than the paper's 5 cm, so that millimetre drift counts as infeasible.
    params = EstimatorParams(period_s=PERIOD_S, feasibility=FeasibilityParams(contact_threshold_m=0.004))
    builder = DiagramBuilder()
    estimator = builder.AddSystem(VitaZeroEstimator(mug, robot, params))
    source = builder.AddSystem(PoseSource(np.arange(FRAMES) * PERIOD_S, visual))
    builder.Connect(source.get_output_port(), estimator.GetInputPort("X_WO_visual"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    est_context = estimator.GetMyContextFromRoot(context)
    estimator.fix_robot_inputs(est_context, case.taxel_values)

    simulator = Simulator(diagram, context)
    print(f"{'frame':>5} {'visual mm':>10} {'refined mm':>11}  feasibility of the visual pose")
    for k in range(FRAMES):
        simulator.AdvanceTo(k * PERIOD_S + PERIOD_S / 2)
        r = estimator.GetOutputPort("frame_result").Eval(est_context)
        e_visual = pose_error(r.X_WO_visual, case.X_WO_true)[0] * 1e3
        e_refined = pose_error(r.X_WO_refined, case.X_WO_true)[0] * 1e3
        print(f"{k:>5} {e_visual:>10.1f} {e_refined:>11.1f}  {r.feasibility.summary()}"
              + (f"  [refined in {r.timings_ms['refinement']:.1f} ms]" if r.refined else ""))


if __name__ == "__main__":
    main()
