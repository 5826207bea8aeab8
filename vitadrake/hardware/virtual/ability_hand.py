"""A virtual PSYONIC Ability Hand on a pseudo-terminal, speaking the UART protocol of
:mod:`vitadrake.hardware.ability_hand_protocol`.

The hand opens a pty pair (``os.openpty()``, slave in raw mode via ``tty.setraw``) and serves it from a
background thread; a client opens :attr:`VirtualAbilityHand.port_path` like the real serial device
(``serial.Serial(port_path, 460800)``).  Behaviour:

* every valid motion or read-only command (address 0x50, a known header, the length its header needs --
  15 bytes, or 3 for read-only ones --, good checksum) gets one reply of the variant its header asks
  for (header echoed), which is how PSYONIC's own client (``ability-hand``) probes and then reads it;
* position commands set a target for the six actuated joints (index, middle, ring, pinky, thumb flexor,
  thumb rotator, rad; targets clamped to the joint limits); the joints move toward it at no more than
  ``max_speed`` rad/s.  Velocity commands move them at the commanded velocity (clamped to ``max_speed``
  and the limits).  Torque and duty commands are acknowledged but move nothing (no dynamics here).
  **Nothing moves unless the hand was built with** ``allow_motion=True``; otherwise motion commands are
  replied to as usual and counted, grips too, in :attr:`refused_motion_commands`.  Read-only commands
  never move it;
* register read / write and grip messages get no reply (the maker's client reads none) and are counted
  in :attr:`ignored_commands` by kind; grips are not modelled, so they move nothing even when allowed;
* replies carry currents in A (a stand-in: proportional to the joint's speed), velocities at the reply's
  resolution (clamped to its ~13 rad/s range) and the signed status byte ``status``;
* FSR values come from ``fsr_source(positions) -> 30 ints in 0..4095`` (default :func:`default_fsr`,
  a fixed deterministic pattern);
* API mode: the hand enters API mode on a valid message and leaves it after 300 ms without one
  (:attr:`in_api_mode`, :attr:`api_mode_exits`).  Leaving API mode drops any motion target (the joints
  hold where they are) and the hand sends nothing until the next valid message, which re-enters API mode
  and is replied to;
* an ``fsr_source`` that raises or returns invalid values costs that reply (counted in
  :attr:`reply_errors`), not the serving thread;
* bad frames (garbage, bad checksum, wrong length, ...) are counted (:attr:`bad_frames`,
  :attr:`frame_errors`) and ignored; they do not keep API mode alive.
"""

from __future__ import annotations

import argparse
import math
import os
import select
import sys
import threading
import time
import tty
from collections import Counter
from collections.abc import Callable, Sequence

from vitadrake.hardware import ability_hand_protocol as ahp

# Joint limits (rad) in wire order: fingers 0..100 deg, thumb flexor 0..100 deg, thumb rotator -100..0 deg.
_FINGER = (0.0, math.radians(100.0))
JOINT_LIMITS = (_FINGER, _FINGER, _FINGER, _FINGER, _FINGER, (-math.radians(100.0), 0.0))
DEFAULT_MAX_SPEED = 4.0  # rad/s
AMPS_PER_RAD_S = 0.05    # the stand-in current: proportional to the joint's speed
_TICK_S = 0.002


def default_fsr(positions: Sequence[float] | None = None) -> list[int]:
    """A fixed deterministic FSR pattern (independent of the joints): ``(100 + 137 * i) % 4096``, with the
    extremes 0 and 4095 at the last two sensors, so packing sees 0x7E / 0x7D-prone and edge values."""
    values = [(100 + 137 * i) % 4096 for i in range(ahp.NUM_FSR)]
    values[-2], values[-1] = 0, 4095
    return values


