"""The Ability Hand protocol against PSYONIC's own Python client (``ability-hand`` 0.2.2, ``ah_wrapper``),
both ways:

(a) the maker's ``AHSerialClient`` connects to ``vitadrake virtual-hand`` and reads its positions and FSR,
    in every reply mode; its ``set_position`` moves the virtual hand only under ``--allow-motion``;
(b) messages built by the maker's ``ah_api`` decode with the project's codec to the same values;
(c) replies encoded by the project parse with the maker's ``ah_parser`` to the same values.

The maker's modules write ``config.py`` (and the client ``ability_hand.log``) into the working directory
when imported, and the client calls ``exit(1)`` when no hand answers, so each use runs in a subprocess
whose working directory is a fresh ``tmp_path``; every wait is bounded.
"""

import contextlib
import json
import math
import os
import select
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import sigint_default
from vitadrake.hardware import ability_hand_protocol as ahp
from vitadrake.hardware.virtual.ability_hand import default_fsr

INITIAL = (0.2, 0.4, 0.6, 0.8, 0.3, -0.5)      # rad, wire order
DEG_PER_COUNT = 150 / 32767
RESULT = "RESULT "


def run_maker(tmp_path, script: str, payload, timeout_s: float = 60.0) -> dict:
    """Runs ``script`` (which reads ``ARGS`` and prints ``RESULT <json>``) with the maker's package in a
    subprocess in ``tmp_path``; returns the JSON."""
    code = "import json, sys\nARGS = json.loads(sys.argv[1])\n" + script
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(payload)], cwd=tmp_path, capture_output=True,
                          text=True, timeout=timeout_s)
    assert proc.returncode == 0, f"the maker's client failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    lines = [line for line in proc.stdout.splitlines() if line.startswith(RESULT)]
    assert lines, f"no result from the maker's client:\n{proc.stdout}\n{proc.stderr}"
    assert (tmp_path / "config.py").is_file()   # it wrote there, not into the repository
    return json.loads(lines[-1][len(RESULT):])


