"""Intrusion detection in the ECU: a second sender on its own IDs, frame-rate anomalies, floods.

Pure logic (no bus; time comes in as ``now_s``): :class:`~ecu.node.EcuCore` feeds it every frame
it receives (:meth:`IntrusionDetector.frame`), the node reports frames on the ECU's own
transmit IDs that it did not send (:meth:`IntrusionDetector.second_sender`: udp_multicast echoes
each frame back to its sender, so the node matches every received own-ID frame against what it
sent; on SocketCAN nothing is echoed and every such frame is foreign). Per frame the cost is a
dictionary increment; the checks run once per window.

**Windows.** A window closes after ``WINDOW_TPS_FRAMES`` (100) ETC_TPS frames, or ``WINDOW_S``
(0.1 s) of the node's clock, whichever comes first. Rates are judged against the *pace* of
the bus, not the wall clock: a lockstep plant sends its frames faster than real time (ecu/node/core.py,
``tps_deadline``), and a rate check on the wall clock would trip on every lockstep run.

* **Frame-rate anomaly** (per ID, U1411): a cyclic DBC message other than ETC_TPS arriving more
  often than its cycle time allows at the window's pace: more than
  ``RATE_FACTOR`` (1.5) x (ETC_TPS frames in the window x ETC_TPS cycle / its cycle) +
  ``RATE_SLACK`` (2) frames. ETC_TPS itself, the pace, is judged against the ECU's control
  steps: every genuine ETC_TPS frame is answered, so more than RATE_FACTOR x steps + RATE_SLACK
  ETC_TPS frames is an anomaly (a second sender, forged frames that fail SecOC). The SecOC sync
  messages: more than ``EVENT_LIMIT`` (20) per window.
* **The UDS request ID** (U1411 too) is judged by its turns, not by a count. A UDS client is
  half-duplex (ISO 14229-2): after a request it waits for the response, or for its P2 timeout,
  before the next; ISO-TP (ISO 15765-2) adds the consecutive frames of a segmented request after
  the ECU's flow control, and the flow control the client sends for a segmented response. How
  many frames that makes in 100 ms depends only on how fast the two answer each other (a tester
  that waits for each answer did 25 requests in 16 ms on udp_multicast, and a 20-frame limit
  set U1411 for it; a segmented request of 4095 bytes is 586 frames), so no count tells a quick
  tester from a flood. What does is a frame a conforming client cannot send at that moment, an
  *out-of-turn* frame: a single or first frame (a new request) while the previous one is
  unanswered, i.e. that arrived (the bus's receive timestamp) before the ECU had sent the last
  frame of its response (taken just before that frame goes to the interface: a client that
  waited received it later, and its next request arrives later still), unless the previous
  request is older than P2server_max (``[uds] p2_ms``: the client may have given up on it), or
  while a segmented transfer runs either way;
  a consecutive frame while the ECU receives no segmented request; a flow control while it
  sends no segmented response; a frame of no ISO-TP type. A request that gets no response
  (suppressPosRspMsgIndicationBit) leaves no turn open. More than ``DIAG_SLACK`` (2) out-of-turn
  frames in a window is the anomaly: a conforming tester sends none, however fast it is (the
  slack covers a single frame crossing an ISO-TP timeout or a clock step), while a flood that
  sends faster than the ECU answers puts every request but the first out of turn. A flood no
  faster than the ECU answers is no more load than a quick tester and is not told from one.
  The comparison needs receive timestamps on the host clock (time.time(); udp_multicast and
  SocketCAN give the kernel's, the virtual bus the sender's); a frame whose timestamp is not
  (lag below 0 or over ``ARRIVAL_MAX_LAG_S``, 1 s) counts as arriving when the loop reads it,
  after every answer already sent, so it is never out of turn: no false alarm, and no flood
  detection on such an interface.
* **The UDS functional request ID** (``[uds] functional_id``, 0x7DF) shares those turns: a
  functional request is answered on the same response ID, so its single frame is judged as a
  request on the physical ID is (a flood of answered requests is no less of one on 0x7DF), but
  for TesterPresent with the suppressPosRspMsgIndicationBit (3E 80), which a client sends to
  every ECU on its own timer (ISO 14229-2's S3client), whatever it is exchanging with one of
  them, and which no ECU answers: always in turn. Any other frame there is out of turn: ISO
  15765-2 has functional addressing for single frames only, so a conforming client sends no
  first, consecutive or flow control frame on it.
* **Flood of high-priority IDs** (U1412): frames of IDs below the highest-priority message of
  the DBC (0x0A0, ETC_MOTOR_CMD) that the DBC does not know: they win arbitration against all
  control traffic; and 29-bit frames whose 11 most significant bits (what they arbitrate with)
  are below it (:meth:`IntrusionDetector.extended_frame`). ``FLOOD_LIMIT`` (20) of them in a
  window is a flood.
* **Second sender** (U1410): any frame on an ECU transmit ID that the ECU did not send.

Each event is counted (``IdsCounters``; UDS DID 0x0106 has them all) and
reported to its DTC once per window (failed in a window with the event, passed in one without:
debounce [1, 10], so a DTC confirms in the window of the attack and heals after ten clean
windows).
"""