class VirtualAbilityHand:
    """A virtual Ability Hand served on a pty from a background thread.  Use ``start()`` / ``stop()`` or
    ``with VirtualAbilityHand(...) as hand:``."""

    def __init__(self, *, allow_motion: bool = False, max_speed: float = DEFAULT_MAX_SPEED,
                 fsr_source: Callable[[Sequence[float]], Sequence[int]] | None = None,
                 initial_positions: Sequence[float] | None = None, api_timeout: float = ahp.API_TIMEOUT_S,
                 status: int = 0):
        if not (max_speed > 0 and math.isfinite(max_speed)):
            raise ValueError(f"max_speed: must be a positive number, got {max_speed!r}")
        self.allow_motion = bool(allow_motion)
        self.max_speed = float(max_speed)
        self.fsr_source = fsr_source or default_fsr
        self.api_timeout = float(api_timeout)
        if isinstance(status, bool) or not isinstance(status, int) or not -128 <= status <= 127:
            raise ValueError(f"status: the signed collision byte must be an int in -128..127, got {status!r}")
        self.status = status
        if initial_positions is None:
            initial_positions = [0.0] * ahp.NUM_JOINTS
        initial_positions = ahp._six(initial_positions, "initial_positions")
        if not all(math.isfinite(float(p)) for p in initial_positions):   # NaN cannot be encoded: no reply ever
            raise ValueError(f"initial_positions: must be finite numbers, got {list(initial_positions)}")
        self._positions = [self._clamp(j, float(p)) for j, p in enumerate(initial_positions)]
        self._velocities = [0.0] * ahp.NUM_JOINTS
        self._target: list[float] | None = None
        self._velocity_command: list[float] | None = None
        self._lock = threading.Lock()
        self._decoder = ahp.FrameDecoder("command")
        self.in_api_mode = False
        self.api_mode_exits = 0
        self.commands_received = 0
        self.replies_sent = 0
        self.refused_motion_commands = 0
        self.ignored_commands: Counter = Counter()
        self.dropped_reply_bytes = 0
        self.reply_errors = 0
        self.last_reply_error: Exception | None = None
        self._last_valid = 0.0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._master = self._slave = None
        self.port_path: str | None = None

    # -- state -------------------------------------------------------------------------------------------

    @staticmethod
    def _clamp(j: int, q: float) -> float:
        lo, hi = JOINT_LIMITS[j]
        return min(max(q, lo), hi)

    @property
    def positions(self) -> tuple[float, ...]:
        with self._lock:
            return tuple(self._positions)

    @property
    def target(self) -> tuple[float, ...] | None:
        with self._lock:
            return None if self._target is None else tuple(self._target)

    def fsr_values(self) -> tuple[int, ...]:
        """The FSR values the hand reports now (from ``fsr_source``)."""
        return tuple(int(v) for v in self.fsr_source(self.positions))

    @property
    def bad_frames(self) -> int:
        return self._decoder.bad_frames

    @property
    def frame_errors(self):
        return dict(self._decoder.errors)

    # -- lifecycle ---------------------------------------------------------------------------------------

    def start(self) -> VirtualAbilityHand:
        if self._thread is not None:
            raise RuntimeError("start: the virtual hand is already running")
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.port_path = os.ttyname(self._slave)
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="virtual-ability-hand", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._thread = None
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self._master = self._slave = None

    def __enter__(self) -> VirtualAbilityHand:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- serving -----------------------------------------------------------------------------------------

    def _serve(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], _TICK_S)
            except (OSError, ValueError):
                break
            now = time.monotonic()
            self._step(now - last)  # integrate up to now under the old command, then take new ones
            last = now
            if ready:
                try:
                    data = os.read(self._master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:  # EIO while no client holds the slave open: keep serving
                    data = b""
                    time.sleep(_TICK_S)
                for payload in self._decoder.feed(data):
                    self._handle(payload, now)
            if self.in_api_mode and now - self._last_valid > self.api_timeout:
                with self._lock:
                    self.in_api_mode = False
                    self.api_mode_exits += 1
                    self._target = None
                    self._velocity_command = None
                    self._velocities = [0.0] * ahp.NUM_JOINTS

    def _step(self, dt: float) -> None:
        if dt <= 0:
            return
        with self._lock:
            for j in range(ahp.NUM_JOINTS):
                q = self._positions[j]
                if self._target is not None:
                    err = self._target[j] - q
                    step = max(-self.max_speed * dt, min(self.max_speed * dt, err))
                elif self._velocity_command is not None:
                    v = max(-self.max_speed, min(self.max_speed, self._velocity_command[j]))
                    step = v * dt
                else:
                    step = 0.0
                new = self._clamp(j, q + step)
                self._velocities[j] = (new - q) / dt
                self._positions[j] = new

    def _handle(self, payload: bytes, now: float) -> None:
        try:
            cmd = ahp.decode_command(payload)
        except ValueError:  # the decoder already checked; keep the thread alive regardless
            return
        self.commands_received += 1
        self._last_valid = now
        self.in_api_mode = True
        if cmd.is_motion and not self.allow_motion:
            self.refused_motion_commands += 1
        elif cmd.kind in ahp.MOTION_KINDS:
            with self._lock:
                if cmd.kind == "position":
                    self._target = [self._clamp(j, q) for j, q in enumerate(cmd.values)]
                    self._velocity_command = None
                elif cmd.kind == "velocity":
                    self._velocity_command = list(cmd.values)
                    self._target = None
                else:
                    self._target = None
                    self._velocity_command = None
        if cmd.variant is None:   # register and grip messages: no reply
            self.ignored_commands[cmd.kind] += 1
            return
        self._reply(cmd)

    def _reply(self, cmd: ahp.Command) -> None:
        with self._lock:
            positions = list(self._positions)
            vmax = ahp.REPLY_VELOCITY_MAX_RAD_S   # the reply's int16 range
            velocities = [max(-vmax, min(vmax, v)) for v in self._velocities]
        currents = [AMPS_PER_RAD_S * v for v in velocities]
        try:
            fsr = None if cmd.variant == 3 else self.fsr_source(positions)
            payload = ahp.encode_reply(cmd.header, positions, currents=currents, velocities=velocities,
                                       fsr=fsr, status=self.status)
        except Exception as exc:  # a bad fsr_source must not kill the serving thread: no reply, noted
            self.reply_errors += 1
            self.last_reply_error = exc
            return
        data = ahp.frame(payload)
        try:
            n = os.write(self._master, data)
        except (BlockingIOError, OSError):
            n = 0
        if n < len(data):
            self.dropped_reply_bytes += len(data) - n
        else:
            self.replies_sent += 1


_WIRE_NAMES = ("index", "middle", "ring", "pinky", "thumb flexor", "thumb rotator")


def _bad_argument(args) -> str:
    """Why the command line cannot be served ('' if it can): the hand class clamps positions to the
    joint limits, which on the command line would hide a typo."""
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        return f"--duration: expected a positive number of seconds, got {args.duration}"
    if not (args.max_speed > 0 and math.isfinite(args.max_speed)):
        return f"--max-speed: expected a positive number (rad/s), got {args.max_speed}"
    for name, q, (lo, hi) in zip(_WIRE_NAMES, args.initial_positions or (), JOINT_LIMITS):
        if not lo <= q <= hi:   # NaN too
            return f"--initial-positions: the {name} must be in [{lo:.4g}, {hi:.4g}] rad, got {q}"
    return ""


def main(argv: Sequence[str] | None = None) -> int:
    """Serve a virtual Ability Hand; print the pty path on the first line; serve until interrupted."""
    # The docstring's first paragraph: its first line stops mid-sentence.
    parser = argparse.ArgumentParser(prog="vitadrake virtual-hand", description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--allow-motion", action="store_true",
                        help="let position / velocity commands move the virtual joints (default: they don't)")
    parser.add_argument("--max-speed", type=float, default=DEFAULT_MAX_SPEED, help="joint speed limit, rad/s")
    parser.add_argument("--initial-positions", type=float, nargs=ahp.NUM_JOINTS, default=None,
                        metavar="RAD", help="the six actuated joints at start, rad, wire order (index, middle, "
                        "ring, pinky, thumb flexor, thumb rotator); default all 0")
    parser.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds (default: serve until interrupted)")
    args = parser.parse_args(list(argv) if argv is not None else None)
    error = _bad_argument(args)
    if error:
        print(f"vitadrake virtual-hand: {error}", file=sys.stderr)
        return 2
    try:
        hand = VirtualAbilityHand(allow_motion=args.allow_motion, max_speed=args.max_speed,
                                  initial_positions=args.initial_positions)
    except ValueError as error:
        print(f"vitadrake virtual-hand: {error}", file=sys.stderr)
        return 2
    hand.start()
    print(hand.port_path, flush=True)
    print(f"virtual Ability Hand: allow_motion={hand.allow_motion}, max_speed={hand.max_speed} rad/s, "
          f"{ahp.BAUD_RATE} baud; Ctrl-C to stop", file=sys.stderr, flush=True)
    try:
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        hand.stop()
        print(f"served {hand.commands_received} commands, {hand.replies_sent} replies, "
              f"{hand.refused_motion_commands} refused motion commands, {hand.bad_frames} bad frames",
              file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
