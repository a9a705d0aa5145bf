"""The Link protocol is complete: every member of the link the agent touches is in it, the
agent never probes its link, and both MavlinkLink and the tests' one FakeLink implement
every member with the protocol's signatures."""

import inspect
import re

from fakes import FakeLink
from uavbridge.mavlink.link import MavlinkLink
from uavbridge.runtime import agents
from uavbridge.runtime.link_api import Link, link_members, missing_members


def mavlink_link() -> MavlinkLink:
    return MavlinkLink(source_system=245, source_component=191, target_system=1, signing_key=None,
                       stream_hz=20.0, stale_s=0.5, link_timeout_s=3.0)


def test_mavlink_link_implements_every_member():
    link = mavlink_link()
    assert missing_members(link) == []
    assert isinstance(link, Link)


def test_the_fake_implements_every_member():
    link = FakeLink()
    assert missing_members(link) == []
    assert isinstance(link, Link)


def test_a_link_missing_a_member_is_named():
    class Partial:
        latest = latest_scan = None
        stats: dict = {}

        async def wait_heartbeat(self, timeout_s: float = 10.0) -> int:
            return 1

        async def arm(self, force=False) -> None:  # a wrong signature
            pass

    bad = missing_members(Partial())
    assert "armed: missing" in bad and "command_long: missing" in bad and "status_texts: missing" in bad
    assert any(b.startswith("arm: signature") for b in bad)
    assert not any(b.startswith("wait_heartbeat") for b in bad)
    assert not isinstance(Partial(), Link)


def test_the_agent_uses_only_protocol_members_and_never_probes():
    src = inspect.getsource(agents)
    assert not re.search(r"(getattr|hasattr)\(\s*(self\.)?link\b", src)
    used = set(re.findall(r"\b(?:self\.link|link)\.([a-z_]+)", src))
    assert used, "the agent's link accesses were not found"
    assert used <= set(link_members()), sorted(used - set(link_members()))
    # and the protocol lists nothing the agent does not use
    assert set(link_members()) - used <= {"disarm", "close"}  # the agent's owner closes it; disarm: land does
