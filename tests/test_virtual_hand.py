"""The virtual Ability Hand on a pty, driven through the real pyserial client."""

import io
import math
import threading
import time
from contextlib import redirect_stdout

import pytest
import serial

from vitadrake.hardware import ability_hand_protocol as ahp
from vitadrake.hardware.virtual.ability_hand import VirtualAbilityHand, default_fsr, main


def _open(hand):
    return serial.Serial(hand.port_path, ahp.BAUD_RATE, timeout=0.05)


def _ask(ser, payload, decoder=None, timeout=1.0):
    """Send one command frame, return the first reply payload (or None after ``timeout``)."""
    decoder = decoder or ahp.FrameDecoder("reply")
    ser.write(ahp.frame(payload))
    ser.flush()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        frames = decoder.feed(ser.read(256))
        if frames:
            return frames[0]
    return None


def _wait_for(predicate, timeout=2.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def _keep_alive(ser, seconds):
    """Read-only commands every 50 ms (well inside the 300 ms API timeout); returns the last reply."""
    dec = ahp.FrameDecoder("reply")
    reply = None
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        r = _ask(ser, ahp.encode_command("read_only", None, 1), dec)
        reply = r or reply
        time.sleep(0.05)
    return reply


def test_read_only_gets_a_72_byte_variant_1_reply_with_the_hands_fsr():
    with VirtualAbilityHand() as hand, _open(hand) as ser:
        payload = _ask(ser, ahp.encode_command("read_only", None, 1))
        assert payload is not None and len(payload) == 72
        reply = ahp.decode_reply(payload)
        assert reply.header == 0xA0 and reply.variant == 1
        assert reply.fsr == hand.fsr_values() == tuple(default_fsr())
        assert reply.positions == pytest.approx(hand.positions, abs=1e-4)
        assert reply.currents is not None and reply.velocities is None and reply.status == 0
        # the other variants
        r2 = ahp.decode_reply(_ask(ser, ahp.encode_command("read_only", None, 2)))
        assert r2.variant == 2 and r2.fsr == hand.fsr_values() and r2.velocities is not None
        p3 = _ask(ser, ahp.encode_command("read_only", None, 3))
        assert len(p3) == 39 and ahp.decode_reply(p3).fsr is None
        assert hand.bad_frames == 0 and hand.in_api_mode


def test_pluggable_fsr_source():
    pattern = [4095 - 10 * i for i in range(30)]
    with VirtualAbilityHand(fsr_source=lambda q: pattern) as hand, _open(hand) as ser:
        reply = ahp.decode_reply(_ask(ser, ahp.encode_command("read_only", None, 2)))
        assert reply.fsr == tuple(pattern)


def test_a_bad_fsr_source_costs_the_reply_not_the_hand():
    with VirtualAbilityHand(fsr_source=lambda q: [5000] * 30) as hand, _open(hand) as ser:
        assert _ask(ser, ahp.encode_command("read_only", None, 1), timeout=0.2) is None
        assert hand.reply_errors == 1 and "values[0]" in str(hand.last_reply_error)
        assert _ask(ser, ahp.encode_command("read_only", None, 3)) is not None  # variant 3 has no FSR


def test_position_command_without_allow_motion_does_not_move():
    target = [1.0, 1.0, 1.0, 1.0, 1.0, -1.0]
    with VirtualAbilityHand() as hand, _open(hand) as ser:
        reply = _ask(ser, ahp.encode_command("position", target, 1))
        assert reply is not None and ahp.decode_reply(reply).header == 0x10  # still replied to
        ahp_v = ahp.encode_command("velocity", [1.0] * 5 + [-1.0], 1)
        assert _ask(ser, ahp_v) is not None
        last = _keep_alive(ser, 0.2)
        assert hand.positions == (0.0,) * 6
        assert ahp.decode_reply(last).positions == pytest.approx((0.0,) * 6, abs=1e-4)
        assert hand.refused_motion_commands == 2 and hand.target is None


def test_position_command_with_allow_motion_moves_toward_the_target_at_bounded_speed():
    target = [1.0, 0.5, 1.2, 0.8, 0.6, -0.9]
    speed = 2.0
    with VirtualAbilityHand(allow_motion=True, max_speed=speed) as hand, _open(hand) as ser:
        t0 = time.monotonic()
        assert _ask(ser, ahp.encode_command("position", target, 1)) is not None
        time.sleep(0.1)
        mid = hand.positions
        elapsed = time.monotonic() - t0
        assert all(abs(q) <= speed * elapsed + 1e-6 for q in mid)  # bounded speed
        assert mid[0] > 0.0 and mid[5] < 0.0                         # moving toward the target
        _keep_alive(ser, 0.6)                                         # 1.2 rad at 2 rad/s needs 0.6 s
        assert _wait_for(lambda: hand.positions == pytest.approx(target, abs=2e-3), 1.0)
        reply = ahp.decode_reply(_ask(ser, ahp.encode_command("read_only", None, 1)))
        assert reply.positions == pytest.approx(target, abs=2e-3)
        # read-only commands never move it
        before = hand.positions
        _ask(ser, ahp.encode_command("read_only", None, 1))
        time.sleep(0.05)
        assert hand.positions == pytest.approx(before, abs=1e-9)


def test_the_makers_connection_probe_is_answered_within_its_50_ms():
    # PSYONIC's client writes [0x50, 0xA2, checksum], sleeps 50 ms and reads what is there.
    with VirtualAbilityHand(initial_positions=(0.1, 0.2, 0.3, 0.4, 0.5, -0.6), status=-3) as hand, _open(hand) as ser:
        ser.write(ahp.frame(bytes([0x50, 0xA2, 0x0E])))
        time.sleep(0.05)
        frames = ahp.FrameDecoder("reply").feed(ser.read(128))
        assert len(frames) == 1 and len(frames[0]) == 39
        reply = ahp.decode_reply(frames[0])
        assert reply.variant == 3 and reply.status == -3 and reply.fsr is None
        assert reply.positions == pytest.approx(hand.positions, abs=1e-4)
        assert reply.currents == (0.0,) * 6 and reply.velocities == (0.0,) * 6


def test_reply_currents_are_amperes_and_velocities_at_the_replys_resolution():
    with VirtualAbilityHand(allow_motion=True, max_speed=2.0) as hand, _open(hand) as ser:
        _ask(ser, ahp.encode_command("position", [1.5] * 5 + [-1.5], 3))
        time.sleep(0.05)
        reply = ahp.decode_reply(_ask(ser, ahp.encode_command("position", [1.5] * 5 + [-1.5], 3)))
        # moving at the 2 rad/s limit: 0.1 A stand-in current, and the velocity read back in rad/s
        assert reply.velocities[0] == pytest.approx(2.0, abs=0.05)
        assert reply.currents[0] == pytest.approx(0.05 * reply.velocities[0], abs=2 / ahp.CURRENT_SCALE)
        assert hand.positions[0] > 0


def test_register_and_grip_messages_get_no_reply_and_a_grip_is_refused_without_allow_motion():
    with VirtualAbilityHand() as hand, _open(hand) as ser:
        for payload in (ahp.encode_register_read(4), ahp.encode_register_write(4, 1), ahp.encode_grip(2)):
            assert _ask(ser, payload, timeout=0.1) is None
        assert hand.ignored_commands == {"register_read": 1, "register_write": 1, "grip": 1}
        assert hand.refused_motion_commands == 1 and hand.commands_received == 3 and hand.bad_frames == 0
        assert _ask(ser, ahp.encode_command("torque", [0.5] * 6, 1)) is not None
        assert _ask(ser, ahp.encode_command("duty", [50] * 6, 2)) is not None
        assert hand.refused_motion_commands == 3 and hand.positions == (0.0,) * 6


def test_status_must_be_a_signed_byte():
    with pytest.raises(ValueError, match="status: .*-128..127"):
        VirtualAbilityHand(status=200)


def test_targets_are_clamped_to_the_joint_limits():
    with VirtualAbilityHand(allow_motion=True, max_speed=20.0) as hand, _open(hand) as ser:
        _ask(ser, ahp.encode_command("position", [2.5, 0, 0, 0, 0, 0.5], 1))
        assert _wait_for(lambda: hand.positions[0] == pytest.approx(math.radians(100)))
        assert hand.positions[5] == 0.0


def test_silence_leaves_api_mode_and_the_next_message_resumes():
    with VirtualAbilityHand(allow_motion=True, max_speed=1.0) as hand, _open(hand) as ser:
        assert _ask(ser, ahp.encode_command("position", [1.5] * 5 + [-1.5], 1)) is not None
        assert hand.in_api_mode
        time.sleep(0.45)
        assert not hand.in_api_mode and hand.api_mode_exits == 1
        assert ser.in_waiting == 0                      # it sends nothing on its own
        held = hand.positions
        assert 0.0 < held[0] < 1.5 and hand.target is None  # the target was dropped on leaving API mode
        time.sleep(0.05)
        assert hand.positions == held
        reply = _ask(ser, ahp.encode_command("read_only", None, 1))
        assert reply is not None and len(reply) == 72
        assert hand.in_api_mode


def test_garbage_is_counted_and_does_not_stop_the_hand():
    with VirtualAbilityHand() as hand, _open(hand) as ser:
        assert _ask(ser, ahp.encode_command("read_only", None, 1)) is not None
        bad = bytearray(ahp.encode_command("read_only", None, 1))
        bad[-1] ^= 0xFF
        ser.write(b"\x7e\x01\x02\x03\x7e" + ahp.frame(bytes(bad)) + b"\x7e" + b"\x55" * 100 + b"\x7e")
        ser.write(b"\x7e\x50\x10\x00\x7e")  # truncated position command
        assert _wait_for(lambda: hand.bad_frames >= 4)
        assert hand.frame_errors == {"garbage": 1, "bad_checksum": 1, "overlong": 1, "bad_length": 1}
        reply = _ask(ser, ahp.encode_command("read_only", None, 3))
        assert reply is not None and len(reply) == 39
        assert hand.commands_received == 2


def test_main_prints_the_pty_path_first():
    out = io.StringIO()
    result = {}

    def run():
        with redirect_stdout(out):
            result["rc"] = main(["--duration", "0.5", "--initial-positions", "0.1", "0.2", "0.3", "0.4", "0.5", "-0.6"])

    t = threading.Thread(target=run)
    t.start()
    assert _wait_for(lambda: "\n" in out.getvalue(), 2.0)
    path = out.getvalue().splitlines()[0]
    assert path.startswith("/dev/")
    with serial.Serial(path, ahp.BAUD_RATE, timeout=0.05) as ser:
        reply = ahp.decode_reply(_ask(ser, ahp.encode_command("read_only", None, 1)))
        assert reply.positions == pytest.approx((0.1, 0.2, 0.3, 0.4, 0.5, -0.6), abs=1e-4)
    t.join(3.0)
    assert result["rc"] == 0


def test_main_names_a_bad_initial_position(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--initial-positions", "0.1", "0.2"])
    assert exit_info.value.code == 2 and "--initial-positions: expected 6 arguments" in capsys.readouterr().err


@pytest.mark.parametrize("argv, said", [
    (["--initial-positions", "nan", "0", "0", "0", "0", "0"], "--initial-positions: the index must be in"),
    (["--initial-positions", "0", "0", "0", "0", "0", "0.5"], "--initial-positions: the thumb rotator must be in"),
    (["--duration", "-1"], "--duration: expected a positive number"),
    (["--duration", "nan"], "--duration: expected a positive number"),
    (["--max-speed", "inf"], "--max-speed: expected a positive number"),
])
def test_the_command_refuses_bad_values_in_one_line(argv, said, capsys):
    from vitadrake.hardware.virtual.ability_hand import main

    assert main(argv) == 2   # before any pty is opened or served
    err = capsys.readouterr().err
    assert err.startswith(f"vitadrake virtual-hand: {said}") and err.count("\n") == 1


def test_a_nan_initial_position_is_refused_by_the_hand():
    from vitadrake.hardware.virtual.ability_hand import VirtualAbilityHand

    with pytest.raises(ValueError, match="initial_positions: must be finite"):
        VirtualAbilityHand(initial_positions=[0.0, float("nan"), 0.0, 0.0, 0.0, 0.0])


def test_the_commands_help_is_its_whole_first_paragraph(capsys):
    from vitadrake.hardware.virtual.ability_hand import main

    with pytest.raises(SystemExit):
        main(["--help"])
    assert "speaking the UART protocol of :mod:`vitadrake.hardware.ability_hand_protocol`." in \
        " ".join(capsys.readouterr().out.split())
