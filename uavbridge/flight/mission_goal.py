"""``uavbridge fly --goal-from-mission``: the goal is the last NAV_WAYPOINT of the mission a
ground station uploaded to the leader's vehicle.

Before the agents start, the leader's vehicle (its ``--connect`` URL) is asked for its
mission with the MAVLink mission protocol as a ground station downloads it
(https://mavlink.io/en/services/mission.html): MISSION_REQUEST_LIST -> MISSION_COUNT, then
MISSION_REQUEST_INT i -> MISSION_ITEM_INT i for every item (each request re-sent until its
item comes), then MISSION_ACK. :func:`goal_of_items` takes the last MAV_CMD_NAV_WAYPOINT,
converts its latitude/longitude into the mission frame about the mission origin with the
project's one geodesy (:func:`uavbridge.models.geodesy.to_ned`), and the scenario flies to
it (re-validated: inside the arena, not inside an obstacle). The waypoint's altitude is not
used (the mission is flown at the take-off altitude; docs/models.md).

Refused with one line (:class:`MissionGoalError`, a UserError): no answer, no mission, no
NAV_WAYPOINT, a waypoint in a frame that is not global (a local frame would be about that
vehicle's own EKF origin, which the ground station and the agents need not share), a goal
outside the arena. The client is pymavlink's ``mavutil``, a stock client (its own socket:
the agents' links open afterwards).
"""

from __future__ import annotations

import time
from dataclasses import replace

from pymavlink.dialects.v20 import common as mavlink2

from uavbridge.errors import UserError
from uavbridge.models.geodesy import GeodesyError, GeoPoint, from_e7, to_ned
from uavbridge.scenario import Scenario, ScenarioError, parse_scenario

M = mavlink2
#: frames a NAV_WAYPOINT's x/y are latitude/longitude in (MISSION_ITEM_INT: degE7)
GLOBAL_INT_FRAMES = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_INT,
                     M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                     M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
#: a request is re-sent this often (s) until answered; the whole download's limit (s)
RETRY_S = 0.5
DOWNLOAD_TIMEOUT_S = 15.0
#: most items downloaded (a mission longer than this is refused rather than walked)
MAX_ITEMS = 1000
FLAG = "--goal-from-mission"


class MissionGoalError(UserError):
    """No goal can be taken from the leader's mission (one line)."""


def goal_of_items(items: list, origin: GeoPoint, sysid: int) -> tuple[float, float]:
    """(north, east) m about ``origin`` of the last NAV_WAYPOINT of ``items`` (MISSION_ITEM_INT
    messages or anything with their frame/command/x/y fields)."""
    if not items:
        raise MissionGoalError(f"{FLAG}: vehicle {sysid} (the leader) has no mission: upload one with a NAV_WAYPOINT "
                               f"first (QGroundControl, MAVProxy `wp load`, MAVSDK mission upload)")
    wps = [it for it in items if int(it.command) == M.MAV_CMD_NAV_WAYPOINT]
    if not wps:
        raise MissionGoalError(f"{FLAG}: the mission of vehicle {sysid} (the leader) has {len(items)} item(s) and no "
                               f"NAV_WAYPOINT")
    wp = wps[-1]
    if int(wp.frame) not in GLOBAL_INT_FRAMES:
        raise MissionGoalError(f"{FLAG}: the last NAV_WAYPOINT of vehicle {sysid} (item {int(wp.seq)}) is in frame "
                               f"{int(wp.frame)}, not a global (latitude/longitude) frame")
    try:
        p = from_e7(int(wp.x), int(wp.y), 0)
    except GeodesyError as exc:
        raise MissionGoalError(f"{FLAG}: the last NAV_WAYPOINT of vehicle {sysid} (item {int(wp.seq)}): {exc}") from None
    north, east, _down = to_ned(GeoPoint(p.lat_deg, p.lon_deg, origin.alt_m), origin)
    return north, east


def scenario_with_goal(sc: Scenario, goal_m: tuple[float, float], sysid: int) -> Scenario:
    """``sc`` flying to ``goal_m``, checked as a scenario file's goal is (one line if not)."""
    doc = sc.to_json()
    doc["goal"] = [float(goal_m[0]), float(goal_m[1])]
    try:
        out = parse_scenario(doc, f"{FLAG} (vehicle {sysid}'s last NAV_WAYPOINT)")
    except ScenarioError as exc:
        raise MissionGoalError(str(exc)) from None
    return replace(out, formation=sc.formation)


