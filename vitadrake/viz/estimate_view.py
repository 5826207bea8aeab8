"""EstimateView: the estimator's decisions in Meshcat, live and in a recording.

The object is drawn three times: at the visual pose (red), at the estimator's output pose (green) and,
when the ground truth is connected (simulation only), at the true pose (grey, translucent). Active
taxels are small blue spheres. A marker above the output pose tells where the pose came from
(``FrameResult.pose_source``): green when the visual pose was feasible (``vision``), amber when touch
repaired it, blue when the backbone had lost the object and touch held the pose, red when the frame's
inputs were unusable and the last good pose is held, grey before the first pose. Everything is set
with ``time_in_recording``, so a Meshcat recording
(``meshcat.StartRecording()`` ... ``PublishRecording()`` / ``StaticHtml()``) replays the run.
"""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat, Mesh, Rgba, Sphere
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from vitadrake.estimation.types import FrameResult
from vitadrake.geometry.object_model import ObjectModel
from vitadrake.geometry.pose import is_valid_pose
from vitadrake.profiling import section

VISUAL_RGBA = Rgba(0.9, 0.15, 0.1, 0.55)
REFINED_RGBA = Rgba(0.1, 0.75, 0.2, 0.9)
TRUTH_RGBA = Rgba(0.6, 0.6, 0.6, 0.3)
TAXEL_RGBA = Rgba(0.1, 0.3, 1.0, 1.0)
VERDICT_RGBA = {"feasible": Rgba(0.1, 0.8, 0.2, 1.0), "refined": Rgba(1.0, 0.65, 0.0, 1.0),
                "held": Rgba(0.9, 0.1, 0.1, 1.0)}
# The marker's colour per FrameResult.pose_source: where the output pose came from.
SOURCE_RGBA = {"vision": VERDICT_RGBA["feasible"], "repaired_by_touch": VERDICT_RGBA["refined"],
               "held_by_touch": Rgba(0.2, 0.35, 1.0, 1.0), "last_good_pose": VERDICT_RGBA["held"],
               "none": Rgba(0.5, 0.5, 0.5, 1.0)}


class EstimateView(LeafSystem):
    """Inputs ``frame_result`` (the estimator's FrameResult) and, optionally, ``X_WO_true``; draws them
    in ``meshcat`` every ``period_s``."""

    def __init__(self, meshcat: Meshcat, object_model: ObjectModel, period_s: float, max_taxels: int = 60,
                 prefix: str = "vitadrake"):
        super().__init__()
        if not period_s > 0:
            raise ValueError(f"EstimateView period_s must be positive, got {period_s}")
        self._meshcat = meshcat
        self._prefix = f"/{prefix.strip('/')}"
        self._max_taxels = max_taxels
        self._marker_height = 0.6 * object_model.diameter
        self.DeclareAbstractInputPort("frame_result", AbstractValue.Make(FrameResult()))
        self.DeclareAbstractInputPort("X_WO_true", AbstractValue.Make(RigidTransform()))
        self.DeclarePeriodicPublishEvent(period_s, 0.0, self._publish)
        mesh = Mesh(str(object_model.obj_path))
        for name, rgba in (("visual", VISUAL_RGBA), ("refined", REFINED_RGBA), ("truth", TRUTH_RGBA)):
            meshcat.SetObject(f"{self._prefix}/{name}", mesh, rgba)
        for source, rgba in SOURCE_RGBA.items():
            meshcat.SetObject(f"{self._prefix}/verdict/{source}", Sphere(0.012), rgba)
        for i in range(max_taxels):
            meshcat.SetObject(f"{self._prefix}/taxels/{i}", Sphere(0.003), TAXEL_RGBA)
            meshcat.SetProperty(f"{self._prefix}/taxels/{i}", "visible", False)
        meshcat.SetProperty(f"{self._prefix}/truth", "visible", False)

    def _publish(self, context):
        with section("meshcat_view"):
            self._draw(context)

    def _draw(self, context):
        t = context.get_time()
        m, root = self._meshcat, self._prefix
        result = self.get_input_port(0).Eval(context)
        if is_valid_pose(result.X_WO_visual):
            m.SetTransform(f"{root}/visual", result.X_WO_visual, time_in_recording=t)
        m.SetTransform(f"{root}/refined", result.X_WO_refined, time_in_recording=t)
        m.SetProperty(f"{root}/refined", "visible", bool(result.pose_valid), time_in_recording=t)
        if self.get_input_port(1).HasValue(context):
            m.SetTransform(f"{root}/truth", self.get_input_port(1).Eval(context), time_in_recording=t)
            m.SetProperty(f"{root}/truth", "visible", True, time_in_recording=t)
        above = RigidTransform(result.X_WO_refined.translation() + [0.0, 0.0, self._marker_height])
        for name in SOURCE_RGBA:
            m.SetProperty(f"{root}/verdict/{name}", "visible", name == result.pose_source, time_in_recording=t)
            m.SetTransform(f"{root}/verdict/{name}", above, time_in_recording=t)
        p_WS = result.active_taxels.p_WS if result.active_taxels.valid else np.zeros((0, 3))
        for i in range(self._max_taxels):
            shown = i < len(p_WS)
            if shown:
                m.SetTransform(f"{root}/taxels/{i}", RigidTransform(p_WS[i]), time_in_recording=t)
            m.SetProperty(f"{root}/taxels/{i}", "visible", shown, time_in_recording=t)


def verdict_of(result: FrameResult) -> str:
    """'feasible' (visual pose kept), 'refined' (repaired) or 'held' (inputs unusable, last pose held)."""
    if result.refined:
        return "refined"
    if result.feasibility is not None and result.feasibility.valid and result.feasibility.feasible:
        return "feasible"
    return "held"
