"""The mission protocol state machine (sim_sitl.mission) on its own: decoded messages in,
messages to send out, wall clock passed in. No sockets."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sim_sitl import mission as MS

M = mavlink2
GCS = (255, 190)
OTHER = (246, 1)


def _msg(cls, *args, src=GCS):
    m = cls(*args)
    m._header = mavlink2.MAVLink_header(m.id, srcSystem=src[0], srcComponent=src[1])
    return m


def _count(n, mtype=MS.MISSION, src=GCS):
    return _msg(M.MAVLink_mission_count_message, 1, 1, n, mtype, src=src)


def _item(seq, lat=47.4, lon=8.5, alt=10.0, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd=M.MAV_CMD_NAV_WAYPOINT,
          src=GCS, mtype=MS.MISSION):
    return _msg(M.MAVLink_mission_item_int_message, 1, 1, seq, frame, cmd, 0, 1, 0.0, 0.0, 0.0, math.nan,
                int(round(lat * 1e7)), int(round(lon * 1e7)), alt, mtype, src=src)


def _names(outs):
    return [o.name for o in outs]


def _ack_type(outs):
    acks = [o for o in outs if o.name == "MISSION_ACK"]
    assert len(acks) == 1, outs
    return acks[0].fields["type"]


def _upload(mp, n, t=0.0):
    out = mp.on_message(_count(n), t)
    for seq in range(n):
        assert out[0].name == "MISSION_REQUEST_INT" and out[0].fields["seq"] == seq
        assert out[0].fields["target_system"] == GCS[0] and out[0].fields["target_component"] == GCS[1]
        out = mp.on_message(_item(seq, lat=47.4 + seq * 1e-4), t)
    return out


def test_upload_then_download_round_trip():
    mp = MS.MissionProtocol(1)
    out = _upload(mp, 3)
    assert _ack_type(out) == M.MAV_MISSION_ACCEPTED and not mp.busy
    assert [it.x for it in mp.items] == [int(round((47.4 + s * 1e-4) * 1e7)) for s in range(3)]
    cur = [o for o in out if o.name == "MISSION_CURRENT"][0]
    assert cur.fields["total"] == 3 and cur.fields["mission_state"] == M.MISSION_STATE_NOT_STARTED

    out = mp.on_message(_msg(M.MAVLink_mission_request_list_message, 1, 1, MS.MISSION), 1.0)
    assert _names(out) == ["MISSION_COUNT"] and out[0].fields["count"] == 3 and mp.busy
    for seq in range(3):
        out = mp.on_message(_msg(M.MAVLink_mission_request_int_message, 1, 1, seq, MS.MISSION), 1.0)
        assert _names(out) == ["MISSION_ITEM_INT"]
        f = out[0].fields
        assert f["seq"] == seq and f["x"] == mp.items[seq].x and f["current"] == int(seq == 0)
    # the legacy MISSION_REQUEST is answered with a float MISSION_ITEM in degrees
    out = mp.on_message(_msg(M.MAVLink_mission_request_message, 1, 1, 2, MS.MISSION), 1.0)
    assert _names(out) == ["MISSION_ITEM"] and out[0].fields["x"] == pytest.approx(47.4002)
    assert mp.on_message(_msg(M.MAVLink_mission_ack_message, 1, 1, 0, MS.MISSION), 1.0) == [] and not mp.busy
    assert mp.first_waypoint() is mp.items[0]


def test_empty_mission_is_count_zero_and_clear_all():
    mp = MS.MissionProtocol(1)
    out = mp.on_message(_msg(M.MAVLink_mission_request_list_message, 1, 1, MS.MISSION), 0.0)
    assert _names(out) == ["MISSION_COUNT"] and out[0].fields["count"] == 0 and not mp.busy
    assert mp.current_message().fields["mission_state"] == M.MISSION_STATE_NO_MISSION
    _upload(mp, 2)
    out = mp.on_message(_msg(M.MAVLink_mission_clear_all_message, 1, 1, MS.MISSION), 1.0)
    assert _ack_type(out) == M.MAV_MISSION_ACCEPTED and mp.items == []
    _upload(mp, 2)
    assert _ack_type(mp.on_message(_count(0), 2.0)) == M.MAV_MISSION_ACCEPTED and mp.items == []


def test_upload_error_codes_keep_the_old_mission():
    mp = MS.MissionProtocol(1, capacity=5)
    _upload(mp, 2)
    old = list(mp.items)
    assert _ack_type(mp.on_message(_count(6), 0.0)) == M.MAV_MISSION_NO_SPACE
    cases = [
        (_item(1), M.MAV_MISSION_INVALID_SEQUENCE),  # item 0 was requested
        (_item(0, frame=M.MAV_FRAME_LOCAL_NED), M.MAV_MISSION_UNSUPPORTED_FRAME),
        (_item(0, cmd=M.MAV_CMD_DO_FLIGHTTERMINATION), M.MAV_MISSION_UNSUPPORTED),
        (_item(0, lat=91.0), M.MAV_MISSION_INVALID_PARAM5_X),
        (_item(0, lon=-181.0), M.MAV_MISSION_INVALID_PARAM6_Y),
        (_item(0, alt=math.inf), M.MAV_MISSION_INVALID_PARAM7),
    ]
    for bad, code in cases:
        assert _names(mp.on_message(_count(3), 0.0)) == ["MISSION_REQUEST_INT"]
        assert _ack_type(mp.on_message(bad, 0.0)) == code, bad
        assert not mp.busy and mp.items == old
    # an item with no upload in progress
    assert _ack_type(mp.on_message(_item(0), 0.0)) == M.MAV_MISSION_ERROR
    # a second client while an upload runs: busy
    mp.on_message(_count(3), 0.0)
    assert _ack_type(mp.on_message(_count(2, src=OTHER), 0.0)) == M.MAV_MISSION_ERROR
    assert _ack_type(mp.on_message(_item(0, src=OTHER), 0.0)) == M.MAV_MISSION_ERROR
    # the client cancels
    assert mp.on_message(_msg(M.MAVLink_mission_ack_message, 1, 1, M.MAV_MISSION_OPERATION_CANCELLED, MS.MISSION),
                         0.0) == []
    assert not mp.busy and mp.items == old


def test_download_out_of_range_is_invalid_sequence():
    mp = MS.MissionProtocol(1)
    _upload(mp, 2)
    out = mp.on_message(_msg(M.MAVLink_mission_request_int_message, 1, 1, 2, MS.MISSION), 0.0)
    assert _ack_type(out) == M.MAV_MISSION_INVALID_SEQUENCE


def test_retries_then_timeout_keep_the_old_mission():
    mp = MS.MissionProtocol(1)
    _upload(mp, 1)
    old = list(mp.items)
    mp.on_message(_count(2), 10.0)
    mp.on_message(_item(0), 10.0)
    assert mp.tick(10.1) == []  # not yet time to re-request
    out = mp.tick(10.0 + MS.RETRY_S)
    assert _names(out) == ["MISSION_REQUEST_INT"] and out[0].fields["seq"] == 1
    assert mp.on_message(_item(0), 10.3) == []  # a duplicate of a stored item: ignored
    out = mp.tick(10.0 + MS.TIMEOUT_S + 0.1)
    assert _names(out) == ["STATUSTEXT"] and not mp.busy and mp.items == old
    assert mp.counters["mission_timeouts"] == 1


def test_resent_last_item_is_acked_again():
    mp = MS.MissionProtocol(1)
    _upload(mp, 2)
    assert _ack_type(mp.on_message(_item(1), 1.0)) == M.MAV_MISSION_ACCEPTED


def test_fence_and_rally_are_not_stored():
    mp = MS.MissionProtocol(1)
    for mtype in (MS.FENCE, MS.RALLY):
        out = mp.on_message(_msg(M.MAVLink_mission_request_list_message, 1, 1, mtype), 0.0)
        assert _names(out) == ["MISSION_COUNT"] and out[0].fields["count"] == 0
        assert out[0].fields["mission_type"] == mtype
        assert _ack_type(mp.on_message(_count(3, mtype), 0.0)) == M.MAV_MISSION_UNSUPPORTED
        assert _ack_type(mp.on_message(_count(0, mtype), 0.0)) == M.MAV_MISSION_ACCEPTED
    assert _ack_type(mp.on_message(_count(1, 7), 0.0)) == M.MAV_MISSION_UNSUPPORTED
    assert not mp.busy and mp.items == []


def test_set_current():
    mp = MS.MissionProtocol(1)
    _upload(mp, 3)
    out = mp.on_message(_msg(M.MAVLink_mission_set_current_message, 1, 1, 2), 0.0)
    assert _names(out) == ["MISSION_CURRENT"] and out[0].fields["seq"] == 2 and mp.current == 2
    out = mp.on_message(_msg(M.MAVLink_mission_set_current_message, 1, 1, 3), 0.0)
    assert _ack_type(out) == M.MAV_MISSION_INVALID_SEQUENCE and mp.current == 2


def test_float_items_are_converted_and_stay_servable():
    mp = MS.MissionProtocol(1)
    mp.on_message(_count(2), 0.0)
    wp = _msg(M.MAVLink_mission_item_message, 1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_WAYPOINT, 0, 1,
              0.0, 0.0, 0.0, math.nan, 47.3977421, 8.5455941, 12.0, MS.MISSION)
    assert _names(mp.on_message(wp, 0.0)) == ["MISSION_REQUEST_INT"]
    # a DO item whose x/y are not finite or do not fit an int32: stored as "unused"
    jump = _msg(M.MAVLink_mission_item_message, 1, 1, 1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_JUMP, 0, 1,
                0.0, 3.0, 0.0, 0.0, math.nan, 1e12, 0.0, MS.MISSION)
    assert _ack_type(mp.on_message(jump, 0.0)) == M.MAV_MISSION_ACCEPTED
    assert (mp.items[0].x, mp.items[0].y) == (473977421, 85455941)
    assert (mp.items[1].x, mp.items[1].y) == (MS.INT32_MAX, MS.INT32_MAX)
    out = mp.item_message(1, GCS)
    M.MAVLink_mission_item_int_message(**out.fields).pack(M.MAVLink(None))  # packs: valid int32 fields
    bad = _msg(M.MAVLink_mission_item_message, 1, 1, 0, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, 0, 1,
               0.0, 0.0, 0.0, 0.0, math.nan, 8.5, 10.0, MS.MISSION)
    mp.on_message(_count(1), 1.0)
    assert _ack_type(mp.on_message(bad, 1.0)) == M.MAV_MISSION_INVALID_PARAM5_X


def test_equality_is_the_stored_mission_and_transfer():
    a, b = MS.MissionProtocol(1), MS.MissionProtocol(1)
    assert a == b
    a.on_message(_item(0), 0.0)  # refused (no upload): only a counter changes
    assert a == b and a.counters != b.counters
    _upload(a, 1)
    assert a != b


# ---------------------------------------------------------------------------- execution (AUTO)
def _stored(cmds):
    mp = MS.MissionProtocol(1)
    mp.on_message(_count(len(cmds)), 0.0)
    for seq, cmd in enumerate(cmds):
        frame = M.MAV_FRAME_MISSION if cmd not in MS.FLOWN else M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        mp.on_message(_item(seq, cmd=cmd, frame=frame), 0.0)
    assert len(mp.items) == len(cmds)
    return mp


def test_auto_flies_nav_items_and_passes_over_the_others():
    mp = _stored([M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_CONDITION_YAW, M.MAV_CMD_NAV_WAYPOINT])
    assert mp.target() is None and mp.current_message().fields["mission_state"] == M.MISSION_STATE_NOT_STARTED
    assert mp.start() and mp.current == 1 and mp.target() is mp.items[1]
    assert mp.current_message().fields["mission_state"] == M.MISSION_STATE_ACTIVE
    action, outs = mp.reached()
    assert action == MS.NEXT and _names(outs) == ["MISSION_ITEM_REACHED", "MISSION_CURRENT"]
    assert outs[0].fields["seq"] == 1 and outs[1].fields["seq"] == 3 and mp.current == 3
    action, outs = mp.reached()
    assert action == MS.HOLD and outs[0].fields["seq"] == 3
    assert mp.current_message().fields["mission_state"] == M.MISSION_STATE_COMPLETE
    assert mp.target() is mp.items[3]  # held at the last waypoint
    assert mp.reached() == (MS.HOLD, [])  # nothing more to reach
    assert mp.start() and mp.current == 1  # AUTO again after COMPLETE: from the start


def test_auto_land_loiter_pause_and_nothing_to_fly():
    mp = _stored([M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LAND])
    assert mp.start()
    mp.reached()
    assert mp.reached()[0] == MS.LAND
    mp = _stored([M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_WAYPOINT])
    assert mp.start() and mp.reached()[0] == MS.HOLD and mp.current == 0  # loiters there for good
    mp = _stored([M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_WAYPOINT])
    assert mp.start()
    mp.reached()
    mp.pause()
    assert mp.target() is None and mp.current == 1
    assert mp.start() and mp.current == 1  # resumed where it was
    assert not _stored([M.MAV_CMD_DO_CHANGE_SPEED]).start()
    assert not MS.MissionProtocol(1).start()
    wp = MS.Item(M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, 1, 0.0, 5.0, 0.0, 0.0, 0, 0, 10.0)
    assert mp.accept_radius_m(wp) == 5.0
    assert mp.accept_radius_m(MS.Item(M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, 1, 0.0, 0.0, 0.0, 0.0, 0, 0,
                                      10.0)) == MS.ACCEPT_RADIUS_M
