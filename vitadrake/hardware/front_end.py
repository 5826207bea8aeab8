"""The hardware front end: the scenario's arms, hands and camera as Drake systems behind the station's seam.

``add_hardware_front_end(builder, scenario, robot_model)`` adds, from ``scenario.hardware``
(vitadrake.hardware.config):

    per arm   UrRtdeReceiver (ur_rtde RTDEReceiveInterface, read-only) --joint_positions, status--+
    per hand  AbilityHandDriver over a ReconnectingSerial (pyserial)  --joint_positions, fsr, status--+
    camera    RealSenseCamera (pyrealsense2, or the frame source given) --color, depth, frame_number--+
                                                                                                     v
              FrameSampler: one consistent frame shortly before each estimator tick
                 -> robot_positions (RobotModel order, by joint name), taxel_values (hands in scenario
                    order), color_image, depth_image
    with a camera  robot_positions -> the robot model rendered at X_WC (vitadrake.robot_mask) -> robot_mask

and returns ``(FrontEndPorts, HardwareHandles)``. The ports are the seam ``vitadrake.station.add_estimation``
wires the backbone and the estimator behind, the same as the simulated and the replay front ends.

Motion: nothing here can move a robot unless ``hardware.allow_motion`` is true. With it false (the
default) no UrRtdeCommander is built (ur_rtde's control interface is never opened, so no script is
uploaded to a controller) and the hand drivers are built read-only (they send only read-only commands,
header 0xA0, which carry no data). With it true, a UrRtdeCommander per arm is built (it connects at once) and the hand drivers
accept position commands; their inputs (``HardwareHandles.commanders[robot].GetInputPort("q_command")``,
``drivers[robot].GetInputPort("position_command")``) are left for a scripted motion to connect; while
unconnected they send nothing.

Faults never stop the Diagram: the receivers reconnect, the serial links reopen, the camera counts
errors and dropped frames, and the sampler counts frames in which a device's reading was stale.
``HardwareHandles.status(context)`` gathers every count; ``status_line`` formats it for ``vitadrake run``.
"""

import dataclasses
import sys
import time

from vitadrake.front_end_ports import FrontEndPorts
from vitadrake.hardware import rtde_protocol
from vitadrake.hardware.ability_hand_driver import AbilityHandDriver
from vitadrake.hardware.config import validate_hardware
from vitadrake.hardware.frame_sampler import FrameSampler
from vitadrake.hardware.realsense_camera import RealSenseCamera, RealSenseFrameSource
from vitadrake.hardware.serial_link import ReconnectingSerial
from vitadrake.hardware.ur_rtde_receiver import UrRtdeReceiver
from vitadrake.robot_mask import add_rendered_robot_mask
from vitadrake.user_errors import run_all


