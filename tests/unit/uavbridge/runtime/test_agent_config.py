"""AgentConfig is validated when built: one bad field -> a ValueError (also a UserError,
so the CLI prints it as one line) whose message names the field."""

from dataclasses import replace

import pytest

from uavbridge.config import Config
from uavbridge.errors import UserError
from uavbridge.runtime.agents import AgentConfig
from uavbridge.runtime.agent_config import AgentConfigError
from uavbridge.runtime.cores import Mission
from uavbridge.scenario import builtin

CFG = Config()
MISSION = Mission.from_scenario(builtin("open"), CFG)


def test_defaults_and_the_fault_tests_values_are_valid():
    ac = AgentConfig(1, MISSION, CFG)
    assert ac.role == "follower" and AgentConfig(5, MISSION).role == "leader"
    AgentConfig(6, MISSION, CFG, start_barrier_s=0.0, failsafe_retries=0, sync_timeout_s=0.05,
                expected_ids=(1, 2, 3, 4, 5, 6), link_silent_s=0.1)


@pytest.mark.parametrize("field, value", [
    ("uav_id", 0), ("uav_id", 7), ("uav_id", 1.0), ("uav_id", True),
    ("expected_ids", (1, 9)),
    ("stale_ms", 0), ("stale_ms", -5), ("stale_ms", 100.5),
    ("link_gap_ms", 0),
    ("sync_timeout_s", 0.0), ("sync_timeout_s", float("nan")),
    ("leader_lost_s", -1.0), ("link_silent_s", 0), ("link_silent_s", float("inf")),
    ("start_barrier_s", -0.1),
    ("failsafe_retries", -1), ("failsafe_retries", 1.5),
    ("use_kf", 1), ("lockstep", "yes"),
])
def test_one_bad_field_is_named(field, value):
    kw = {"uav_id": 1, field: value}
    with pytest.raises(ValueError, match=rf"^AgentConfig\.{field} ") as err:
        AgentConfig(mission=MISSION, cfg=CFG, **kw)
    assert isinstance(err.value, UserError) and isinstance(err.value, AgentConfigError)
    assert "\n" not in str(err.value) and repr(value) in str(err.value)


@pytest.mark.parametrize("field, value", [("takeoff_alt_m", 0.0), ("max_steps", 0)])
def test_the_missions_use_is_checked(field, value):
    with pytest.raises(ValueError, match=rf"^AgentConfig\.mission\.{field} "):
        AgentConfig(1, replace(MISSION, **{field: value}), CFG)


def test_not_a_mission():
    with pytest.raises(ValueError, match=r"^AgentConfig\.mission "):
        AgentConfig(1, "open", CFG)
