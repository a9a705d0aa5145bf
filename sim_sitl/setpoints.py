"""Setpoints as a flight stack reads them: decoding SET_POSITION_TARGET_LOCAL_NED /
SET_POSITION_TARGET_GLOBAL_INT into a :class:`Setpoint`, and :func:`resolve`, the one
place that says what a setpoint means *now* (the NED velocity, yaw rate and vertical speed
the airframe flies this step). Pure functions, no I/O.

Frames (MAVLink common.xml, as PX4 and ArduCopter read them):

* ``LOCAL_NED``: position from the local origin, velocity NED.
* ``LOCAL_OFFSET_NED``: position is an offset from where the vehicle is when the setpoint
  arrives, velocity NED.
* ``BODY_NED``: position as LOCAL_NED, velocity forward/right (rotated by the heading).
* ``BODY_OFFSET_NED`` / ``BODY_FRD``: position is a forward/right/down offset from where the
  vehicle is when the setpoint arrives (rotated by the heading then), velocity forward/right.
* GLOBAL_INT / GLOBAL_RELATIVE_ALT_INT / GLOBAL_TERRAIN_ALT_INT (SET_POSITION_TARGET_GLOBAL_INT):
  lat/lon through :mod:`sim_sitl.geodesy`, altitude AMSL or relative to the origin (the
  world is flat: terrain altitude = relative), velocity NED.

Position setpoints are flown by a P controller on the position error (gain ``kp_xy`` /
``kp_z``) plus the velocity as feed-forward, clipped to the vehicle's horizontal / vertical
speed limits; the result goes down the same velocity path as a velocity setpoint. A
position setpoint's yaw is taken within :data:`YAW_AT_TARGET_M` of the target (on the way
the heading follows the path: the unicycle cannot fly sideways).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from uavbridge.mavlink import protocol as P

FRAMES_NED = (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_LOCAL_OFFSET_NED)
FRAMES_BODY = (mavlink2.MAV_FRAME_BODY_NED, mavlink2.MAV_FRAME_BODY_OFFSET_NED, mavlink2.MAV_FRAME_BODY_FRD)
#: local frames whose position is an offset from the vehicle's position at receipt
FRAMES_OFFSET = (mavlink2.MAV_FRAME_LOCAL_OFFSET_NED, mavlink2.MAV_FRAME_BODY_OFFSET_NED, mavlink2.MAV_FRAME_BODY_FRD)
FRAMES_GLOBAL = (mavlink2.MAV_FRAME_GLOBAL_INT, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                 mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
#: gain of the absolute-yaw servo, 1/s (the rate is clipped to Ω_max by setpoint_to_command)
YAW_GAIN = 4.0
#: a position setpoint's absolute yaw is flown only within this horizontal distance of the
#: target, m: the airframe (the paper's unicycle, eq 7) flies along its heading, so on the
#: way the heading follows the path
YAW_AT_TARGET_M = 0.25
_XY = P.POSITION_TARGET_TYPEMASK_X_IGNORE | P.POSITION_TARGET_TYPEMASK_Y_IGNORE
_VXY = P.POSITION_TARGET_TYPEMASK_VX_IGNORE | P.POSITION_TARGET_TYPEMASK_VY_IGNORE


@dataclass
class Setpoint:
    """A setpoint as accepted: positions already absolute NED (offset frames resolved at
    receipt), velocities still in their frame (NED, or body forward/right when ``body``)."""

    vel_m_s: tuple[float, float]  # in ``frame`` (NED, or body forward/right); (0, 0) when ignored
    body: bool  # BODY_*: rotate the velocity by the current heading
    yaw_rate_rad_s: float | None  # used when the mask asks for it
    yaw_rad: float | None  # absolute yaw target
    stamp_ms: int
    pos_ned_m: tuple[float, float] | None = None  # horizontal position target, NED
    down_m: float | None = None  # vertical position target (NED down, m)
    vz_m_s: float | None = None  # vertical velocity (positive down), used when given


@dataclass(frozen=True)
class Pose:
    """What the flight stack knows of its vehicle when a setpoint arrives or is flown."""

    x_m: float
    y_m: float
    down_m: float
    heading_rad: float


@dataclass(frozen=True)
class Limits:
    """Position-controller gains and speed limits (from the flight stack's parameters)."""

    kp_xy: float
    kp_z: float
    max_xy_m_s: float
    max_up_m_s: float
    max_down_m_s: float


def _f(x) -> float | None:
    return float(x) if isinstance(x, (int, float)) and math.isfinite(x) else None


def _bounded(x, bound: float) -> float | None:
    f = _f(x)
    return f if f is not None and abs(f) <= bound else None


def _rot(heading_rad: float, fwd: float, right: float) -> tuple[float, float]:
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return c * fwd - s * right, s * fwd + c * right


def _decode(mask: int, frame_body: bool, pos: tuple | None, vel: tuple, yaw, yaw_rate,
            stamp_ms: int) -> Setpoint | None:
    """The mask-dependent part shared by the local and global decoders. ``pos`` is the
    (north, east, down) target already in the local frame (None entries: ignored), or None
    when the frame's position could not be decoded."""
    if (mask & P.ACCEL_IGNORE) != P.ACCEL_IGNORE:
        return None  # acceleration / force setpoints: not flown by this SITL
    xy_used = (mask & _XY) == 0
    vxy_used = (mask & _VXY) == 0
    if (not xy_used and mask & _XY != _XY) or (not vxy_used and mask & _VXY != _VXY):
        return None  # one horizontal axis without the other
    if not (xy_used or vxy_used):
        return None  # nothing horizontal: not a setpoint this SITL flies
    z_used = not mask & P.POSITION_TARGET_TYPEMASK_Z_IGNORE
    vz_used = not mask & P.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    pos_xy = down = None
    if xy_used or z_used:
        if pos is None:
            return None
        if xy_used:
            if pos[0] is None or pos[1] is None:
                return None
            pos_xy = (pos[0], pos[1])
        if z_used:
            if pos[2] is None:
                return None
            down = pos[2]
    vx, vy, vz = (_bounded(c, P.MAX_ABS_VEL_M_S) for c in vel)
    if vxy_used and (vx is None or vy is None):
        return None
    if vz_used and vz is None:
        return None
    yr = None if mask & P.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE else _bounded(yaw_rate, P.MAX_ABS_RATE_RAD_S)
    yw = None if mask & P.POSITION_TARGET_TYPEMASK_YAW_IGNORE else _bounded(yaw, P.MAX_ABS_ANGLE_RAD)
    if (not mask & P.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE and yr is None) or \
            (not mask & P.POSITION_TARGET_TYPEMASK_YAW_IGNORE and yw is None):
        return None
    return Setpoint((vx, vy) if vxy_used else (0.0, 0.0), frame_body, yr, yw, stamp_ms, pos_ned_m=pos_xy,
                    down_m=down, vz_m_s=vz if vz_used else None)


def decode_local(m, pose: Pose) -> Setpoint | None:
    """SET_POSITION_TARGET_LOCAL_NED -> Setpoint, or None (malformed or not flyable)."""
    frame = int(m.coordinate_frame)
    if frame not in FRAMES_NED + FRAMES_BODY:
        return None
    mask = int(m.type_mask)
    if mask & _XY and mask & P.POSITION_TARGET_TYPEMASK_Z_IGNORE:
        pos = None  # no position component used (a velocity setpoint): _decode never reads it
    else:
        pos = _local_position(m, frame, pose)
    return _decode(mask, frame in FRAMES_BODY, pos, (m.vx, m.vy, m.vz), m.yaw, m.yaw_rate, int(m.time_boot_ms))


def _local_position(m, frame: int, pose: Pose) -> tuple:
    """A SET_POSITION_TARGET_LOCAL_NED's (north, east, down) target in the local frame
    (None entries: malformed)."""
    px, py, pz = (_bounded(c, P.MAX_ABS_POS_M) for c in (m.x, m.y, m.z))
    if frame in FRAMES_OFFSET:
        bx, by = (px or 0.0), (py or 0.0)
        if frame != mavlink2.MAV_FRAME_LOCAL_OFFSET_NED:
            bx, by = _rot(pose.heading_rad, bx, by)
        return (None if px is None else pose.x_m + bx, None if py is None else pose.y_m + by,
                None if pz is None else pose.down_m + pz)
    return px, py, pz


def decode_global(m, to_ned, home_alt_m: float) -> Setpoint | None:
    """SET_POSITION_TARGET_GLOBAL_INT -> Setpoint, or None. ``to_ned(lat_deg, lon_deg) ->
    (north, east)`` is the SITL's geodesy; ``home_alt_m`` the AMSL altitude of down = 0."""
    frame = int(m.coordinate_frame)
    if frame not in FRAMES_GLOBAL:
        return None
    mask = int(m.type_mask)
    lat, lon = int(m.lat_int) / 1e7, int(m.lon_int) / 1e7
    alt = _bounded(m.alt, P.MAX_ABS_POS_M)
    pos = None
    if abs(lat) <= 90.0 and abs(lon) <= 180.0:
        n, e = to_ned(lat, lon)
        down = None if alt is None else (-(alt - home_alt_m) if frame == mavlink2.MAV_FRAME_GLOBAL_INT else -alt)
        pos = (n, e, down)
    return _decode(mask, False, pos, (m.vx, m.vy, m.vz), m.yaw, m.yaw_rate, int(m.time_boot_ms))


def resolve(sp: Setpoint, pose: Pose, lim: Limits) -> tuple[np.ndarray, float | None, float | None]:
    """What ``sp`` asks of the airframe now: (NED horizontal velocity (2,), yaw rate or None
    (None: the heading servoes onto the velocity), vertical speed positive down or None
    (None: hold the altitude))."""
    v = np.asarray(sp.vel_m_s, float)
    if sp.body:
        c, s = math.cos(pose.heading_rad), math.sin(pose.heading_rad)
        v = np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])
    yaw = sp.yaw_rad
    if sp.pos_ned_m is not None:
        err = np.array([sp.pos_ned_m[0] - pose.x_m, sp.pos_ned_m[1] - pose.y_m])
        if math.hypot(err[0], err[1]) > YAW_AT_TARGET_M:
            yaw = None
        v = v + lim.kp_xy * err
        speed = math.hypot(v[0], v[1])
        if speed > lim.max_xy_m_s:
            v = v * (lim.max_xy_m_s / speed)
    vz = sp.vz_m_s
    if sp.down_m is not None:
        vz = (vz or 0.0) + lim.kp_z * (sp.down_m - pose.down_m)
    if vz is not None:
        vz = min(max(vz, -lim.max_up_m_s), lim.max_down_m_s)
    if sp.yaw_rate_rad_s is not None:
        return v, sp.yaw_rate_rad_s, vz
    if yaw is not None:
        err = (yaw - pose.heading_rad + math.pi) % (2 * math.pi) - math.pi
        return v, YAW_GAIN * err, vz  # clipped to Ω_max by setpoint_to_command
    return v, None, vz