@dataclasses.dataclass
class HardwareHandles:
    """The hardware systems ``add_hardware_front_end`` built, by robot name, and their connections."""

    receivers: dict[str, UrRtdeReceiver]
    drivers: dict[str, AbilityHandDriver]
    links: dict[str, ReconnectingSerial]
    camera: RealSenseCamera | None
    sampler: FrameSampler
    commanders: dict[str, object] = dataclasses.field(default_factory=dict)

    def status(self, context) -> dict:
        """Every device's counters now (``context``: the root Context)."""
        out = {"arms": {}, "hands": {}, "camera": None}
        for name, receiver in self.receivers.items():
            s = receiver.GetOutputPort("status").Eval(receiver.GetMyContextFromRoot(context))
            out["arms"][name] = {"host": receiver.host, "connected": s.connected, "stale": s.stale,
                                 "samples": s.samples, "late_samples": s.late_samples,
                                 "repeated_samples": s.repeated_samples, "disconnects": s.disconnects,
                                 "reconnects": s.reconnects, "connections": s.connections,
                                 "failed_attempts": s.failed_attempts,
                                 "last_error": s.last_error}
        for name, driver in self.drivers.items():
            s = driver.GetOutputPort("status").Eval(driver.GetMyContextFromRoot(context))
            link = self.links[name]
            out["hands"][name] = {"port": link.path, "connected": link.connected, "replies": s.replies,
                                  "missed_replies": s.missed_replies, "bad_frames": s.bad_frames,
                                  "frame_errors": dict(s.frame_errors), "disconnects": link.disconnects,
                                  "reconnects": link.reconnects, "last_error": link.last_error}
        if self.camera is not None:
            s = self.camera.GetOutputPort("status").Eval(self.camera.GetMyContextFromRoot(context))
            out["camera"] = {"frames": s.frames, "dropped_frames": s.dropped_frames, "errors": s.errors,
                             "unpaired_frames": s.unpaired_frames, "last_error": s.last_error}
        s = self.sampler.GetOutputPort("status").Eval(self.sampler.GetMyContextFromRoot(context))
        out["frames"] = {"latched": s.frames, "late_camera_frames": s.late_camera_frames,
                         "stale_arm_frames": dict(s.stale_arm_frames), "stale_hand_frames": dict(s.stale_hand_frames),
                         "unmeasured_arm_frames": dict(s.unmeasured_arm_frames),
                         "unmeasured_hand_frames": dict(s.unmeasured_hand_frames)}
        return out

    @staticmethod
    def events(before: dict | None, now: dict) -> list[str]:
        """One line per device that dropped or came back since ``before`` (two ``status`` results; none
        at the first status, ``before`` None), naming its address and the error: the status line's
        counters alone do not say why a device gives no data. A device that never connected does not
        get here: ``wait_for_first_samples`` stops the run before its first frame, naming it."""
        if before is None:
            return []
        lines = []
        unmeasured = "its joints are unmeasured (NaN in the log): no touch-based pose until it"
        for name, a in now["arms"].items():
            b = before["arms"][name]
            where = f"{a['host']}:{rtde_protocol.PORT}"
            if a["disconnects"] > b["disconnects"]:
                lines.append(f"arm {name}: lost {where}: {a['last_error'] or 'no data'}; {unmeasured} reconnects")
            elif a["connections"] > b["connections"]:
                lines.append(f"arm {name}: reconnected to {where}")
        for name, h in now["hands"].items():
            b = before["hands"][name]
            if h["disconnects"] > b["disconnects"]:
                lines.append(f"hand {name}: {h['port']} disconnected: {h['last_error'] or 'no reply'}; "
                             f"{unmeasured} is reopened")
            elif h["reconnects"] > b["reconnects"]:
                lines.append(f"hand {name}: {h['port']} reopened")
        return lines

    def status_line(self, context) -> str:
        """One line: frames, late/dropped camera frames, and per device its faults and reconnects."""
        s = self.status(context)
        parts = [f"frames {s['frames']['latched']}"]
        if s["camera"] is not None:
            c = s["camera"]
            parts.append(f"camera: {c['frames']} frames, {c['dropped_frames']} dropped, "
                         f"{s['frames']['late_camera_frames']} late" + (f", {c['errors']} errors" if c["errors"] else "")
                         + (f", {c['unpaired_frames']} unpaired" if c["unpaired_frames"] else ""))
        unmeasured = s["frames"]["unmeasured_arm_frames"], s["frames"]["unmeasured_hand_frames"]
        for name, a in s["arms"].items():
            parts.append(f"arm {name}: {'ok' if a['connected'] and not a['stale'] else 'STALE'} {a['samples']} samples, "
                         f"{a['late_samples']} late, {a['disconnects']} disconnects, {a['reconnects']} reconnects"
                         + (f", {unmeasured[0][name]} frames unmeasured" if unmeasured[0].get(name) else ""))
        for name, h in s["hands"].items():
            parts.append(f"hand {name}: {'ok' if h['connected'] else 'DISCONNECTED'} {h['replies']} replies, "
                         f"{h['missed_replies']} missed, {h['bad_frames']} bad frames, {h['disconnects']} disconnects, "
                         f"{h['reconnects']} reconnects"
                         + (f", {unmeasured[1][name]} frames unmeasured" if unmeasured[1].get(name) else ""))
        return " | ".join(parts)

    def wait_for_first_samples(self, context, hw, timeout_s: float, poll_s: float = 0.01) -> float:
        """Reads every arm, hand and the camera, outside the Diagram's time (their forced events, on the
        root ``context``), every ``poll_s`` until each has given a first sample -- an RTDE sample, a reply,
        a frame --, so that the frame the FrameSampler latches at initialization, the session's first, is
        a measurement and not the devices' empty defaults. Every device is read in every round, so the
        samples are fresh when the wait ends. Returns the seconds waited. A device that gives none within
        ``timeout_s`` is a TimeoutError (an OSError) naming its scenario field (``hw``: the hardware
        section the station was built from), its address and its last error.

        Nothing here moves a robot: the receivers only read, the hand drivers' forced exchange sends a
        read-only command whatever ``allow_motion`` says, and the commanders are not touched."""
        devices = [*self.receivers.values(), *self.drivers.values(), *([self.camera] if self.camera else [])]
        start = time.monotonic()
        while True:
            for device in devices:
                device.ExecuteForcedEvents(device.GetMyMutableContextFromRoot(context), publish=False)
            missing = self._without_sample(context, hw)
            waited = time.monotonic() - start
            if not missing:
                return waited
            if waited >= timeout_s:
                raise TimeoutError(f"{'; '.join(missing)}: no sample within {timeout_s:g} s of the start "
                                   "(hardware.first_sample_timeout_s); nothing was recorded")
            time.sleep(poll_s)

    def _without_sample(self, context, hw) -> list[str]:
        """One phrase per device that has given no sample yet, naming its scenario field and address."""
        s = self.status(context)
        out = []
        for i, arm in enumerate(hw.arms):
            a = s["arms"][arm.robot]
            if a["samples"] == 0:
                out.append(f"scenario field 'hardware.arms[{i}].host': arm {arm.robot} at {a['host']}:{rtde_protocol.PORT} "
                           f"({a['last_error'] or 'connected, no data'})")
        for i, hand in enumerate(hw.hands):
            h = s["hands"][hand.robot]
            if h["replies"] == 0:
                out.append(f"scenario field 'hardware.hands[{i}].serial_port': hand {hand.robot} on {h['port']} "
                           f"({h['last_error'] or 'no reply'})")
        if s["camera"] is not None and s["camera"]["frames"] == 0:
            c = s["camera"]
            field = "playback_file" if hw.camera is not None and hw.camera.playback_file else "serial_number"
            out.append(f"scenario field 'hardware.camera.{field}': the camera ({c['last_error'] or 'no frame'})")
        return out

    def close(self) -> None:
        """Releases every connection (the commanders first: they stop any motion), each even when an
        earlier one raised."""
        devices = [*self.commanders.values(), *self.receivers.values(), *self.links.values()]
        run_all(*(d.close for d in devices + ([self.camera] if self.camera is not None else [])))