@contextlib.contextmanager
def virtual_hand_command(*args, timeout_s: float = 30.0):
    """``vitadrake virtual-hand ARGS`` in a subprocess; yields (pty path, process). On exit it is
    interrupted (Ctrl-C) and its stderr summary is in ``process.summary``."""
    proc = subprocess.Popen([sys.executable, "-m", "vitadrake.cli", "virtual-hand", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=sigint_default)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
        assert ready, f"vitadrake virtual-hand printed no port within {timeout_s} s"
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/"), f"vitadrake virtual-hand's first line is not a device: {path!r}"
        yield path, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate(timeout=10)
        proc.summary = err


CLIENT = """
import time
from ah_wrapper import AHSerialClient, Hand
client = AHSerialClient(port=ARGS["port"], baud_rate=460800, reply_mode=ARGS["reply_mode"], auto_start_threads=False)
client.hand = Hand(addr=0x50, fsr_offset=False)   # the raw conversion: no tare by the first reading
if ARGS["target"] is not None:
    client.set_position(ARGS["target"])
client.start_threads()
deadline = time.monotonic() + ARGS["wait_s"]
while time.monotonic() < deadline:
    p = client.hand.get_position()
    if p is not None and client.n_reads > 20 and (ARGS["reply_mode"] == 2 or client.hand.get_fsr() is not None):
        if ARGS["target"] is None or max(abs(a - b) for a, b in zip(p, ARGS["target"])) < 0.05:
            break
    time.sleep(0.01)
time.sleep(ARGS["hold_s"])
h = client.hand
out = {"position": h.get_position(), "fsr": h.get_fsr(), "current": h.get_current(), "velocity": h.get_velocity(),
       "hot_cold": h.get_hot_cold(), "reads": client.n_reads - 1}
client.close()
print("RESULT " + json.dumps(out), flush=True)
"""


def client_reads(tmp_path, port, reply_mode, target=None, wait_s=5.0, hold_s=0.0):
    return run_maker(tmp_path, CLIENT, {"port": port, "reply_mode": reply_mode, "target": target, "wait_s": wait_s,
                                        "hold_s": hold_s})


def wire_degrees(rad):
    return [ahp.rad_to_counts(q) * DEG_PER_COUNT for q in rad]


# -- (a) the maker's client against vitadrake virtual-hand -----------------------------------------------------


@pytest.mark.parametrize("reply_mode", [0, 1, 2])
def test_the_makers_client_connects_and_reads_the_virtual_hand(tmp_path, reply_mode):
    initial = [str(q) for q in INITIAL]
    with virtual_hand_command("--initial-positions", *initial) as (port, proc):
        out = client_reads(tmp_path, port, reply_mode)
    assert (tmp_path / "ability_hand.log").is_file()
    assert out["reads"] >= 20
    # positions in degrees, exactly the counts the hand sent
    assert out["position"] == pytest.approx(wire_degrees(INITIAL), abs=1e-9)
    if reply_mode in (0, 1):    # variants 1, 2: FSR, as forces by the maker's conversion
        np.testing.assert_allclose(out["fsr"], ahp.fsr_force_n(np.array(default_fsr())), rtol=1e-12, atol=0)
        assert out["fsr"][-2] == 0 and out["fsr"][-1] == pytest.approx(6.958, abs=1e-3)
    else:                       # variant 3: no FSR
        assert out["fsr"] is None
    assert (out["current"] is None) == (reply_mode == 1)
    assert (out["velocity"] is None) == (reply_mode == 0)
    for key in ("current", "velocity"):
        if out[key] is not None:
            assert out[key] == [0.0] * 6   # at rest
    assert out["hot_cold"] == 0
    # its writes were position commands (30 deg from its constructor): refused, the hand did not move
    assert "refused motion commands" in proc.summary and " 0 bad frames" in proc.summary, proc.summary


def test_the_makers_set_position_moves_the_virtual_hand_only_with_allow_motion(tmp_path):
    target = [20.0, 35.0, 50.0, 65.0, 40.0, -45.0]   # degrees, the maker's units
    initial = [str(q) for q in INITIAL]
    with virtual_hand_command("--initial-positions", *initial) as (port, proc):
        held = client_reads(tmp_path, port, 0, target=target, wait_s=0.5, hold_s=0.5)
    refused = int(proc.summary.split(" refused motion commands")[0].rsplit(" ", 1)[-1])
    assert held["position"] == pytest.approx(wire_degrees(INITIAL), abs=1e-9)
    assert refused > 100, proc.summary     # ~500 commands a second, each refused
    (tmp_path / "moving").mkdir()
    with virtual_hand_command("--allow-motion", "--initial-positions", *initial) as (port, proc):
        moved = client_reads(tmp_path / "moving", port, 0, target=target, wait_s=5.0, hold_s=0.1)
    # the maker's client truncates to counts; the hand reaches that target and reports it
    commanded = [int(d * (32767 / 150)) * DEG_PER_COUNT for d in target]
    assert moved["position"] == pytest.approx(commanded, abs=1e-9)
    assert " 0 refused motion commands" in proc.summary, proc.summary


def test_the_makers_client_exits_when_nothing_answers(tmp_path):
    """What the project works around: on a port where no hand answers the client exits the process."""
    master, slave = os.openpty()
    try:
        proc = subprocess.run([sys.executable, "-c", "from ah_wrapper import AHSerialClient\n"
                               f"AHSerialClient(port={os.ttyname(slave)!r}, baud_rate=460800)"],
                              cwd=tmp_path, capture_output=True, text=True, timeout=30)
    finally:
        os.close(master)
        os.close(slave)
    assert proc.returncode == 1 and "Could not connect to any hand" in proc.stdout
    assert "when trying to connect" in (tmp_path / "ability_hand.log").read_text()


# -- (b) the maker's messages through the project's codec -----------------------------------------------------

# A position whose counts are 0x7D7E (32126) puts both special bytes into the payload (stuffed by the maker).
STUFFED_DEG = (32126 + 0.5) / (32767 / 150)
MESSAGES = """
from ah_wrapper import ah_api
msgs = []
for mode in (0, 1, 2):
    msgs.append(("read_only", mode, None, ah_api.create_misc_msg(0xA0 + mode)))
    msgs.append(("position", mode, ARGS["pos"], ah_api.create_pos_msg(mode, ARGS["pos"])))
    msgs.append(("velocity", mode, ARGS["vel"], ah_api.create_vel_msg(mode, ARGS["vel"])))
    msgs.append(("torque", mode, ARGS["amps"], ah_api.create_torque_msg(mode, ARGS["amps"])))
    msgs.append(("duty", mode, ARGS["duty"], ah_api.create_duty_msg(mode, ARGS["duty"])))
msgs.append(("position", 0, 30, ah_api.create_pos_msg(0, 30)))   # one value for all: the rotator negated
msgs.append(("register_read", None, [ARGS["reg"]], ah_api.create_read_reg_msg(ARGS["reg"])))
msgs.append(("register_write", None, [ARGS["reg"], ARGS["val"]], ah_api.create_write_reg_msg(ARGS["reg"], ARGS["val"])))
msgs.append(("grip", None, [ARGS["grip"], 0x80], ah_api.create_grip_msg(ARGS["grip"], 0x80)))
print("RESULT " + json.dumps([(k, m, v, bytes(b).hex()) for k, m, v, b in msgs]))
"""


def test_messages_built_by_the_makers_api_decode_to_the_same_values(tmp_path):
    args = {"pos": [STUFFED_DEG, 35.5, 99.9, 0.0, 12.34, -88.8], "vel": [100.0, -250.5, 0.0, 3000.0, -1.0, 42.0],
            "amps": [0.5, -0.25, 1.0, 0.0, 0.0101, -2.0], "duty": [50.0, -100.0, 100.0, 0.0, 33.3, -12.5],
            "reg": 0x7E7D, "val": -123456, "grip": 0x7E}
    messages = run_maker(tmp_path, MESSAGES, args)
    assert len(messages) == 19
    scale = {"position": 32767 / 150, "velocity": 32767 / 3000, "torque": 620.606079}
    to_maker_units = {"position": math.degrees, "velocity": math.degrees, "torque": lambda a: a, "duty": lambda d: d}
    seen_stuffing = False
    for kind, mode, values, hex_ in messages:
        wire = bytes.fromhex(hex_)
        seen_stuffing |= 0x7D in wire
        decoder = ahp.FrameDecoder("command")
        payloads = decoder.feed(wire)
        assert len(payloads) == 1 and decoder.bad_frames == 0, (kind, hex_)
        cmd = ahp.decode_command(payloads[0])
        assert cmd.kind == kind, hex_
        if kind in ("register_read", "register_write", "grip"):
            assert cmd.variant is None and list(cmd.values) == values
            continue
        assert cmd.variant == mode + 1
        if kind == "read_only":
            assert cmd.values == () and len(payloads[0]) == 3
            continue
        if not isinstance(values, list):
            values = [values] * 5 + [-values]
        # the maker truncates toward zero: the counts are int(value x scale) (duty: mapped onto +-3546)
        if kind == "duty":
            expected = [int(max(-3546, min(3546, (d + 100) * (3546 + 3546) / (100 + 100) - 3546))) for d in values]
        else:
            expected = [int(max(min(v * scale[kind], 32767), -32767)) for v in values]
        assert list(cmd.counts) == expected, kind
        one_count = {"position": DEG_PER_COUNT, "velocity": 3000 / 32767, "torque": 1 / 620.606079,
                     "duty": 100 / 3546}[kind]
        decoded = [to_maker_units[kind](v) for v in cmd.values]
        assert decoded == pytest.approx(values, abs=one_count), kind
    assert seen_stuffing


# -- (c) the project's replies through the maker's parser -----------------------------------------------------

PARSE = """
from ah_wrapper.ppp_stuffing import PPPUnstuff
from ah_wrapper.ah_parser import parse_packet
unstuffer = PPPUnstuff()
out = []
for b in bytes.fromhex(ARGS["wire"]):     # as its read thread does, byte by byte
    frame = unstuffer.unstuff_byte(b)
    if frame:
        p = parse_packet(byte_array=frame)
        out.append(None if p is None else {"type": type(p).__name__, "valid": p.valid, "pos": p.pos, "cur": p.cur,
                                           "vel": p.vel, "fsr": p.fsr, "hot_cold": p.hot_cold})
print("RESULT " + json.dumps(out))
"""


def test_replies_encoded_by_the_project_parse_with_the_makers_parser(tmp_path):
    rng = np.random.default_rng(7)
    replies, inputs = [], []
    for i, header in enumerate([0x10, 0x11, 0x12, 0x20, 0x31, 0x42, 0xA0, 0xA1, 0xA2]):
        variant = (header & 0x0F) + 1
        positions = np.radians(rng.uniform(-100, 100, 6))
        positions[0] = math.radians(0x7D7E / ahp.POSITION_SCALE)   # stuffed bytes inside
        currents = rng.uniform(-2, 2, 6)
        velocities = np.radians(rng.uniform(-700, 700, 6))
        fsr = None if variant == 3 else [0, 4095, 0x7E, 0x7D] + rng.integers(0, 4096, 26).tolist()
        status = [-128, -1, 0, 1, 127, -40, 5, 0, -2][i]
        replies.append(ahp.encode_reply(header, positions, currents=currents, velocities=velocities, fsr=fsr,
                                        status=status))
        inputs.append((np.degrees(positions), currents, np.degrees(velocities), fsr, status))
    wire = b"".join(ahp.frame(p) for p in replies)
    parsed = run_maker(tmp_path, PARSE, {"wire": wire.hex()})
    assert len(parsed) == len(replies)
    for payload, theirs, (deg, amps, deg_s, fsr, status) in zip(replies, parsed, inputs):
        ours = ahp.decode_reply(payload)
        assert theirs is not None and theirs["valid"], payload.hex()
        assert theirs["type"] == f"Type{ours.variant}Packet"
        # what was encoded, within half a count, as the maker reads it ...
        assert theirs["pos"] == pytest.approx(deg, abs=0.5 * DEG_PER_COUNT)
        assert theirs["hot_cold"] == status
        if ours.variant in (1, 3):
            assert theirs["cur"] == pytest.approx(amps, abs=0.5 / ahp.CURRENT_SCALE)
        if ours.variant in (2, 3):
            assert theirs["vel"] == pytest.approx(deg_s, abs=0.5 * 3000 / 32767 / 4)
        if fsr is not None:
            assert theirs["fsr"] == pytest.approx(ahp.fsr_force_n(np.array(fsr)).tolist(), rel=1e-12)
        # ... and what the project's decoder reads
        assert theirs["pos"] == pytest.approx(np.degrees(ours.positions), abs=1e-9)
        assert theirs["hot_cold"] == ours.status
        if ours.currents is not None:
            assert theirs["cur"] == pytest.approx(ours.currents, abs=1e-12)
        if ours.velocities is not None:
            assert theirs["vel"] == pytest.approx(np.degrees(ours.velocities), abs=1e-9)
        if ours.fsr is not None:
            assert theirs["fsr"] == pytest.approx(ours.fsr_force_n, rel=1e-12)
        else:
            assert theirs["fsr"] == [0] * 30
