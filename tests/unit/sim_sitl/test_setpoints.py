"""Setpoint decoding and resolution (sim_sitl.setpoints) on their own: masks, frames,
the position controller, the vertical channel. No sockets."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sim_sitl import geodesy
from sim_sitl import setpoints as S
from uavbridge.mavlink import protocol as P

M = mavlink2
POSE = S.Pose(100.0, 200.0, -10.0, math.pi / 2)  # heading east
LIM = S.Limits(kp_xy=1.0, kp_z=1.0, max_xy_m_s=5.0, max_up_m_s=3.0, max_down_m_s=1.5)
#: position only (x, y, z used; velocity, acceleration, yaw, yaw rate ignored)
POS = 0x0DF8
POS_VEL = 0x0DC0
VEL_VZ_IGNORED = P.TYPEMASK_VELOCITY_YAW_RATE | P.POSITION_TARGET_TYPEMASK_VZ_IGNORE


def _local(mask, frame=M.MAV_FRAME_LOCAL_NED, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), yaw=0.0, yaw_rate=0.0):
    return M.MAVLink_set_position_target_local_ned_message(7, 1, 1, frame, mask, *pos, *vel, 0.0, 0.0, 0.0, yaw,
                                                           yaw_rate)


def test_velocity_yaw_rate_stream_resolves_to_itself():
    # the agents' stream: velocity + yaw rate in LOCAL_NED, vz 0 -> exactly what it says
    sp = S.decode_local(_local(P.TYPEMASK_VELOCITY_YAW_RATE, vel=(3.25, -1.5, 0.0), yaw_rate=0.3), POSE)
    assert sp.pos_ned_m is None and sp.down_m is None and sp.vz_m_s == 0.0 and sp.stamp_ms == 7
    v, wr, vz = S.resolve(sp, POSE, LIM)
    assert v.tolist() == [3.25, -1.5] and wr == 0.3 and vz == 0.0
    # vz ignored: the altitude is held
    v, wr, vz = S.resolve(S.decode_local(_local(VEL_VZ_IGNORED, vel=(1.0, 0.0, 2.0)), POSE), POSE, LIM)
    assert vz is None


def test_body_velocity_is_rotated_by_the_heading_now():
    sp = S.decode_local(_local(P.TYPEMASK_VELOCITY, frame=M.MAV_FRAME_BODY_NED, vel=(2.0, 1.0, 0.0)), POSE)
    v, wr, _ = S.resolve(sp, POSE, LIM)
    assert v == pytest.approx([-1.0, 2.0]) and wr is None  # forward = east, right = south


def test_position_setpoint_is_p_on_the_error_clipped():
    sp = S.decode_local(_local(POS, pos=(102.0, 201.0, -12.0)), POSE)
    assert sp.pos_ned_m == (102.0, 201.0) and sp.down_m == -12.0 and sp.vz_m_s is None
    v, wr, vz = S.resolve(sp, POSE, LIM)
    assert v == pytest.approx([2.0, 1.0]) and wr is None and vz == pytest.approx(-2.0)
    far = S.decode_local(_local(POS, pos=(200.0, 200.0, -100.0)), POSE)
    v, _, vz = S.resolve(far, POSE, LIM)
    assert v == pytest.approx([5.0, 0.0]) and vz == -LIM.max_up_m_s  # clipped to the speed limits
    down = S.decode_local(_local(POS, pos=(100.0, 200.0, 0.0)), POSE)
    assert S.resolve(down, POSE, LIM)[2] == LIM.max_down_m_s


def test_position_with_velocity_feed_forward():
    sp = S.decode_local(_local(POS_VEL, pos=(101.0, 200.0, -10.0), vel=(1.0, 0.5, 0.25)), POSE)
    v, _, vz = S.resolve(sp, POSE, LIM)
    assert v == pytest.approx([2.0, 0.5]) and vz == pytest.approx(0.25)


@pytest.mark.parametrize("frame, target", [
    (M.MAV_FRAME_LOCAL_NED, (3.0, 4.0)),  # absolute
    (M.MAV_FRAME_BODY_NED, (3.0, 4.0)),  # position as LOCAL_NED
    (M.MAV_FRAME_LOCAL_OFFSET_NED, (103.0, 204.0)),  # offset from the position at receipt, NED
    (M.MAV_FRAME_BODY_OFFSET_NED, (96.0, 203.0)),  # offset forward (east) 3, right (south) 4
    (M.MAV_FRAME_BODY_FRD, (96.0, 203.0)),
])
def test_position_frames(frame, target):
    sp = S.decode_local(_local(POS, frame=frame, pos=(3.0, 4.0, -1.0)), POSE)
    assert sp.pos_ned_m == pytest.approx(target)
    assert sp.down_m == pytest.approx(-1.0 if frame in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_NED) else -11.0)


def test_vertical_velocity_climbs_and_is_clipped():
    mask = P.TYPEMASK_VELOCITY  # vx, vy, vz used
    assert S.resolve(S.decode_local(_local(mask, vel=(0.0, 0.0, -1.0)), POSE), POSE, LIM)[2] == -1.0
    assert S.resolve(S.decode_local(_local(mask, vel=(0.0, 0.0, -9.0)), POSE), POSE, LIM)[2] == -3.0
    assert S.resolve(S.decode_local(_local(mask, vel=(0.0, 0.0, 9.0)), POSE), POSE, LIM)[2] == 1.5


def test_absolute_yaw_servo():
    sp = S.decode_local(_local(P.TYPEMASK_VELOCITY_YAW, vel=(1.0, 0.0, 0.0), yaw=math.pi / 2 + 0.1), POSE)
    assert S.resolve(sp, POSE, LIM)[1] == pytest.approx(S.YAW_GAIN * 0.1)


@pytest.mark.parametrize("kw", [
    dict(mask=0x0C38),  # acceleration used
    dict(mask=POS | P.POSITION_TARGET_TYPEMASK_Y_IGNORE | P.POSITION_TARGET_TYPEMASK_Z_IGNORE),  # x without y
    dict(mask=P.TYPEMASK_VELOCITY | P.POSITION_TARGET_TYPEMASK_VY_IGNORE),  # vx without vy
    dict(mask=0x0DFF),  # nothing horizontal
    dict(mask=P.TYPEMASK_VELOCITY, vel=(math.nan, 0.0, 0.0)),
    dict(mask=P.TYPEMASK_VELOCITY, vel=(0.0, 0.0, math.inf)),  # vz used and not finite
    dict(mask=P.TYPEMASK_VELOCITY, vel=(2e3, 0.0, 0.0)),
    dict(mask=POS, pos=(math.nan, 0.0, 0.0)),
    dict(mask=POS, pos=(2e6, 0.0, 0.0)),
    dict(mask=P.TYPEMASK_VELOCITY_YAW_RATE, yaw_rate=math.inf),
    dict(mask=P.TYPEMASK_VELOCITY, frame=M.MAV_FRAME_GLOBAL_INT),
])
def test_malformed_or_unflyable_setpoints_are_refused(kw):
    assert S.decode_local(_local(**kw), POSE) is None


def test_velocity_only_ignores_a_garbage_position():
    # position ignored by the mask: its fields may hold anything
    sp = S.decode_local(_local(P.TYPEMASK_VELOCITY_YAW_RATE, pos=(math.nan, math.inf, 1e9), vel=(1.0, 2.0, 0.0)), POSE)
    assert sp is not None and sp.pos_ned_m is None


def test_global_int_through_the_geodesy():
    lat0, lon0, home_alt = 47.397742, 8.545594, 488.0
    lat, lon = geodesy.ned_to_geo(150.0, -40.0, lat0, lon0)

    def to_ned(la, lo):
        return geodesy.geo_to_ned(la, lo, lat0, lon0)

    def msg(frame, alt, mask=POS):
        return M.MAVLink_set_position_target_global_int_message(0, 1, 1, frame, mask, int(round(lat * 1e7)),
                                                                int(round(lon * 1e7)), alt, 0, 0, 0, 0, 0, 0, 0, 0)

    rel = S.decode_global(msg(M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 12.0), to_ned, home_alt)
    assert rel.pos_ned_m == pytest.approx((150.0, -40.0), abs=0.02) and rel.down_m == -12.0
    amsl = S.decode_global(msg(M.MAV_FRAME_GLOBAL_INT, home_alt + 7.0), to_ned, home_alt)
    assert amsl.down_m == pytest.approx(-7.0)
    assert S.decode_global(msg(M.MAV_FRAME_LOCAL_NED, 1.0), to_ned, home_alt) is None
    bad = M.MAVLink_set_position_target_global_int_message(0, 1, 1, M.MAV_FRAME_GLOBAL_INT, POS, 91 * 10**7, 0, 1.0,
                                                           0, 0, 0, 0, 0, 0, 0, 0)
    assert S.decode_global(bad, to_ned, home_alt) is None


def test_geodesy_round_trip():
    for n, e in [(0.0, 0.0), (512.5, -300.25), (-1000.0, 2500.0)]:
        lat, lon = geodesy.ned_to_geo(n, e, 47.4, 8.5)
        assert geodesy.geo_to_ned(lat, lon, 47.4, 8.5) == pytest.approx((n, e), abs=1e-6)



def test_position_yaw_is_taken_at_the_target():
    pos_yaw = 0x09F8  # position + yaw
    far = S.decode_local(_local(pos_yaw, pos=(110.0, 200.0, -10.0), yaw=0.0), POSE)
    assert S.resolve(far, POSE, LIM)[1] is None  # on the way: the heading follows the path
    near = S.decode_local(_local(pos_yaw, pos=(100.1, 200.0, -10.0), yaw=0.0), POSE)
    assert S.resolve(near, POSE, LIM)[1] == pytest.approx(S.YAW_GAIN * -math.pi / 2)