def add_hardware_front_end(builder, scenario, robot_model, camera_source=None, serial_opener=None):
    """Adds the hardware front end of ``scenario`` (see the module docstring); returns
    ``(FrontEndPorts, HardwareHandles)``. ``camera_source``: a frame source for the RealSenseCamera
    (default: a RealSenseFrameSource from ``hardware.camera``); ``serial_opener(path, baud)``: opens a
    hand's port (default pyserial)."""
    hw = validate_hardware(scenario)
    period = scenario.estimator.period_s
    arms = {a.robot: a for a in hw.arms}
    hands = {h.robot: h for h in hw.hands}
    receivers, drivers, links, commanders = {}, {}, {}, {}
    camera = None
    try:
        for robot in scenario.robots:
            if robot.name in arms:
                a = arms[robot.name]
                receivers[robot.name] = builder.AddNamedSystem(
                    f"{robot.name}_ur_rtde", UrRtdeReceiver(a.host, a.frequency_hz, a.period_s, a.reconnect_interval_s))
                if hw.allow_motion:   # the one place a system that moves an arm is built
                    from vitadrake.hardware.ur_rtde_commander import UrRtdeCommander

                    try:
                        commander = UrRtdeCommander(a.host, allow_motion=True, frequency=a.frequency_hz)
                    except RuntimeError as error:   # ur_rtde's "Could not connect": the user's setting
                        raise OSError(f"scenario field 'hardware.arms[{hw.arms.index(a)}].host': the controller "
                                      f"{a.host} cannot be reached for motion: {error}") from error
                    commanders[robot.name] = builder.AddNamedSystem(f"{robot.name}_ur_commander", commander)
            h = hands[robot.name]
            index = hw.hands.index(h)
            try:
                link = ReconnectingSerial(h.serial_port, h.baud, h.reopen_interval_s, opener=serial_opener)
            except OSError as error:
                raise OSError(f"scenario field 'hardware.hands[{index}].serial_port': {error}") from error
            links[robot.name] = link
            drivers[robot.name] = builder.AddNamedSystem(
                f"{robot.name}_ability_hand", AbilityHandDriver(link, h.period_s, allow_motion=hw.allow_motion))
        camera_info = None
        if hw.camera is not None:
            c = hw.camera
            source = camera_source or RealSenseFrameSource(c.width, c.height, c.fps, c.serial_number, c.playback_file)
            try:
                camera = builder.AddNamedSystem("realsense", RealSenseCamera(source))
            except RuntimeError as error:   # no device, a recording librealsense cannot read: the user's setting
                field = "playback_file" if c.playback_file else "serial_number"
                raise OSError(f"scenario field 'hardware.camera.{field}': {error}") from error
            info = camera.stream_info
            if c.playback_file and (info.width, info.height, info.fps) != (c.width, c.height, c.fps):
                # A recording plays the streams it holds: the configured ones would silently not apply.
                print(f"scenario field 'hardware.camera': width, height and fps ({c.width} x {c.height} at {c.fps:g} Hz) "
                      f"do not apply to a playback_file; {c.playback_file} plays {info.width} x {info.height} at "
                      f"{info.fps:g} Hz", file=sys.stderr)
            camera_info = camera.camera_info
        sampler = builder.AddNamedSystem("frame_sampler", FrameSampler(robot_model, scenario.robots, period, camera_info,
                                                                          unmeasured_after_s=hw.unmeasured_after_s))
    except BaseException:
        HardwareHandles(receivers, drivers, links, camera, None, commanders).close()
        raise
    for name, receiver in receivers.items():
        builder.Connect(receiver.GetOutputPort("joint_positions"), sampler.GetInputPort(f"{name}_arm_q"))
        builder.Connect(receiver.GetOutputPort("status"), sampler.GetInputPort(f"{name}_arm_status"))
    for name, driver in drivers.items():
        builder.Connect(driver.GetOutputPort("joint_positions"), sampler.GetInputPort(f"{name}_hand_q"))
        builder.Connect(driver.GetOutputPort("fsr"), sampler.GetInputPort(f"{name}_fsr"))
        builder.Connect(driver.GetOutputPort("status"), sampler.GetInputPort(f"{name}_hand_status"))
    ports = FrontEndPorts(robot_positions=sampler.GetOutputPort("robot_positions"),
                          taxel_values=sampler.GetOutputPort("taxel_values"))
    if camera is not None:
        builder.Connect(camera.GetOutputPort("color_image"), sampler.GetInputPort("color_image"))
        builder.Connect(camera.GetOutputPort("depth_image"), sampler.GetInputPort("depth_image"))
        builder.Connect(camera.GetOutputPort("frame_number"), sampler.GetInputPort("camera_frame_number"))
        ports.color_image = sampler.GetOutputPort("color_image")
        ports.depth_image = sampler.GetOutputPort("depth_image")
        ports.camera_info = camera_info
        ports.X_WC = hw.camera.X_WC.GetDeterministicValue()
        # The robots' pixels, rendered from the measured joints (for the DepthTracker's exclude_robot).
        ports.robot_mask = add_rendered_robot_mask(builder, robot_model, ports.robot_positions, camera_info, ports.X_WC,
                                                   hw.camera.robot_mask_margin_px)
    return ports, HardwareHandles(receivers, drivers, links, camera, sampler, commanders)
