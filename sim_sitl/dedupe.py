"""Duplicate copies of one ground-station message on the swarm's GCS port.

A ground station that listens on the GCS port (pymavlink's ``udpin``, so MAVProxy and
mavutil scripts) sends every message to every address it has heard from: to each vehicle's
GCS socket. The socket of the vehicle a message names handles it, and the other sockets
route their copy to that vehicle too (a client that only answers the last speaker needs
that routing): without this filter every command would run once per vehicle (a second
NAV_TAKEOFF is FAILED on ArduCopter, a mission upload restarts). A copy is the same
frame (same bytes: sender, sequence number, payload) for the same vehicle within
:data:`WINDOW_S`; a sender would have to send 256 frames in that time for a genuine repeat
to look like a copy. Pure."""

from __future__ import annotations

#: copies of one frame arrive within this long of each other (wall s)
WINDOW_S = 0.5


class Deduper:
    def __init__(self, window_s: float = WINDOW_S) -> None:
        self.window_s = window_s
        self._seen: dict[tuple[int, bytes], float] = {}
        self._pruned = 0.0

    def is_copy(self, dest_sysid: int, frame: bytes, now_s: float) -> bool:
        """True if ``frame`` for vehicle ``dest_sysid`` was already seen within the window;
        records it otherwise."""
        if now_s - self._pruned > self.window_s:
            self._seen = {k: t for k, t in self._seen.items() if now_s - t <= self.window_s}
            self._pruned = now_s
        key = (dest_sysid, frame)
        t = self._seen.get(key)
        if t is not None and now_s - t <= self.window_s:
            return True
        self._seen[key] = now_s
        return False
