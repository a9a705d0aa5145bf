"""The SITL's output bytes and its CPU per vehicle-step, offline, against any tree.

    PYTHONPATH=TREE python uavbridge/tools/sitl_digest.py --vehicles N [--steps S] [--realistic-frames] [--signing]

A lockstep :class:`sim_sitl.server.SitlServer` of N vehicles (``several``; its sockets
bound, then every transport replaced by a recorder) flown by a scripted client fed
through ``VehicleLink.on_datagram``: arm and take off at step 0, OFFBOARD (PX4) at step
60, then a velocity + yaw-rate setpoint per vehicle and step, each the answer to the
step's stamp. Every datagram the SITL sends (address and bytes, in order) goes into one
SHA-256; the last line (JSON) is that digest, the datagram count, the final true states'
digest, and the CPU time (``time.process_time``, after 20 steps) of the telemetry emit
(``_emit_step``) and of the answers' handling (the client's encoding included), per world
step and per vehicle-step. Two trees that send the same bytes print the same digests.
``--signing``: MAVLink 2 signing with fixed signing timestamps on both sides (the SITL's
own would follow the wall clock). No flight process, no agents: a measuring tool, not part
of the SITL.
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import json
import time

from pymavlink.dialects.v20 import common as mavlink2

#: the scripted client's OFFBOARD switch (step) and the steps not timed (warm-up)
OFFBOARD_STEP = 60
WARMUP_STEPS = 20
#: fixed MAVLink 2 signing timestamps (10 µs units) and key of ``--signing``
SIGNING_TIMESTAMP = 10**12
SIGNING_KEY = bytes(range(32))


class _Recorder:
    """A datagram transport that hashes what is sent (address, then bytes)."""

    def __init__(self) -> None:
        self.digest = hashlib.sha256()
        self.datagrams = 0

    def sendto(self, data, addr) -> None:
        self.digest.update(repr(addr).encode())
        self.digest.update(bytes(data))
        self.datagrams += 1

    def is_closing(self) -> bool:
        return False

    def close(self) -> None:
        pass


async def _run(n: int, steps: int, realistic: bool, signing: bool) -> dict:
    from sim_sitl.config import LOCKSTEP, SitlConfig
    from sim_sitl.server import SitlServer
    from uavbridge.mavlink import protocol as P
    from uavbridge.scenario import builtin

    key = SIGNING_KEY if signing else None
    cfg = SitlConfig(n_vehicles=n, api_port_base=47000, gcs_port=47999, api_local_port_base=None,
                     gcs_local_port_base=None, tcp_port_base=None, clock=LOCKSTEP, lockstep_expect=n,
                     separate_origins=realistic, stagger_boot=realistic, signing_key=key)
    srv = SitlServer(cfg, builtin("several"))
    await srv.start()
    for t in srv._tasks:  # no clock, no 1 Hz heartbeat: the steps are driven here
        t.cancel()
    rec = _Recorder()
    for link in srv.all_links():
        link.transport.close()
        link.transport = rec
        if key is not None:
            link.mav.signing.timestamp = SIGNING_TIMESTAMP
    clients = []
    for v in srv.vehicles:
        out: list[bytes] = []
        c = P.new_codec(out.append, 200 + v.sysid % 50, 1)
        if key is not None:
            P.setup_signing(c, key, link_id=7, timestamp_10us=SIGNING_TIMESTAMP)
        clients.append((c, out))

    def send(i: int, msg) -> None:
        c, out = clients[i]
        out.clear()
        c.send(msg)
        srv.links[i][0].on_datagram(b"".join(out), ("127.0.0.1", 40000 + i))

    M = mavlink2
    nan = float("nan")
    for i, v in enumerate(srv.vehicles):
        send(i, M.MAVLink_command_long_message(v.sysid, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        send(i, M.MAVLink_command_long_message(v.sysid, 1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, nan, nan, nan, nan))
    srv._emit_step()
    t_emit = t_ans = 0.0
    for k in range(steps):
        t0 = time.process_time()
        for i, v in enumerate(srv.vehicles):
            if k == OFFBOARD_STEP:
                base, cm = ((M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6 << 16) if cfg.autopilot == "px4" else (1, 4))
                send(i, M.MAVLink_set_mode_message(v.sysid, base, cm))
            vx, vy = (1.0 + 0.1 * i, 0.3) if k > OFFBOARD_STEP else (0.0, 0.0)
            send(i, M.MAVLink_set_position_target_local_ned_message(
                srv.vehicle_ms(v.sysid), v.sysid, 1, M.MAV_FRAME_LOCAL_NED, P.TYPEMASK_VELOCITY_YAW_RATE,
                0, 0, 0, vx, vy, 0, 0, 0, 0, 0, 0.05))
        t1 = time.process_time()
        if srv._missing():
            raise RuntimeError(f"step {k}: no answer from {srv._missing()}")
        srv.step()
        srv._update_attachment()
        t2 = time.process_time()
        srv._emit_step()
        t3 = time.process_time()
        if k >= WARMUP_STEPS:
            t_ans += t1 - t0
            t_emit += t3 - t2
    timed = max(1, steps - WARMUP_STEPS)
    await srv.close()
    return {"vehicles": n, "steps": steps, "realistic_frames": realistic, "signing": signing,
            "datagrams": rec.datagrams, "digest": rec.digest.hexdigest()[:16],
            "state_digest": hashlib.sha256(srv.state.tobytes()).hexdigest()[:16],
            "modes": sorted({v.mode for v in srv.vehicles}), "airborne": sum(v.airborne for v in srv.vehicles),
            "emit_us_per_step": round(1e6 * t_emit / timed), "emit_us_per_vehicle": round(1e6 * t_emit / timed / n, 1),
            "answers_us_per_step": round(1e6 * t_ans / timed),
            "answers_us_per_vehicle": round(1e6 * t_ans / timed / n, 1)}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicles", type=int, default=6)
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--realistic-frames", action="store_true", help="separate origins and staggered boot clocks")
    p.add_argument("--signing", action="store_true")
    a = p.parse_args(argv)
    print(json.dumps(asyncio.run(_run(a.vehicles, a.steps, a.realistic_frames, a.signing))))


if __name__ == "__main__":
    main()
