"""The MAVLink mission protocol of one vehicle: a pure state machine fed decoded messages
(and the wall clock), returning the messages to send. No I/O: the server sends them on the
link the transfer came from.

What it does (https://mavlink.io/en/services/mission.html, PX4's behaviour where the
protocol leaves a choice):

* Download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT -> MISSION_ITEM_INT
  (MISSION_REQUEST -> MISSION_ITEM, degrees as floats); the client's MISSION_ACK ends it.
  An empty list is answered with MISSION_COUNT 0. A request for a sequence number out of
  range gets MISSION_ACK MAV_MISSION_INVALID_SEQUENCE.
* Upload: MISSION_COUNT -> MISSION_REQUEST_INT 0 .. n-1 (each re-sent every
  :data:`RETRY_S` until its item comes) -> MISSION_ITEM_INT -> MISSION_ACK. Results:
  ACCEPTED; NO_SPACE (count > :data:`CAPACITY`); INVALID_SEQUENCE (an item ahead of the
  one requested); UNSUPPORTED_FRAME; UNSUPPORTED (a command this SITL does not store);
  INVALID_PARAM5_X / 6_Y / 7 (latitude, longitude, altitude out of range or not finite);
  ERROR (an item with no upload in progress, or from another client while one is);
  OPERATION_CANCELLED (the client cancelled with MISSION_ACK). The new mission replaces
  the old one only when complete: a failed, cancelled or timed-out (:data:`TIMEOUT_S`
  without progress) upload keeps the old mission, as PX4 does. A re-sent last item after
  the ACCEPTED is acknowledged again (the client lost the ACK).
* MISSION_CLEAR_ALL -> MISSION_ACK ACCEPTED; MISSION_SET_CURRENT (and
  MAV_CMD_DO_SET_MISSION_CURRENT, through :meth:`MissionProtocol.set_current`) ->
  MISSION_CURRENT; :meth:`MissionProtocol.current_message` is the streamed MISSION_CURRENT.
* mission_type: MISSION is stored. FENCE and RALLY are not (the SITL's geofence is the
  arena, it has no rally points): a download answers MISSION_COUNT 0 (there is nothing),
  clearing or uploading an empty list is ACCEPTED, uploading items is
  MAV_MISSION_UNSUPPORTED. Any other mission_type: MAV_MISSION_UNSUPPORTED.

Execution (AUTO: PX4 AUTO.MISSION, ArduPilot AUTO; :meth:`MissionProtocol.start`,
:meth:`MissionProtocol.target`, :meth:`MissionProtocol.reached`): the vehicle flies from
the current item on. NAV_WAYPOINT, NAV_LOITER_* and NAV_LAND are flown to their position
(a position target the vehicle's ordinary position controller follows, so the physics is
the shared pipeline's); every other item (DO_*, CONDITION_*, NAV_TAKEOFF in the air,
NAV_DELAY, NAV_RETURN_TO_LAUNCH) is passed over. An item is reached within its acceptance
radius (NAV_WAYPOINT's param2 when > 0, else :data:`ACCEPT_RADIUS_M`, PX4's NAV_ACC_RAD /
ArduCopter's WPNAV_RADIUS), horizontally: MISSION_ITEM_REACHED, then MISSION_CURRENT of
the next flown item. After the last one the vehicle holds there (mission_state COMPLETE);
a NAV_LAND lands there; a NAV_LOITER_UNLIM holds there for good.

Outputs are :class:`Out` (message name + the fields of pymavlink's ``<name>_send``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink2

M = mavlink2
#: most items a mission may have (PX4 stores ~2000 on an SD card; a SITL needs fewer)
CAPACITY = 500
#: an upload's request is re-sent this often (wall s) until its item arrives (PX4: 250 ms)
RETRY_S = 0.25
#: an upload or download without progress for this long (wall s) is abandoned (PX4: 5 s)
TIMEOUT_S = 5.0
#: frames a stored item may use
FRAMES = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_INT,
          M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT,
          M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, M.MAV_FRAME_MISSION)
GLOBAL_FRAMES = FRAMES[:-1]
#: commands a stored item may carry (NAV: where x/y/z are a position in a global frame)
NAV_COMMANDS = (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TURNS,
                M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_NAV_LAND,
                M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LOITER_TO_ALT, M.MAV_CMD_NAV_DELAY)
DO_COMMANDS = (M.MAV_CMD_DO_JUMP, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_CONDITION_DELAY,
               M.MAV_CMD_CONDITION_YAW, M.MAV_CMD_DO_SET_ROI_LOCATION, M.MAV_CMD_DO_SET_ROI_NONE,
               M.MAV_CMD_DO_MOUNT_CONTROL, M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
               M.MAV_CMD_IMAGE_START_CAPTURE, M.MAV_CMD_IMAGE_STOP_CAPTURE, M.MAV_CMD_VIDEO_START_CAPTURE,
               M.MAV_CMD_VIDEO_STOP_CAPTURE, M.MAV_CMD_DO_VTOL_TRANSITION)
COMMANDS = NAV_COMMANDS + DO_COMMANDS
MISSION, FENCE, RALLY, ALL = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY,
                              M.MAV_MISSION_TYPE_ALL)
IDLE, UPLOAD, DOWNLOAD = "idle", "upload", "download"
#: NAV commands AUTO flies to (their x/y/z a position); the others are passed over
FLOWN = (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TURNS, M.MAV_CMD_NAV_LOITER_TIME,
         M.MAV_CMD_NAV_LOITER_TO_ALT, M.MAV_CMD_NAV_LAND)
#: horizontal acceptance radius of a flown item without its own, m (PX4 NAV_ACC_RAD for a
#: multicopter, ArduCopter WPNAV_RADIUS 200 cm)
ACCEPT_RADIUS_M = 2.0
#: what the vehicle does once an item is reached (MissionProtocol.reached)
NEXT, HOLD, LAND = "next", "hold", "land"


@dataclass(frozen=True)
class Out:
    """A message to send: ``name`` (e.g. "MISSION_ACK") and its fields."""

    name: str
    fields: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Item:
    """One stored mission item, MISSION_ITEM_INT's fields (x/y: degE7 in global frames)."""

    frame: int
    command: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float


