"""What drives the virtual devices: a simulated run of the scenario's own task, sampled like the devices.

``record_drive(scenario)`` simulates the scenario's task with the simulated station
(``vitadrake.station.build_station``: the same scene, plan, taxel model and camera as ``vitadrake
simulate``) and samples, every ``sample_period_s`` (10 ms), what each device would report:

* per arm: the six joint angles (ur_rtde's order), as the UR controller streams them;
* per hand: the six actuated joints in the hand's wire order (index, middle, ring, pinky, thumb flexor,
  thumb rotator) and its 30 FSR values (the simulated taxels' raw 12-bit counts);
* the first camera's frames at its own rate: RGB pixels and ``z16`` depth (1 mm units, 0 = no data;
  what a RealSense delivers), its intrinsics and its pose ``X_WC``; and the object's true pose per frame
  (for reference: the station never sees it).

The result (:class:`DriveRecording`) is cached as an ``.npz`` in ``cache_dir()/virtual_drive``, keyed by
the scenario's simulation-relevant text, since simulating costs seconds and is deterministic.

Playback is a zero-order hold on a shared clock: sample ``i`` is held from ``times[i]`` to
``times[i+1]``, so every value a virtual device emits is exactly one recorded sample (tests compare
them bit for bit), and before the clock starts the devices hold sample 0, after the end the last one.
:class:`VirtualClock` is that clock: a wall-clock epoch in a small file, so that the arm controllers
(separate processes), the hands and the camera all play the same instant of the task.
:class:`SampledArmTrajectory` is the picklable ``joint_trajectory`` a ``VirtualUrProcess`` takes.
"""

import dataclasses
import hashlib
import os
import time
from pathlib import Path

import numpy as np

DEPTH_SCALE_M = 0.001          # a D400's z16 unit
# Bump when the recording's content changes (invalidates the cache); 2: FSR counts by PSYONIC's conversion;
# 3: intrinsics with pixel centres at integers (vitadrake.geometry.pinhole), as a RealSense reports them.
FORMAT = 3


class VirtualClock:
    """Seconds since the task started, shared by processes through ``path`` (the epoch, time.time()).
    ``elapsed()`` is 0 until :meth:`start` writes the epoch. Picklable (a path and a cached epoch)."""

    def __init__(self, path):
        self.path = str(path)
        self._epoch = None

    def start(self, epoch: float | None = None) -> float:
        epoch = time.time() if epoch is None else float(epoch)
        tmp = f"{self.path}.tmp-{os.getpid()}"
        with open(tmp, "w") as f:
            f.write(repr(epoch))
        os.replace(tmp, self.path)  # readers see the whole number or nothing
        self._epoch = epoch
        return epoch

    def elapsed(self) -> float:
        if self._epoch is None:
            try:
                with open(self.path) as f:
                    self._epoch = float(f.read())
            except (FileNotFoundError, ValueError):
                return 0.0
        return max(0.0, time.time() - self._epoch)


def sample_index(times: np.ndarray, t: float) -> int:
    """The zero-order-hold sample at ``t``: the last with ``times[i] <= t`` (0 before the first)."""
    return max(0, int(np.searchsorted(times, t, side="right")) - 1)


