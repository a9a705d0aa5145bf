"""One simulated flight stack: modes, arming, takeoff/land phases, setpoints, failsafe,
parameters and the personality differences. No I/O and no physics: the server feeds it
messages and the world step, it answers MAV_RESULTs and queues STATUSTEXTs.

Personalities (``px4`` | ``ardupilot``):

* PX4: modes by custom main/sub mode; OFFBOARD is refused unless a setpoint stream is
  alive (a setpoint within ``OFFBOARD_STREAM_ALIVE_S`` of simulated or wall time, so a
  2 Hz+ stream qualifies at any ``--speed``; in lockstep of simulated time only); setpoints fly only in OFFBOARD;
  offboard loss (no setpoint for COM_OF_LOSS_T, default 1.0 s) -> Hold. Takeoff param7
  is AMSL (NaN -> MIS_TAKEOFF_ALT); after takeoff the vehicle holds.
* ArduCopter: GUIDED 4, LOITER 5, BRAKE 17, LAND 9; setpoints outside GUIDED are ignored
  (counted); no setpoint for GUID_TIMEOUT (default 3 s) -> stop, stay in GUIDED. Takeoff
  needs GUIDED; param7 is relative altitude.

Times are simulated seconds (``now_s``), so failsafes are deterministic in lockstep (in
realtime at ``--speed X`` a client must stream faster than X / timeout).
"""

from __future__ import annotations

import math
import time
import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sim_sitl.fence import FenceState
from sim_sitl.mission import MissionProtocol
from sim_sitl.setpoints import Limits, Pose, Setpoint, resolve
from uavbridge.mavlink import protocol as P

__all__ = ["Setpoint", "Vehicle", "PARAMS", "PARAM_RANGES"]

ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
TEMP_REJECTED = mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mavlink2.MAV_RESULT_DENIED
UNSUPPORTED = mavlink2.MAV_RESULT_UNSUPPORTED
FAILED = mavlink2.MAV_RESULT_FAILED

GROUND, TAKEOFF, AIR, LANDING = "ground", "takeoff", "air", "landing"
#: a setpoint this recent counts as a live stream for PX4's OFFBOARD entry check
OFFBOARD_STREAM_ALIVE_S = 0.5
FORCE_MAGIC = 21196.0
#: MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN param6 that forces a reboot while armed
#: (MAVLink REBOOT_SHUTDOWN_CONDITIONS_FORCE; MAVProxy's ``reboot force`` sends it)
REBOOT_FORCE_MAGIC = float(mavlink2.REBOOT_SHUTDOWN_CONDITIONS_FORCE)
#: simulated seconds a rebooted vehicle reports MAV_STATE_BOOT (and refuses to arm)
BOOT_S = 1.0

