"""Malformed-but-valid-CRC MAVLink (issue 7, hostile input): every message type the SITL
handles and every type the link handles, with NaN / inf / huge / out-of-range fields. Each
frame is a counted drop or a clean refusal (COMMAND_ACK DENIED/FAILED/UNSUPPORTED), never an
exception, and changes NO state (snapshots before/after compared); the SITL keeps stepping.
Fuzzed bytes (hypothesis) are in tests/integration/test_sitl_fuzz.py."""

from __future__ import annotations

import asyncio
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mav_helpers import (HOSTILE_FLOATS, REFUSALS, assert_same, assert_sane, frame, link_snapshot, offline_sitl,
                         sitl_snapshot)
from pymavlink.dialects.v20 import common as M

from uavbridge.mavlink import protocol as P
from uavbridge.mavlink.link import HANDLED_IDS, LinkError, MavlinkLink

SP_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate")


def _setpoint(mask: int, values: dict[str, float], frame_id: int = M.MAV_FRAME_LOCAL_NED, stamp: int = 0,
              target: int = 1):
    f = {n: 0.0 for n in SP_FIELDS}
    f.update({"vx": 1.5, "vy": -0.5, "yaw_rate": 0.2, "yaw": 0.3})
    f.update(values)
    return M.MAVLink_set_position_target_local_ned_message(stamp, target, 1, frame_id, mask, *(f[n] for n in SP_FIELDS))


def _no_wall(snap: dict) -> dict:
    """Comparable across two SITL instances (wall-clock stamps differ)."""
    for v in snap["vehicles"]:
        v.pop("last_setpoint_wall", None)
    return snap


# ----------------------------------------------------------------------------- SITL: setpoints
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_every_type_mask_with_hostile_values_is_rejected(autopilot):
    """All 65536 type masks, every float field hostile: rejected, counted, nothing moves."""
    off = offline_sitl(autopilot=autopilot, state="offboard")
    v = off.srv.vehicles[0]
    before = sitl_snapshot(off.srv)
    rejected = v.counters["setpoints_rejected"]
    for mask in range(1 << 16):
        h = HOSTILE_FLOATS[mask % len(HOSTILE_FLOATS)]
        off.feed(frame(_setpoint(mask, {n: h for n in SP_FIELDS}, stamp=mask)))
    assert_same(before, sitl_snapshot(off.srv), "a hostile setpoint")
    assert v.counters["setpoints_rejected"] == rejected + (1 << 16)
    assert not off.replies()  # no answer to a setpoint
    assert_sane(off.srv)


#: the masks the SITL flies (velocity, + yaw rate, + yaw, either way with vz / force bits)
FLOWN_MASKS = sorted({base | extra for base in (P.TYPEMASK_VELOCITY, P.TYPEMASK_VELOCITY_YAW_RATE,
                                                P.TYPEMASK_VELOCITY_YAW)
                      for extra in (0, P.POSITION_TARGET_TYPEMASK_VZ_IGNORE, P.POSITION_TARGET_TYPEMASK_FORCE_SET)})


def _used(mask: int, name: str) -> bool:
    """Fields the SITL reads under ``mask`` (vz unless the mask ignores it: the vertical
    channel follows it; with VZ_IGNORE the altitude is held)."""
    if name in ("vx", "vy"):
        return True
    if name == "vz":
        return not mask & P.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    if name == "yaw":
        return not mask & P.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    if name == "yaw_rate":
        return not mask & P.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    return False


@pytest.mark.parametrize("mask", FLOWN_MASKS, ids=hex)
def test_hostile_value_in_each_setpoint_field(mask):
    """A hostile value in a field the mask uses: refused, no state change. In a field it
    ignores: the setpoint flies exactly as if that field were 0."""
    for name in SP_FIELDS:
        for h in HOSTILE_FLOATS + ((1.1e3,) if name in ("vx", "vy") else (13.0,) if name == "yaw" else
                                   (101.0,) if name == "yaw_rate" else ()):
            off = offline_sitl(state="offboard")
            v = off.srv.vehicles[0]
            before = sitl_snapshot(off.srv)
            n_rej = v.counters["setpoints_rejected"]
            off.feed(frame(_setpoint(mask, {name: h})))
            if _used(mask, name):
                assert_same(before, sitl_snapshot(off.srv), f"{name}={h} under mask {mask:#x}")
                assert v.counters["setpoints_rejected"] == n_rej + 1
            else:
                ref = offline_sitl(state="offboard")
                ref.feed(frame(_setpoint(mask, {name: 0.0})))
                off.steps(5)
                ref.steps(5)
                assert_same(_no_wall(sitl_snapshot(ref.srv)), _no_wall(sitl_snapshot(off.srv)),
                            f"ignored {name}={h} under mask {mask:#x}")
            assert_sane(off.srv)


