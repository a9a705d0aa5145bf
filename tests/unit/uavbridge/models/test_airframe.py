"""The airframe models (uavbridge.models.airframe) and the pipeline's one choice of them."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from uavbridge import step as S
from uavbridge.config import MULTICOPTER, ConfigError, KinematicsConfig, MulticopterConfig
from uavbridge.models import kinematics as km
from uavbridge.models.airframe import AE, AN, VE, VN, Multicopter, Unicycle, airframe_of
from uavbridge.models.control import setpoint_to_command
from uavbridge.models.world import empty_world

KIN = KinematicsConfig()
MC = replace(KIN, airframe=MULTICOPTER)
LO, HI = np.array([-1e4, -1e4]), np.array([1e4, 1e4])


def _fly(frame, kin, state, legs):
    """Fly ``legs`` = [(vel (2,), yaw rate, steps)] through the airframe's inner loop and
    kinematics; returns the states after each step (T, W)."""
    out = []
    for vel, rate, steps in legs:
        for _ in range(steps):
            cmd = frame.inner_loop(state[None], np.asarray(vel, float)[None], np.array([rate]), kin)
            state = frame.step(state[None], cmd, kin, LO, HI)[0]
            out.append(state)
    return np.array(out)


def _until_rest(frame, kin, state, max_steps=200):
    path = _fly(frame, kin, state, [((0.0, 0.0), 0.0, max_steps)])
    assert path[-1][3] < 1e-3, "did not come to rest"
    return path[-1]


def test_the_pipeline_picks_the_airframe_from_the_config():
    assert airframe_of(KIN) is Unicycle  # the paper's, the default
    assert airframe_of(MC) is Multicopter
    with pytest.raises(ConfigError):
        replace(KIN, airframe="boat")
    with pytest.raises(ConfigError):
        MulticopterConfig(jerk_max_m_s3=0.0)


@pytest.mark.parametrize("bearing_deg", [0.0, 60.0, -135.0])
def test_multicopter_holds_a_ned_velocity_while_it_yaws(bearing_deg):
    """The issue's target: 3 m/s held for 4 s while yawing at 0.3 rad/s ends within 15 % of
    12 m along the commanded direction and within 1 m across it (from hover, to rest)."""
    b = math.radians(bearing_deg)
    u = np.array([math.cos(b), math.sin(b)])
    start = Multicopter.spawn(np.array([100.0, -50.0, 2.0, 0.0]))
    steps = int(round(4.0 / KIN.dt_s))
    held = _fly(Multicopter, MC, start, [(3.0 * u, 0.3, steps)])
    end = _until_rest(Multicopter, MC, held[-1])
    d = end[:2] - start[:2]
    along, across = float(d @ u), float(d @ np.array([-u[1], u[0]]))
    assert along == pytest.approx(12.0, rel=0.15)
    assert abs(across) < 1.0
    # the yaw turned by the commanded rate, independently of the velocity
    assert km.wrap_pi(held[-1][2] - start[2]) == pytest.approx(0.3 * 4.0, abs=1e-9)
    # and the velocity was held: 3 m/s along u at the end of the leg
    assert held[-1][VN:VE + 1] == pytest.approx(3.0 * u, abs=0.05)


def test_unicycle_turns_its_velocity_with_its_heading():
    """The issue's bug, still the unicycle's nature (eq 7): the same stream curves away."""
    start = Unicycle.spawn(np.array([100.0, -50.0, 0.0, 0.0]))
    held = _fly(Unicycle, KIN, start, [((3.0, 0.0), 0.3, 40)])
    d = held[-1][:2] - start[:2]
    assert d[0] < 0.85 * 12.0 or abs(d[1]) > 1.0


def test_multicopter_respects_acceleration_jerk_speed_and_yaw_rate_limits():
    mc = MC.multicopter
    rng = np.random.default_rng(3)
    state = Multicopter.spawn(np.zeros(4))
    legs = [(rng.uniform(-40, 40, 2), rng.uniform(-5, 5), int(rng.integers(1, 30))) for _ in range(40)]
    legs += [((25.0, 0.0), 0.0, 40), ((-25.0, 0.0), 0.0, 40)]  # full reversal
    path = np.vstack([state[None], _fly(Multicopter, MC, state, legs)])
    dt = KIN.dt_s
    acc = path[:, AN:AE + 1]
    vel = path[:, VN:VE + 1]
    assert np.all(np.linalg.norm(acc, axis=-1) <= mc.acc_max_m_s2 + 1e-9)
    assert np.all(np.linalg.norm(np.diff(acc, axis=0), axis=-1) / dt <= mc.jerk_max_m_s3 + 1e-6)
    assert np.all(np.linalg.norm(vel, axis=-1) <= mc.v_max_m_s + 1e-9)
    assert np.all(np.abs(km.wrap_pi(np.diff(path[:, 2]))) <= mc.yaw_rate_max_rad_s * dt + 1e-9)
    # the stored acceleration is the velocity's change; speed is |v|; position integrates v
    assert np.allclose(np.diff(vel, axis=0) / dt, acc[1:])
    assert np.allclose(path[:, 3], np.linalg.norm(vel, axis=-1))
    assert np.allclose(np.diff(path[:, :2], axis=0), vel[1:] * dt)


def test_multicopter_tracks_a_step_first_order_without_overshoot():
    mc = MC.multicopter
    path = _fly(Multicopter, MC, Multicopter.spawn(np.zeros(4)), [((0.0, 5.0), 0.0, 60)])
    ve = path[:, VE]
    assert np.all(np.diff(ve) >= -1e-12) and ve.max() <= 5.0 + 1e-9
    # 63 % of the step within tau plus the jerk ramp, 99 % within 6 tau
    k63 = int(np.argmax(ve >= 0.63 * 5.0))
    assert (k63 + 1) * KIN.dt_s <= mc.tau_s + mc.acc_max_m_s2 / mc.jerk_max_m_s3 / 2 + KIN.dt_s
    assert ve[int(6 * mc.tau_s / KIN.dt_s)] >= 0.99 * 5.0
    assert np.allclose(path[:, VN], 0.0)  # holonomic: no cross-track motion


def test_multicopter_without_a_yaw_rate_servoes_its_heading_onto_the_velocity():
    st = Multicopter.spawn(np.array([0.0, 0.0, 0.0, 0.0]))
    cmd = Multicopter.inner_loop(st[None], np.array([[0.0, 4.0]]), None, MC)
    assert cmd[0, 2] == pytest.approx(MC.multicopter.yaw_rate_max_rad_s)  # k_ψ·π/2 clipped
    mixed = Multicopter.inner_loop(np.stack([st, st]), np.array([[0.0, 4.0], [0.0, 4.0]]), np.array([0.1, 0.1]),
                                   MC, has_rate=np.array([True, False]))
    assert mixed[:, 2] == pytest.approx([0.1, MC.multicopter.yaw_rate_max_rad_s])
    hover = Multicopter.inner_loop(st[None], np.zeros((1, 2)), None, MC)
    assert hover[0, 2] == 0.0
    over = Multicopter.inner_loop(st[None], np.array([[100.0, 0.0]]), None, MC)
    assert np.linalg.norm(over[0, :2]) == pytest.approx(MC.multicopter.v_max_m_s)


def test_step_pipeline_flies_the_configured_airframe_and_stills_grounded_rows():
    world = empty_world(1, (1000.0, 1000.0))
    st = Multicopter.spawn(np.array([[[500.0, 500.0, 1.0, 0.0], [400.0, 400.0, 0.5, 0.0]]]))
    st[0, 1, VN:] = (2.0, 1.0, 0.5, 0.5)
    st[0, 1, 3] = math.hypot(2.0, 1.0)
    cmd = S.inner_loop(st[0], np.array([[3.0, 0.0], [3.0, 0.0]]), np.array([0.3, 0.3]), MC)
    assert cmd.shape == (2, 3)
    new, _ = S.advance(st, cmd[None], world, MC, still=np.array([[False, True]]))
    assert new.shape == (1, 2, 8)
    assert np.array_equal(new[0, 0], Multicopter.step(st[0, 0], cmd[0], MC, world.arena_min_m[0],
                                                      world.arena_max_m[0]))
    assert np.array_equal(new[0, 1, :3], st[0, 1, :3]) and np.all(new[0, 1, 3:] == 0.0)
    # the default config still flies the unicycle through the same two functions
    u = st[..., :4].copy()
    ucmd = S.inner_loop(u[0], np.array([[3.0, 0.0], [3.0, 0.0]]), np.array([0.3, 0.3]), KIN)
    assert np.array_equal(ucmd, setpoint_to_command(u[0], np.array([[3.0, 0.0], [3.0, 0.0]]), KIN,
                                                    np.array([0.3, 0.3])))
    assert np.array_equal(S.advance(u, ucmd[None], world, KIN)[0],
                          km.step(u, ucmd[None], KIN, world.arena_min_m[:, None], world.arena_max_m[:, None]))


def test_telemetry_view_reports_the_true_velocity_with_the_course_as_heading():
    """A multicopter's onboard heading is its course (airframe.course_heading): the view's
    velocity along it is the vehicle's velocity, whatever the yaw; at rest it is the yaw."""
    st = Multicopter.spawn(np.array([10.0, 20.0, 3.5, 0.0]))
    st[VN:VE + 1] = (0.1, -3.0)  # flying west-ish while yawed south
    st[3] = math.hypot(0.1, -3.0)
    assert np.array_equal(Multicopter.velocity_ned(st), [0.1, -3.0])
    for f32 in (True, False):
        view = S.telemetry_view(st, f32, MC)
        assert view.shape == (4,)
        assert view[2] == pytest.approx(math.atan2(-3.0, 0.1) + 2 * math.pi, abs=1e-6)
        assert view[3] == pytest.approx(math.hypot(0.1, -3.0), abs=1e-6)
        assert km.velocity_ned(view) == pytest.approx([0.1, -3.0], abs=1e-6)
    rest = Multicopter.spawn(np.array([10.0, 20.0, 3.5, 0.0]))
    assert S.telemetry_view(rest, False, MC)[2] == 3.5
    assert np.array_equal(S.telemetry_view(st[:4], True), S.telemetry_view(st[:4], True, KIN))
    assert Multicopter.yaw_rate(np.array([0.0, 0.0, 7.0]), MC) == MC.multicopter.yaw_rate_max_rad_s


