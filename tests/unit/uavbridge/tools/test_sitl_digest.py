"""tools/sitl_digest.py: the same SITL gives the same digest; one byte less changes it."""

from __future__ import annotations

import asyncio

from sim_sitl import server as S
from uavbridge.tools import sitl_digest


def _run(**kw) -> dict:
    return asyncio.run(sitl_digest._run(2, 70, kw.get("realistic", False), kw.get("signing", False)))


def test_digest_is_reproducible_and_sees_a_missing_stream(monkeypatch):
    a, b = _run(), _run()
    assert a["digest"] == b["digest"] and a["state_digest"] == b["state_digest"]
    assert a["modes"] == ["offboard"] and a["airborne"] == 2 and a["datagrams"] > 0
    send = S.SitlServer._send_stream

    def without_battery(self, link, i, name, *rest):
        if name != "BATTERY_STATUS":
            send(self, link, i, name, *rest)

    monkeypatch.setattr(S.SitlServer, "_send_stream", without_battery)
    c = _run()
    assert c["digest"] != a["digest"]
    assert c["state_digest"] == a["state_digest"]  # the same flight: only the telemetry differs


def test_signed_digest_is_reproducible():
    assert _run(signing=True)["digest"] == _run(signing=True)["digest"]