def _finite(x: float) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


INT32_MAX = 2**31 - 1


def _int32(v: float, scale: float = 1.0) -> int:
    """``v × scale`` as an int32 field; INT32_MAX (MAVLink's "unused") when it is not
    finite or does not fit."""
    if not _finite(v):
        return INT32_MAX
    r = round(v * scale)
    return int(r) if -INT32_MAX <= r <= INT32_MAX else INT32_MAX


def _item_of(m) -> Item:
    """MISSION_ITEM_INT as is; MISSION_ITEM's degrees (global frames) to degE7."""
    if m.get_type() == "MISSION_ITEM":
        scale = 1e7 if m.frame in GLOBAL_FRAMES else 1.0
        x, y = _int32(m.x, scale), _int32(m.y, scale)
    else:
        x, y = int(m.x), int(m.y)
    return Item(int(m.frame), int(m.command), int(m.autocontinue), float(m.param1), float(m.param2),
                float(m.param3), float(m.param4), x, y, float(m.z))


def check_item(it: Item) -> int:
    """MAV_MISSION_ACCEPTED, or the MAV_MISSION_RESULT that refuses the item."""
    if it.frame not in FRAMES:
        return M.MAV_MISSION_UNSUPPORTED_FRAME
    if it.command not in COMMANDS:
        return M.MAV_MISSION_UNSUPPORTED
    if it.command in NAV_COMMANDS and it.frame in GLOBAL_FRAMES:
        if not -900_000_000 <= it.x <= 900_000_000:
            return M.MAV_MISSION_INVALID_PARAM5_X
        if not -1_800_000_000 <= it.y <= 1_800_000_000:
            return M.MAV_MISSION_INVALID_PARAM6_Y
        if not _finite(it.z) or abs(it.z) > 1e5:
            return M.MAV_MISSION_INVALID_PARAM7
    return M.MAV_MISSION_ACCEPTED