def test_the_agents_rebuild_the_simulators_view_from_telemetry():
    """runtime.cores.state_from_telemetry builds the view step.telemetry_view gives the
    offline controllers, bit for bit (float32 fields), for both airframes."""
    from types import SimpleNamespace

    from uavbridge.runtime.cores import state_from_telemetry

    st = Multicopter.spawn(np.array([10.0, 20.0, 3.5, 0.0]))
    st[VN:VE + 1] = (0.1, -3.0)
    st[3] = math.hypot(0.1, -3.0)
    f = lambda x: float(np.float32(x))  # noqa: E731
    tel = SimpleNamespace(pos_ned_m=(f(st[0]), f(st[1])), vel_ned_m_s=(f(st[VN]), f(st[VE])),
                          heading_rad=math.fmod(f(km.wrap_pi(st[2])) + 2 * math.pi, 2 * math.pi),
                          speed_m_s=math.hypot(f(st[VN]), f(st[VE])))
    assert np.array_equal(state_from_telemetry(tel, MC), S.telemetry_view(st, True, MC))
    assert state_from_telemetry(tel)[2] == tel.heading_rad  # the unicycle's heading is the yaw


def test_a_multicopter_flies_its_commanded_acceleration_and_faces_its_course():
    """step.crossing for a multicopter: the command is its NED acceleration a, sent as
    v + a·τ, so its velocity loop's acceleration is a (already flying it: no jerk ramp);
    the yaw rate servoes the yaw onto the next velocity's direction. The unicycle's crossing
    is command_to_setpoint's, untouched."""
    from uavbridge.models.control import command_to_setpoint

    view = np.array([[0.0, 0.0, 0.3, 5.0]])
    ucmd = np.array([[4.0, 0.5]])  # a_c 4 m/s^2, turning
    assert np.array_equal(S.crossing(view, ucmd, KIN, False)[0], command_to_setpoint(view, ucmd, KIN)[0])
    measured = np.array([[4.0, 2.0]])  # the telemetry's velocity
    acc = np.array([[3.0, -4.0]])
    yaw = np.array([1.0])
    vel, rate = S.crossing(view, acc, MC, False, measured, yaw)
    assert np.allclose(vel, measured + acc * MC.multicopter.tau_s)
    course = math.atan2(2.0 - 0.4, 4.0 + 0.3)
    assert rate[0] == pytest.approx(float(np.clip(KIN.k_heading * (course - 1.0), -2.0, 2.0)))
    assert S.crossing(view, acc, MC, False, measured)[1][0] == 0.0  # no yaw known: hold it
    st = Multicopter.spawn(np.array([0.0, 0.0, 1.0, 0.0]))
    st[VN:VE + 1] = measured[0]
    st[3] = np.linalg.norm(measured)
    st[AN:AE + 1] = acc[0]
    nxt = Multicopter.step(st, Multicopter.inner_loop(st, vel[0], rate[0], MC), MC, LO, HI)
    assert nxt[AN:AE + 1] == pytest.approx(acc[0], abs=1e-9)
    assert nxt[VN:VE + 1] == pytest.approx(measured[0] + acc[0] * KIN.dt_s, abs=1e-9)


