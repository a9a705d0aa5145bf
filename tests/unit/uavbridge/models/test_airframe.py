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


def test_telemetry_view_reports_the_true_velocity_and_yaw():
    st = Multicopter.spawn(np.array([10.0, 20.0, 3.5, 0.0]))
    st[VN:VE + 1] = (0.1, -3.0)  # flying west-ish while yawed south
    st[3] = math.hypot(0.1, -3.0)
    assert np.array_equal(Multicopter.velocity_ned(st), [0.1, -3.0])
    for f32 in (True, False):
        view = S.telemetry_view(st, f32, MC)
        assert view.shape == (4,)
        assert view[2] == pytest.approx(3.5, abs=1e-6)
        assert view[3] == pytest.approx(math.hypot(0.1, -3.0), abs=1e-6)
    assert np.array_equal(S.telemetry_view(st[:4], True), S.telemetry_view(st[:4], True, KIN))
    assert Multicopter.yaw_rate(np.array([0.0, 0.0, 7.0]), MC) == MC.multicopter.yaw_rate_max_rad_s


def test_a_multicopter_is_sent_the_setpoint_that_starts_the_commanded_acceleration():
    """step.crossing for a multicopter: lead_setpoint makes the velocity loop's first
    acceleration (v_sp - v)/τ equal the command's (v_next - v)/Δt; the unicycle's crossing
    is command_to_setpoint's, untouched."""
    from uavbridge.models.airframe import lead_setpoint
    from uavbridge.models.control import command_to_setpoint

    view = np.array([[0.0, 0.0, 0.3, 5.0]])
    cmd = np.array([[4.0, 0.5]])  # a_c 4 m/s^2, turning
    v_next, _ = command_to_setpoint(view, cmd, KIN)
    assert np.array_equal(S.crossing(view, cmd, KIN, False)[0], v_next)
    measured = np.array([[4.0, 2.0]])  # the telemetry's velocity, not along the heading
    vel, rate = S.crossing(view, cmd, MC, False, measured)
    assert np.allclose((vel - measured) / MC.multicopter.tau_s, (v_next - measured) / KIN.dt_s)
    assert np.array_equal(vel, lead_setpoint(v_next, measured, MC))
    assert rate == pytest.approx(0.5)
    # without a measured velocity the view's (speed along the heading) is used
    assert np.allclose(S.crossing(view, cmd, MC, False)[0], lead_setpoint(v_next, km.velocity_ned(view), MC))
    # flown: after one step the multicopter has the command's acceleration (within its limits)
    st = Multicopter.spawn(np.array([0.0, 0.0, 0.3, 0.0]))
    st[VN:VE + 1] = measured[0]
    st[3] = np.linalg.norm(measured)
    st[AN:AE + 1] = (v_next[0] - measured[0]) / KIN.dt_s  # already accelerating: no jerk ramp
    nxt = Multicopter.step(st, Multicopter.inner_loop(st, vel[0], rate[0], MC), MC, LO, HI)
    want = clip_norm_ref((v_next[0] - measured[0]) / KIN.dt_s, MC.multicopter.acc_max_m_s2)
    assert nxt[AN:AE + 1] == pytest.approx(want, abs=1e-9)


def clip_norm_ref(vec, limit):
    n = float(np.linalg.norm(vec))
    return vec if n <= limit else vec * (limit / n)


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
