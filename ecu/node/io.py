"""The ECU node's I/O: :class:`EcuNode` runs an :class:`~ecu.node.core.EcuCore` on a python-can
bus (the receive loop, the clock, the send path and its echo check, the NVM file), and
:class:`DiagLink` carries UDS over ISO-TP (can-isotp) in the same thread.

UDS comes on two request IDs (``[uds]``): the physical ``request_id`` (0x7E0), with ISO-TP's
segmented transfers both ways, and the functional ``functional_id`` (0x7DF), which a tester
sends to every ECU at once. ISO 15765-2 has functional addressing for single frames only: a
single frame on the functional ID is a request, anything else there (a first, consecutive or
flow control frame, a single frame whose SF_DL is 0 or more than the frame carries, an empty
frame) is ignored and counted with the ISO-TP errors (``Faults.isotp``). The response to a
functional request goes out on the response ID (0x7E8) as any other, segmented if it is long:
the tester's flow control then comes on the physical request ID. The link has one response ID,
so a functional request that arrives while a segmented physical request or response is under
way is not served (ignored and counted so too): but for TesterPresent with the
suppressPosRspMsgIndicationBit (3E 80, the keep-alive a tester sends to every ECU on its own
timer), which needs no response and is served at once, restarting S3. Until a functional frame
comes, all this costs the loop one identifier comparison per received frame.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from pathlib import Path

import can
import isotp

import dbc
from dbc.cli import UsageError
from dbc.echo import EchoFilter
from dbc.recorder import Recorder
from ecu.diagnostics import dtc
from ecu.diagnostics.ids import ARRIVAL_MAX_LAG_S
from ecu.node.core import EcuCore
from ecu.xcp.daq import MAX_DAQ
from ecu.xcp.slave import PENDING_EVENT_S

log = logging.getLogger(__name__)

__all__ = ["EcuNode", "DiagLink"]

#: TesterPresent with the suppressPosRspMsgIndicationBit: the functional keep-alive (ISO 14229-1)
KEEP_ALIVE = b"\x3e\x80"
#: FC.WAIT frames in a row the ECU, sending a segmented response, takes (can-isotp's wftmax).
#: ISO 15765-2 has the sender wait on, restarting N_Bs, at each WAIT; N_WFTmax limits the
#: receiver that sends them. can-isotp's default, 0, counted every WAIT as an error and let N_Bs
#: run on from the first frame, so a tester's second WAIT came too late. A tester still
#: waiting after this many (over 4 minutes at N_Bs apart) is taken as stuck: the transfer ends.
WAIT_FRAMES_MAX = 255


def _receive_lag(msg: can.Message, max_s: float) -> float:
    """How long ago a frame arrived by its receive timestamp on the host clock (time.time():
    udp_multicast's and SocketCAN's are the kernel's); 0 where the interface gives none on that
    clock, i.e. a lag below 0 or from ``max_s`` on."""
    lag = time.time() - msg.timestamp
    return lag if 0.0 < lag < max_s else 0.0


class DiagLink:
    """ISO-TP between the node's bus loop and the UDS server, without threads.

    A can-isotp :class:`isotp.TransportLayerLogic` whose receive function pops the frames the
    node loop pushed (``feed``) and whose transmit function sends through the node; the node
    calls :meth:`process` after feeding a frame and while a transfer is in progress.
    """

    def __init__(self, send, rx_id: int, tx_id: int, padding: int | None = 0xCC):
        self._send = send
        self._rx: collections.deque = collections.deque()
        self.errors = 0
        #: when the last frame went out (time.time(), just before the send): the intrusion
        #: detector's end of a response (ecu/diagnostics/ids.py, the UDS request ID's turns)
        self.sent_s = 0.0
        params = {"stmin": 0, "blocksize": 0, "tx_padding": padding, "wftmax": WAIT_FRAMES_MAX,
                  "logger_name": "ecu.isotp"}
        logging.getLogger("ecu.isotp").setLevel(logging.ERROR)
        self.layer = isotp.TransportLayerLogic(
            rxfn=self._rxfn, txfn=self._txfn,
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=rx_id, txid=tx_id),
            error_handler=self._error, params=params)

    def _rxfn(self, timeout: float) -> isotp.CanMessage | None:
        while self._rx:
            msg = self._rx.popleft()
            if self._ignored_now(msg.data):
                self.errors += 1
                continue
            return msg
        return None

    def _ignored_now(self, data) -> bool:
        """Whether a frame can-isotp is about to take is one ISO 15765-2 has ignored in the
        state the link is in now (checked when can-isotp takes it, on its state then):

        * a flow control the response being sent does not await (9.8.3, Table 18: "if
          awaited, process the FC N_PDU, otherwise ignore it"): the ECU awaits one after its
          first frame and after each block of BS consecutive frames, nowhere else (can-isotp
          2.0.7 takes one in any state: a stray Overflow or WAIT mid-block stopped the
          response, a ContinueToSend changed its STmin). An awaited one with a reserved
          FlowStatus (3-F) aborts the transmission (9.6.5, N_INVALID_FS; can-isotp would
          ignore it and go on at a ContinueToSend after it), counted so too;
        * a consecutive frame of the segmented request under way that is shorter than its
          first frame (CAN_DL below 8 on classic CAN) and does not carry the rest of the
          message: ISO 15765-2:2016 has every consecutive frame but the last at the first
          frame's CAN_DL (RX_DL), and a receiver ignore one that is not, as Linux's isotp and
          scapy's ISOTPSoftSocket do (can-isotp 2.0.7 takes RX_DL as max(8, CAN_DL): it took
          the frame and put the next frames' bytes at the wrong offsets); N_Cr runs on."""
        layer = self.layer
        pci = data[0] >> 4
        if pci == 3:
            if layer.tx_state != layer.TxState.WAIT_FC:
                return True
            if data[0] & 0x0F > 2:
                layer.stop_sending()
                return True
            return False
        if pci != 2 or len(data) >= 8 or layer.rx_state != layer.RxState.WAIT_CF:
            return False
        return len(data) - 1 < layer.rx_frame_length - len(layer.rx_buffer)

    def _txfn(self, msg: isotp.CanMessage) -> None:
        self.sent_s = time.time()
        self._send(can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False,
                               dlc=msg.dlc, data=bytes(msg.data)))

    def _error(self, error: Exception) -> None:
        self.errors += 1

    def feed(self, msg: can.Message) -> None:
        """Queue a frame for :meth:`process`; a frame ISO 15765-2 has the receiver ignore
        (:meth:`ignored_frame`) is dropped here and counted in :attr:`errors`: can-isotp 2.0.7
        would take some of them, and end a reception under way on the others. A flow control
        with a reserved STmin (0x80-0xF0, 0xFA-0xFF) goes to can-isotp with 0x7F, the longest,
        which ISO 15765-2 (9.6.5) has the sender use for the transfer (can-isotp refuses such
        a frame and waits on until N_Bs ends it). What else is ignored depends on the state
        the link is in when can-isotp takes the frame: :meth:`_ignored_now`."""
        data = msg.data
        if self.ignored_frame(data):
            self.errors += 1
            return
        if data[0] >> 4 == 3 and (0x80 <= data[2] <= 0xF0 or data[2] >= 0xFA):
            data = bytes(data[:2]) + b"\x7f" + bytes(data[3:])
        self._rx.append(isotp.CanMessage(arbitration_id=msg.arbitration_id, dlc=len(data),
                                         data=bytes(data), extended_id=False))

    def functional_request(self, data) -> bytes | None:
        """The request a frame on the functional request ID carries: a single frame's payload
        (ISO 15765-2: functional addressing is for single frames only). None for anything else,
        which is ignored and counted in :attr:`errors`: a first, consecutive or flow control
        frame, a single frame with SF_DL 0 or beyond the frame's data (classic CAN: at most 7),
        an empty frame."""
        if data and data[0] >> 4 == 0 and 0 < data[0] <= min(7, len(data) - 1):
            return bytes(data[1:1 + data[0]])
        self.errors += 1
        return None

    @staticmethod
    def ignored_frame(data) -> bool:
        """Whether ``data`` is a frame that ISO 15765-2 has a receiver ignore on classic CAN
        with normal addressing: an empty frame, one of a reserved N_PCI type (4-F); a single
        frame with SF_DL 0 (reserved: the escape to a length byte is CAN FD's, for CAN_DL over
        8) or beyond its frame; a flow control without its BS and STmin bytes; a first frame
        with CAN_DL below 8 (a first frame fills its frame), with FF_DL below 8, a message a
        single frame carries, or with the 32-bit FF_DL escape for a length up to 4095, which
        the 12-bit field carries."""
        if not data:
            return True
        pci = data[0] >> 4
        if pci == 0:
            return data[0] == 0 and len(data) <= 8 or data[0] > len(data) - 1
        if pci != 1:
            return pci > 3 or pci == 3 and len(data) < 3
        if len(data) < 8:
            return True
        ff_dl = ((data[0] & 0x0F) << 8) | data[1]
        if ff_dl:
            return ff_dl < 8
        return int.from_bytes(data[2:6], "big") <= 0xFFF

    def process(self) -> list[bytes]:
        """Run the ISO-TP state machines; returns the requests completed."""
        self.layer.process()
        out = []
        while (payload := self.layer.recv()) is not None:
            out.append(bytes(payload))
        return out

    def send(self, payload: bytes) -> None:
        self.layer.send(payload)
        self.layer.process()

    @property
    def busy(self) -> bool:
        return self.layer.transmitting() or self.layer.is_rx_active()

    @property
    def receiving(self) -> bool:
        """A segmented request is being received (the ECU waits for its consecutive frames)."""
        return self.layer.is_rx_active()

    @property
    def sending(self) -> bool:
        """A segmented response is being sent (the ECU waits for flow control or sends its
        consecutive frames)."""
        return self.layer.transmitting()


class EcuNode:
    """The ECU on a python-can bus: the receive loop, the clock, UDS over ISO-TP, the NVM file."""

    #: Longest wait in the receive loop (for the peer timeout and the UDS timers).
    IDLE_WAIT_S = 0.1
    #: Fewest seconds between two writes of the fault memory while running.
    NVM_INTERVAL_S = 1.0

    def __init__(self, bus: can.BusABC, core: EcuCore, recorder: Recorder | None = None,
                 peer_timeout_s: float | None = None, dtc_file: str | Path | None = None):
        self.bus = bus
        self.core = core
        self.recorder = recorder
        self.peer_timeout_s = peer_timeout_s
        self.dtc_file = Path(dtc_file) if dtc_file else None
        # the controller builder's worker starts when a calibration tool connects, so that it is
        # ready by the first structural write (not at every start: ecu/node/builder.py)
        core.xcp.on_connect = core.builder.start
        codec = core.codec
        ids = core.xcp_ids
        self._own = {codec.spec(dbc.MOTOR_CMD).frame_id, codec.spec(dbc.STATUS).frame_id,
                     core.uds_response_id, ids.res} | set(range(ids.daq, ids.daq + MAX_DAQ))
        if core.secoc is not None:
            self._own.add(core.secoc.own_sync_id)
        self._functional_id = core.uds_functional_id
        self._xcp_cmd = ids.cmd
        self._xcp_res = ids.res
        self._tps_id = codec.spec(dbc.TPS).frame_id
        self._tx_error_reported = False
        self._pending_sent = 0.0       # when the last XCP command or EV_CMD_PENDING went
        self._last_tps = 0.0           # when the last ETC_TPS frame came (run: from its start)
        self._last_tick = -math.inf    # when core.tick last ran (its timers: at least every IDLE_WAIT_S)
        self._diag_active = False      # an ISO-TP exchange is under way (checked only then)
        self._diag_arrival = 0.0       # when the last frame on the UDS request ID arrived
        self._answering = False        # a response is being sent (for the IDS: when it ends)
        self.echo = EchoFilter()       # the frames sent, to tell their echoes from a second sender
        self.diag = DiagLink(self._send_raw, core.uds_request_id, core.uds_response_id, core.uds_tx_padding)
        self._stop = False
        self._nvm_revision = -1
        self._nvm_saved_s = -math.inf
        if self.dtc_file is not None:
            # a file that is not a DTC memory image (the node writes its own atomically: another
            # file given by mistake) is an error, not an empty memory: it would be written over
            keep = "not written over (give another --dtc-file, or move it away)"
            try:
                image = dtc.load(self.dtc_file)
            except ValueError as exc:
                raise UsageError(f"{exc}; {keep}") from None
            if image is not None:
                try:
                    core.load_nvm_image(image, time.monotonic())
                except (ValueError, TypeError, AttributeError) as exc:
                    raise UsageError(f"DTC memory {self.dtc_file} unusable ({exc}); {keep}") from None

    def stop(self) -> None:
        """Ask :meth:`run` to return (from another thread; within IDLE_WAIT_S)."""
        self._stop = True

    def run(self, max_steps: int | None = None) -> None:
        core = self.core
        self._last_tps = time.monotonic()
        core.start_sync(self._last_tps)
        self._send_sync()
        self._diag_active = False
        while not self._stop and (max_steps is None or core.steps < max_steps):
            try:
                self._pass()
            except UsageError:                 # the peer is gone: the command's own error
                raise
            except Exception:                  # a defect must not end the control loop
                self._software_fault()

    def _pass(self) -> None:
        """One pass of the loop: a frame (or none, by the next deadline), a build's XCP answer,
        the timers, the ISO-TP exchange under way and the fault memory."""
        core = self.core
        now = time.monotonic()
        wait = self.IDLE_WAIT_S
        deadline = core.next_deadline()
        if deadline is not None:
            wait = min(wait, max(0.0, deadline - now))
        if self._diag_active or core.rebuilding:
            wait = min(wait, 0.001)
        try:
            msg = self.bus.recv(wait)
        except can.CanOperationError:          # a frame the interface cannot unpack (forged
            core.faults.bus_error += 1         # datagram): counted, the loop goes on
            msg = None
        now = time.monotonic()
        if core.rebuilding:                    # a calibration change's controller: built yet?
            answers = core.calibration_responses()
            if answers:
                self._send_xcp(answers)
            elif now - self._pending_sent >= PENDING_EVENT_S:
                self._pending_sent = now       # not built yet: the master restarts its time-out
                self._send_xcp(core.xcp.pending_event())
        if msg is not None:
            if msg.is_error_frame:
                core.faults.bus_error += 1
                if self.recorder:
                    self.recorder.record(msg)
            elif msg.arbitration_id in self._own:
                self._own_id_frame(msg)
            else:
                if self.recorder:
                    self.recorder.record(msg)
                self._frame(msg, now)
        elif self.peer_timeout_s and now - self._last_tps > self.peer_timeout_s:
            raise UsageError(f"no {dbc.TPS} frame for {self.peer_timeout_s:g} s: is the plant running on this bus?")
        # the deadline from the top of the loop: a TPS frame handled since only moves it
        # later, and tick() checks the one in force; the S3 and IDS timers at least every
        # IDLE_WAIT_S, also while frames come before every deadline
        if deadline is None or now >= deadline or now - self._last_tick >= self.IDLE_WAIT_S:
            self._last_tick = now
            for name, signals, counter in core.tick(now):
                self._send(name, signals, counter)
            if core.sync_out:
                self._send_sync()
        if self._diag_active:
            if self.diag.busy:
                self._diagnostics(now)
            else:
                self._diag_active = False
        if self.dtc_file is not None:
            self._save_nvm(now)

    def _frame(self, msg: can.Message, now: float) -> None:
        """A received frame of another node: a UDS request (physical or functional), an XCP
        command or one for the core. The DBC's, the diagnostic and the XCP identifiers are
        11-bit (ISO-TP's normal addressing, the A2L's CAN_ID_MASTER): a 29-bit frame with the
        same number is none of them, an unknown frame (counted)."""
        core, fid = self.core, msg.arbitration_id
        if msg.is_extended_id:
            core.faults.unknown_id += 1
            core.ids.extended_frame(fid, now)      # (one that wins arbitration: a flood frame)
        elif fid == core.uds_request_id:
            core.ids.frame(fid, now)
            diag = self.diag
            self._diag_arrival = arrival = msg.timestamp if _receive_lag(msg, ARRIVAL_MAX_LAG_S) else time.time()
            core.ids.diag_frame(msg.data[0] >> 4 if msg.data else -1, arrival, diag.receiving, diag.sending)
            diag.feed(msg)
            self._diagnostics(now)
            self._diag_active = True
        elif fid == self._functional_id:
            self._functional_frame(msg, now)
        elif fid == self._xcp_cmd:
            core.ids.frame(fid, now)
            self._send_xcp(core.xcp_request(msg.data))
            self._pending_sent = now
        else:
            # a TPS frame's arrival, not when this loop got to it (on the node's monotonic clock)
            arrival = now - _receive_lag(msg, 0.05) if fid == self._tps_id else now
            for name, signals, counter in core.handle(fid, msg.data, arrival):
                self._send(name, signals, counter)
            if core.sync_out:
                self._send_sync()
            if core.xcp_tx:
                for can_id, data in core.xcp_tx:
                    self._send_raw(can.Message(arbitration_id=can_id, is_extended_id=False, data=data))
                core.xcp_tx.clear()
            if fid == self._tps_id:
                self._last_tps = now

    def _software_fault(self) -> None:
        """A defect raised in the loop: the safe command at once, P0606 and LimpHome
        (:meth:`EcuCore.software_fault`); the first is logged with its traceback, the rest
        counted (the summary at exit and ``Faults.software``)."""
        core = self.core
        if not core.faults.software:
            log.exception("software fault in the ECU loop: safe command, LimpHome, P0606 "
                          "(counted; further faults are counted silently)")
        try:
            for name, signals, counter in core.software_fault():
                self._send(name, signals, counter)
        except Exception:                      # not even the safe command: the bus decides
            core.faults.tx_error += 1

    def _own_id_frame(self, msg: can.Message) -> None:
        """A frame on one of the ECU's transmit IDs: its own, echoed back (udp_multicast), or a
        second sender's (intrusion detection; logged as received)."""
        if self.echo.is_echo(msg.arbitration_id, msg.data):
            return
        self.core.ids.second_sender(msg.arbitration_id)
        if self.recorder:
            self.recorder.record(msg)
        secoc = self.core.secoc
        if secoc is not None and msg.arbitration_id == secoc.own_sync_id:
            # a sync request in the ECU's name (forged or replayed): the plant answers it with
            # a new epoch, which the ECU must note to follow (dbc/secoc.py)
            self.core.handle(msg.arbitration_id, bytes(msg.data), time.monotonic())

    def _functional_frame(self, msg: can.Message, now: float) -> None:
        """A frame on the functional request ID (the module documentation): a single frame's
        request served, answered on the response ID; anything else ignored and counted."""
        core, diag = self.core, self.diag
        core.ids.frame(msg.arbitration_id, now)
        arrival = msg.timestamp if _receive_lag(msg, ARRIVAL_MAX_LAG_S) else time.time()
        request = diag.functional_request(msg.data)
        keep_alive = request == KEEP_ALIVE
        core.ids.diag_functional_frame(msg.data[0] >> 4 if msg.data else -1, arrival, diag.receiving,
                                       diag.sending, keep_alive)
        if request is not None and diag.busy and not keep_alive:
            diag.errors += 1                   # the response ID carries a segmented transfer
        elif request is not None:
            self._serve(request, arrival, now, functional=True)
            self._diag_active = True           # a segmented response: the loop sends it on
        self._diagnostics(now)

    def _serve(self, request: bytes, arrival: float, now: float, functional: bool = False) -> None:
        """One complete UDS request: the core's response handed to ISO-TP (on the response
        ID), then an ECUReset it answered performed."""
        core = self.core
        core.ids.diag_request(arrival)
        response = core.diag_request(request, now, functional)
        if response is not None:
            try:
                self.diag.send(response)
                self._answering = True
            except (ValueError, RuntimeError) as exc:
                self.diag.errors += 1           # (Faults.isotp follows it: _diagnostics)
                log.error("UDS response not sent: %s", exc)
        core.diag_sent(now)         # an ECUReset after its response (ISO 14229-1)

    def _diagnostics(self, now: float) -> None:
        core = self.core
        diag = self.diag
        for request in diag.process():
            self._serve(request, self._diag_arrival, now)
        if self._answering and not diag.sending:      # its last frame is out (or it was given up)
            core.ids.diag_answered(diag.sent_s)
            self._answering = False
            core.uds.hold_s3(now)                      # S3 runs from the end of the response
        elif diag.busy:
            core.uds.hold_s3(now)                      # ... and not while a transfer is under way
        core.faults.isotp = diag.errors

    def _save_nvm(self, now: float, force: bool = False, final: bool = False) -> OSError | None:
        """Write the fault memory when it changed (at most every NVM_INTERVAL_S unless asked):
        a write that fails is a line on stderr and the ECU runs on; the ``final`` one (at the
        exit) is returned instead, for :meth:`close` to make it the exit's error."""
        core = self.core
        if self.dtc_file is None:
            return None
        rev = core.dtcs.stored_revision
        if not force:
            if rev == self._nvm_revision and not core.nvm_request:
                return None
            if not core.nvm_request and now - self._nvm_saved_s < self.NVM_INTERVAL_S:
                return None
        failed = None
        try:
            dtc.save(core.nvm_image(), self.dtc_file)
        except OSError as exc:
            failed = exc
            if not final:
                log.error("cannot write DTC memory %s: %s", self.dtc_file, exc)
        self._nvm_revision = rev
        self._nvm_saved_s = now
        core.nvm_request = False
        return failed

    def close(self) -> None:
        """Write the fault memory one last time and end the controller builder's worker (the
        CLI calls this on exit and on signals). A last write that fails is a UsageError: the
        exit says the DTC memory is lost, with its code (as --save-calibration's does)."""
        failed = self._save_nvm(time.monotonic(), force=True, final=True)
        self.core.builder.close()
        if failed is not None:
            raise UsageError(f"cannot write DTC memory {self.dtc_file}: {failed.strerror or failed}; "
                             "this run's DTC memory is not saved")

    def _send_raw(self, out: can.Message) -> None:
        out.timestamp = time.time()
        out.is_rx = False
        self.echo.sent(out.arbitration_id, out.data)
        try:
            self.bus.send(out)
        except can.CanError as exc:
            self.core.faults.tx_error += 1
            if not self._tx_error_reported:
                log.error("send of 0x%03X failed: %s (counted; further failures are counted silently)",
                          out.arbitration_id, exc)
                self._tx_error_reported = True
            return
        if self.recorder:
            self.recorder.record(out)

    def _send_xcp(self, responses: list[bytes]) -> None:
        for data in responses:
            self._send_raw(can.Message(arbitration_id=self._xcp_res, is_extended_id=False, data=data))

    def _send(self, name: str, signals: dict, counter: int) -> None:
        core = self.core
        self._send_raw(core.codec.message(name, core.encode(name, signals, counter)))

    def _send_sync(self) -> None:
        for frame_id, data in self.core.take_sync():
            self._send_raw(can.Message(arbitration_id=frame_id, is_extended_id=False, dlc=len(data), data=data))
