"""A SceneGraph for the cameras alone, so the plant's 1 ms steps do not move the render engine.

A SceneGraph updates the poses of *every* render engine it holds whenever its geometry poses are
evaluated, and the plant evaluates them on every discrete step for contact. With a VTK engine in the
plant's SceneGraph that update cost as much as the rest of the step (measured on sim_pick with a
renderer but no camera: 5.0-7.9 s of wall for 3 s simulated without it, 9.5-12.8 s with it). The
cameras render at 30 Hz, so the render engine lives in a second SceneGraph that holds a copy of the
plant's perception geometry (same shapes, poses in their frames, perception properties, so the same
render labels) and gets the bodies' poses from the plant through :class:`BodyFramePoses`, evaluated
only when a camera renders. The images are the ones the plant's own SceneGraph would render.
"""

from __future__ import annotations

import dataclasses
from typing import List

from pydrake.common.value import AbstractValue
from pydrake.geometry import FramePoseVector, GeometryFrame, GeometryInstance, Role, SceneGraph
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem


class BodyFramePoses(LeafSystem):
    """Input ``body_poses`` (the plant's); output ``frame_poses`` (FramePoseVector): the pose in W of
    each render-scene frame, the pose of the plant body it copies. Stateless."""

    def __init__(self, plant, frames: List[tuple]):
        super().__init__()
        self._frames = [(frame_id, int(body_index)) for frame_id, body_index in frames]
        self.DeclareAbstractInputPort("body_poses", plant.get_body_poses_output_port().Allocate())
        self.DeclareAbstractOutputPort("frame_poses", lambda: AbstractValue.Make(FramePoseVector()), self._calc)

    def _calc(self, context, output):
        poses = self.get_input_port(0).Eval(context)
        vector = output.get_mutable_value()
        for frame_id, body_index in self._frames:
            vector.set_value(frame_id, RigidTransform(poses[body_index]))


@dataclasses.dataclass
class RenderScene:
    scene_graph: SceneGraph
    poses: BodyFramePoses
    geometries: int


def copy_perception_geometry(plant, scene_graph, target: SceneGraph, source) -> tuple[list, int]:
    """Registers in ``target`` (under its ``source``) a copy of every perception geometry of ``plant``'s
    ``scene_graph``: same shapes, poses in their frames, names and perception properties (so the same
    render labels); geometry on the world frame anchored, the rest on one new frame per plant body.
    Returns ``([(new frame id, BodyIndex of the body it copies), ...], geometries copied)``: the frames
    to pose."""
    inspector = scene_graph.model_inspector()
    world = SceneGraph.world_frame_id()
    frames = {}
    count = 0
    for geometry_id in inspector.GetAllGeometryIds(Role.kPerception):
        frame_id = inspector.GetFrameId(geometry_id)
        instance = GeometryInstance(inspector.GetPoseInFrame(geometry_id), inspector.GetShape(geometry_id),
                                    inspector.GetName(geometry_id))
        if frame_id == world:
            new_id = target.RegisterAnchoredGeometry(source, instance)
        else:
            if frame_id not in frames:
                body = plant.GetBodyFromFrameId(frame_id)
                frames[frame_id] = (target.RegisterFrame(source, GeometryFrame(inspector.GetName(frame_id))),
                                    body.index())
            new_id = target.RegisterGeometry(source, frames[frame_id][0], instance)
        target.AssignRole(source, new_id, inspector.GetPerceptionProperties(geometry_id))
        count += 1
    return list(frames.values()), count


def add_render_scene(builder, plant, scene_graph, renderer_name: str, render_engine) -> RenderScene:
    """Adds a SceneGraph holding ``render_engine`` (as ``renderer_name``) and a copy of the perception
    geometry of ``plant``'s ``scene_graph``, posed from the plant's body poses (see the module
    docstring). Connect cameras to ``result.scene_graph.get_query_output_port()``."""
    render_sg = builder.AddNamedSystem("render_scene_graph", SceneGraph())
    render_sg.AddRenderer(renderer_name, render_engine)
    source = render_sg.RegisterSource("plant_perception_copy")
    frames, count = copy_perception_geometry(plant, scene_graph, render_sg, source)
    poses = builder.AddNamedSystem("render_frame_poses", BodyFramePoses(plant, frames))
    builder.Connect(plant.get_body_poses_output_port(), poses.get_input_port(0))
    builder.Connect(poses.get_output_port(0), render_sg.get_source_pose_port(source))
    return RenderScene(render_sg, poses, count)
