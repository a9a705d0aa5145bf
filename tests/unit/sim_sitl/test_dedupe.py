"""Copies of one ground-station frame on the GCS port (sim_sitl.dedupe)."""

from __future__ import annotations

from sim_sitl.dedupe import WINDOW_S, Deduper


def test_a_copy_for_the_same_vehicle_within_the_window():
    d = Deduper()
    frame = b"\xfd\x09\x00\x00\x07\xff\xbe\x4c\x00\x00abc"
    assert not d.is_copy(1, frame, 10.0)
    assert d.is_copy(1, frame, 10.0 + WINDOW_S / 2)  # the copy another vehicle's socket routed
    assert not d.is_copy(2, frame, 10.0)  # a frame for another vehicle (broadcast) is its own
    assert not d.is_copy(1, frame[:-1] + b"d", 10.1)  # another frame
    assert not d.is_copy(1, frame, 10.0 + 3 * WINDOW_S)  # a genuine repeat, much later