#: personality -> {param name: default}; all REAL32 on the wire
PARAMS: dict[str, dict[str, float]] = {
    P.PX4: {"COM_OF_LOSS_T": 1.0, "MIS_TAKEOFF_ALT": 2.5, "MPC_XY_VEL_MAX": 30.0, "MPC_Z_VEL_MAX_UP": 3.0,
            "MPC_LAND_SPEED": 1.5, "COM_DISARM_PRFLT": 10.0, "MAV_SYS_ID": 1.0,
            # position setpoints (sim_sitl.setpoints): P gains, descent limit
            "MPC_XY_P": 0.95, "MPC_Z_P": 1.0, "MPC_Z_VEL_MAX_DN": 1.5,
            # the arena is the geofence (read-only: see FIXED_PARAMS): warn only (the arena
            # walls stop the vehicle), no circular / height limit
            "GF_ACTION": 1.0, "GF_MAX_HOR_DIST": 0.0, "GF_MAX_VER_DIST": 0.0},
    P.ARDUPILOT: {"GUID_TIMEOUT": 3.0, "PILOT_TKOFF_ALT": 250.0, "WPNAV_SPEED": 3000.0, "PILOT_SPEED_UP": 300.0,
                  "LAND_SPEED": 150.0, "DISARM_DELAY": 10.0, "SYSID_THISMAV": 1.0,
                  "PSC_POSXY_P": 1.0, "PSC_POSZ_P": 1.0, "WPNAV_SPEED_UP": 250.0, "WPNAV_SPEED_DN": 150.0,
                  # the arena is the geofence (read-only): enabled, polygon type, report only
                  "FENCE_ENABLE": 1.0, "FENCE_TYPE": 4.0, "FENCE_ACTION": 0.0},
}
#: accepted PARAM_SET range per parameter (a value outside is refused, the value kept)
PARAM_RANGES: dict[str, tuple[float, float]] = {
    "COM_OF_LOSS_T": (0.0, 60.0), "MIS_TAKEOFF_ALT": (0.5, 500.0), "MPC_XY_VEL_MAX": (0.0, 100.0),
    "MPC_Z_VEL_MAX_UP": (0.5, 20.0), "MPC_LAND_SPEED": (0.1, 10.0), "COM_DISARM_PRFLT": (0.0, 600.0),
    "MAV_SYS_ID": (1.0, 250.0), "GUID_TIMEOUT": (0.1, 60.0), "PILOT_TKOFF_ALT": (0.0, 100000.0),
    "WPNAV_SPEED": (20.0, 10000.0), "PILOT_SPEED_UP": (50.0, 1000.0), "LAND_SPEED": (30.0, 200.0),
    "DISARM_DELAY": (0.0, 127.0), "SYSID_THISMAV": (1.0, 255.0),
    "MPC_XY_P": (0.0, 2.0), "MPC_Z_P": (0.0, 1.5), "MPC_Z_VEL_MAX_DN": (0.5, 4.0),
    "PSC_POSXY_P": (0.5, 2.0), "PSC_POSZ_P": (1.0, 3.0), "WPNAV_SPEED_UP": (10.0, 1000.0),
    "WPNAV_SPEED_DN": (10.0, 500.0),
}
#: parameters that describe what the SITL does and cannot be changed (PARAM_SET keeps the
#: value): the arena is the geofence, always on, and only reported
FIXED_PARAMS = ("GF_ACTION", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST", "FENCE_ENABLE", "FENCE_TYPE", "FENCE_ACTION")
for _name in FIXED_PARAMS:
    _value = PARAMS[P.PX4].get(_name, PARAMS[P.ARDUPILOT].get(_name))
    PARAM_RANGES[_name] = (_value, _value)
#: lowest altitude (m above the ground) a vertical setpoint can take an airborne vehicle to
#: (below it the flight stack would have to land: use LAND)
MIN_AGL_M = 0.5
_LOSS_PARAM = {P.PX4: "COM_OF_LOSS_T", P.ARDUPILOT: "GUID_TIMEOUT"}
_DISARM_PARAM = {P.PX4: "COM_DISARM_PRFLT", P.ARDUPILOT: "DISARM_DELAY"}
_INITIAL_MODE = {P.PX4: "hold", P.ARDUPILOT: "stabilize"}
#: the mode that flies the stored mission (PX4 AUTO.MISSION, ArduCopter AUTO)
AUTO_MODE = {P.PX4: "mission", P.ARDUPILOT: "auto"}


def position_only(sp: Setpoint) -> bool:
    """A setpoint that is a position (and maybe a heading) and no velocity."""
    return sp.pos_ned_m is not None and tuple(sp.vel_m_s) == (0.0, 0.0) and not sp.vz_m_s and sp.yaw_rate_rad_s is None


def _finite(*v: float) -> bool:
    return all(math.isfinite(x) for x in v)


class Vehicle:
    """Flight-stack state of vehicle ``sysid`` (1-based)."""

    def __init__(self, sysid: int, personality: str, home_xy_m: tuple[float, float]) -> None:
        self.sysid = sysid
        self.personality = personality
        self.params = dict(PARAMS[personality])
        self.params["MAV_SYS_ID" if personality == P.PX4 else "SYSID_THISMAV"] = float(sysid)
        self.home_xy_m = home_xy_m
        self.setpoint: Setpoint | None = None
        self.mission = MissionProtocol(sysid)  # stored like the parameters: kept by a reboot
        self.locked_step_ms: int | None = None  # lockstep: stamp already accepted for this step
        #: lockstep (set by the server): PX4's OFFBOARD entry check is on simulated time only
        #: (the wall-clock alternative would make it depend on the machine's speed)
        self.lockstep = False
        self._power_on(0.0)
        self.booting_until_s: float | None = None  # set by a reboot: MAV_STATE_BOOT until then
        self.statustext: list[tuple[int, str]] = []
        self.counters = {"setpoints": 0, "setpoints_ignored": 0, "setpoints_rejected": 0,
                         "commands": 0, "commands_unsupported": 0, "failsafes": 0, "collisions": 0,
                         "reboots": 0}

    # ------------------------------------------------------------------ derived state
    @property
    def airborne(self) -> bool:
        return self.phase != GROUND

    @property
    def offboard_mode(self) -> str:
        return P.OFFBOARD_MODE[self.personality]

    def under_setpoint_control(self, now_s: float) -> bool:
        """Armed, in the air, in OFFBOARD/GUIDED and flying a live setpoint (lockstep's
        "active")."""
        return (self.armed and self.phase == AIR and not self.crashed and self.mode == self.offboard_mode
                and self.setpoint is not None and not self.failsafe)

    def custom_mode(self) -> int:
        return P.MODES[self.personality][self.mode]

    def base_mode(self) -> int:
        m = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in ("offboard", "guided", "hold", "loiter", "brake", "takeoff", "land", "rtl"):
            m |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            m |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        return m

    def system_status(self) -> int:
        if self.crashed:
            return mavlink2.MAV_STATE_CRITICAL
        if self.booting_until_s is not None:
            return mavlink2.MAV_STATE_BOOT
        return mavlink2.MAV_STATE_ACTIVE if self.armed else mavlink2.MAV_STATE_STANDBY

    def landed_state(self) -> int:
        return {GROUND: mavlink2.MAV_LANDED_STATE_ON_GROUND, TAKEOFF: mavlink2.MAV_LANDED_STATE_TAKEOFF,
                AIR: mavlink2.MAV_LANDED_STATE_IN_AIR, LANDING: mavlink2.MAV_LANDED_STATE_LANDING}[self.phase]

    def prearm_ok(self) -> bool:
        return not self.crashed and self.phase == GROUND and self.booting_until_s is None

    # ------------------------------------------------------------------ reboot
    def reboot(self, now_s: float) -> None:
        """Restart the flight stack: disarmed, on the ground, default mode, setpoint,
        failsafe and crash cleared, MAV_STATE_BOOT for :data:`BOOT_S`. Parameters are
        kept (they live in flash); the server puts the body on the ground."""
        self.mission.pause()
        self._power_on(now_s)
        self.booting_until_s = now_s + BOOT_S
        self.counters["reboots"] += 1
        self.text(mavlink2.MAV_SEVERITY_WARNING, "Rebooting")

    def _power_on(self, now_s: float) -> None:
        """The flight state a stack starts with (power-on and reboot): disarmed on the
        ground in the default mode, no setpoint, failsafe or crash."""
        self.mode = _INITIAL_MODE[self.personality]
        self.armed = False
        self.phase = GROUND
        self.down_m = 0.0
        self.vz_flown_m_s = 0.0  # the vertical speed of the last step (down +), telemetry's vz
        self.takeoff_alt_m = 0.0
        self.crashed = False
        self.setpoint = None
        #: a target the stack set itself: the mission item flown in AUTO (the server keeps it
        #: current), PX4's MAV_CMD_DO_REPOSITION in Hold; None: Hold stops where it is
        self.auto_target: Setpoint | None = None
        self.last_setpoint_s = -math.inf
        self.last_setpoint_wall = -math.inf
        self.failsafe = False  # setpoint loss latched until a fresh setpoint
        self.ground_since_s = now_s
        self.locked_step_ms = None
        self.fence = FenceState()

    def check_boot(self, now_s: float) -> None:
        if self.booting_until_s is not None and now_s >= self.booting_until_s - 1e-9:
            self.booting_until_s = None
            self.text(mavlink2.MAV_SEVERITY_INFO, "Ready (booted)")

    def text(self, severity: int, msg: str) -> None:
        self.statustext.append((severity, msg[:50]))

    # ------------------------------------------------------------------ modes
    def set_mode_by_name(self, name: str, now_s: float) -> int:
        if name not in P.MODES[self.personality]:
            return DENIED
        if name == self.mode:
            return ACCEPTED
        if self.personality == P.PX4 and name == "offboard":
            alive = (now_s - self.last_setpoint_s <= OFFBOARD_STREAM_ALIVE_S
                     or (not self.lockstep and time.monotonic() - self.last_setpoint_wall <= OFFBOARD_STREAM_ALIVE_S))
            if self.setpoint is None or not alive:
                self.text(mavlink2.MAV_SEVERITY_WARNING, "Offboard refused: no setpoint stream")
                return TEMP_REJECTED
        if name == AUTO_MODE[self.personality]:
            if not self.airborne:
                self.text(mavlink2.MAV_SEVERITY_WARNING, "Mission: take off first")
                return TEMP_REJECTED
            if not self.mission.start():
                self.text(mavlink2.MAV_SEVERITY_WARNING, "Mission: no waypoint to fly")
                return DENIED if self.personality == P.PX4 else FAILED
            self.mode = name
            self.failsafe = False
            self.auto_target = None  # the server sets the item's target before the next step
            return ACCEPTED
        before = self.mode
        if name == "land":
            res = self.land()
        elif name == "takeoff":
            res = self.takeoff(math.nan, now_s)
        elif name in ("hold", "brake", "loiter", "offboard", "guided", "posctl", "stabilize", "althold", "poshold"):
            self.mode = name
            self.failsafe = False
            if name == self.offboard_mode and self.personality == P.ARDUPILOT:
                self.setpoint = None  # ArduPilot: GUIDED starts with a hold until setpoints arrive
            res = ACCEPTED
        else:
            return DENIED  # modes this SITL does not fly (rtl, acro, ...)
        if res == ACCEPTED and self.mode != before:
            if before == AUTO_MODE[self.personality]:
                self.mission.pause()  # left AUTO: the current item is kept for a resume
            self.auto_target = None  # a new mode: no reposition / mission target
        return res

    def set_mode_custom(self, base_mode: float, custom_main: float, custom_sub: float, now_s: float) -> int:
        """MAV_CMD_DO_SET_MODE / SET_MODE: PX4 main+sub, ArduPilot mode number in main."""
        base, main, sub = (P.integral(x, 0, 255) for x in (base_mode, custom_main, custom_sub))
        if base is None or main is None or sub is None:
            return DENIED  # NaN, inf, fractional or out of a byte: malformed
        if not base & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return DENIED
        if self.personality == P.PX4:
            cm = P.px4_custom_mode(main, sub if main == P.PX4_MAIN_AUTO else 0)
        else:
            cm = main
        name = P.mode_name(self.personality, cm)
        if name.startswith("unknown"):
            return DENIED
        return self.set_mode_by_name(name, now_s)

    # ------------------------------------------------------------------ arming / phases
    def arm(self, arm: bool, force: bool, now_s: float) -> int:
        if arm:
            if self.armed:
                return ACCEPTED
            if not self.prearm_ok() and not force:
                self.text(mavlink2.MAV_SEVERITY_CRITICAL, "Arming denied: pre-arm checks failed")
                return DENIED
            self.armed = True
            self.ground_since_s = now_s
            self.text(mavlink2.MAV_SEVERITY_INFO, "Armed")
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if self.airborne and not force:
            self.text(mavlink2.MAV_SEVERITY_WARNING, "Disarming denied: in air")
            return DENIED
        self.disarm()
        return ACCEPTED

    def disarm(self) -> None:
        self.armed = False
        self.phase = GROUND
        self.down_m = 0.0
        self.setpoint = None
        self.text(mavlink2.MAV_SEVERITY_INFO, "Disarmed")

    def takeoff(self, alt_m: float, now_s: float, home_alt_m: float = 0.0, amsl: bool = False) -> int:
        if not self.armed:
            return DENIED
        if self.personality == P.ARDUPILOT and self.mode != "guided":
            return FAILED
        if self.airborne:
            return ACCEPTED if self.personality == P.PX4 else FAILED
        if not math.isfinite(alt_m):
            alt_m = (self.params["MIS_TAKEOFF_ALT"] if self.personality == P.PX4
                     else self.params["PILOT_TKOFF_ALT"] / 100.0)
        elif amsl:
            alt_m = alt_m - home_alt_m
        if not 0.5 <= alt_m <= 500.0:
            return DENIED
        self.takeoff_alt_m = float(alt_m)
        self.phase = TAKEOFF
        if self.personality == P.PX4:
            self.mode = "takeoff"
        self.text(mavlink2.MAV_SEVERITY_INFO, f"Takeoff to {alt_m:.1f} m")
        return ACCEPTED

    def land(self) -> int:
        if not self.armed:
            return ACCEPTED if self.phase == GROUND else DENIED
        if self.mode == AUTO_MODE[self.personality]:
            self.mission.pause()
        self.mode = "land"
        self.setpoint = None
        if self.phase == GROUND:
            return ACCEPTED
        self.phase = LANDING
        self.text(mavlink2.MAV_SEVERITY_INFO, "Landing")
        return ACCEPTED

    # ------------------------------------------------------------------ setpoints
    def on_setpoint(self, sp: Setpoint, now_s: float, lockstep_step_ms: int | None) -> bool:
        """A SET_POSITION_TARGET_LOCAL_NED that passed the frame/mask checks. Returns True
        if it is now the flown setpoint."""
        if self.personality == P.ARDUPILOT and self.mode != "guided":
            self.counters["setpoints_ignored"] += 1
            return False
        self.counters["setpoints"] += 1
        self.last_setpoint_s = now_s
        self.last_setpoint_wall = time.monotonic()
        if self.failsafe:
            self.failsafe = False
        if lockstep_step_ms is not None:
            if self.locked_step_ms == lockstep_step_ms:
                return False  # this step's setpoint is already fixed (the first answer); a re-send only refreshes
            if sp.stamp_ms == lockstep_step_ms:
                self.locked_step_ms = lockstep_step_ms
        self.setpoint = sp
        return True

    def check_failsafe(self, now_s: float) -> None:
        if not (self.armed and self.phase == AIR and self.mode == self.offboard_mode) or self.failsafe:
            return
        if self.setpoint is None:
            return
        if self.personality == P.ARDUPILOT and position_only(self.setpoint):
            return  # ArduCopter's GUID_TIMEOUT is for velocity/acceleration targets: a position is held
        timeout = self.params[_LOSS_PARAM[self.personality]]
        if now_s - self.last_setpoint_s > timeout:
            self.failsafe = True
            self.counters["failsafes"] += 1
            if self.personality == P.PX4:
                self.mode = "hold"
                self.setpoint = None
                self.text(mavlink2.MAV_SEVERITY_WARNING, "Failsafe: offboard lost, holding")
            else:
                self.text(mavlink2.MAV_SEVERITY_WARNING, "Failsafe: guided timeout, stopping")

    def check_auto_disarm(self, now_s: float) -> None:
        if self.armed and self.phase == GROUND and now_s - self.ground_since_s > self.params[_DISARM_PARAM[self.personality]]:
            self.disarm()
            self.text(mavlink2.MAV_SEVERITY_INFO, "Auto-disarmed on ground")

    def limits(self) -> Limits:
        """The position controller's gains and speed limits, from the parameters."""
        p = self.params
        if self.personality == P.PX4:
            return Limits(p["MPC_XY_P"], p["MPC_Z_P"], p["MPC_XY_VEL_MAX"], p["MPC_Z_VEL_MAX_UP"],
                          p["MPC_Z_VEL_MAX_DN"])
        return Limits(p["PSC_POSXY_P"], p["PSC_POSZ_P"], p["WPNAV_SPEED"] / 100.0, p["WPNAV_SPEED_UP"] / 100.0,
                      p["WPNAV_SPEED_DN"] / 100.0)

    def flown(self, pose: Pose) -> tuple[np.ndarray, float | None, float | None]:
        """(NED velocity setpoint (2,), yaw rate or None, vertical speed (positive down) or
        None = hold altitude) this step (:func:`sim_sitl.setpoints.resolve`); zero velocity
        and zero yaw rate when not under setpoint control (Hold, Brake, failsafe, collision)."""
        if self.failsafe or self.crashed or self.phase != AIR:
            return np.zeros(2), 0.0, None
        sp = self.setpoint if self.mode == self.offboard_mode else None
        if sp is None and self.mode in (AUTO_MODE[self.personality], "hold"):
            sp = self.auto_target
        if sp is None:
            return np.zeros(2), 0.0, None
        return resolve(sp, pose, self.limits())

    def reposition(self, target: Setpoint, now_s: float) -> int:
        """MAV_CMD_DO_REPOSITION (the target already in the local frame): PX4 flies there in
        Hold (AUTO.LOITER) and holds; ArduPilot in GUIDED, as a position target (asked to
        change mode by param2's MAV_DO_REPOSITION_FLAGS_CHANGE_MODE when not in GUIDED:
        the server checks)."""
        if self.phase != AIR or self.crashed:
            return TEMP_REJECTED
        if self.personality == P.PX4:
            if self.mode == AUTO_MODE[P.PX4]:
                self.mission.pause()
            self.mode = "hold"
            self.failsafe = False
            self.auto_target = target
            return ACCEPTED
        if self.mode != "guided":
            res = self.set_mode_by_name("guided", now_s)
            if res != ACCEPTED:
                return res
        self.on_setpoint(target, now_s, None)
        return ACCEPTED

    def flown_velocity(self, heading_rad: float, x_m: float = 0.0, y_m: float = 0.0) -> tuple[np.ndarray, float | None]:
        """:meth:`flown` without the vertical part (the position is needed only by
        position setpoints)."""
        v, wr, _ = self.flown(Pose(x_m, y_m, self.down_m, heading_rad))
        return v, wr

    # ------------------------------------------------------------------ vertical channel
    def vertical_step(self, dt_s: float, climb_m_s: float, descent_m_s: float, now_s: float,
                      vz_m_s: float | None = None) -> None:
        """Takeoff climb, landing descent, and in the air the setpoint's vertical speed
        ``vz_m_s`` (positive down; None holds the altitude), never below :data:`MIN_AGL_M`.
        ``vz_flown_m_s`` is the vertical speed this step actually flew (telemetry's vz)."""
        down0 = self.down_m
        self._vertical(dt_s, climb_m_s, descent_m_s, now_s, vz_m_s)
        self.vz_flown_m_s = (self.down_m - down0) / dt_s if dt_s > 0 else 0.0

    def _vertical(self, dt_s: float, climb_m_s: float, descent_m_s: float, now_s: float,
                  vz_m_s: float | None) -> None:
        if self.phase == AIR and vz_m_s is not None and vz_m_s != 0.0:
            self.down_m = min(-MIN_AGL_M, self.down_m + vz_m_s * dt_s)
        elif self.phase == TAKEOFF:
            self.down_m = max(-self.takeoff_alt_m, self.down_m - climb_m_s * dt_s)
            if -self.down_m >= self.takeoff_alt_m - 1e-9:
                self.phase = AIR
                if self.personality == P.PX4 and self.mode == "takeoff":
                    self.mode = "hold"
        elif self.phase == LANDING:
            self.down_m = min(0.0, self.down_m + descent_m_s * dt_s)
            if self.down_m >= 0.0:
                self.text(mavlink2.MAV_SEVERITY_INFO, "Landed")
                self.disarm()
                self.ground_since_s = now_s

    # ------------------------------------------------------------------ params
    def param_names(self) -> list[str]:
        return list(self.params)

    def set_param(self, name: str, value: float) -> bool:
        if name not in self.params or not math.isfinite(value):
            return False
        lo, hi = PARAM_RANGES.get(name, (0.0, math.inf))
        if not lo <= value <= hi:
            return False
        self.params[name] = float(value)
        return True
