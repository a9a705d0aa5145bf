"""The SITL's physics, without sockets or clocks: the shared step pipeline's vehicle side.

One :class:`Physics` holds the world and the N vehicles' true states. Per world step
(:meth:`Physics.step`) it runs :mod:`uavbridge.step` exactly as the offline simulator does
after the setpoint has crossed MAVLink: ``inner_loop`` (the setpoint against the true
state) → ``advance`` (kinematics clipped to the arena, then the movers) → the range scan of
the new positions; :meth:`Physics.contacts` then reports new obstacle and inter-vehicle
contacts. What a flight stack does with them (crash, failsafe, reboot) is the server's and
the :class:`sim_sitl.vehicle.Vehicle`'s business.

Movers (lockstep): with ``hold_movers`` the obstacles stay put until the first step at
which a vehicle flies a non-zero setpoint, so a lockstep swarm's first controlled step sees
the offline simulator's world at step 0 whatever its take-off timing.
"""

from __future__ import annotations

import numpy as np

from uavbridge import step as S
from uavbridge.config import Config
from uavbridge.models.airframe import airframe_of
from uavbridge.models.kinematics import wrap_pi
from uavbridge.models.sensor import scan_cm
from uavbridge.models.world import World
from uavbridge.scenario import Scenario


class Physics:
    """World + N vehicle bodies. ``state`` (N, W) of the airframe (``model.kin.airframe``,
    :mod:`uavbridge.models.airframe`): [x_north, y_east, heading, speed, ...]."""

    def __init__(self, scenario: Scenario, n: int, model: Config, hold_movers: bool = False) -> None:
        self.model = model
        self.kin = model.kin
        self.airframe = airframe_of(model.kin)
        self.world: World = scenario.world()
        self.state = self.airframe.spawn(S.spawn_states(scenario, n, model))
        self.last_cmd = np.zeros((n, self.airframe.cmd_width))
        self.touching = np.zeros((n, n), bool)
        self.movers_running = not hold_movers
        self.scan = self._scan()

    @property
    def n(self) -> int:
        return self.state.shape[0]

    def _scan(self) -> np.ndarray:
        """(N, 72) OBSTACLE_DISTANCE of the current positions, cm."""
        return scan_cm(self.state[None, :, :2], self.world, self.model.sensor)[0]

    def step(self, vel: np.ndarray, rate: np.ndarray, has_rate: np.ndarray, flying: np.ndarray) -> None:
        """One Δt: each flying vehicle tracks its velocity setpoint (N, 2) NED and, where
        ``has_rate``, its yaw rate (N,) (else its heading servoes onto the velocity); the
        others keep position and heading at zero speed."""
        kin = self.kin
        cmd = S.inner_loop(self.state, vel, rate, kin, has_rate)
        moving = bool(np.any(vel[flying] != 0.0) or np.any(rate[flying] != 0.0))
        self.movers_running = self.movers_running or moving
        st, self.world = S.advance(self.state[None], cmd[None], self.world, kin, still=~flying[None],
                                   movers=self.movers_running)
        self.state = st[0]
        self.last_cmd = np.where(flying[:, None], cmd, 0.0)
        self.scan = self._scan()

    def contacts(self, airborne: np.ndarray, alive: np.ndarray) -> tuple[np.ndarray, list[list[int]]]:
        """(hit (N,) bool: an ``alive`` (airborne, not crashed) vehicle touches an obstacle,
        new_touch: per vehicle the 1-based ids of ``airborne`` vehicles (crashed ones too:
        their bodies are still up there) it came into contact with this step)."""
        n = self.n
        if not alive.any():
            self.touching[:] = False
            return np.zeros(n, bool), [[] for _ in range(n)]
        pos = self.state[None, :, :2]
        hit = S.obstacle_contacts(pos, self.world, self.kin)[0][0] & alive
        touch = S.touching(pos, self.kin)[0] & airborne[:, None] & airborne[None, :]
        new = [[int(j) + 1 for j in np.flatnonzero(touch[i] & ~self.touching[i])] for i in range(n)]
        self.touching = touch
        return hit, new

    def stop(self, i: int) -> None:
        """Vehicle row i stops dead (a crash, a reboot): zero speed, no command, no contact."""
        self.state[i] = self.airframe.still(self.state[i])
        self.last_cmd[i] = 0.0
        self.touching[i, :] = False
        self.touching[:, i] = False

    def telemetry_values(self) -> list[tuple]:
        """Per vehicle, the floats its telemetry carries: (x, y, heading, vn, ve, yaw in
        [-π, π), yaw rate)."""
        st = self.state
        vel = self.airframe.velocity_ned(st)
        yaw = wrap_pi(st[:, 2])
        rate = self.airframe.yaw_rate(self.last_cmd, self.kin)
        return list(zip(st[:, 0].tolist(), st[:, 1].tolist(), st[:, 2].tolist(), vel[:, 0].tolist(),
                        vel[:, 1].tolist(), yaw.tolist(), rate.tolist()))
