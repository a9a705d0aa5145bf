"""Every constant of the paper, in one place, each with its equation or table.

Frames and units: MAVLink local NED everywhere (x north, y east, metres; heading =
yaw, clockwise from north, radians). The paper's y-down pygame frame (eq 6's minus
sign) is not reproduced anywhere.

Choices the paper leaves open are marked ``CHOICE`` and explained in docs/models.md.
All configs are frozen dataclasses, validated once in ``__post_init__``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

#: OBSTACLE_DISTANCE "no return" value (MAVLink common.xml: UINT16_MAX = no obstacle).
UINT16_MAX = 65535


class ConfigError(ValueError):
    """A configuration value is out of its allowed range."""


def _require(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


#: the airframe models of :mod:`uavbridge.models.airframe` (``--airframe``)
UNICYCLE = "unicycle"
MULTICOPTER = "multicopter"
AIRFRAMES = (UNICYCLE, MULTICOPTER)


@dataclass(frozen=True)
class MulticopterConfig:
    """The holonomic multicopter airframe (not in the paper; docs/models.md "Airframes").

    The velocity setpoint is tracked through a first-order response whose acceleration is
    norm-limited and whose change of acceleration is jerk-limited; yaw is independent of the
    velocity. Flight-stack defaults the values are weighed against: PX4 mc_pos_control
    MPC_XY_VEL_P_ACC 1.8 1/s, MPC_ACC_HOR 3 m/s^2 (range 2-15), MPC_ACC_HOR_MAX 5 m/s^2,
    MPC_JERK_AUTO 4 m/s^3 (range 1-80), MPC_JERK_MAX 8 m/s^3; ArduCopter WPNAV_ACCEL
    2.5 m/s^2, PSC_JERK_XY 5 m/s^3.
    """

    #: CHOICE: time constant of the velocity response, s: 1 / PX4's MPC_XY_VEL_P_ACC (1.8 1/s,
    #: the velocity loop an offboard velocity setpoint drives directly).
    tau_s: float = 1.0 / 1.8
    #: CHOICE: horizontal acceleration limit, m/s^2: Table I's maximum acceleration (10 m/s^2),
    #: so both airframes share the paper's envelope; inside PX4's MPC_ACC_HOR range (2-15).
    acc_max_m_s2: float = 10.0
    #: CHOICE: jerk limit, m/s^3: full acceleration reached in 0.5 s, ArduCopter's
    #: WPNAV_ACCEL / PSC_JERK_XY ratio (2.5 / 5); inside PX4's MPC_JERK_AUTO range (1-80).
    jerk_max_m_s3: float = 20.0
    #: CHOICE: horizontal speed limit, m/s: Table I's maximum speed (30 m/s).
    v_max_m_s: float = 30.0
    #: CHOICE: yaw-rate limit, rad/s: Table I's Ω_max (2 rad/s), as the unicycle's turn rate.
    yaw_rate_max_rad_s: float = 2.0

    def __post_init__(self) -> None:
        _require(self.tau_s > 0, "tau_s must be > 0")
        _require(self.acc_max_m_s2 > 0 and self.jerk_max_m_s3 > 0, "acceleration and jerk limits must be > 0")
        _require(self.v_max_m_s > 0 and self.yaw_rate_max_rad_s > 0, "speed and yaw-rate limits must be > 0")


@dataclass(frozen=True)
class KinematicsConfig:
    """Unicycle kinematics, eqs 3-9 and Table I; ``airframe`` picks the vehicle model the
    flight stack side flies (:mod:`uavbridge.models.airframe`)."""

    dt_s: float = 0.1  # §IV.A: simulation step Δt = 0.1 s
    v_min_m_s: float = 0.0  # eq 3/8. CHOICE: 0 (Table I starts at 0 m/s; multirotors hover)
    v_max_m_s: float = 30.0  # Table I: maximum speed 30 m/s
    a_max_m_s2: float = 10.0  # Table I: maximum acceleration 10 m/s^2 (bound on a_c)
    #: eq 4 / eq 8 Ω_max. CHOICE: Table I's "angular speed acceleration 2 rad/s^2" is read
    #: as the turn-rate bound Ω_max = 2 rad/s: the state (eq 1) holds no angular rate an
    #: angular-acceleration limit could act on.
    omega_max_rad_s: float = 2.0
    #: eq 3 K_a. CHOICE: K_a = Δt so that a_c is a true acceleration in m/s^2.
    k_a: float = 0.1
    #: eq 4 K_ω. CHOICE: 1, so that ω_c is the commanded turn rate in rad/s.
    k_omega: float = 1.0
    #: CHOICE (not in the paper): heading-error gain of the force→command law, 1/s.
    k_heading: float = 4.0
    #: CHOICE: physical radius of a vehicle for collision checks, m.
    vehicle_radius_m: float = 1.0
    #: CHOICE (not in the paper): the airframe of the vehicle side (SITL, offline world):
    #: "unicycle" = eqs 3-9 (the paper's, training's and parity's), "multicopter" = holonomic.
    airframe: str = UNICYCLE
    multicopter: MulticopterConfig = field(default_factory=MulticopterConfig)

    def __post_init__(self) -> None:
        _require(self.airframe in AIRFRAMES, f"airframe must be one of {', '.join(AIRFRAMES)}")
        _require(self.dt_s > 0, "dt_s must be > 0")
        _require(0 <= self.v_min_m_s < self.v_max_m_s, "need 0 <= v_min < v_max")
        _require(self.a_max_m_s2 > 0 and self.omega_max_rad_s > 0, "limits must be > 0")
        _require(self.k_a > 0 and self.k_omega > 0 and self.k_heading > 0, "gains must be > 0")
        _require(self.vehicle_radius_m > 0, "vehicle_radius_m must be > 0")


@dataclass(frozen=True)
class SensorConfig:
    """Range sensor, eq 10, reported as MAVLink OBSTACLE_DISTANCE."""

    range_m: float = 60.0  # Table I: perception range R_sense = 60 m
    sectors: int = 72  # OBSTACLE_DISTANCE: 72 distances
    increment_deg: float = 5.0  # 72 x 5° = 360°
    min_distance_cm: int = 1  # OBSTACLE_DISTANCE.min_distance
    #: OBSTACLE_DISTANCE.max_distance; the sensor's range in cm.
    max_distance_cm: int = 6000
    #: CHOICE (docs/models.md "Safety filter"): the points :func:`uavbridge.step.perception`
    #: hands on, "runs" (each contiguous run's nearest return, what every controller reads) or
    #: "local_minima" (every local minimum of the range profile, so a mover that is one run
    #: with a wall is a point of its own and the obstacle-motion estimate tracks it; a
    #: multicopter's, set by ``--airframe multicopter``): with these, the controllers (the
    #: policy, the follower law) still read the runs' nearest points, rebuilt from the scan
    #: by :func:`uavbridge.step.filter_hazards`.
    #: Both airframes: "local_minima" (the unicycle since session 11, for the followers'
    #: hidden movers, ConsensusConfig.hidden_movers; its leader's policy and filter read the
    #: runs' points as before).
    motion_points: str = "local_minima"

    def __post_init__(self) -> None:
        _require(self.motion_points in ("runs", "local_minima"), "motion_points must be 'runs' or 'local_minima'")
        _require(self.range_m > 0, "range_m must be > 0")
        _require(self.sectors * self.increment_deg == 360.0, "sectors x increment must cover 360°")
        _require(round(self.range_m * 100) == self.max_distance_cm, "max_distance_cm must equal range")


@dataclass(frozen=True)
class ApfConfig:
    """Artificial potential field, eq 19 and Table II; deflection eqs 14-16."""

    k_att_min: float = 0.3  # Table II: attractive force factor 0.3-1.5
    k_att_max: float = 1.5
    k_rep_min: float = 50.0  # Table II: repulsive force factor 50-300 (η of eq 19)
    k_rep_max: float = 300.0
    f_att_max: float = 800.0  # Table II: attractive force limitation 800
    #: Table II: repulsive force limitation 1000. CHOICE: on the norm of the sum over obstacles.
    f_rep_max: float = 1000.0
    warning_range_m: float = 50.0  # Table II: warning range 50 m (R_out of eq 27)
    hazard_range_m: float = 30.0  # Table II: hazardous action range 30 m (R_in of eq 27)
    #: eq 19 ρ0. CHOICE: the warning range; distances in eq 19 are in units of ρ0.
    rho0_m: float = 50.0
    #: CHOICE: floor on ρ̃ = ρ/ρ0 in eq 19 so the field stays finite at contact.
    rho_floor: float = 0.02
    #: CHOICE (force→command): force norm at which the leader commands v_max.
    f_full_speed: float = 100.0
    #: CHOICE (force→command): leader speed at full field, m/s; below v_max so that
    #: followers can close formation gaps.
    v_cruise_m_s: float = 20.0
    #: CHOICE: best fixed gains of a 4 x 5 sweep over Table II (k_att 0.3/0.6/1.0/1.5 x k_rep
    #: 50/100/150/225/300) with plain apf on `--generate train --count 100 --seed 1`: 73 % success.
    #: CHOICE (not in the paper): geofence repulsion from the arena walls of eq 9, eq-19
    #: form within this range (m; 0 = off) and gain; the vehicle knows its geofence.
    fence_range_m: float = 20.0
    fence_gain: float = 100.0
    k_att_default: float = 1.5
    k_rep_default: float = 100.0

    def __post_init__(self) -> None:
        _require(0 < self.k_att_min < self.k_att_max, "need 0 < k_att_min < k_att_max")
        _require(0 < self.k_rep_min < self.k_rep_max, "need 0 < k_rep_min < k_rep_max")
        _require(0 < self.hazard_range_m < self.warning_range_m, "need 0 < hazard < warning range")
        _require(self.rho0_m > 0 and 0 < self.rho_floor < 1, "bad rho0 / rho_floor")
        _require(self.f_full_speed > 0, "f_full_speed must be > 0")


@dataclass(frozen=True)
class EscapeConfig:
    """The apf-escape baseline (not in the paper): a stagnation detector plus a vortex."""

    window_steps: int = 30  # sliding window of 3 s (same detector as eq 25's r_stag)
    min_progress_m: float = 6.0  # stuck if the leader moved less than this over the window
    hold_steps: int = 40  # keep the tangential component this long after detection
    tangential_gain: float = 1.0  # tangential force = gain x |F_rep| + this floor
    tangential_floor: float = 40.0

    def __post_init__(self) -> None:
        _require(self.window_steps >= 2 and self.hold_steps >= 1, "bad escape window")


@dataclass(frozen=True)
class ConsensusConfig:
    """Second-order consensus for followers, eqs 17-21 and Fig. 4.

    Vehicles are numbered 1..N as in the paper; UAV 5 leads. Offsets δ_i0 are NED metres
    relative to the leader (CHOICE: fixed in NED, not rotating with the leader's heading).
    """

    n_uav: int = 6
    leader_id: int = 5  # Fig. 4: UAV No. 5 is the leader
    k_p: float = 0.8  # eqs 18/20 position gain. CHOICE (paper gives no value)
    k_v: float = 1.4  # eqs 18/20 velocity gain. CHOICE
    #: CHOICE: "mission" = δ_i0 below are in the mission frame (x along the start→goal
    #: bearing, y to its right) and a scenario rotates them into NED once, at load time (a
    #: fixed δ, as eq 18 needs, that keeps the wedge behind the leader whatever the
    #: direction of flight); "ned" = taken as NED as they stand.
    offsets_frame: str = "mission"
    #: δ_i0 per UAV id (1-based), m. CHOICE: a wedge opening behind the leader.
    offsets_ned_m: tuple[tuple[float, float], ...] = (
        (-30.0, -30.0),  # UAV 1
        (-30.0, 0.0),  # UAV 2
        (-30.0, 30.0),  # UAV 3
        (-15.0, -15.0),  # UAV 4
        (0.0, 0.0),  # UAV 5 (leader)
        (-15.0, 15.0),  # UAV 6
    )
    #: d_i of eq 18: followers that observe the leader. CHOICE: all of them.
    observes_leader: tuple[int, ...] = (1, 2, 3, 4, 6)
    #: a_ij of eq 20 (undirected follower-follower edges, weight 1). CHOICE: chain 1-4-6-3 plus 1-2-3.
    follower_edges: tuple[tuple[int, int], ...] = ((1, 4), (4, 6), (6, 3), (1, 2), (2, 3))
    #: CHOICE: followers' own obstacle repulsion, eq-19 form evaluated as an acceleration
    #: (m/s^2) on ρ̃ = ρ/ρ0_f: |u_avd| = k_rep_f (1/ρ̃ − 1)/ρ̃².
    k_rep_follower: float = 5.0
    rho0_follower_m: float = 12.0  # 25 m made every gap under ~40 m a local minimum (docs/models.md)
    #: CHOICE: inter-vehicle separation, same form on disc-to-disc distance, m/s^2 and m.
    separation_range_m: float = 12.0
    k_sep: float = 8.0
    #: CHOICE: cap on a follower's acceleration command |u_i|, m/s^2 (= a_max).
    u_max_m_s2: float = 10.0
    #: CHOICE (§II.A "prioritise obstacle avoidance"): the formation terms (eqs 18+20) are
    #: norm-limited to this before the avoidance terms are added, so avoidance always wins.
    u_form_max_m_s2: float = 8.0
    #: CHOICE: damping of the approach speed toward a perceived obstacle point within
    #: ρ0_f (1/s): −k·(1 − ρ/ρ0_f)·max(0, v·r̂)·r̂. A second-order vehicle needs it to brake.
    k_damp_obstacle: float = 2.5
    #: CHOICE: the same damping on the closing speed toward another vehicle within range.
    k_damp_separation: float = 1.5
    #: CHOICE: below this speed a follower turns toward u instead of banking (Ω = u_n / v).
    v_turn_min_m_s: float = 2.0
    #: CHOICE: the leader keeps clear of the vehicles it hears too: its field gains
    #: scale x separation_accel (m/s^2 -> field units; 100 makes 10 m/s^2 equal the 1000 limit).
    leader_separation_scale: float = 100.0
    #: CHOICE: followers' speed cap (m/s): v_cruise + 5, so they close gaps but can still brake.
    v_follower_max_m_s: float = 25.0
    #: CHOICE: look-ahead (s) of the follower's repulsion: eq 19 is evaluated on
    #: ρ − T·(closing speed), so a fast approach is repelled earlier.
    lookahead_s: float = 1.5
    #: CHOICE: the follower's avoidance is turned by this angle (rad) toward the side its
    #: formation pull leans to, so a follower never stalls head-on behind an obstacle.
    avoid_deflection_rad: float = 0.6
    #: CHOICE (not in the paper; consensus.FollowerEscape): a follower stuck in front of an
    #: obstacle (moved < min_progress over the window while its pull is >= escape_pull and
    #: an obstacle repels it) adds a tangential vortex (|F_avd| + floor) on a latched side
    #: for hold steps: the leader's apf-escape, on every follower.
    escape: bool = False
    escape_window_steps: int = 30
    escape_min_progress_m: float = 6.0
    escape_pull_m_s2: float = 4.0
    escape_hold_steps: int = 40
    escape_floor_m_s2: float = 4.0
    escape_gain: float = 1.0  # the vortex is escape_gain·|F_avd| + escape_floor_m_s2
    #: CHOICE (not in the paper): the leader paces itself on its formation: its field's
    #: velocity is scaled by clip(1 − (e − e_lo)/(e_hi − e_lo), pace_min, 1), e = the largest
    #: slot error (m) of the followers it hears (slot = leader + δ_i0 − δ_leader); 1 = off.
    #: Shipped on the final approach only (pace_goal_m below): validation 200 seed 0 / 1
    #: swarm success 85.0 / 88.0 % -> 90.0 / 89.5 % (docs/models.md "Final-approach
    #: pacing"); over the whole flight it cost the leader its movers; the agents fly a paced
    #: flight as offline (test_fake_flight_reproduces_offline).
    #: CHOICE (eq 10 allows obstacle velocities; models/obstacle_motion.py): followers
    #: estimate each perceived point's closing speed from successive scans and add it to
    #: their look-ahead and damping. Match gate (m) and cap (m/s) of the estimate.
    obstacle_motion: bool = True
    obstacle_gate_m: float = 3.0
    obstacle_closing_cap_m_s: float = 10.0
    #: look-ahead (s) on a mover's own closing speed: a vehicle must be out of its way, not
    #: only stopped, before it arrives
    obstacle_lookahead_s: float = 1.5
    #: CHOICE: pacing only while the leader perceives no obstacle nearer than this (m):
    #: slowing must never cost the leader its own safety (near obstacles its policy flies
    #: at its own pace).
    pace_clear_m: float = 40.0
    pace_error_lo_m: float = 5.0
    pace_error_hi_m: float = 80.0
    pace_min: float = 0.3
    #: CHOICE: nor while a perceived point closes in faster than this (m/s, obstacle motion):
    #: a slowed leader is what movers ran into
    pace_mover_m_s: float = 0.5
    #: CHOICE: and only within this distance (m) of its goal: the final approach, where the
    #: followers' error peaks (the wedge's slots swing as the leader comes at the goal from
    #: its own side); inf: the whole flight
    pace_goal_m: float = 120.0
    #: CHOICE (not in the paper; models/trail.py): a follower whose slot is farther than
    #: trail_engage_m behind an obstacle of its own scan (the line to the slot blocked
    #: within trail_corridor_m beyond its radius) flies the leader's trail (one point every
    #: trail_spacing_m, from the leader's samples it hears) at v_follower_max: toward the
    #: farthest point of the next trail_window it sees a free corridor to. It leaves it when
    #: the line to its slot has been free trail_release_steps in a row, or within
    #: trail_release_m of the slot.
    trail: bool = True
    trail_spacing_m: float = 2.0
    trail_engage_m: float = 15.0
    trail_release_m: float = 8.0
    trail_corridor_m: float = 2.0
    trail_window: int = 30
    trail_release_steps: int = 10
    trail_closing_steps: int = 20
    trail_min_closing_m: float = 5.0
    trail_static_m_s: float = 0.5
    #: CHOICE (docs/models.md "The trail's end at the slot"): the trail is flown only up to
    #: its point nearest the follower's slot, searched ahead of where the follower is on it
    #: (beyond it the trail leads away from the slot, to the leader): a follower there leaves
    #: it, one nearest that point or past it does not join. Validation 200 seed 0 / seed 1
    #: swarm 88.5 / 89.5 -> 89.5 / 90.5 %, dynamic 92.5 -> 95.0 %, local-minima 100 %. The
    #: unicycle's followers only: on a multicopter's, validation seed 0 read leader 93.0 /
    #: swarm 80.0 % / 9 follower-obstacle episodes / 1 contact against 94.5 / 84.0 % / 6 / 0.
    trail_end_at_slot: bool = True
    #: the cap only where the trail's point nearest the slot is within trail_end_within_m of
    #: it (inf: always). 30 m measured, not kept (docs/models.md "Larger formations"): the
    #: 12/24/48-UAV wedges back to about session 12's figures, validation 200 seed 0 with 2
    #: follower-obstacle episodes against 1.
    trail_end_within_m: float = math.inf
    #: CHOICE (not in the paper; consensus.mover_escape, docs/models.md "Movers and the
    #: followers"): a follower that a perceived point closes in on faster than
    #: mover_escape_closing_m_s, within mover_escape_horizon_s of contact (range less its
    #: radius over the closing speed), is threatened: its formation pull loses its component
    #: against its way out. The way out is straight away from the mover (the law's own
    #: repulsion) where its own scan and geofence leave it mover_escape_free_m that way (a
    #: corridor mover_escape_width_m either side); where not, the free direction nearest
    #: straight away, up to 90° sideways (out of the mover's line of approach), onto which
    #: that mover's repulsion is turned, at least mover_escape_floor_m_s2. Validation 200
    #: seed 0 / seed 1 follower-obstacle episodes 3 / 5 -> 1 / 1 with hidden_movers below.
    #: The unicycle's followers only (a multicopter's filter flees movers itself; with both
    #: on, its validation seed 0 read leader 91.5 / swarm 79.5 % / 7 episodes, main 92.5 /
    #: 82.0 % / 4).
    mover_escape: bool = True
    mover_escape_closing_m_s: float = 0.5
    mover_escape_horizon_s: float = 3.0
    mover_escape_free_m: float = 10.0
    mover_escape_width_m: float = 3.0
    mover_escape_floor_m_s2: float = 6.0
    mover_escape_fan_step_rad: float = math.pi / 6.0  # the sideways directions tried: ±30°, ±60°, ±90°
    mover_escape_fan_steps: int = 3
    #: CHOICE (with SensorConfig.motion_points "local_minima"): a follower's law also reads
    #: the local range minima closing in faster than mover_escape_closing_m_s that are no
    #: run's nearest point (a mover one run with an obstacle behind it, which the law did not
    #: see until it was the nearer: validation-1-0099; step.hidden_movers). Unicycle only.
    hidden_movers: bool = True
    #: CHOICE (not in the paper; consensus.turn_boost, docs/models.md "The final turn"): a
    #: unicycle follower turns its formation pull's lateral part turn_gain times harder than
    #: Ω = u_n / v (the extra scaled by |u_form| / u_form_max), within Ω_max; 1 = off. With
    #: turn_clear_m > 0 the extra only where its scan (and geofence) leave the heading it
    #: would have after turn_clear_s of the boosted turn free for turn_clear_m. Off: with
    #: turn_lat_max_m_s2 5 it read about +1.5 points of swarm success and two follower-obstacle
    #: episodes more on validation seeds 0 and 1 (two draws each, docs/models.md).
    turn_gain: float = 1.0
    turn_clear_m: float = 0.0
    turn_clear_s: float = 1.0
    turn_when_repelled: bool = True  # off: none while a perceived point repels it (eq 19 > 0)
    #: CHOICE (not in the paper; consensus.turn_pace, step._turn_bound_on): a unicycle leader
    #: that hears a follower more than turn_lag_m from its slot on its final approach
    #: (pace_goal_m), its field goal-seeking (|F_rep| <= turn_rep_frac |F_att|) and no mover
    #: closing (pace_mover_m_s), bounds its lateral acceleration v·Ω to turn_lat_max_m_s2
    #: (turning slower, slowing to max(turn_v_min_m_s, a / Ω)); inf = off (alone, 5 read
    #: −1.0 / +0.5 points on seeds 0 / 1, docs/models.md "The final turn").
    turn_lat_max_m_s2: float = math.inf
    turn_lag_m: float = 5.0
    turn_rep_frac: float = 1.0
    turn_v_min_m_s: float = 5.0
    #: CHOICE (session 13, docs/models.md "Airframes"; obstacle_motion.MoverTracks): a
    #: multicopter's followers estimate movers' velocity VECTORS from successive scans: the
    #: circle each local minimum's face fits (radius within track_radius_m, rms ≤
    #: track_fit_rms_m), its centre tracked in the mission frame (gate track_gate_m per
    #: step, α-β fading memory track_theta); known after track_min_scans scans; a minimum
    #: whose face gives no anchor keeps its track, predicted on, for track_coast_scans. The
    #: unicycle's flights do not read it. Off: with the sidestep below it cost the
    #: multicopter's validation 200 seed 0 / seed 1 swarm success 84.0 / 81.5 -> 78.5 / 78.0 %
    #: (measured, not kept; the estimate itself is within 0.1 m/s of the truth, docs).
    mover_tracks: bool = False
    track_radius_m: tuple[float, float] = (1.0, 40.0)
    track_fit_rms_m: float = 0.2
    track_gate_m: float = 2.0
    track_theta: float = 0.85
    track_min_scans: int = 4
    track_coast_scans: int = 10
    #: a face (obstacle_motion._face): the sectors the range climbs to from its minimum, no
    #: step larger than track_face_step_share of the range + 1 m (another obstacle's edge),
    #: track_face_sectors[0] either side (then the narrower ones where it fits nothing), for
    #: the track_fit_minima nearest minima; a corner: two lines (rms ≤ track_line_rms_m)
    #: whose angle's sine is ≥ track_corner_sin (30°)
    track_face_step_share: float = 0.2
    track_face_sectors: tuple[int, ...] = (5, 3)
    track_fit_minima: int = 8
    track_line_rms_m: float = 0.05
    track_corner_sin: float = 0.5
    #: CHOICE (session 13; consensus.mover_sidestep): a multicopter follower no faster than
    #: sidestep_speed_m_s within sidestep_hold_m of the band an upstream tracked mover
    #: (faster than sidestep_mover_m_s, its front reaching it within sidestep_horizon_s)
    #: sweeps steps across the mover's velocity to sidestep_clear_m outside it (at most
    #: sidestep_speed_max_m_s, time constant sidestep_tau_s) on the side its scan leaves
    #: free (a corridor sidestep_width_m either side of its path: its filter keeps the
    #: obstacles' margins), and holds there until the mover has passed (with mover_tracks).
    mover_sidestep: bool = True
    sidestep_mover_m_s: float = 1.0
    sidestep_speed_m_s: float = 4.0
    sidestep_horizon_s: float = 4.0
    sidestep_hold_m: float = 6.0
    sidestep_clear_m: float = 5.0
    sidestep_speed_max_m_s: float = 8.0
    sidestep_tau_s: float = 0.5
    sidestep_width_m: float = 1.5

    def __post_init__(self) -> None:
        _require(self.n_uav >= 1, "n_uav must be >= 1")
        _require(1 <= self.leader_id <= self.n_uav, "leader_id must be in 1..n_uav")
        _require(len(self.offsets_ned_m) == self.n_uav, "one offset per UAV")
        ids = set(range(1, self.n_uav + 1))
        _require(set(self.observes_leader) <= ids - {self.leader_id}, "observes_leader: follower ids only")
        for i, j in self.follower_edges:
            _require(i != j and {i, j} <= ids - {self.leader_id}, f"bad follower edge ({i}, {j})")
        _require(self.k_p > 0 and self.k_v > 0, "k_p, k_v must be > 0")
        _require(self.offsets_frame in ("mission", "ned"), "offsets_frame must be 'mission' or 'ned'")
        _require(0.0 < self.pace_min <= 1.0, "pace_min must be in (0, 1]")
        _require(self.pace_goal_m > 0, "pace_goal_m must be > 0")

    @property
    def follower_ids(self) -> tuple[int, ...]:
        return tuple(i for i in range(1, self.n_uav + 1) if i != self.leader_id)

    def edges(self) -> list[tuple[int, int]]:
        """The topology's edges (eq 32's ℰ): leader edges (d_i = 1) then follower edges."""
        return [(self.leader_id, i) for i in self.observes_leader] + list(self.follower_edges)


@dataclass(frozen=True)
class SafetyConfig:
    """The safety filter every vehicle flies (not in the paper; docs/models.md "Safety
    filter"): a braking-distance barrier on [a_c, ω_c] within Table I's a_max, Ω_max and
    v_max, from what the vehicle knows (its range scan, the vehicles it hears)."""

    #: CHOICE: the switch. On: measured in docs/models.md (swarm success, contacts).
    enabled: bool = True
    #: CHOICE: the leader's filter also keeps clear of obstacles and of its geofence (and may
    #: turn). On (session 10, with the trap escape, LeaderConfig): the leader alone on
    #: validation 200 seed 0 / 1 97.5 / 96.0 % (collisions 2.5 / 4.0 %, every one the policy
    #: grazing a static obstacle) -> 99.0 / 97.5 % (0.0 / 1.5 %), dynamic 92.5 -> 97.5 %,
    #: local-minima 100 -> 97.5 %; in formation the leader 98.0 / 97.0 -> 98.5 / 99.0 %
    #: (docs/models.md "Safety filter"). Off: the leader's obstacle avoidance is its policy's
    #: own; the leader always keeps clear of the vehicles it hears.
    leader_obstacles: bool = True
    #: CHOICE: a unicycle leader's filter may turn it (off: it only brakes, never steers).
    leader_turns: bool = True
    #: CHOICE: a multicopter leader's filter keeps clear of obstacles and of its geofence
    #: (the arena walls) whatever ``leader_obstacles`` says: braking along its velocity is a
    #: holonomic vehicle's exact stopping path, the turns of the policy's field assume the
    #: unicycle's (v·Ω_max = 40 m/s² sideways at 20 m/s, against its a_max 10), and without it
    #: the shipped policy flew it into obstacles and out of bounds (validation 200 alone: 87.0 %
    #: -> 95.0 %; docs/models.md "Airframes", "Safety filter").
    leader_obstacles_multicopter: bool = True
    #: CHOICE: a follower's filter keeps clear of its geofence's walls too (the arena's bounds
    #: are in its mission, as the leader's; eq 9's clip otherwise pins it on a wall, where a
    #: queue of followers on the leader's trail touched once, validation-0-0093). Off: on
    #: validation 200 seed 0 / seed 1 it gave 84.5 / 87.0 % swarm success and 5 / 6
    #: follower-obstacle episodes against 85.0 / 88.0 % and 3 / 4 (the contact is gone)
    follower_fence: bool = False
    #: CHOICE: the geofence's walls join the filter's hazards of a follower flying the
    #: leader's trail only (the trail runs where the leader ran, along a wall too): it
    #: removes validation-0-0093's contact at no cost off the trail (docs/models.md
    #: "Final-approach pacing")
    follower_fence_trail: bool = True
    #: CHOICE: a vehicle heard within this distance (m) of a geofence wall is taken not to fly
    #: through it: its velocity's component out through that wall is dropped before the
    #: filter and the separation read it (eq 9's clip pins a unicycle on the wall while its
    #: state still says it flies: a neighbour credited it with flying away and touched it,
    #: validation-0-0007 with 48 UAVs); 0 = off
    fence_pinned_m: float = 0.5
    #: CHOICE: with the filter on, the leader's field drops its separation term
    #: (ConsensusConfig.leader_separation_scale): the filter keeps it clear of the vehicles it
    #: hears, and the term's push from followers close behind drove a 12-wedge's leader out of
    #: bounds (validation 50: leader 44 % -> 96 %). True keeps the term as well.
    leader_separation: bool = False
    #: CHOICE (a multicopter leader that knows its acceleration only, docs/models.md
    #: "Airframes", session 12): its filter keeps clear of the vehicles it hears by the pair's
    #: closest approach while both brake to rest (safety._pair_slack), among the movers'
    #: barriers, instead of the reciprocal budgets that charge a follower's whole stopping
    #: path toward it (its followers' filters keep theirs). The unicycle's flights unchanged.
    leader_pair_vehicles_multicopter: bool = True
    #: CHOICE (a multicopter that knows its acceleration only, docs/models.md "Safety
    #: filter"): a perceived point closing in at w must find the vehicle flying away from it
    #: at w, or the shortfall times this horizon (s) comes off its budget.
    mover_horizon_s: float = 3.0
    #: CHOICE: clearance kept to a perceived obstacle point beyond the vehicle radius, m
    #: (covers the cm flooring of OBSTACLE_DISTANCE and a 5 m/s mover for 0.1 s).
    margin_obstacle_m: float = 1.5
    #: CHOICE: disc-to-disc clearance kept between two vehicles, m.
    margin_vehicle_m: float = 2.0
    #: half the OBSTACLE_DISTANCE sector (5°/2): the point may lie anywhere in its wedge.
    sector_half_width_deg: float = 2.5
    #: CHOICE: turn rates tried across [−Ω_max, Ω_max] when the nominal turn cannot be made safe.
    turn_candidates: int = 9
    #: CHOICE (uavbridge/spawn.py): a default formation start is free when it is this far (m)
    #: inside the arena and from every obstacle surface, and this far (m, centre to centre)
    #: from every vehicle placed before it; a start that is not is moved to the nearest free one.
    spawn_clearance_m: float = 5.0
    spawn_spacing_m: float = 6.0

    def __post_init__(self) -> None:
        _require(self.margin_obstacle_m >= 0 and self.margin_vehicle_m >= 0, "safety margins must be >= 0")
        _require(0 <= self.sector_half_width_deg < 90, "sector_half_width_deg must be in [0, 90)")
        _require(self.turn_candidates >= 2, "turn_candidates must be >= 2")
        _require(self.spawn_clearance_m >= 0 and self.spawn_spacing_m >= 0, "spawn clearances must be >= 0")


@dataclass(frozen=True)
class LeaderConfig:
    """The leader's trap escape (not in the paper; docs/models.md "Trap escape"): a layer
    after the policy's field (:class:`uavbridge.leader.TrapEscape`) that knows only what the
    onboard computer knows (its position, its goal, its range scan and geofence). A reactive
    policy without memory circles inside a deep U; this layer remembers its progress and,
    when stuck, follows the wall on one committed side (bug-like) until the goal is nearer
    than where it got stuck."""

    #: CHOICE: the switch (False: the policy's field as it stands).
    trap_escape: bool = True
    #: CHOICE: stuck = the goal distance has not improved on its best by trap_progress_m
    #: over trap_window_steps steps (10 s) with an obstacle point perceived.
    trap_window_steps: int = 100
    trap_progress_m: float = 10.0
    #: CHOICE: the wall-follower keeps this distance (m) to the nearest perceived point ...
    trap_standoff_m: float = 20.0
    #: ... steering toward / away from the wall with this gain on the relative distance error.
    trap_radial_gain: float = 1.0
    #: CHOICE: it leaves the wall once the goal is this much (m) nearer than where it got stuck ...
    trap_leave_m: float = 10.0
    #: ... or after this many steps (then a new trap in the same flight turns the other side).
    trap_max_follow_steps: int = 300
    #: CHOICE: ... or once the following has led this much (m) farther from the goal than where
    #: it got stuck (the wall leads away; then too the other side next time); inf: never. A U
    #: trap's following leads ~80 m away at most; the multicopter's slow detours passed the
    #: stuck test and were followed up to 225 m away until the time ran out: leader alone,
    #: validation 200 seed 0 / 1, dynamic 96.5 / 96.5 / 97.5 -> 97.0 / 98.0 / 100 % on the
    #: multicopter, the unicycle's flights unchanged (docs/models.md "Airframes", session 11).
    trap_regress_m: float = 100.0
    #: CHOICE: never within this distance (m) of the goal (the warning range): there the
    #: policy's field is left as it stands.
    trap_goal_m: float = 50.0
    #: CHOICE: and only a leader within this distance (m) of where it was trap_window_steps
    #: ago (circling in a trap, or at rest; 0: any): one that is far from there is on a
    #: detour, which the policy makes good.
    trap_box_m: float = 80.0

    def __post_init__(self) -> None:
        _require(self.trap_window_steps >= 2 and self.trap_max_follow_steps >= 1, "bad trap window")
        _require(self.trap_progress_m > 0 and self.trap_standoff_m > 0 and self.trap_leave_m >= 0,
                 "bad trap distances")
        _require(self.trap_radial_gain >= 0 and self.trap_box_m >= 0, "trap_radial_gain and trap_box_m must be >= 0")
        _require(self.trap_regress_m > 0, "trap_regress_m must be > 0")


@dataclass(frozen=True)
class Config:
    """The whole model configuration, built once at an entry point."""

    kin: KinematicsConfig = field(default_factory=KinematicsConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    apf: ApfConfig = field(default_factory=ApfConfig)
    escape: EscapeConfig = field(default_factory=EscapeConfig)
    consensus: ConsensusConfig = field(default_factory=ConsensusConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    goal_radius_m: float = 10.0  # scenario default (issue schema)
    max_steps: int = 800  # Table III: maximum step length per round
    leader: LeaderConfig = field(default_factory=LeaderConfig)


DEFAULT = Config()

__all__ = [
    "UINT16_MAX",
    "ConfigError",
    "UNICYCLE",
    "MULTICOPTER",
    "AIRFRAMES",
    "MulticopterConfig",
    "KinematicsConfig",
    "SensorConfig",
    "ApfConfig",
    "EscapeConfig",
    "LeaderConfig",
    "ConsensusConfig",
    "SafetyConfig",
    "Config",
    "DEFAULT",
]