from __future__ import annotations

from dataclasses import dataclass

import dbc

WINDOW_TPS_FRAMES = 100
WINDOW_S = 0.1
RATE_FACTOR = 1.5
RATE_SLACK = 2
EVENT_LIMIT = 20
FLOOD_LIMIT = 20
DIAG_SLACK = 2
ARRIVAL_MAX_LAG_S = 1.0

#: ISO-TP frame types (the high nibble of the first byte)
ISOTP_SINGLE, ISOTP_FIRST, ISOTP_CONSECUTIVE, ISOTP_FLOW_CONTROL = 0, 1, 2, 3

DTC_SECOND_SENDER = "U1410"
DTC_RATE = "U1411"
DTC_FLOOD = "U1412"


@dataclass
class IdsCounters:
    """What the detector has seen (saturating at 65535 when read over UDS)."""

    second_sender: int = 0     # frames on the ECU's transmit IDs it did not send
    rate_anomalies: int = 0    # (window, ID) pairs over their rate
    flood_frames: int = 0      # unknown frames of IDs above every DBC message in priority
    floods: int = 0            # windows with FLOOD_LIMIT of them or more
    windows: int = 0           # windows closed
    diag_out_of_turn: int = 0  # frames on the UDS request IDs a conforming tester cannot send then


