"""The onboard swarm runtime: agents flying MAVLink vehicles, talking over Zenoh.

Modules: ``wire`` (binary state format), ``bus`` (Zenoh session, keys, liveliness),
``estimator`` (per-neighbour Kalman filters), ``faults`` (loss/delay injection),
``agents`` (leader and follower control loops), ``swarm`` (lifecycle), and the CLI
shells ``cli_fly``, ``cli_agent`` and ``bench``.
"""
