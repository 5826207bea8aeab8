"""The scenario's ``hardware`` section: which devices the hardware station talks to, as plain dataclasses.

Loaded by ``pydrake.common.yaml.yaml_load_typed`` as part of the Scenario (so a misspelt field is an
error naming it). (No ``from __future__ import annotations`` here: yaml_load_typed needs real type
objects, not strings.) Example::

    hardware:
      arms:
        - {robot: right, host: 192.168.1.10, frequency_hz: 500}
        - {robot: left, host: 192.168.1.11}
      hands:
        - {robot: right, serial_port: /dev/serial/by-id/usb-PSYONIC-right, baud: 460800}
        - {robot: left, serial_port: /dev/serial/by-id/usb-PSYONIC-left}
      camera:
        serial_number: "123456789012"     # or playback_file: session.bag
        width: 640
        height: 480
        fps: 30
        X_WC: {translation: [0.95, -0.15, 0.45], rotation: !Rpy {deg: [-121.55, 0.0, 52.13]}}
      allow_motion: false
      virtual: false

Arms and hands name the scenario robot (``robots[i].name``) they belong to. ``allow_motion`` is the one
switch that lets the station build anything that can move a robot (the UR commanders, position commands
to the hands); it is false unless the scenario says otherwise. ``virtual`` starts virtual devices
(vitadrake.hardware.virtual.devices) in place of the real ones, driven by a simulation of the scenario's
own task, and points the station at them.
"""

import dataclasses
import math
from pathlib import Path
from typing import List, Optional

from pydrake.common.schema import Transform


@dataclasses.dataclass
class UrArmConfig:
    """One UR arm's controller, read over RTDE (ur_rtde's RTDEReceiveInterface).

    robot: the scenario robot (``robots[i].name``) whose arm this is.
    host: the controller's IP address or host name (RTDE port 30004, dashboard 29999).
    frequency_hz: the RTDE output frequency asked of the controller, Hz (at most 500 for e-Series).
    period_s: how often the station copies the latest sample into the Diagram, s.
    reconnect_interval_s: at most one reconnection attempt per this interval after the link drops, s.
    """

    robot: str = ""
    host: str = ""
    frequency_hz: float = 500.0
    period_s: float = 0.01
    reconnect_interval_s: float = 1.0


@dataclasses.dataclass
class AbilityHandConfig:
    """One PSYONIC Ability Hand on a serial port (UART protocol, vitadrake.hardware.ability_hand_protocol).

    robot: the scenario robot whose hand this is.
    serial_port: the device path; prefer a stable one (``/dev/serial/by-id/...``): after a disconnect
        the station reopens the same path.
    baud: the UART rate (the hand's is 460800).
    period_s: one command/reply exchange per period, s (must be below the hand's 300 ms API timeout).
    reopen_interval_s: after a disconnect, at most one attempt to reopen the port per this interval, s.
    """

    robot: str = ""
    serial_port: str = ""
    baud: int = 460800
    period_s: float = 0.01
    reopen_interval_s: float = 0.5


@dataclasses.dataclass
class RealSenseConfig:
    """The Intel RealSense camera the backbone sees (vitadrake.hardware.realsense_camera).

    serial_number: the device to open ("" = the first one found). Ignored with ``playback_file``.
    playback_file: a recording to play instead of a live device ("" = live): a ``.bag`` (ROS1), or a
        ``.db3`` (ROS2) where the installed librealsense plays those; played once, in real time.
    width, height: the color and (aligned) depth resolution, pixels (a live device; a recording plays
        the size it holds, and ``vitadrake run`` says so when these differ).
    fps: the stream rate, Hz (likewise: a recording plays at its own rate).
    X_WC: the calibrated pose of the color camera's optical frame C (+z forward, +x right, +y down) in
        the world W (m).
    robot_mask_margin_px: how far the robots' mask (their model rendered at the measured joints from
        X_WC, for the DepthTracker's ``exclude_robot``) is grown around the model's pixels, to cover the
        calibration's and the model's error (pixels, >= 0).
    """

    serial_number: str = ""
    playback_file: str = ""
    width: int = 640
    height: int = 480
    fps: float = 30.0
    X_WC: Transform = dataclasses.field(default_factory=Transform)
    robot_mask_margin_px: int = 3