def _fly_commands(state, kin, command, steps):
    """Fly ``command(view) -> cmd`` through the onboard pipeline (view, crossing) and the
    vehicle side (inner loop, kinematics) for ``steps``; the states (T, W)."""
    frame = airframe_of(kin)
    out = []
    for _ in range(steps):
        view = S.telemetry_view(state[None], False, kin)
        vel, rate = S.crossing(view, command(view), kin, False, frame.velocity_ned(state[None]), state[None, 2])
        state = frame.step(state[None], frame.inner_loop(state[None], vel, rate, kin), kin, LO, HI)[0]
        out.append(state)
    return np.array(out)


def test_a_multicopter_reaches_a_desired_velocity_without_overshoot_and_holds():
    """The leader's realisation (velocity_command): from rest to 20 m/s east-north-east
    within the envelope, no overshoot beyond 1 %, then reversing, then the hold to rest."""
    mc = MC.multicopter
    target = 20.0 * np.array([math.cos(1.2), math.sin(1.2)])
    frame = airframe_of(MC)
    path = _fly_commands(Multicopter.spawn(np.array([0.0, 0.0, 0.0, 0.0])), MC,
                         lambda v: frame.velocity_command(v, target[None], MC), 60)
    vel = path[:, VN:VE + 1]
    assert np.linalg.norm(vel[-1] - target) < 0.05
    assert np.max(np.linalg.norm(vel, axis=-1)) <= 20.0 * 1.01
    assert np.all(np.linalg.norm(path[:, AN:AE + 1], axis=-1) <= mc.acc_max_m_s2 + 1e-9)
    # it got there (within 1 %) sooner than with v_des sent as the setpoint (the bare loop, τ)
    bare = _fly(Multicopter, MC, Multicopter.spawn(np.array([0.0, 0.0, 0.0, 0.0])), [(target, 0.0, 60)])

    def arrival(p):
        return int(np.argmax(np.linalg.norm(p[:, VN:VE + 1] - target, axis=-1) < 0.2))

    assert arrival(path) + 5 <= arrival(bare)
    back = _fly_commands(path[-1], MC, lambda v: frame.velocity_command(v, -target[None], MC), 80)
    assert np.linalg.norm(back[-1, VN:VE + 1] + target) < 0.05
    rest = _fly_commands(back[-1], MC, lambda v: S.hold_command(v, MC), 60)
    assert rest[-1, 3] < 0.01
    # and the yaw followed the course (it faces where it flies)
    assert abs(km.wrap_pi(back[-1, 2] - math.atan2(-target[1], -target[0]))) < 0.01


