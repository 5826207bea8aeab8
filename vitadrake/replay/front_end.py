"""The replay front end: a session log (vitadrake.replay) played into the station's seam.

``add_replay_front_end(builder, log, robot_model)`` adds a :class:`~vitadrake.replay.LogPlayer` and returns
``(FrontEndPorts, player)``: the recorded ``robot_positions``, ``taxel_values``, color and depth images,
the recorded camera intrinsics and calibration ``X_WC``, and (given the RobotModel) the robots' mask
rendered from the recorded joints; no ground truth and no object mask (a hardware session has neither).

Two helpers are shared with the live hardware station (vitadrake.hardware.run) so that both build the
estimation half identically -- which is what makes a replay reproduce a live run exactly:
``tracked_object_model(scenario)`` (the estimator's model of the first object, from the same OBJ file
the simulated scene uses) and ``connect_initial_pose(builder, scenario, backbone)`` (the backbone's first
frame starts from the object's scenario pose ``objects[0].X_WO_initial``: on hardware, where the object
is put before the session; there is no label image to segment it from).

``scenario_from_log(log)`` is the scenario the session ran, as recorded in the log.
``object_model_fingerprint(scenario)`` (the tracked object's mesh file, the SHA-256 of its bytes and its
scale) goes into the log's metadata at record time, so that a replay can tell when the model changed
since (then it cannot reproduce the live poses).
"""

from pathlib import Path

from pydrake.common.value import AbstractValue
from pydrake.systems.primitives import ConstantValueSource

from vitadrake.front_end_ports import FrontEndPorts
from vitadrake.replay.log_player import LogPlayer
from vitadrake.replay.log_reader import SessionLog
from vitadrake.robot_mask import add_rendered_robot_mask


def scenario_from_log(log: SessionLog):
    """The Scenario recorded in ``log`` (relative paths resolve against the original scenario file when it
    still exists, else against the shipped models and diagrams)."""
    from vitadrake.scenario import ScenarioError, load_scenario

    if not log.scenario_text.strip():
        raise ValueError(f"session log {log.path}: it records no scenario (topic /vitadrake/scenario is empty)")
    try:
        scenario = load_scenario(None, None, log.scenario_text)
    except ScenarioError as error:
        raise ValueError(f"session log {log.path}: its recorded scenario does not load: {error}") from error
    source = log.metadata.get("scenario_file")
    if source and Path(source).is_file():
        scenario.source_file = source
    return scenario


def _tracked_mesh(scenario):
    """(mesh file, scale to metres) of ``scenario.objects[0]`` (descriptor or bare mesh)."""
    from vitadrake.geometry.descriptions import load_object_description
    from vitadrake.scenario import resolve_path

    obj = scenario.objects[0]
    if obj.description:
        desc = load_object_description(resolve_path(scenario, obj.description, "objects[0].description"))
        return desc.mesh_path(), desc.scale
    return resolve_path(scenario, obj.mesh, "objects[0].mesh"), obj.mesh_scale


def tracked_object_model(scenario):
    """The ObjectModel of ``scenario.objects[0]`` (descriptor or bare mesh, scaled to metres)."""
    from vitadrake.geometry.mesh_io import drake_obj_path
    from vitadrake.geometry.object_model import load_object_model

    path, scale = _tracked_mesh(scenario)
    return load_object_model(drake_obj_path(path, scale=scale))


def object_model_fingerprint(scenario) -> dict:
    """``{"mesh", "sha256", "scale"}`` of the tracked object's mesh (see the module docstring)."""
    from vitadrake.geometry.mesh_io import file_sha256

    path, scale = _tracked_mesh(scenario)
    scale = [float(v) for v in scale] if isinstance(scale, (list, tuple)) else float(scale)
    return {"mesh": str(path), "sha256": file_sha256(path), "scale": scale}


def object_model_change(log: SessionLog, scenario) -> str:
    """'' when the tracked object's mesh and scale are the ones recorded in ``log`` (or the log predates
    the record), else what changed, in words."""
    recorded = log.metadata.get("object_model")
    if not isinstance(recorded, dict):
        return ""
    now = object_model_fingerprint(scenario)
    changes = []
    if recorded.get("sha256") != now["sha256"]:
        changes.append(f"the mesh {now['mesh']} is not the one recorded (sha256 {str(recorded.get('sha256'))[:12]} "
                       f"recorded, {now['sha256'][:12]} now)")
    if recorded.get("scale") != now["scale"]:
        changes.append(f"its scale is {now['scale']}, recorded {recorded.get('scale')}")
    return "; ".join(changes)


def connect_initial_pose(builder, scenario, backbone) -> None:
    """Feeds ``objects[0].X_WO_initial`` (its mean when random) to the backbone's ``initial_pose`` input."""
    X = scenario.objects[0].X_WO_initial
    X_WO = X.GetDeterministicValue() if X.IsDeterministic() else X.Mean()
    source = builder.AddNamedSystem("initial_pose", ConstantValueSource(AbstractValue.Make(X_WO)))
    builder.Connect(source.get_output_port(), backbone.GetInputPort("initial_pose"))


def add_replay_front_end(builder, log: SessionLog, robot_model=None, robot_mask_margin_px: int = 3):
    """Adds a LogPlayer of ``log``; returns ``(FrontEndPorts, player)``. With ``robot_model`` (the
    RobotModel of the recorded joints) the ports also have the robots' mask, rendered from the recorded
    joints as the live station renders it from the measured ones (vitadrake.robot_mask)."""
    player = builder.AddSystem(LogPlayer(log))
    ports = FrontEndPorts(robot_positions=player.GetOutputPort("robot_positions"),
                          taxel_values=player.GetOutputPort("taxel_values"),
                          color_image=player.GetOutputPort("color_image"),
                          depth_image=player.GetOutputPort("depth_image"),
                          camera_info=log.camera_info, X_WC=log.X_WC)
    if robot_model is not None:
        ports.robot_mask = add_rendered_robot_mask(builder, robot_model, ports.robot_positions, log.camera_info,
                                                   log.X_WC, robot_mask_margin_px)
    return ports, player
