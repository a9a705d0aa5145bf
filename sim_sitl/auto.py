"""What a vehicle flies on its own: the stored mission in AUTO (PX4 AUTO.MISSION, ArduCopter
AUTO), MAV_CMD_DO_REPOSITION (PX4: fly there in Hold; ArduPilot: a GUIDED position target)
and MAV_CMD_MISSION_START. Pure functions of the vehicle, its pose and the SITL's geodesy
(``to_local(lat_deg, lon_deg) -> (north, east)`` in the vehicle's own local frame).

Each produces a position target (:class:`sim_sitl.setpoints.Setpoint`) that the vehicle's
ordinary position controller (:func:`sim_sitl.setpoints.resolve`) turns into the velocity
the shared step pipeline flies: no second copy of the physics. Item bookkeeping (which is
current, reached, complete) is :class:`sim_sitl.mission.MissionProtocol`'s.
"""

from __future__ import annotations

import math
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

from sim_sitl.mission import GLOBAL_FRAMES, LAND, Item, Out
from sim_sitl.setpoints import Pose, Setpoint
from sim_sitl.vehicle import AIR, AUTO_MODE, DENIED, Vehicle
from uavbridge.mavlink import protocol as P

M = mavlink2
ToLocal = Callable[[float, float], tuple[float, float]]
#: frames whose altitude is AMSL (the others: relative to home; the world is flat)
AMSL_FRAMES = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
COMMANDS = (M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_MISSION_START)


def _down(alt: float, frame: int, home_alt_m: float) -> float:
    return -(alt - home_alt_m) if frame in AMSL_FRAMES else -alt


def position_target(n: float, e: float, down: float | None) -> Setpoint:
    return Setpoint((0.0, 0.0), False, None, None, 0, pos_ned_m=(n, e), down_m=down)


def item_target(it: Item, to_local: ToLocal, home_alt_m: float) -> Setpoint:
    """A mission item's position as a target in the vehicle's local frame."""
    n, e = to_local(it.x / 1e7, it.y / 1e7)
    return position_target(n, e, _down(it.z, it.frame, home_alt_m) if math.isfinite(it.z) else None)


def mission_step(v: Vehicle, pose: Pose, to_local: ToLocal, home_alt_m: float) -> list[Out]:
    """One step of AUTO before the physics: the current item's target, and when it is
    reached (horizontally within its acceptance radius) the next one; returns the messages
    to send (MISSION_ITEM_REACHED, MISSION_CURRENT)."""
    if v.mode != AUTO_MODE[v.personality] or v.phase != AIR or v.crashed:
        return []
    it = v.mission.target()
    if it is None:  # the mission was replaced or cleared meanwhile: hold here
        v.auto_target = None
        return []
    sp = item_target(it, to_local, home_alt_m)
    out: list[Out] = []
    if v.mission.run_state == M.MISSION_STATE_ACTIVE:
        err = math.hypot(sp.pos_ned_m[0] - pose.x_m, sp.pos_ned_m[1] - pose.y_m)  # type: ignore[index]
        if err <= v.mission.accept_radius_m(it):
            action, out = v.mission.reached()
            if action == LAND:
                v.land()
                return out
            nxt = v.mission.target()
            if nxt is not None:
                sp = item_target(nxt, to_local, home_alt_m)
    v.auto_target = sp
    return out


def command(v: Vehicle, cmd: int, fin: list[float | None], frame: int | None, pose: Pose, to_local: ToLocal,
            home_alt_m: float, now_s: float) -> int:
    """MAV_RESULT of MAV_CMD_DO_REPOSITION / MAV_CMD_MISSION_START (``fin``: the seven
    params, None where not finite; ``frame``: COMMAND_INT's, None for COMMAND_LONG, whose
    altitude is AMSL as PX4 reads it)."""
    if cmd == M.MAV_CMD_MISSION_START:
        first = fin[0]
        if first is not None and first > 0:
            if first != int(first) or not v.mission.set_current(int(first)):
                return DENIED
        return v.set_mode_by_name(AUTO_MODE[v.personality], now_s)
    # DO_REPOSITION: param2 bit 0 MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, param5/6 lat/lon
    # (deg; NaN: here), param7 altitude (NaN: this one)
    flags = int(fin[1]) if fin[1] is not None and fin[1] >= 0 else 0
    if (v.personality == P.ARDUPILOT and v.mode != "guided"
            and not flags & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE):
        return DENIED
    if frame is not None and frame not in GLOBAL_FRAMES:
        return DENIED
    lat, lon, alt = fin[4], fin[5], fin[6]
    if (lat is None) != (lon is None):
        return DENIED
    if lat is not None and not (abs(lat) <= 90.0 and abs(lon) <= 180.0):  # type: ignore[operator]
        return DENIED
    n, e = (pose.x_m, pose.y_m) if lat is None else to_local(lat, lon)  # type: ignore[arg-type]
    down = pose.down_m if alt is None else _down(alt, frame if frame is not None else M.MAV_FRAME_GLOBAL, home_alt_m)
    return v.reposition(position_target(n, e, down), now_s)
