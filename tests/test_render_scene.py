"""vitadrake.sim.render_scene: the cameras' own SceneGraph renders what the plant's SceneGraph would."""

import numpy as np
from pydrake.geometry import (Box, ClippingRange, ColorRenderCamera, DepthRange, DepthRenderCamera,
                              MakeRenderEngineVtk, RenderCameraCore, RenderEngineVtkParams, SceneGraph, Sphere)
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import SpatialInertia
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraInfo

from vitadrake.sim.render_scene import add_render_scene


def _scene(with_render_scene: bool):
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.001), builder)
    box = plant.AddRigidBody("box", SpatialInertia.SolidBoxWithMass(0.1, 0.05, 0.04, 0.03))
    plant.RegisterVisualGeometry(box, RigidTransform([0.01, 0, 0]), Box(0.05, 0.04, 0.03), "box", [0.8, 0.2, 0.2, 1])
    ball = plant.AddRigidBody("ball", SpatialInertia.SolidSphereWithMass(0.05, 0.02))
    plant.RegisterVisualGeometry(ball, RigidTransform(), Sphere(0.02), "ball", [0.2, 0.8, 0.2, 1])
    plant.RegisterVisualGeometry(plant.world_body(), RigidTransform([0, 0, -0.05]), Box(0.5, 0.5, 0.02), "floor",
                                 [0.5, 0.5, 0.5, 1])
    plant.Finalize()
    engine = MakeRenderEngineVtk(RenderEngineVtkParams())
    render_sg = scene_graph
    if with_render_scene:
        render_sg = add_render_scene(builder, plant, scene_graph, "vtk", engine).scene_graph
        assert scene_graph.RendererCount() == 0            # nothing renders in the plant's SceneGraph
    else:
        scene_graph.AddRenderer("vtk", engine)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    plant.SetFreeBodyPose(plant_context, box, RigidTransform(RollPitchYaw(0.2, 0.1, 0.5), [0.02, 0.01, 0.0]))
    plant.SetFreeBodyPose(plant_context, ball, RigidTransform([-0.05, 0.03, 0.01]))
    query = render_sg.get_query_output_port().Eval(render_sg.GetMyContextFromRoot(context))
    core = RenderCameraCore("vtk", CameraInfo(64, 48, np.pi / 3), ClippingRange(0.05, 3.0), RigidTransform())
    X_WC = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0, 0, 0.4])   # looking down at the bodies
    depth = query.RenderDepthImage(DepthRenderCamera(core, DepthRange(0.1, 3.0)), SceneGraph.world_frame_id(), X_WC)
    label = query.RenderLabelImage(ColorRenderCamera(core), SceneGraph.world_frame_id(), X_WC)
    color = query.RenderColorImage(ColorRenderCamera(core), SceneGraph.world_frame_id(), X_WC)
    return np.array(depth.data), np.array(label.data), np.array(color.data), {int(box.index()), int(ball.index())}


def test_render_scene_renders_the_plants_perception_geometry_identically():
    depth_a, label_a, color_a, bodies = _scene(False)
    depth_b, label_b, color_b, _ = _scene(True)
    assert np.isfinite(depth_a).any() and bodies <= set(np.unique(label_a).tolist())   # both bodies in view
    np.testing.assert_array_equal(depth_b, depth_a)
    np.testing.assert_array_equal(label_b, label_a)    # labels are the plant's body indices
    np.testing.assert_array_equal(color_b, color_a)