def test_every_coordinate_frame():
    off = offline_sitl(state="offboard")
    flown = {M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED,
             M.MAV_FRAME_BODY_FRD}
    before = sitl_snapshot(off.srv)
    for fr in range(256):
        if fr not in flown:
            off.feed(frame(_setpoint(P.TYPEMASK_VELOCITY_YAW_RATE, {}, frame_id=fr)))
    assert_same(before, sitl_snapshot(off.srv), "a setpoint in an unsupported frame")
    assert off.srv.vehicles[0].counters["setpoints_rejected"] == 256 - len(flown)
    # a setpoint for another system is ignored, counted
    off.feed(frame(_setpoint(P.TYPEMASK_VELOCITY_YAW_RATE, {"vx": 9.0}, target=77)))
    assert_same(before, sitl_snapshot(off.srv), "a setpoint for system 77")
    assert off.srv.vehicles[0].counters["setpoints_ignored"] == 1
    assert_sane(off.srv)


# ----------------------------------------------------------------------------- SITL: commands
NAN = math.nan
REBOOT_FORCE = float(M.REBOOT_SHUTDOWN_CONDITIONS_FORCE)
#: (case, vehicle state, command, base params (a valid command that changes or reports
#: something), {param index: extra hostile values} for the params the command reads: a
#: hostile value there must be refused; every other param is ignored (same outcome as base))
COMMANDS = [
    ("arm", "ground", M.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), {0: (0.5, 2.0, -1.0, 1e-45)}),
    ("disarm-forced", "offboard", M.MAV_CMD_COMPONENT_ARM_DISARM, (0, 21196, 0, 0, 0, 0, 0), {0: (0.5, -1.0), 1: (21000.0,)}),
    ("set-mode-hold", "offboard", M.MAV_CMD_DO_SET_MODE, (1, 4, 3, 0, 0, 0, 0), {0: (0.5, 256.0), 1: (4.5, 300.0), 2: (3.5, -3.0)}),
    ("takeoff", "armed", M.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, NAN, NAN, NAN, NAN), {6: (0.0, 488.1, 1e6)}),
    ("land", "offboard", M.MAV_CMD_NAV_LAND, (0, 0, 0, NAN, NAN, NAN, NAN), {}),
    ("message-interval", "offboard", M.MAV_CMD_SET_MESSAGE_INTERVAL, (30, 200000, 0, 0, 0, 0, 0),
     {0: (30.5, -1.0, float(1 << 24)), 1: (-5.0, -1e-3, 1e11)}),
    ("request-message", "offboard", M.MAV_CMD_REQUEST_MESSAGE, (30, 0, 0, 0, 0, 0, 0), {0: (30.5, -1.0, float(1 << 24))}),
    ("capabilities", "offboard", M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1, 0, 0, 0, 0, 0, 0), {}),
    ("reboot-forced", "offboard", M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, (1, 0, 0, 0, 0, REBOOT_FORCE, 0),
     {0: (1.5, 4.0, -1.0), 5: (REBOOT_FORCE + 4,)}),  # (float32: +1 would round back to the magic)
]


def _run_command(state: str, cmd: int, params) -> tuple[int, dict]:
    """(MAV_RESULT, snapshot 3 steps later) of one command on a fresh SITL."""
    off = offline_sitl(state=state)
    off.feed(frame(M.MAVLink_command_long_message(1, 1, cmd, 0, *params)))
    acks = off.acks()
    assert len(acks) == 1 and acks[0].command == cmd, f"one COMMAND_ACK per command, got {acks}"
    off.steps(3)
    snap = _no_wall(sitl_snapshot(off.srv))
    assert_sane(off.srv)
    return acks[0].result, snap