@dataclasses.dataclass
class SessionLogConfig:
    """Recording of every input of a ``vitadrake run`` (vitadrake.replay).

    enabled: record ``session.mcap`` in the output folder.
    chunk_size_bytes: a chunk ends when it holds this much (and at least every ``flush_interval_s``).
    flush_interval_s: the longest a frame waits in memory before it reaches the file, s (what an
        interrupted or killed run can lose at most).
    fsync: also force each chunk to the disk (survives a power cut, not only a crash).
    compression: "zstd", "lz4" or "none".
    """

    enabled: bool = True
    chunk_size_bytes: int = 4 * 2**20
    flush_interval_s: float = 1.0
    fsync: bool = False
    compression: str = "zstd"


@dataclasses.dataclass
class HardwareConfig:
    """The devices of the hardware station (``vitadrake run``).

    arms: one entry per scenario robot that has an arm.
    hands: one entry per scenario robot (every robot has a hand).
    camera: the RealSense the backbone sees (None: no camera; only a backbone without images works).
    allow_motion: build the systems that can move a robot (false: only read-only traffic is sent).
    virtual: start virtual devices driven by a simulation of the scenario's task and run against
        them (hosts must then be loopback addresses, one per arm; serial ports and the camera are
        the virtual ones).
    status_period_s: how often ``vitadrake run`` prints the devices' status line, s.
    first_sample_timeout_s: before its first frame the station reads every device until each has given
        a sample (an arm's RTDE sample, a hand's reply, a camera frame), so that the first frame is a
        measurement; a device that gives none within this time is an error naming it, before anything
        is recorded, s.
    unmeasured_after_s: an arm or hand whose last sample is older than this (or that has given none)
        has no measured joint angles: its joints (and a hand's FSR values) are NaN in the frame, not
        its last reading (vitadrake.hardware.frame_sampler); a shorter outage holds the last reading, s
        (positive, and longer than every arm's and hand's ``period_s``).
    log: the session recording.
    meshcat_host: the address Meshcat binds to when the scenario asks for Meshcat ("localhost"
        unless the scenario asks otherwise).
    """

    arms: List[UrArmConfig] = dataclasses.field(default_factory=list)
    hands: List[AbilityHandConfig] = dataclasses.field(default_factory=list)
    camera: Optional[RealSenseConfig] = None
    allow_motion: bool = False
    virtual: bool = False
    status_period_s: float = 1.0
    first_sample_timeout_s: float = 10.0
    unmeasured_after_s: float = 0.5
    log: SessionLogConfig = dataclasses.field(default_factory=SessionLogConfig)
    meshcat_host: str = "localhost"


# The fastest status line `vitadrake run` prints: faster is a flood of lines, not information.
MIN_STATUS_PERIOD_S = 0.1


def _positive(field: str, value, unit: str = "s") -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (value > 0 and math.isfinite(value)):
        raise ValueError(f"scenario field '{field}': expected a positive number ({unit}), got {value!r}")


