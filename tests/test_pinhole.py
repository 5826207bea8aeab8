"""Pixel centres: Drake's renderer against the intrinsics the backbones measure images with."""

import numpy as np
from pydrake.geometry import (Box, ClippingRange, DepthRange, DepthRenderCamera, MakeRenderEngineVtk, RenderCameraCore,
                              RenderEngineVtkParams, SceneGraph)
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import SpatialInertia
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraInfo

from vitadrake.geometry.pinhole import centred_from_rendered, rendered_from_centred


def _render_tilted_plane(info: CameraInfo, X_CP: RigidTransform) -> np.ndarray:
    """Depth (H, W) RenderEngineVtk draws of a 2 m plate's face at X_CP (its normal P's -z, towards the camera)."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.0), builder)
    scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    body = plant.AddRigidBody("plate", SpatialInertia.SolidSphereWithMass(0.1, 0.05))
    plant.RegisterVisualGeometry(body, RigidTransform([0.0, 0.0, 0.005]), Box(2.0, 2.0, 0.01), "plate", np.ones(4))
    plant.Finalize()
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant.SetFreeBodyPose(plant.GetMyMutableContextFromRoot(context), body, X_CP)
    camera = DepthRenderCamera(RenderCameraCore("vtk", info, ClippingRange(0.05, 5.0), RigidTransform()),
                               DepthRange(0.1, 5.0))
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    return np.array(query.RenderDepthImage(camera, SceneGraph.world_frame_id(), RigidTransform()).data[:, :, 0])


def _plane_depth(info: CameraInfo, X_CP: RigidTransform) -> np.ndarray:
    """The depth of the plate's face along each pixel's ray, pixel (u, v) looking along
    ((u - cx) / fx, (v - cy) / fy, 1): pixel centres at integers."""
    v, u = np.mgrid[0:info.height(), 0:info.width()].astype(float)
    rays = np.stack([(u - info.center_x()) / info.focal_x(), (v - info.center_y()) / info.focal_y(),
                     np.ones_like(u)], -1)
    n = X_CP.rotation().matrix()[:, 2]
    return (n @ X_CP.translation()) / (rays @ n)


def test_drake_renders_pixel_centres_half_a_pixel_on_and_centred_intrinsics_measure_its_images():
    # A plate tilted both ways 1 m in front of the camera: its depth changes along both image axes, so
    # a ray half a pixel off in either direction shows as millimetres of depth.
    info = CameraInfo(320, 240, 240.0, 240.0, 159.5, 119.5)
    X_CP = RigidTransform(RollPitchYaw(-0.2, 0.3, 0.0), [0.0, 0.0, 1.0])
    z = _render_tilted_plane(info, X_CP)
    seen = np.isfinite(z)
    assert seen.mean() > 0.99
    measured = centred_from_rendered(info)
    assert (measured.center_x(), measured.center_y()) == (159.0, 119.0)
    assert (measured.focal_x(), measured.focal_y(), measured.width(), measured.height()) == (240.0, 240.0, 320, 240)
    assert np.max(np.abs(z - _plane_depth(measured, X_CP))[seen]) < 1e-5
    # Read with the render's own CameraInfo, every ray is half a pixel off: about a millimetre of depth here.
    assert np.mean(np.abs(z - _plane_depth(info, X_CP))[seen]) > 5e-4


def test_rendered_from_centred_undoes_centred_from_rendered():
    info = CameraInfo(640, 480, 610.0, 605.0, 321.3, 238.9)
    back = rendered_from_centred(centred_from_rendered(info))
    np.testing.assert_allclose(back.intrinsic_matrix(), info.intrinsic_matrix(), atol=1e-12)
    assert rendered_from_centred(info).center_x() == info.center_x() + 0.5