@pytest.mark.parametrize("case,state,cmd,base,strict", COMMANDS, ids=[c[0] for c in COMMANDS])
def test_command_with_hostile_params(case, state, cmd, base, strict):
    base_result, ref_snap = _run_command(state, cmd, base)
    assert base_result == M.MAV_RESULT_ACCEPTED, f"{case}: the base command itself must work"
    for i in range(7):
        values = HOSTILE_FLOATS + tuple(strict.get(i, ()))
        for h in values:
            if isinstance(base[i], float) and math.isnan(base[i]) and isinstance(h, float) and math.isnan(h):
                continue  # NaN is the base value there ("use the default")
            params = list(base)
            params[i] = h
            off = offline_sitl(state=state)
            before = sitl_snapshot(off.srv)
            off.feed(frame(M.MAVLink_command_long_message(1, 1, cmd, 0, *params)))
            acks = off.acks()
            assert len(acks) == 1, f"{case} param{i + 1}={h}: {len(acks)} acks"
            if i in strict:
                assert acks[0].result in REFUSALS, f"{case} param{i + 1}={h} was {acks[0].result}, not refused"
                assert_same(before, sitl_snapshot(off.srv), f"{case} param{i + 1}={h}")
            else:
                assert acks[0].result == base_result, f"{case}: ignored param{i + 1}={h} changed the answer"
                off.steps(3)
                assert_same(ref_snap, _no_wall(sitl_snapshot(off.srv)), f"{case}: ignored param{i + 1}={h}")
            assert_sane(off.srv)


def test_command_int_goes_through_the_same_checks():
    off = offline_sitl(state="offboard")
    before = sitl_snapshot(off.srv)
    for y in (-2**31, 2**31 - 1, 0, 20190225):  # param6 (y) must be the force magic exactly
        off.feed(frame(M.MAVLink_command_int_message(1, 1, 0, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 0,
                                                     1.0, 0, 0, 0, 0, y, 0.0)))
    for h in HOSTILE_FLOATS:
        off.feed(frame(M.MAVLink_command_int_message(1, 1, 0, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0,
                                                     h, 21196.0, 0, 0, 0, 0, 0.0)))
    acks = off.acks()
    assert len(acks) == 4 + len(HOSTILE_FLOATS) and all(a.result in REFUSALS for a in acks)
    assert_same(before, sitl_snapshot(off.srv), "hostile COMMAND_INT")
    assert_sane(off.srv)


def test_unknown_commands_and_request_message_ids_are_refused():
    off = offline_sitl(state="offboard")
    before = sitl_snapshot(off.srv)
    supported = {400, 176, 22, 21, 511, 512, 520, 246}
    for cmd in [c for c in range(0, 65536, 97) if c not in supported] + [65535]:
        off.feed(frame(M.MAVLink_command_long_message(1, 1, cmd, 0, NAN, math.inf, -1e38, 0, 0, 0, 0)))
    acks = off.acks()
    assert acks and all(a.result == M.MAV_RESULT_UNSUPPORTED for a in acks)
    served = {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, M.MAVLINK_MSG_ID_HOME_POSITION, M.MAVLINK_MSG_ID_HEARTBEAT,
              *(getattr(M, f"MAVLINK_MSG_ID_{n}") for n in ("OBSTACLE_DISTANCE", "ATTITUDE", "LOCAL_POSITION_NED",
                                                           "GLOBAL_POSITION_INT", "POSITION_TARGET_LOCAL_NED",
                                                           "SYS_STATUS", "EXTENDED_SYS_STATE", "BATTERY_STATUS",
                                                           "MISSION_CURRENT", "FENCE_STATUS", "SYSTEM_TIME", "GPS_GLOBAL_ORIGIN"))}
    unknown = [i for i in M.mavlink_map if i not in served] + [9999, 0xFFFFFF, (1 << 24) - 2]
    for msg_id in unknown:
        off.feed(frame(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, float(msg_id), 0, 0, 0, 0, 0, 0)))
    replies = off.replies()
    assert {m.get_type() for m in replies} == {"COMMAND_ACK"}  # nothing else is sent for them
    assert len(replies) == len(unknown) and all(m.result == M.MAV_RESULT_DENIED for m in replies)
    assert_same(before, sitl_snapshot(off.srv), "unknown commands / message ids")
    assert_sane(off.srv)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_set_mode_message_every_mode_encoding(autopilot):
    """SET_MODE with every base mode and custom mode a byte-wise sweep reaches: either
    refused (no state change) or the vehicle is in the named mode it encodes."""
    off = offline_sitl(autopilot=autopilot, state="offboard")
    if autopilot == "px4":
        customs = [P.px4_custom_mode(main, sub) for main in range(256) for sub in (0, 1, 3, 6, 255)]
    else:
        customs = list(range(300)) + [2**32 - 1, 2**31, 0x10004]
    n_accepted = 0
    for base_mode in (0, 1, 0x81, 0xFF):
        for cm in customs:
            before = sitl_snapshot(off.srv)
            off.feed(frame(M.MAVLink_set_mode_message(1, base_mode, cm)))
            (ack,) = off.acks()
            if ack.result == M.MAV_RESULT_ACCEPTED:
                n_accepted += 1
                # (PX4: the sub mode only matters under AUTO, as P.mode_name reads it)
                assert base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not \
                    P.mode_name(autopilot, cm).startswith("unknown"), f"accepted base {base_mode:#x} custom {cm:#x}"
                assert off.srv.vehicles[0].mode in P.MODES[autopilot]
                off = offline_sitl(autopilot=autopilot, state="offboard")  # fresh for the next one
            else:
                assert ack.result in REFUSALS
                assert_same(before, sitl_snapshot(off.srv), f"SET_MODE base {base_mode:#x} custom {cm:#x}")
    assert n_accepted > 0
    assert_sane(off.srv)


