"""The virtual devices of a ``virtual: true`` scenario (``diagrams/hardware_virtual.yaml``).

``VirtualDevices(scenario)`` (a context manager) stands up, for the scenario's hardware section:

* one **virtual UR5e controller per arm** (``VirtualUrProcess``, its own process) on the arm's
  loopback ``host`` (127.0.0.2, 127.0.0.3, ...), serving RTDE, dashboard and script ports to the real
  ur_rtde client;
* one **virtual Ability Hand per hand** on a pseudo-terminal (:class:`ScriptedAbilityHand`, the UART
  protocol of ``VirtualAbilityHand``), opened by the real pyserial client through a stable symlink
  ``<workdir>/hand_<robot>`` that follows the hand across restarts (as ``/dev/serial/by-id`` does);
* the **camera**: a :class:`~vitadrake.hardware.virtual.camera.RecordedFrameSource` for
  RealSenseCamera, in the station's process (a RealSense has no network protocol to emulate).

All of them play one simulated run of the scenario's own task (vitadrake.hardware.virtual.drive:
arm joints, hand joints, FSR values, camera frames), zero-order hold on a shared
:class:`~vitadrake.hardware.virtual.drive.VirtualClock`; they hold the first sample until
:meth:`VirtualDevices.start_clock` (called by the station once it is connected) and the last after the
task ends. So the station sees a consistent scene: the camera shows the hand where the joint angles
put it, touching where the FSRs fire.

:meth:`VirtualDevices.start` returns the scenario's hardware section resolved against the devices: the
hands' ``serial_port`` are the symlinks and the camera is the simulated one (its size, rate and
calibration ``X_WC`` -- a perfect calibration -- replace the file's). The hosts are the file's.

Faults for tests and demonstrations: :meth:`stop_rtde` / :meth:`start_rtde` (an arm's RTDE server goes
away and comes back), :meth:`restart_hand` (the hand's port disappears and reappears: a disconnect and a
reconnect), :meth:`inject_hand_faults` (garbage, truncated frames and bad checksums before the hand's
next replies). The hands are built read-only (``allow_motion`` False) so that any motion command the
station sent would show in ``refused_motion_commands``.
"""

import copy
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from pydrake.common.schema import Rotation, Transform
from pydrake.math import RigidTransform

from vitadrake.hardware import ability_hand_protocol as ahp
from vitadrake.hardware.config import RealSenseConfig, validate_hardware
from vitadrake.hardware.virtual.ability_hand import JOINT_LIMITS, VirtualAbilityHand
from vitadrake.hardware.virtual.camera import RecordedFrameSource
from vitadrake.hardware.virtual.drive import (
    DriveRecording,
    SampledArmTrajectory,
    VirtualClock,
    record_drive,
    sample_index,
)
from vitadrake.hardware.virtual.ur import VirtualUrProcess
from vitadrake.user_errors import run_all

FAULT_KINDS = ("garbage", "truncated", "bad_checksum")


