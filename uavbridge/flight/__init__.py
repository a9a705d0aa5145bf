"""The flight library: fly the swarm against the bundled SITL, get a summary dict.

::

    plan = plan_flight(scenario, controller, ControllerSpec("apf"), log_dir="out")
    summary = fly(plan)

Modules: ``plan`` (:class:`FlightPlan`, checked before anything starts), ``run`` (the
flight loop), ``in_process`` / ``processes`` (the two deployments: every agent in this
process, or one ``uavbridge agent`` process each), ``sitl`` (the SITL child process),
``ground_station`` (COMMAND_LONG on the GCS port: reboots, final landing), ``chaos``
(the ``--chaos`` drill), ``signals`` (Ctrl-C/SIGTERM), ``monitor`` (live status line),
``metrics`` (figures from the agents' logs), ``logs`` (recovery from agent_<i>.jsonl),
``summary`` (the summary dict and its lines). The command line is ``uavbridge fly``
(:mod:`uavbridge.cli.fly`); the benchmarks in :mod:`uavbridge.tools` fly through here too.
"""

from uavbridge.flight.plan import DEFAULT_SCENARIO, ControllerSpec, FlightPlan, fresh_swarm_name, plan_flight
from uavbridge.flight.run import fly
from uavbridge.flight.summary import print_summary, succeeded

__all__ = ["DEFAULT_SCENARIO", "ControllerSpec", "FlightPlan", "fly", "fresh_swarm_name", "plan_flight",
           "print_summary", "succeeded"]