def test_param_set_hostile_values_keep_the_old_value():
    off = offline_sitl(state="offboard")
    v = off.srv.vehicles[0]
    before = sitl_snapshot(off.srv)
    for name in list(v.params):
        for h in HOSTILE_FLOATS + (-1.0, -1e-3, 1e9):
            off.feed(frame(M.MAVLink_param_set_message(1, 1, name.encode(), h, M.MAV_PARAM_TYPE_REAL32)))
            (echo,) = [m for m in off.replies() if m.get_type() == "PARAM_VALUE"]
            assert echo.param_id == name and echo.param_value == pytest.approx(v.params[name])
    for junk in (b"", b"\xff\xfe\x00", b"X" * 16, b"com_of_loss_t"):
        off.feed(frame(M.MAVLink_param_set_message(1, 1, junk, 1.0, M.MAV_PARAM_TYPE_REAL32)))
    for idx in (-32768, -2, 7, 999, 32767):
        off.feed(frame(M.MAVLink_param_request_read_message(1, 1, b"\x80\x81", idx)))
    assert all(m.get_type() == "PARAM_VALUE" for m in off.replies())
    assert_same(before, sitl_snapshot(off.srv), "hostile PARAM_SET / PARAM_REQUEST_READ")
    assert_sane(off.srv)


def test_gcs_port_routing_with_hostile_targets():
    """On the GCS port a frame naming another vehicle is routed to it: hostile ones too
    end as refusals, whatever target they name."""
    off = offline_sitl(n=3, state="offboard")
    before = sitl_snapshot(off.srv)
    for tgt in range(256):
        off.feed(frame(_setpoint(P.TYPEMASK_VELOCITY_YAW_RATE, {"vx": NAN}, target=tgt)), sysid=1, kind="gcs")
        off.feed(frame(M.MAVLink_command_long_message(tgt, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, NAN, 0, 0, 0, 0, 0, 0)),
                 sysid=2, kind="gcs")
    assert_same(before, sitl_snapshot(off.srv), "hostile frames on the GCS port")
    acks = [a for s in (1, 2, 3) for a in off.acks(s, "gcs")]
    assert len(acks) == 4 and all(a.result == M.MAV_RESULT_DENIED for a in acks)  # targets 0 (at 2), 1, 2, 3
    assert sum(v.counters["setpoints_rejected"] for v in off.srv.vehicles) == 3
    assert_sane(off.srv)


def test_lockstep_keeps_stepping_under_hostile_setpoints():
    """Lockstep: hostile setpoints for the current step neither answer the step nor
    refresh the vehicle's liveness."""
    off = offline_sitl(clock="lockstep", state="offboard")
    srv = off.srv
    off.steps(1)  # a new step: the vehicle has not answered it yet
    v = srv.vehicles[0]
    before = sitl_snapshot(srv)
    for h in HOSTILE_FLOATS:
        off.feed(frame(_setpoint(P.TYPEMASK_VELOCITY_YAW_RATE, {"vx": h}, stamp=srv.time_boot_ms)))
    assert v.locked_step_ms != srv.time_boot_ms and srv._missing() == [1]
    assert_same(before, sitl_snapshot(srv), "hostile lockstep setpoints")
    off.feed(frame(_setpoint(P.TYPEMASK_VELOCITY_YAW_RATE, {}, stamp=srv.time_boot_ms)))
    assert srv._missing() == []
    assert_sane(srv)