class IntrusionDetector:
    """See the module documentation. ``dtcs`` is the ECU's fault memory (None: no DTCs)."""

    def __init__(self, codec, dtcs=None, diag_request_id: int | None = None, diag_p2_s: float = 0.05,
                 diag_functional_id: int | None = None):
        self.dtcs = dtcs
        self.counters = IdsCounters()
        self._tps_id = codec.spec(dbc.TPS).frame_id
        self._tps_cycle = codec.spec(dbc.TPS).cycle_time_s or 1e-3
        ids = [m.frame_id for m in codec.db.messages]
        self._diag_id = diag_request_id
        self._known = set(ids) | {i for i in (diag_request_id, diag_functional_id) if i is not None}
        self._top_priority = min(ids)
        own = {codec.spec(n).frame_id for n in (dbc.MOTOR_CMD, dbc.STATUS)}
        #: cyclic messages the ECU receives, judged against the pace: ID -> its cycle (s)
        self._cyclic = {s.frame_id: s.cycle_time_s for s in codec.specs
                        if s.cycle_time_s and s.frame_id not in own and s.frame_id != self._tps_id}
        self._events = {m.frame_id for m in codec.db.messages if not m.cycle_time}
        self._counts: dict[int, int] = {}
        self._p2_s = diag_p2_s
        self._asked_s = 0.0                    # when the last UDS request's last frame arrived
        self._answered_s: float | None = None  # when the ECU sent its response's last frame
        self._out_of_turn = 0
        self._flood = 0
        self._second = 0
        self._steps = 0
        self._tps = 0
        self._start_s: float | None = None

    def frame(self, frame_id: int, now_s: float | None) -> None:
        """Every frame the ECU receives (not its own echoes)."""
        if frame_id not in self._known and frame_id < self._top_priority:
            self._flood += 1
            self.counters.flood_frames += 1
        else:
            self._counts[frame_id] = self._counts.get(frame_id, 0) + 1
        if frame_id == self._tps_id:
            self._tps += 1
        if self._start_s is None:
            self._start_s = now_s
        if self._tps >= WINDOW_TPS_FRAMES or (now_s is not None and self._start_s is not None
                                              and now_s - self._start_s >= WINDOW_S):
            self.close_window(now_s)

    def extended_frame(self, can_id: int, now_s: float | None) -> None:
        """A 29-bit frame (every ID of this bus is 11-bit: the node counts it unknown). It
        arbitrates with its 11 most significant bits first and loses only to the 11-bit frame of
        the same base, so one whose base is below the DBC's highest-priority message is a flood
        frame as an 11-bit one there is."""
        if can_id >> 18 < self._top_priority:
            self._flood += 1
            self.counters.flood_frames += 1
        if self._start_s is None:
            self._start_s = now_s
        elif now_s is not None and now_s - self._start_s >= WINDOW_S:
            self.close_window(now_s)

    def diag_frame(self, pci: int, arrival_s: float, receiving: bool, sending: bool) -> None:
        """A frame on the UDS request ID, before the ISO-TP layer takes it (the module
        documentation's turns): ``pci`` its ISO-TP type (the first byte's high nibble; -1 for an
        empty frame), ``arrival_s`` when it arrived on the clock :meth:`diag_answered` gets,
        ``receiving`` / ``sending`` whether the ECU is receiving a segmented request (its flow
        control sent) / sending a segmented response."""
        if pci == ISOTP_CONSECUTIVE:
            in_turn = receiving
        elif pci == ISOTP_FLOW_CONTROL:
            in_turn = sending
        elif pci in (ISOTP_SINGLE, ISOTP_FIRST):
            answered = self._answered_s
            in_turn = not (receiving or sending) and (
                answered is None or arrival_s >= answered or arrival_s - self._asked_s >= self._p2_s)
        else:
            in_turn = False
        if not in_turn:
            self._out_of_turn += 1
            self.counters.diag_out_of_turn += 1

    def diag_functional_frame(self, pci: int, arrival_s: float, receiving: bool, sending: bool,
                              keep_alive: bool) -> None:
        """A frame on the UDS functional request ID (the module documentation), as
        :meth:`diag_frame` has them; ``keep_alive``: it is the single frame of TesterPresent with
        the suppressPosRspMsgIndicationBit."""
        if keep_alive:
            return
        if pci == ISOTP_SINGLE:
            self.diag_frame(pci, arrival_s, receiving, sending)
        else:
            self._out_of_turn += 1
            self.counters.diag_out_of_turn += 1

    def diag_request(self, arrival_s: float) -> None:
        """A UDS request is complete: its last frame arrived at ``arrival_s``; unanswered yet."""
        self._asked_s = arrival_s
        self._answered_s = None

    def diag_answered(self, sent_s: float) -> None:
        """The ECU sent the last frame of its response to that request at ``sent_s``."""
        self._answered_s = sent_s

    def step(self) -> None:
        """One control step ran (a genuine ETC_TPS frame was answered)."""
        self._steps += 1

    def second_sender(self, frame_id: int) -> None:
        self._second += 1
        self.counters.second_sender += 1

    def tick(self, now_s: float) -> None:
        """The node's clock: closes a window that has lasted WINDOW_S (no frames need to come)."""
        if self._start_s is not None and now_s - self._start_s >= WINDOW_S:
            self.close_window(now_s)
        elif self._start_s is None and self._second:
            self.close_window(now_s)

    def close_window(self, now_s: float | None) -> None:
        c = self.counters
        c.windows += 1
        pace = self._tps * self._tps_cycle
        over = []
        for fid, n in self._counts.items():
            if fid == self._tps_id:
                limit = RATE_FACTOR * self._steps + RATE_SLACK
            elif fid in self._cyclic:
                limit = RATE_FACTOR * pace / self._cyclic[fid] + RATE_SLACK
            elif fid in self._events:
                limit = EVENT_LIMIT
            else:
                continue                      # unknown low-priority IDs: the unknown-ID count
            if n > limit:
                over.append(fid)
        if self._out_of_turn > DIAG_SLACK:
            over.append(self._diag_id)
        c.rate_anomalies += len(over)
        flood = self._flood >= FLOOD_LIMIT
        c.floods += flood
        if self.dtcs is not None:
            self.dtcs.report(DTC_SECOND_SENDER, self._second > 0)
            self.dtcs.report(DTC_RATE, bool(over))
            self.dtcs.report(DTC_FLOOD, flood)
        self._counts = {}
        self._flood = self._second = self._steps = self._tps = self._out_of_turn = 0
        self._start_s = now_s
