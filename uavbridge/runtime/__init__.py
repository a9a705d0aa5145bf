"""The onboard swarm runtime: agents flying MAVLink vehicles, talking over Zenoh.

Modules: ``wire`` (binary state format), ``bus`` (Zenoh session, key expressions,
liveliness), ``estimator`` (per-neighbour Kalman filters), ``faults`` (loss/delay
injection), ``cores`` (the pure decisions), ``supervision`` (the fault state machine),
``link_api`` (the vehicle link an agent needs), ``agent_config`` / ``results`` (an agent's
validated configuration, its flight log and result), ``agents`` (the asyncio shell of the
leader and follower agents), ``tlog`` (crash-safe .tlog / .jsonl logs). Flying a whole
swarm is :mod:`uavbridge.flight`; the commands (``uavbridge fly``, ``uavbridge agent``) are
in :mod:`uavbridge.cli`, the benchmarks in :mod:`uavbridge.tools`.

Agents on separate computers: run a Zenoh router (``uavbridge router``, or ``zenohd``; TLS,
mTLS and access control: deploy/zenoh) on a host every computer reaches, and start each
agent with a Zenoh client configuration, e.g.
``router.json5`` = ``{mode: "client", connect: {endpoints: ["tcp/ROUTER_HOST:7447"]}}``::

    uavbridge agent --id 5 --mavlink udpin:0.0.0.0:14544 --scenario mission.json \\
        --swarm alpha --zenoh-config router.json5

TLS / mTLS and access control are Zenoh's own settings in that same file
(``transport.link.tls``, ``access_control``) with ``tls/`` endpoints. Without a file an
agent is a peer on loopback with multicast scouting off (nothing leaves the machine);
``--zenoh-connect tcp/HOST:PORT`` / ``--zenoh-listen`` add endpoints.
"""