@dataclasses.dataclass
class DriveRecording:
    """A sampled simulated task (see the module docstring). Arrays per robot name."""

    times: np.ndarray                        # (N,) s
    arm_q: dict[str, np.ndarray]             # (N, 6) rad, ur_rtde order
    hand_q: dict[str, np.ndarray]            # (N, 6) rad, wire order
    fsr: dict[str, np.ndarray]               # (N, 30) int counts
    frame_times: np.ndarray                  # (M,) s
    color: np.ndarray                        # (M, H, W, 3) uint8 RGB
    depth: np.ndarray                        # (M, H, W) uint16, DEPTH_SCALE_M per unit
    X_WO_true: np.ndarray                    # (M, 4, 4) the object's pose at each frame (reference only)
    intrinsics: np.ndarray                   # (6,) width, height, fx, fy, ppx, ppy
    fps: float
    X_WC: np.ndarray                         # (4, 4)
    depth_scale_m: float = DEPTH_SCALE_M

    @property
    def duration_s(self) -> float:
        return float(self.times[-1])

    def save(self, path) -> None:
        arrays = {"times": self.times, "frame_times": self.frame_times, "color": self.color, "depth": self.depth,
                  "X_WO_true": self.X_WO_true, "intrinsics": self.intrinsics, "fps": np.array(self.fps),
                  "X_WC": self.X_WC, "depth_scale_m": np.array(self.depth_scale_m)}
        for name in self.arm_q:
            arrays[f"arm_q/{name}"] = self.arm_q[name]
        for name in self.hand_q:
            arrays[f"hand_q/{name}"] = self.hand_q[name]
            arrays[f"fsr/{name}"] = self.fsr[name]
        tmp = Path(f"{path}.tmp-{os.getpid()}.npz")
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path) -> "DriveRecording":
        with np.load(path) as z:
            d = {k: z[k] for k in z.files}
        per = {kind: {k.split("/", 1)[1]: v for k, v in d.items() if k.startswith(kind + "/")}
               for kind in ("arm_q", "hand_q", "fsr")}
        return cls(d["times"], per["arm_q"], per["hand_q"], per["fsr"], d["frame_times"], d["color"], d["depth"],
                   d["X_WO_true"], d["intrinsics"], float(d["fps"]), d["X_WC"], float(d["depth_scale_m"]))


@dataclasses.dataclass
class SampledArmTrajectory:
    """``joint_trajectory`` of a virtual UR: the recorded arm samples of one robot, zero-order hold on a
    :class:`VirtualClock` (the controller's own time argument is ignored: the clock is shared).
    Loads its samples from the drive file lazily, so the pickle handed to the process stays small."""

    drive_file: str
    robot: str
    clock: VirtualClock
    _times: np.ndarray | None = None
    _q: np.ndarray | None = None

    def _load(self):
        if self._q is None:
            with np.load(self.drive_file) as z:
                self._times, self._q = z["times"], z[f"arm_q/{self.robot}"]

    def __call__(self, t: float):
        self._load()
        return self._q[sample_index(self._times, self.clock.elapsed())].tolist()

    def velocity(self, t: float):
        """The slope to the next sample (0 at the end): what the arm is doing over this sample."""
        self._load()
        i = sample_index(self._times, self.clock.elapsed())
        if i + 1 >= len(self._times):
            return [0.0] * self._q.shape[1]
        return ((self._q[i + 1] - self._q[i]) / (self._times[i + 1] - self._times[i])).tolist()


def _simulated(scenario):
    """The part of ``scenario`` the drive simulates: without its devices and its backbone, which do not
    change what the robots, taxels and camera do (so sessions that differ only there share one drive)."""
    import copy

    from vitadrake.hardware.config import HardwareConfig
    from vitadrake.scenario import BackboneConfig

    sim = copy.deepcopy(scenario)
    sim.source_file = scenario.source_file
    sim.hardware = HardwareConfig()
    sim.backbone = BackboneConfig()
    sim.meshcat = False
    return sim


def _simulation_key(scenario, sample_period_s: float) -> str:
    from pydrake.common.yaml import yaml_dump_typed

    sim = _simulated(scenario)
    text = yaml_dump_typed(sim) + f"\nsample_period_s: {sample_period_s!r}\nformat: {FORMAT}\n"
    text += f"source: {scenario.source_file}\n"  # relative paths resolve against it
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def drive_cache_path(scenario, sample_period_s: float = 0.01) -> Path:
    from vitadrake.paths import cache_dir

    folder = cache_dir() / "virtual_drive"
    folder.mkdir(parents=True, exist_ok=True)
    return folder / f"{_simulation_key(scenario, sample_period_s)}.npz"