class MissionProtocol:
    """Stored mission + the transfer in progress of one vehicle (``sysid``)."""

    def __init__(self, sysid: int, capacity: int = CAPACITY) -> None:
        self.sysid = sysid
        self.capacity = capacity
        self.items: list[Item] = []
        self.current = 0
        self.state = IDLE
        self.partner: tuple[int, int] | None = None  # (sysid, compid) of the transfer's client
        self._count = 0
        self._buffer: list[Item] = []
        self._last_rx = 0.0
        self._last_tx = 0.0
        self._acked_last: tuple[tuple[int, int], int] | None = None  # (partner, seq) of the last ACCEPTED
        self.run_state = M.MISSION_STATE_NOT_STARTED  # ACTIVE in AUTO, COMPLETE after the last item
        self.counters = {"mission_uploads": 0, "mission_downloads": 0, "mission_errors": 0, "mission_timeouts": 0,
                         "mission_items_reached": 0}

    def _state(self) -> tuple:
        return (self.sysid, self.capacity, self.items, self.current, self.state, self.partner, self._count,
                self._buffer, self._acked_last, self.run_state)

    def __eq__(self, other: object) -> bool:
        """Same stored mission and transfer (counters and wall-clock stamps aside)."""
        return isinstance(other, MissionProtocol) and self._state() == other._state()

    __hash__ = None  # type: ignore[assignment]  # mutable

    # ------------------------------------------------------------------ helpers
    @property
    def busy(self) -> bool:
        return self.state != IDLE

    def _ack(self, to: tuple[int, int], result: int, mtype: int = MISSION) -> Out:
        if result != M.MAV_MISSION_ACCEPTED:
            self.counters["mission_errors"] += 1
        return Out("MISSION_ACK", dict(target_system=to[0], target_component=to[1], type=result, mission_type=mtype))

    def _request(self, seq: int) -> Out:
        assert self.partner is not None
        return Out("MISSION_REQUEST_INT", dict(target_system=self.partner[0], target_component=self.partner[1],
                                               seq=seq, mission_type=MISSION))

    def _idle(self) -> None:
        self.state = IDLE
        self.partner = None
        self._buffer = []

    def current_message(self) -> Out:
        """The MISSION_CURRENT a vehicle streams."""
        n = len(self.items)
        return Out("MISSION_CURRENT", dict(seq=self.current if n else 0, total=n if n else 0xFFFF,
                                           mission_state=self.run_state if n else M.MISSION_STATE_NO_MISSION,
                                           mission_mode=int(self.run_state == M.MISSION_STATE_ACTIVE)))

    # ------------------------------------------------------------------ execution
    def _flown_from(self, seq: int) -> int | None:
        for k in range(max(seq, 0), len(self.items)):
            it = self.items[k]
            if it.command in FLOWN and it.frame in GLOBAL_FRAMES:
                return k
        return None

    def start(self) -> bool:
        """Entering AUTO: fly from the current item on (from the start again after a
        completed run); False when no item from there on is flown (nothing to do)."""
        seq = 0 if self.run_state == M.MISSION_STATE_COMPLETE else self.current
        k = self._flown_from(seq)
        if k is None:
            return False
        self.current = k
        self.run_state = M.MISSION_STATE_ACTIVE
        return True

    def pause(self) -> None:
        """Left AUTO (another mode, landed, rebooted): the current item is kept for a resume."""
        if self.run_state == M.MISSION_STATE_ACTIVE:
            self.run_state = M.MISSION_STATE_PAUSED

    def target(self) -> Item | None:
        """The item flown now (ACTIVE, or the last one held after COMPLETE), or None."""
        if self.run_state not in (M.MISSION_STATE_ACTIVE, M.MISSION_STATE_COMPLETE) or not self.items:
            return None
        it = self.items[min(self.current, len(self.items) - 1)]
        return it if it.command in FLOWN and it.frame in GLOBAL_FRAMES else None

    def accept_radius_m(self, it: Item) -> float:
        return it.param2 if it.command == M.MAV_CMD_NAV_WAYPOINT and _finite(it.param2) and it.param2 > 0 \
            else ACCEPT_RADIUS_M

    def reached(self) -> tuple[str, list[Out]]:
        """The current (ACTIVE) item is reached: (what the vehicle does now, the messages:
        MISSION_ITEM_REACHED, then MISSION_CURRENT of the next flown item)."""
        if self.run_state != M.MISSION_STATE_ACTIVE:
            return HOLD, []
        seq = self.current
        it = self.items[seq]
        self.counters["mission_items_reached"] += 1
        out = [Out("MISSION_ITEM_REACHED", dict(seq=seq))]
        if it.command == M.MAV_CMD_NAV_LOITER_UNLIM:
            action = HOLD
        elif it.command == M.MAV_CMD_NAV_LAND:
            action = LAND
        else:
            action = NEXT
        k = self._flown_from(seq + 1) if action == NEXT else None
        if k is None:
            self.run_state = M.MISSION_STATE_COMPLETE
            action = LAND if action == LAND else HOLD
        else:
            self.current = k
        return action, out + [self.current_message()]

    def item_message(self, seq: int, to: tuple[int, int], as_int: bool = True) -> Out:
        it = self.items[seq]
        f = dict(target_system=to[0], target_component=to[1], seq=seq, frame=it.frame, command=it.command,
                 current=int(seq == self.current), autocontinue=it.autocontinue, param1=it.param1,
                 param2=it.param2, param3=it.param3, param4=it.param4, x=it.x, y=it.y, z=it.z,
                 mission_type=MISSION)
        if as_int:
            return Out("MISSION_ITEM_INT", f)
        if it.frame in GLOBAL_FRAMES:
            f["x"], f["y"] = it.x / 1e7, it.y / 1e7
        else:
            f["x"], f["y"] = float(it.x), float(it.y)
        return Out("MISSION_ITEM", f)

    def set_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.items):
            return False
        self.current = seq
        return True

    def first_waypoint(self) -> Item | None:
        """The first NAV_WAYPOINT of the stored mission (in a global frame), or None."""
        for it in self.items:
            if it.command == M.MAV_CMD_NAV_WAYPOINT and it.frame in GLOBAL_FRAMES:
                return it
        return None

    # ------------------------------------------------------------------ input
    def on_message(self, m, now_s: float) -> list[Out]:
        """One decoded mission message addressed to this vehicle; ``now_s`` is the wall
        clock (the protocol's retries and timeouts are the client's wall-clock ones)."""
        t = m.get_type()
        src = (m.get_srcSystem(), m.get_srcComponent())
        mtype = int(getattr(m, "mission_type", MISSION))
        if t == "MISSION_REQUEST_LIST":
            return self._request_list(src, mtype, now_s)
        if t == "MISSION_COUNT":
            return self._count_in(src, int(m.count), mtype, now_s)
        if t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            return self._serve(src, int(m.seq), mtype, t == "MISSION_REQUEST_INT", now_s)
        if t in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            return self._item_in(src, m, mtype, now_s)
        if t == "MISSION_ACK":
            if self.busy and src == self.partner:
                if self.state == UPLOAD:
                    self.counters["mission_errors"] += 1  # the client cancelled the upload
                self._idle()
            return []
        if t == "MISSION_CLEAR_ALL":
            if mtype in (MISSION, ALL):
                if self.busy and src != self.partner:
                    return [self._ack(src, M.MAV_MISSION_ERROR, mtype)]
                self._idle()
                self.items = []
                self.current = 0
                self.run_state = M.MISSION_STATE_NOT_STARTED
                return [self._ack(src, M.MAV_MISSION_ACCEPTED, mtype), self.current_message()]
            if mtype in (FENCE, RALLY):
                return [self._ack(src, M.MAV_MISSION_ACCEPTED, mtype)]
            return [self._ack(src, M.MAV_MISSION_UNSUPPORTED, mtype)]
        if t == "MISSION_SET_CURRENT":
            if not self.set_current(int(m.seq)):
                return [self._ack(src, M.MAV_MISSION_INVALID_SEQUENCE),
                        Out("STATUSTEXT", dict(severity=M.MAV_SEVERITY_WARNING,
                                               text=b"MISSION_SET_CURRENT: no such item"))]
            return [self.current_message()]
        return []

    def _request_list(self, src, mtype: int, now_s: float) -> list[Out]:
        if mtype in (FENCE, RALLY):
            return [Out("MISSION_COUNT", dict(target_system=src[0], target_component=src[1], count=0,
                                              mission_type=mtype))]
        if mtype != MISSION:
            return [self._ack(src, M.MAV_MISSION_UNSUPPORTED, mtype)]
        if self.state == UPLOAD and src != self.partner:
            return [self._ack(src, M.MAV_MISSION_ERROR)]
        self._idle()
        n = len(self.items)
        if n:
            self.state = DOWNLOAD
            self.partner = src
            self._last_rx = now_s
        self.counters["mission_downloads"] += 1
        return [Out("MISSION_COUNT", dict(target_system=src[0], target_component=src[1], count=n, mission_type=MISSION))]

    def _serve(self, src, seq: int, mtype: int, as_int: bool, now_s: float) -> list[Out]:
        if mtype != MISSION:
            return [self._ack(src, M.MAV_MISSION_UNSUPPORTED if mtype not in (FENCE, RALLY)
                              else M.MAV_MISSION_INVALID_SEQUENCE, mtype)]
        if self.state == UPLOAD:
            return [self._ack(src, M.MAV_MISSION_ERROR)]  # an upload is in progress: no items to serve
        if not 0 <= seq < len(self.items):
            return [self._ack(src, M.MAV_MISSION_INVALID_SEQUENCE)]
        if self.state == DOWNLOAD and src == self.partner:
            self._last_rx = now_s
        return [self.item_message(seq, src, as_int)]

    def _count_in(self, src, count: int, mtype: int, now_s: float) -> list[Out]:
        if mtype in (FENCE, RALLY):
            return [self._ack(src, M.MAV_MISSION_ACCEPTED if count == 0 else M.MAV_MISSION_UNSUPPORTED, mtype)]
        if mtype != MISSION:
            return [self._ack(src, M.MAV_MISSION_UNSUPPORTED, mtype)]
        if self.busy and src != self.partner:
            return [self._ack(src, M.MAV_MISSION_ERROR)]  # busy with another client
        self._idle()
        if count > self.capacity:
            return [self._ack(src, M.MAV_MISSION_NO_SPACE)]
        if count == 0:
            self.items = []
            self.current = 0
            self.run_state = M.MISSION_STATE_NOT_STARTED
            self.counters["mission_uploads"] += 1
            return [self._ack(src, M.MAV_MISSION_ACCEPTED), self.current_message()]
        self.state = UPLOAD
        self.partner = src
        self._count = count
        self._buffer = []
        self._acked_last = None
        self._last_rx = self._last_tx = now_s
        return [self._request(0)]

    def _item_in(self, src, m, mtype: int, now_s: float) -> list[Out]:
        seq = int(m.seq)
        if self.state != UPLOAD or src != self.partner:
            if self._acked_last == (src, seq):
                return [self._ack(src, M.MAV_MISSION_ACCEPTED)]  # the client lost our ACK
            return [self._ack(src, M.MAV_MISSION_ERROR, mtype)]  # no upload from this client
        if mtype != MISSION:
            self._idle()
            return [self._ack(src, M.MAV_MISSION_UNSUPPORTED, mtype)]
        expected = len(self._buffer)
        if seq < expected:
            return []  # a duplicate of an item already stored: its request is re-sent by tick()
        if seq > expected:
            self._idle()
            return [self._ack(src, M.MAV_MISSION_INVALID_SEQUENCE)]
        it = _item_of(m)
        res = check_item(it)
        if res != M.MAV_MISSION_ACCEPTED:
            self._idle()
            return [self._ack(src, res)]
        self._buffer.append(it)
        self._last_rx = self._last_tx = now_s
        if len(self._buffer) < self._count:
            return [self._request(len(self._buffer))]
        self.items = self._buffer
        self.current = 0
        self.run_state = M.MISSION_STATE_NOT_STARTED
        self.counters["mission_uploads"] += 1
        self._idle()
        self._acked_last = (src, seq)
        return [self._ack(src, M.MAV_MISSION_ACCEPTED), self.current_message()]

    # ------------------------------------------------------------------ clock
    def tick(self, now_s: float) -> list[Out]:
        """Retries and timeouts (call every :data:`RETRY_S` or so while :attr:`busy`)."""
        if not self.busy:
            return []
        if now_s - self._last_rx > TIMEOUT_S:
            what = self.state
            self.counters["mission_timeouts"] += 1
            self._idle()
            if what == UPLOAD:
                return [Out("STATUSTEXT", dict(severity=M.MAV_SEVERITY_WARNING,
                                               text=b"Mission upload timed out: old mission kept"))]
            return []
        if self.state == UPLOAD and now_s - self._last_tx >= RETRY_S - 1e-9:
            self._last_tx = now_s
            return [self._request(len(self._buffer))]
        return []