def test_a_multicopter_follower_flies_its_acceleration_within_its_caps():
    """accel_command: the follower law's u itself (norm-limited to a_max), never past the
    follower speed cap; the unicycle keeps the consensus module's split as is."""
    view = np.array([[0.0, 0.0, 0.0, 10.0], [0.0, 0.0, 0.0, 24.9]])
    u = np.array([[3.0, -4.0], [30.0, 0.0]])
    ucmd = np.array([[1.0, 2.0], [3.0, 4.0]])
    assert Unicycle.accel_command(view, u, ucmd, KIN, 25.0) is ucmd
    a = Multicopter.accel_command(view, u, ucmd, MC, 25.0)
    assert a[0] == pytest.approx([3.0, -4.0])
    assert np.linalg.norm(km.velocity_ned(view[1]) + a[1] * KIN.dt_s) == pytest.approx(25.0)
    assert np.all(np.linalg.norm(a, axis=-1) <= MC.multicopter.acc_max_m_s2 + 1e-9)


def test_offline_simulator_and_sitl_physics_fly_the_multicopter_alike():
    """The multicopter through the shared pipeline: the offline simulator and the SITL's
    physics flown by the agents' LeaderCore (from float32 telemetry, its vx, vy included)
    see the same observation sequence, bit for bit, and reach the same verdict."""
    from sim_sitl.physics import Physics
    from uavbridge.config import DEFAULT
    from uavbridge.leader import ApfController
    from uavbridge.models.metrics import RUNNING
    from uavbridge.runtime.cores import LeaderCore, Mission, onboard_outcome
    from uavbridge.scenario import builtin
    from uavbridge.sim import run_episodes

    cfg = replace(DEFAULT, kin=MC)
    sc = replace(builtin("several"), max_steps=250)

    class Spy:
        """The apf leader (escape gains would do as well), recording its onboard view."""

        def __init__(self):
            self.inner = ApfController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default)
            self.name, self.seen = "apf", []

        def reset(self, batch, rows=None):
            self.inner.reset(batch, rows)

        def act(self, ctx):
            self.seen.append(np.array(ctx.state, copy=True))
            return self.inner.act(ctx)

    off = Spy()
    res = run_episodes([sc], off, cfg)
    on = Spy()
    mission = Mission.from_scenario(sc, cfg)
    core = LeaderCore(cfg, mission, on)
    phys = Physics(sc, 1, cfg)
    assert phys.state.shape == (1, 8)
    for k in range(1, sc.max_steps + 1):
        view = S.telemetry_view(phys.state, True, MC)[0]
        vn, ve = phys.telemetry_values()[0][3:5]
        dec = core.decide(view, phys.scan[0].astype(np.int64),
                          vel_ned=(float(np.float32(vn)), float(np.float32(ve))))
        phys.step(np.array([dec.vel_ned_m_s]), np.array([dec.yaw_rate_rad_s]), np.ones(1, bool), np.ones(1, bool))
        out = onboard_outcome(S.telemetry_view(phys.state, True, MC)[0], phys.scan[0], k, mission, cfg)
        if out != RUNNING:
            break
    assert (out, k) == (int(res.outcome[0]), int(res.steps[0]))
    assert len(on.seen) == len(off.seen) and all(np.array_equal(a[0], b[0]) for a, b in zip(on.seen, off.seen))