def depth_to_z16(depth_m: np.ndarray, scale_m: float = DEPTH_SCALE_M) -> np.ndarray:
    """Metres as ``z16`` units (rounded; non-finite, non-positive or out-of-range depth = 0, no data)."""
    d = np.asarray(depth_m, dtype=np.float64)
    units = np.where(np.isfinite(d) & (d > 0), np.round(d / scale_m), 0.0)
    units[units > 65535] = 0
    return units.astype(np.uint16)


def record_drive(scenario, sample_period_s: float = 0.01, use_cache: bool = True, progress: bool = False) -> tuple:
    """(DriveRecording, path of its .npz) for ``scenario``'s task (see the module docstring)."""
    path = drive_cache_path(scenario, sample_period_s)
    if use_cache and path.is_file():
        return DriveRecording.load(path), path
    from pydrake.systems.analysis import Simulator

    from vitadrake.station import build_station

    if not scenario.cameras:
        raise ValueError("scenario field 'cameras': the virtual camera plays the simulated first camera; "
                         "the scenario has none")
    station = build_station(_simulated(scenario))
    simulator = Simulator(station.diagram)
    context = simulator.get_mutable_context()
    station.initialize_context(context)
    simulator.Initialize()
    ports, robot_model = station.front_end.ports, station.robot_model
    plant = robot_model.plant

    def value(port):
        return port.Eval(port.get_system().GetMyContextFromRoot(context))

    arm_idx, hand_idx = {}, {}
    for k, robot in enumerate(scenario.robots):
        spec = robot_model.specs[k]
        if spec.arm is not None:
            arm_idx[robot.name] = [plant.GetJointByName(j, robot_model.arm_instances[k]).position_start()
                                   for j in spec.arm.joints]
        hand_idx[robot.name] = [plant.GetJointByName(j, robot_model.hand_instances[k]).position_start()
                                for j in spec.hand.actuated_joints]
    fps = float(scenario.cameras[0].fps)
    n = round(scenario.duration_s / sample_period_s) + 1
    times = np.arange(n) * sample_period_s
    arm_q = {r: np.zeros((n, 6)) for r in arm_idx}
    hand_q = {r: np.zeros((n, 6)) for r in hand_idx}
    fsr = {r: np.zeros((n, 30), dtype=np.int64) for r in hand_idx}
    frame_times, colors, depths, truths = [], [], [], []
    last_frame = -1
    started = time.perf_counter()
    for i, t in enumerate(times):
        if t > 0:
            simulator.AdvanceTo(float(t))
        q = np.asarray(value(ports.robot_positions))
        taxels = np.asarray(value(ports.taxel_values))
        for r, idx in arm_idx.items():
            arm_q[r][i] = q[idx]
        for k, (r, idx) in enumerate(hand_idx.items()):
            hand_q[r][i] = q[idx]
            fsr[r][i] = np.clip(np.round(taxels[30 * k:30 * k + 30]), 0, 4095).astype(np.int64)
        frame = int(np.floor(t * fps + 1e-6))   # the camera's latest sample time is frame / fps
        if frame != last_frame and t > 0:
            last_frame = frame
            frame_times.append(frame / fps)
            colors.append(np.array(value(ports.color_image).data[:, :, :3]))
            depths.append(depth_to_z16(np.array(value(ports.depth_image).data[:, :, 0])))
            truths.append(value(ports.X_WO_true).GetAsMatrix4())
        if progress and i % 50 == 0:
            print(f"\rsimulating the virtual devices' task: {t:5.2f}/{times[-1]:.2f} s "
                  f"({time.perf_counter() - started:.0f} s)", end="", flush=True)
    if progress:
        print()
    info = ports.camera_info
    intrinsics = np.array([info.width(), info.height(), info.focal_x(), info.focal_y(), info.center_x(),
                           info.center_y()], dtype=float)
    drive = DriveRecording(times, arm_q, hand_q, fsr, np.array(frame_times), np.stack(colors), np.stack(depths),
                           np.stack(truths), intrinsics, fps, ports.X_WC.GetAsMatrix4())
    drive.save(path)
    return drive, path