# ----------------------------------------------------------------------------- link
@pytest.fixture
async def link():
    lk = await MavlinkLink.open("udpout:127.0.0.1:9", target_system=1)
    vehicle_frames = [
        M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0x99, P.PX4_MODES["offboard"],
                                    M.MAV_STATE_ACTIVE, 3),
        M.MAVLink_attitude_message(100, 0.0, 0.0, 0.5, 0.0, 0.0, 0.1),
        M.MAVLink_local_position_ned_message(100, 10.0, 20.0, -5.0, 1.0, 0.5, 0.0),
        M.MAVLink_obstacle_distance_message(100000, 0, [1000] * 72, 0, 20, 2000, 5.0, 0.0, M.MAV_FRAME_LOCAL_NED),
        M.MAVLink_global_position_int_message(100, 473977420, 85455940, 493000, 5000, 100, 50, 0, 0),
        M.MAVLink_extended_sys_state_message(0, M.MAV_LANDED_STATE_IN_AIR),
        M.MAVLink_statustext_message(6, b"ready"),
    ]
    for m in vehicle_frames:
        lk._on_datagram(frame(m, 1, 1), ("127.0.0.1", 9))
    assert lk.latest is not None and lk.latest_scan is not None and lk.mode == "offboard"
    yield lk
    await lk.close()


def _feed_link(lk, msg, sysid: int = 1, comp: int = 1) -> None:
    lk._on_datagram(frame(msg, sysid, comp), ("127.0.0.1", 9))


def _lpn(**kw):
    f = dict(time_boot_ms=200, x=11.0, y=21.0, z=-5.0, vx=1.0, vy=0.5, vz=0.0)
    f.update(kw)
    return M.MAVLink_local_position_ned_message(**f)


async def test_link_drops_hostile_local_position_and_attitude(link):
    before = link_snapshot(link)
    bad = link.stats["rx_bad_values"]
    n = 0
    for name in ("x", "y", "z", "vx", "vy", "vz"):
        for h in HOSTILE_FLOATS + ((2e6,) if name in "xyz" else (2e3,)):
            _feed_link(link, _lpn(**{name: h}))
            n += 1
    for name in ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"):
        for h in HOSTILE_FLOATS + (13.0,):
            f = dict(time_boot_ms=200, roll=0.0, pitch=0.0, yaw=0.5, rollspeed=0.0, pitchspeed=0.0, yawspeed=0.0)
            f[name] = h
            _feed_link(link, M.MAVLink_attitude_message(**f))
            n += 1
    assert link_snapshot(link) == before
    assert link.stats["rx_bad_values"] == bad + n
    _feed_link(link, _lpn())  # a good one still goes through
    assert link.latest.pos_ned_m == (11.0, 21.0) and link.latest.heading_rad == pytest.approx(0.5)


def _obstacle(**kw):
    f = dict(time_usec=200000, sensor_type=0, distances=[900] * 72, increment=0, min_distance=20, max_distance=2000,
             increment_f=5.0, angle_offset=0.0, frame=M.MAV_FRAME_LOCAL_NED)
    f.update(kw)
    return M.MAVLink_obstacle_distance_message(**f)


def _repack(raw: bytes, payload_len: int, crc_extra: int) -> bytes:
    """The same frame with its payload cut or zero-extended to ``payload_len`` bytes and a
    valid CRC again (MAVLink 2 trims trailing zeros; a hostile sender trims anything)."""
    payload = (raw[10:10 + raw[1]] + bytes(255))[:payload_len]
    header = bytearray(raw[:10])
    header[1] = payload_len
    crc = M.x25crc(bytes(header[1:]) + payload)
    crc.accumulate(bytes([crc_extra]))
    return bytes(header) + payload + struct.pack("<H", crc.crc)


