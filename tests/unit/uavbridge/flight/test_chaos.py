"""The fault-drill spec and swarm clock (uavbridge.flight.chaos) on their own. The drills
flown through `uavbridge fly --chaos` are in tests/e2e/test_drills.py."""

import pytest

from uavbridge.errors import UserError
from uavbridge.flight.chaos import ChaosEvent, SwarmClock, parse_chaos
from uavbridge.runtime.wire import Flags


def test_chaos_spec_parses_and_sorts_by_step():
    ev = parse_chaos("restart:3@130, kill:3@80,reboot:4@120", 6, processes=True)
    assert [(e.action, e.uav, e.step) for e in ev] == [("kill", 3, 80), ("reboot", 4, 120), ("restart", 3, 130)]
    (s,) = parse_chaos("silence:2@100:2.5", 6, processes=False)
    assert s == ChaosEvent("silence:2@100:2.5", "silence", 2, 100, 2.5)
    assert parse_chaos("silence:2@100", 6, processes=False)[0].arg_s == 2.0
    assert parse_chaos(None, 6, False) == []


@pytest.mark.parametrize("spec, processes, msg", [
    ("kill:3", True, "expected ACTION:UAV@STEP"),
    ("explode:3@10", True, "unknown action"),
    ("kill:7@10", True, "UAVs 1..6"),
    ("kill:0@10", True, "UAVs 1..6"),
    ("kill:3@10", False, "needs --processes"),
    ("silence:2@10:2", True, "one-process"),
    ("silence:2@10:nan", False, "(0, 60]"),
    ("silence:2@10:0", False, "(0, 60]"),
    ("silence:2@10:abc", False, "not a number"),
    ("reboot:2@10:5", False, "takes no argument"),
    ("restart:3@10", True, "earlier kill"),
    ("kill:3@-1", True, "expected ACTION:UAV@STEP"),
])
def test_bad_chaos_specs_are_one_line_errors(spec, processes, msg):
    with pytest.raises(UserError, match=None) as ei:
        parse_chaos(spec, 6, processes)
    text = str(ei.value)
    assert msg in text and "\n" not in text


def test_swarm_clock_counts_from_the_leaders_first_controlled_stamp():
    class S:
        def __init__(self, sender, stamp, flags=0):
            self.sender_id, self.stamp_ms, self.flags = sender, stamp, Flags(flags)

    c = SwarmClock(leader_id=5, dt_ms=100)
    assert c.on_sample(S(1, 7000, Flags.OFFBOARD)) is None  # a follower's offboard does not start it
    assert c.on_sample(S(5, 7800, Flags.OFFBOARD | Flags.LEADER)) == 0
    assert c.on_sample(S(2, 8800)) == 10  # highest stamp heard, any vehicle
    assert c.on_sample(S(5, 8000)) == 10  # never goes back