def mavutil_url(url: str) -> str:
    """A ``--connect`` URL (:func:`uavbridge.mavlink.link.parse_url`) as pymavlink's
    ``mavlink_connection`` spells it (its ``udp:`` listens; ours sends)."""
    from uavbridge.mavlink.link import parse_url
    direction, host, port = parse_url(url)
    return {"in": "udpin", "out": "udpout", "tcp": "tcp"}[direction] + f":{host}:{port}"


def download_mission(url: str, sysid: int, *, signing_key: bytes | None = None,
                     timeout_s: float = DOWNLOAD_TIMEOUT_S) -> list:
    """The MISSION_ITEM_INTs of vehicle ``sysid``'s mission (mission_type MISSION), from its
    MAVLink ``url``; MissionGoalError when it does not answer in ``timeout_s``."""
    from pymavlink import mavutil
    try:
        conn = mavutil.mavlink_connection(mavutil_url(url), source_system=245, source_component=190, retries=2,
                                          dialect="common")
    except (OSError, ValueError) as exc:
        raise MissionGoalError(f"{FLAG}: {url}: cannot connect ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        if signing_key is not None:
            conn.setup_signing(signing_key, sign_outgoing=True)
        return _download(conn, url, sysid, time.monotonic() + timeout_s)
    finally:
        conn.close()


def _download(conn, url: str, sysid: int, deadline: float) -> list:
    mav = conn.mav
    comp = None
    # a HEARTBEAT from the vehicle's autopilot first (udpout: ours makes us its destination)
    while comp is None:
        _deadline(deadline, url, sysid, "a HEARTBEAT")
        mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
        m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=RETRY_S)
        if m is not None and m.get_srcSystem() == sysid and m.autopilot != M.MAV_AUTOPILOT_INVALID:
            comp = m.get_srcComponent()

    def ask(send, want: str, ok):
        while True:
            _deadline(deadline, url, sysid, want)
            send()
            end = time.monotonic() + RETRY_S
            while time.monotonic() < end:
                m = conn.recv_match(type=[want, "MISSION_ACK"], blocking=True, timeout=max(0.01, end - time.monotonic()))
                if m is None or m.get_srcSystem() != sysid:
                    continue
                if m.get_type() == "MISSION_ACK":
                    if m.type != M.MAV_MISSION_ACCEPTED:
                        raise MissionGoalError(f"{FLAG}: vehicle {sysid} refused the mission download "
                                               f"(MAV_MISSION_RESULT {m.type})")
                    continue
                if ok(m):
                    return m

    count = ask(lambda: mav.mission_request_list_send(sysid, comp, M.MAV_MISSION_TYPE_MISSION), "MISSION_COUNT",
                lambda m: getattr(m, "mission_type", 0) == M.MAV_MISSION_TYPE_MISSION).count
    if count > MAX_ITEMS:
        raise MissionGoalError(f"{FLAG}: vehicle {sysid}'s mission has {count} items (at most {MAX_ITEMS})")
    items = []
    for seq in range(count):
        items.append(ask(lambda s=seq: mav.mission_request_int_send(sysid, comp, s, M.MAV_MISSION_TYPE_MISSION),
                         "MISSION_ITEM_INT", lambda m, s=seq: m.seq == s))
    mav.mission_ack_send(sysid, comp, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION)
    return items


def _deadline(deadline: float, url: str, sysid: int, what: str) -> None:
    if time.monotonic() > deadline:
        raise MissionGoalError(f"{FLAG}: no {what} from vehicle {sysid} at {url} within {DOWNLOAD_TIMEOUT_S:g} s")


def goal_from_mission(sc: Scenario, url: str, sysid: int, origin: GeoPoint, signing_key: bytes | None = None
                      ) -> Scenario:
    """``sc`` flying to the last NAV_WAYPOINT of vehicle ``sysid``'s mission at ``url``."""
    items = download_mission(url, sysid, signing_key=signing_key)
    return scenario_with_goal(sc, goal_of_items(items, origin, sysid), sysid)