async def test_link_obstacle_distance_odd_increments_and_lengths(link):
    before = link_snapshot(link)
    bad = link.stats["rx_bad_values"]
    odd = [dict(increment_f=h) for h in HOSTILE_FLOATS + (-5.0, 361.0)]
    odd += [dict(increment_f=0.0, increment=0), dict(angle_offset=math.nan), dict(angle_offset=math.inf),
            dict(angle_offset=1e38), dict(angle_offset=-400.0), dict(min_distance=3000, max_distance=20),
            *[dict(frame=f) for f in (2, 3, 6, 8, 9, 11, 13, 255)]]
    for kw in odd:
        _feed_link(link, _obstacle(**kw))
    assert link_snapshot(link) == before
    assert link.stats["rx_bad_values"] == bad + len(odd)
    # any payload length 0..255 with a valid CRC: a counted drop or a layout-valid scan
    full = frame(_obstacle(), 1, 1)
    for n in range(0, 256):
        link._on_datagram(_repack(full, n, M.MAVLink_obstacle_distance_message.crc_extra), ("127.0.0.1", 9))
        s = link.latest_scan
        assert s.distances_cm.shape == (72,) and 0.0 < s.increment_deg <= 360.0
        assert math.isfinite(s.angle_offset_deg) and s.min_distance_cm <= s.max_distance_cm
    assert link.latest == before["latest"] and link.armed and link.mode == "offboard"


async def test_link_command_ack_hostile(link):
    loop = asyncio.get_running_loop()
    fut = loop.create_future()
    link._acks[M.MAV_CMD_COMPONENT_ARM_DISARM] = fut
    before = link_snapshot(link)
    for cmd in list(range(0, 65536, 251)) + [65535]:
        if cmd != M.MAV_CMD_COMPONENT_ARM_DISARM:
            _feed_link(link, M.MAVLink_command_ack_message(cmd, 0, 0, 0, 245, 191))
    # an ACK for the pending command addressed to another client, and IN_PROGRESS
    _feed_link(link, M.MAVLink_command_ack_message(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 77, 1))
    _feed_link(link, M.MAVLink_command_ack_message(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_IN_PROGRESS, 50, 0, 245, 191))
    snap = link_snapshot(link)
    snap.pop("last_rx_mono")
    before.pop("last_rx_mono")
    assert snap == before and not fut.done()
    # an unknown result for a pending command: a clean LinkError, not an exception elsewhere
    link._acks.pop(M.MAV_CMD_COMPONENT_ARM_DISARM)

    async def fake_ack():
        await asyncio.sleep(0.05)
        _feed_link(link, M.MAVLink_command_ack_message(M.MAV_CMD_COMPONENT_ARM_DISARM, 200, 0, 0, 245, 191))

    task = asyncio.create_task(fake_ack())
    with pytest.raises(LinkError, match="refused: 200"):
        await link._command_ok(M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), "arming", 2.0)
    await task
    assert link.armed is True  # the HEARTBEAT says armed; an ACK does not change that


async def test_link_heartbeat_unknown_autopilots_components_and_modes(link):
    before = link_snapshot(link)
    for ap in range(256):
        if ap not in (M.MAV_AUTOPILOT_PX4, M.MAV_AUTOPILOT_ARDUPILOTMEGA):
            _feed_link(link, M.MAVLink_heartbeat_message(2, ap, 0, 0x12345678, M.MAV_STATE_EMERGENCY, 3))
    for comp in (0, 2, 100, 191, 255):  # another component of the vehicle, even claiming PX4
        _feed_link(link, M.MAVLink_heartbeat_message(2, M.MAV_AUTOPILOT_PX4, 0, 0, M.MAV_STATE_EMERGENCY, 3), comp=comp)
    for status in (9, 100, 255):  # no such MAV_STATE
        _feed_link(link, M.MAVLink_heartbeat_message(2, M.MAV_AUTOPILOT_PX4, 0x99, P.PX4_MODES["offboard"], status, 3))
    _feed_link(link, M.MAVLink_heartbeat_message(2, M.MAV_AUTOPILOT_PX4, 0, 0, M.MAV_STATE_EMERGENCY, 3), sysid=9)
    snap = link_snapshot(link)
    assert snap == before, "a foreign or malformed HEARTBEAT changed the link"
    assert link.stats["rx_foreign_heartbeats"] == 253 + 5  # (MAV_AUTOPILOT_INVALID: another GCS, not counted)
    # the autopilot in a mode this bridge does not know: shown as unknown (it is not offboard)
    _feed_link(link, M.MAVLink_heartbeat_message(2, M.MAV_AUTOPILOT_PX4, 0x99, P.px4_custom_mode(9), M.MAV_STATE_ACTIVE, 3))
    assert link.mode.startswith("unknown") and link.stats["rx_unknown_mode"] == 1 and link.armed