class ScriptedAbilityHand(VirtualAbilityHand):
    """A VirtualAbilityHand whose joints and FSR values play one robot's recorded hand samples on the
    shared clock (instead of following motion commands), and which can be told to corrupt its stream.

    It overrides VirtualAbilityHand's two hooks: ``_step`` (joint integration: here, the recorded
    sample) and ``_reply`` (here, queued faults are written just before a reply)."""

    def __init__(self, times: np.ndarray, hand_q: np.ndarray, fsr: np.ndarray, clock: VirtualClock):
        self._times, self._hand_q, self._fsr, self._clock = times, hand_q, fsr, clock
        super().__init__(allow_motion=False, fsr_source=self._recorded_fsr, initial_positions=self._sample(0))
        self._faults: list[str] = []
        self._fault_lock = threading.Lock()
        self.faults_sent = {kind: 0 for kind in FAULT_KINDS}

    def _sample(self, i: int) -> list:
        return [min(max(float(q), lo), hi) for q, (lo, hi) in zip(self._hand_q[i], JOINT_LIMITS)]

    def _index(self) -> int:
        return sample_index(self._times, self._clock.elapsed())

    def _recorded_fsr(self, positions):
        return [int(v) for v in self._fsr[self._index()]]

    def _step(self, dt: float) -> None:
        new = self._sample(self._index())
        with self._lock:
            if dt > 0:
                self._velocities = [(a - b) / dt for a, b in zip(new, self._positions)]
            self._positions = new

    def inject(self, kinds) -> None:
        """Queue faults (each of ``FAULT_KINDS``), one written before each of the next replies."""
        for kind in kinds:
            if kind not in FAULT_KINDS:
                raise ValueError(f"inject: fault kind must be one of {FAULT_KINDS}, got {kind!r}")
        with self._fault_lock:
            self._faults.extend(kinds)

    def _fault_bytes(self, kind: str, cmd) -> bytes:
        payload = ahp.encode_reply(cmd.header, self.positions, currents=[0] * ahp.NUM_JOINTS,
                                   velocities=[0.0] * ahp.NUM_JOINTS, fsr=self._recorded_fsr(None), status=0)
        if kind == "garbage":
            return bytes([0x13, 0x37, 0xAA, 0x55, 0x00, 0xFF] * 5) + b"\x7e"
        if kind == "truncated":
            return ahp.frame(payload)[: len(payload) // 2]   # cut mid-frame; the next frame's 0x7E ends it
        bad = bytearray(payload)
        bad[-1] = (bad[-1] + 1) & 0xFF
        return ahp.frame(bytes(bad))

    def _reply(self, cmd) -> None:
        with self._fault_lock:
            kind = self._faults.pop(0) if self._faults else None
        if kind is not None and cmd.variant != 3:
            try:
                os.write(self._master, self._fault_bytes(kind, cmd))
                self.faults_sent[kind] += 1
            except OSError:
                pass
        super()._reply(cmd)


class VirtualDevices:
    """The virtual devices of ``scenario`` (see the module docstring). ``drive``: a recording to play
    (default: ``record_drive(scenario)``, cached); ``drive_file``: its .npz (the arm processes read it)."""

    def __init__(self, scenario, drive: DriveRecording | None = None, drive_file: str | None = None,
                 workdir: str | None = None, progress: bool = False):
        validate_hardware(scenario)
        self.scenario = scenario
        if drive is None or drive_file is None:
            drive, drive_file = record_drive(scenario, progress=progress)
        self.drive, self.drive_file = drive, str(drive_file)
        self._own_workdir = workdir is None
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="vitadrake-virtual-"))
        self.clock = VirtualClock(self.workdir / "clock")
        self.arms: dict[str, VirtualUrProcess] = {}
        self.hands: dict[str, ScriptedAbilityHand] = {}
        self.hand_links: dict[str, str] = {}
        self.camera_source: RecordedFrameSource | None = None
        self.hardware = None

    # -- lifecycle ---------------------------------------------------------------------------------------
    def start(self):
        """Starts every device; returns the resolved hardware section (see the module docstring)."""
        hw = copy.deepcopy(self.scenario.hardware)
        try:
            for i, arm in enumerate(hw.arms):
                if arm.robot not in self.drive.arm_q:
                    raise ValueError(f"scenario field 'hardware.arms': robot {arm.robot!r} has no arm in the drive")
                trajectory = SampledArmTrajectory(self.drive_file, arm.robot, self.clock)
                process = VirtualUrProcess(host=arm.host, joint_trajectory=trajectory)
                self.arms[arm.robot] = process   # closed below if it fails to start
                try:
                    process.start()
                except RuntimeError as error:   # its ports are taken (another run on that address): the setting's
                    raise OSError(f"scenario field 'hardware.arms[{i}].host': {error}") from error
            for hand in hw.hands:
                virtual = ScriptedAbilityHand(self.drive.times, self.drive.hand_q[hand.robot], self.drive.fsr[hand.robot],
                                              self.clock).start()
                self.hands[hand.robot] = virtual
                link = str(self.workdir / f"hand_{hand.robot}")
                self._point(link, virtual.port_path)
                self.hand_links[hand.robot] = link
                hand.serial_port = link
        except BaseException:
            self.close()
            raise
        self.camera_source = RecordedFrameSource(self.drive, self.clock)
        w, h = int(self.drive.intrinsics[0]), int(self.drive.intrinsics[1])
        X_WC = RigidTransform(self.drive.X_WC)
        hw.camera = RealSenseConfig(width=w, height=h, fps=self.drive.fps,
                                    X_WC=Transform(translation=X_WC.translation(), rotation=Rotation(X_WC.rotation())))
        self.hardware = hw
        return hw

    @staticmethod
    def _point(link: str, target: str) -> None:
        tmp = f"{link}.tmp"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(target, tmp)
        os.replace(tmp, link)   # atomic: a reader sees the old or the new target

    def start_clock(self) -> float:
        """t = 0 of the task for every device."""
        return self.clock.start()

    def close(self) -> None:
        """Stops every device and removes the temporary folder, each step even when an earlier one raised
        (a second Ctrl-C during a shutdown)."""
        arms, hands = list(self.arms.values()), list(self.hands.values())
        self.arms, self.hands = {}, {}
        steps = [ur.close for ur in arms] + [hand.stop for hand in hands]
        if self._own_workdir:
            steps.append(lambda: shutil.rmtree(self.workdir, ignore_errors=True))
        run_all(*steps)

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()

    # -- faults ------------------------------------------------------------------------------------------
    def stop_rtde(self, robot: str) -> None:
        self.arms[robot].stop_rtde()

    def start_rtde(self, robot: str) -> None:
        self.arms[robot].start_rtde()

    def restart_hand(self, robot: str, down_s: float = 0.0) -> str:
        """Closes the hand's pty (its clients see the device vanish), waits ``down_s``, serves a new one
        behind the same symlink; returns the new pty's path."""
        hand = self.hands[robot]
        hand.stop()
        if down_s > 0:
            time.sleep(down_s)
        hand.start()
        self._point(self.hand_links[robot], hand.port_path)
        return hand.port_path

    def inject_hand_faults(self, robot: str, kinds) -> None:
        self.hands[robot].inject(kinds)

    def ur_state(self, robot: str) -> dict:
        return self.arms[robot].state()