def validate_hardware(scenario) -> HardwareConfig:
    """Checks the hardware section against the scenario's robots: every robot with an arm has exactly
    one arm entry, every robot exactly one hand entry, no entry names an unknown robot, hosts and ports
    are given, rates and intervals are positive numbers, a recording to play back exists. Returns the
    section; raises ValueError naming the field (before any device is started)."""
    hw: HardwareConfig = scenario.hardware
    if not isinstance(hw, HardwareConfig):
        raise ValueError(f"scenario field 'hardware': expected a mapping of the hardware section (arms, hands, "
                         f"camera, ...), got {hw!r}")
    names = [r.name for r in scenario.robots]
    for kind, entries in (("arms", hw.arms), ("hands", hw.hands)):
        seen = set()
        for i, entry in enumerate(entries):
            field = f"hardware.{kind}[{i}]"
            if entry.robot not in names:
                raise ValueError(f"scenario field '{field}.robot': {entry.robot!r} is not a robot of the scenario "
                                 f"(robots: {names})")
            if entry.robot in seen:
                raise ValueError(f"scenario field '{field}.robot': robot {entry.robot!r} has two {kind} entries")
            seen.add(entry.robot)
            _positive(f"{field}.period_s", entry.period_s)
            interval = "reconnect_interval_s" if kind == "arms" else "reopen_interval_s"
            _positive(f"{field}.{interval}", getattr(entry, interval))
        for i, robot in enumerate(scenario.robots):
            if kind == "arms" and not robot.arm:
                if robot.name in seen:
                    raise ValueError(f"scenario field 'hardware.arms': robot {robot.name!r} has no arm "
                                     f"(robots[{i}].arm is empty) but an arm entry")
                continue
            if robot.name not in seen:
                raise ValueError(f"scenario field 'hardware.{kind}': robot {robot.name!r} (robots[{i}]) has no entry; "
                                 f"add {{robot: {robot.name}, ...}}")
    for i, arm in enumerate(hw.arms):
        if not arm.host:
            raise ValueError(f"scenario field 'hardware.arms[{i}].host': no controller address given")
        if not 0 < arm.frequency_hz <= 500:
            raise ValueError(f"scenario field 'hardware.arms[{i}].frequency_hz': must be in (0, 500] Hz, got "
                             f"{arm.frequency_hz}")
    for i, hand in enumerate(hw.hands):
        if not hand.serial_port and not hw.virtual:
            raise ValueError(f"scenario field 'hardware.hands[{i}].serial_port': no serial device given")
        if not 0 < hand.period_s < 0.3:
            raise ValueError(f"scenario field 'hardware.hands[{i}].period_s': must be in (0, 0.3) s (the hand "
                             f"leaves API mode after 300 ms without a message), got {hand.period_s}")
        if hand.baud <= 0:
            raise ValueError(f"scenario field 'hardware.hands[{i}].baud': must be positive, got {hand.baud}")
    if hw.camera is not None:
        c = hw.camera
        if c.width <= 0 or c.height <= 0:
            raise ValueError(f"scenario field 'hardware.camera': width and height must be positive, got "
                             f"{c.width} x {c.height}")
        _positive("hardware.camera.fps", c.fps, "Hz")
        if c.playback_file and not hw.virtual and not Path(c.playback_file).is_file():
            raise ValueError(f"scenario field 'hardware.camera.playback_file': {c.playback_file!r} is not a file "
                             "(expected a .bag or .db3 RealSense recording)")
        if not c.X_WC.IsDeterministic():
            raise ValueError("scenario field 'hardware.camera.X_WC': the calibration must be a fixed pose")
        if not 0 <= c.robot_mask_margin_px <= 50:
            raise ValueError(f"scenario field 'hardware.camera.robot_mask_margin_px': expected a number of pixels "
                             f"from 0 to 50, got {c.robot_mask_margin_px}")
    if not (hw.status_period_s >= MIN_STATUS_PERIOD_S and math.isfinite(hw.status_period_s)):
        raise ValueError(f"scenario field 'hardware.status_period_s': expected at least {MIN_STATUS_PERIOD_S} s "
                         f"(one status line per period), got {hw.status_period_s}")
    _positive("hardware.first_sample_timeout_s", hw.first_sample_timeout_s)
    _positive("hardware.unmeasured_after_s", hw.unmeasured_after_s)
    periods = [(f"hardware.{kind}[{i}].period_s", e.period_s) for kind, entries in (("arms", hw.arms), ("hands", hw.hands))
               for i, e in enumerate(entries)]
    for field, period in periods:
        if not hw.unmeasured_after_s > period:
            raise ValueError(f"scenario field 'hardware.unmeasured_after_s': must be longer than every device's period "
                             f"(else a device reads as unmeasured between its samples); {field} is {period} s, got "
                             f"{hw.unmeasured_after_s}")
    if isinstance(hw.log.chunk_size_bytes, bool) or not hw.log.chunk_size_bytes > 0:
        raise ValueError(f"scenario field 'hardware.log.chunk_size_bytes': expected a positive number of bytes, "
                         f"got {hw.log.chunk_size_bytes}")
    _positive("hardware.log.flush_interval_s", hw.log.flush_interval_s)
    if hw.log.compression not in ("zstd", "lz4", "none"):
        raise ValueError(f"scenario field 'hardware.log.compression': one of zstd, lz4, none; got "
                         f"{hw.log.compression!r}")
    if hw.virtual:
        for i, arm in enumerate(hw.arms):
            if not arm.host.startswith("127."):
                raise ValueError(f"scenario field 'hardware.arms[{i}].host': a virtual arm serves on a loopback "
                                 f"address (127.0.0.2, ...), got {arm.host!r}")
        hosts = [a.host for a in hw.arms]
        if len(set(hosts)) != len(hosts):
            raise ValueError(f"scenario field 'hardware.arms': virtual arms need one loopback address each, got {hosts}")
    return hw