async def test_link_global_position_and_extended_state_hostile(link):
    before = link_snapshot(link)
    bad = link.stats["rx_bad_values"]
    i32 = (-2**31, 2**31 - 1)
    cases = [(lat, 85455940, 493000, 5000) for lat in i32 + (900000001,)]
    cases += [(473977420, lon, 493000, 5000) for lon in i32]
    cases += [(473977420, 85455940, alt, rel) for alt, rel in ((2**31 - 1, 0), (-2**31, 0), (493000, 2**31 - 1),
                                                               (493000, -2**31), (20_000_000, 0))]
    for lat, lon, alt, rel in cases:
        _feed_link(link, M.MAVLink_global_position_int_message(100, lat, lon, alt, rel, 0, 0, 0, 0))
    for ls in (5, 99, 255):
        _feed_link(link, M.MAVLink_extended_sys_state_message(0, ls))
    assert link_snapshot(link) == before and link.amsl_offset_m == pytest.approx(488.0)
    assert link.stats["rx_bad_values"] == bad + len(cases) + 3


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=1, max_size=50), st.integers(0, 255))
def test_link_statustext_binary_garbage(raw, severity):
    async def go():
        lk = await MavlinkLink.open("udpout:127.0.0.1:9", target_system=1)
        try:
            before = len(lk.status_texts)
            _feed_link(lk, M.MAVLink_statustext_message(severity, raw))
            if len(lk.status_texts) > before:  # kept only as printable text of a real severity
                _, sev, text = lk.status_texts[-1]
                assert sev <= M.MAV_SEVERITY_DEBUG and text.isprintable() and "\ufffd" not in text
            else:
                assert lk.stats["rx_bad_values"] == 1
        finally:
            await lk.close()

    asyncio.run(go())


def test_link_decodes_only_the_frames_it_reads():
    """A datagram of clean frames: the target's frames of the messages the link reads are
    decoded, the others (another system's, POSITION_TARGET_LOCAL_NED, SYS_STATUS) only
    counted; the state and every counter are those of decoding everything
    (``decoded_ids`` None), and a frame that is not read still shows the link alive."""
    frames = [frame(_lpn(x=12.0), 1, 1),
              frame(M.MAVLink_position_target_local_ned_message(200, 1, 0x5C7, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0), 1, 1),
              frame(M.MAVLink_sys_status_message(0, 0, 0, 100, 16200, 500, 90, 0, 0, 0, 0, 0, 0), 1, 1),
              frame(_lpn(x=99.0), 2, 1)]

    async def feed(ids, datagrams):
        lk = await MavlinkLink.open("udpout:127.0.0.1:9", target_system=1)
        lk.decoded_ids = ids
        decoded = []
        dec, fast = lk._mav.decode, P.decode_frame  # the codec's decode, and the clean frames' one
        lk._mav.decode = lambda buf: decoded.append(P.frame_msgid(bytes(buf))) or dec(buf)
        P.decode_frame = lambda f: decoded.append(P.frame_msgid(f)) or fast(f)
        try:
            for d in datagrams:
                lk._on_datagram(d, ("127.0.0.1", 9))
            snap = link_snapshot(lk)
            snap.pop("last_rx_mono")
            return snap, lk.stats, decoded, lk.last_rx_mono
        finally:
            P.decode_frame = fast
            await lk.close()

    some, some_stats, some_decoded, _ = asyncio.run(feed(HANDLED_IDS, [b"".join(frames)]))
    every, every_stats, every_decoded, _ = asyncio.run(feed(None, [b"".join(frames)]))
    assert some_decoded == [M.MAVLINK_MSG_ID_LOCAL_POSITION_NED]
    assert len(every_decoded) == 4
    assert some == every and some_stats == every_stats
    assert some["latest"].pos_ned_m == (12.0, 21.0) and some_stats["rx_other_system"] == 1
    assert some_stats["rx_packets"] == 4
    _, _, decoded, alive = asyncio.run(feed(frozenset({M.MAVLINK_MSG_ID_LOCAL_POSITION_NED}), frames[1:3]))
    assert decoded == [] and alive is not None  # nothing read, but the target's link is alive
