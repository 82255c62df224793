"""The XCP slave: a core with no bus and no clock, fed one CTO at a time (like ecu.diagnostics.uds).

:meth:`XcpSlave.handle` takes the data of one frame on the CMD identifier and returns the
response CTOs (``FF ...`` positive, ``FE code`` error; none to a command while disconnected,
as the standard requires, or when the frame is empty). :meth:`XcpSlave.event` samples the
DAQ lists of one event channel. Nothing a master sends raises: a malformed command is
ERR_CMD_SYNTAX, an unknown one ERR_CMD_UNKNOWN, a parameter out of range ERR_OUT_OF_RANGE.

ASAM MCD-1 XCP 1.x on classic CAN: MAX_CTO = MAX_DTO = 8, Intel byte order, byte granularity,
no block modes (masters split transfers into single UPLOAD/DOWNLOAD commands), resources
CAL/PAG and DAQ, each protected by seed and key (:mod:`ecu.xcp.security`) until unlocked;
UPLOAD, SHORT_UPLOAD, BUILD_CHECKSUM and the info commands are open.

Memory (:mod:`ecu.xcp.memory`): the information region (the EPK at the A2L's ADDR_EPK, the
other GET_ID texts, event names), the calibration segment (two pages: 0 reference, read-only;
1 working, RAM) and the measurement region. DOWNLOAD writes the working page; a characteristic whose last byte has arrived is
checked against its limits and handed to ``commit`` (the ECU applies it at its next control
step); a refused one is restored and answered ERR_OUT_OF_RANGE.

**Responses that wait.** ``commit`` and ``ecu_page`` may answer :data:`PENDING`: the ECU checks
the change off its control thread (it builds a new controller). The command then gets no
response yet; :meth:`XcpSlave.resolve` gives it once the ECU knows: positive, or the command's
error with the old values back (DOWNLOAD: ERR_OUT_OF_RANGE; SET_CAL_PAGE, COPY_CAL_PAGE:
ERR_PAGE_NOT_VALID; a defect: ERR_GENERIC). XCP is request/response, so the master waits (up
to its timeout); a command that comes meanwhile is answered ERR_CMD_BUSY and not executed, but
SYNCH: always ERR_CMD_SYNCH, the master's pre-action after a timeout. SYNCH abandons the waiting
command as if it had not come (``abandon()``: the ECU forgets the change's check; the bytes a
DOWNLOAD wrote, a COPY_CAL_PAGE's page, come back, a SET_CAL_PAGE does not switch, the MTA stays):
it is never answered, so that every response after ERR_CMD_SYNCH is the next command's (pyxcp
hands each command the first response it has queued), and the master repeats it.
"""

from __future__ import annotations

import os
import random
import struct
import zlib
from dataclasses import dataclass
from typing import Callable

from ecu.xcp import daq as D
from ecu.xcp import protocol as P
from ecu.xcp.memory import EPK_ADDRESS, INFO_BASE, REFERENCE_PAGE, WORKING_PAGE, CalibrationPages, Characteristic
from ecu.xcp.security import KEY_LEN, SEED_LEN, compute_key

MAX_CTO = 8
MAX_CHECKSUM_BLOCK = 0x10000
PROTOCOL_VERSION = 0x01
TRANSPORT_VERSION = 0x01
DRIVER_VERSION = 0x10
#: T1, the command time-out the A2L declares (PROTOCOL_LAYER, ecu/xcp/a2l.py writes it from this):
#: a master that takes it from the A2L (CANape, INCA) gives up on a response after T1
COMMAND_TIMEOUT_S = 0.1
#: seconds from a command whose response waits to its first EV_CMD_PENDING, and between two of
#: them: T1/2, so that the master, which restarts its time-out at each, never reaches T1
PENDING_EVENT_S = COMMAND_TIMEOUT_S / 2

_MIN_LEN = {
    P.CONNECT: 2, P.GET_ID: 2, P.GET_SEED: 3, P.UNLOCK: 2, P.SET_MTA: 8, P.UPLOAD: 2,
    P.SHORT_UPLOAD: 8, P.BUILD_CHECKSUM: 8, P.DOWNLOAD: 2, P.SHORT_DOWNLOAD: 8,
    P.SET_CAL_PAGE: 4, P.GET_CAL_PAGE: 3, P.COPY_CAL_PAGE: 5, P.SET_DAQ_PTR: 6, P.WRITE_DAQ: 8,
    P.SET_DAQ_LIST_MODE: 8, P.GET_DAQ_LIST_MODE: 4, P.START_STOP_DAQ_LIST: 4,
    P.START_STOP_SYNCH: 2, P.GET_DAQ_EVENT_INFO: 4, P.ALLOC_DAQ: 4, P.ALLOC_ODT: 5,
    P.ALLOC_ODT_ENTRY: 6,
}
_CAL_COMMANDS = {P.DOWNLOAD, P.SHORT_DOWNLOAD, P.SET_CAL_PAGE, P.COPY_CAL_PAGE}
_DAQ_COMMANDS = {P.FREE_DAQ, P.ALLOC_DAQ, P.ALLOC_ODT, P.ALLOC_ODT_ENTRY, P.SET_DAQ_PTR, P.WRITE_DAQ,
                 P.SET_DAQ_LIST_MODE, P.START_STOP_DAQ_LIST, P.START_STOP_SYNCH}


class _Refused(Exception):
    def __init__(self, code: int, extra: bytes = b""):
        self.code, self.extra = code, extra


def _address_extension(ext: int) -> None:
    """The ECU has one address space, extension 0 (the A2L declares no other): any other
    extension of SET_MTA, SHORT_UPLOAD or WRITE_DAQ is a parameter out of range."""
    if ext != 0:
        raise _Refused(P.ERR_OUT_OF_RANGE)


class _Pending:
    """The answer ``commit`` or ``ecu_page`` gives when the ECU decides later (:data:`PENDING`).
    It is neither true nor false: a caller must test ``is PENDING``."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "PENDING"

    def __bool__(self) -> bool:
        raise TypeError("PENDING is neither accepted nor refused: test `is PENDING`")


PENDING = _Pending()


class _Waiting(Exception):
    """Raised by a handler whose response waits: what to do when the ECU has decided."""

    def __init__(self, accept: Callable[[], None], refuse: Callable[[], None], code: int, refused: bool = False,
                 abort: Callable[[], None] | None = None):
        self.accept, self.refuse, self.code, self.refused = accept, refuse, code, refused
        self.abort = abort or refuse            # SYNCH: back to the state before the command


@dataclass(frozen=True)
class SlaveConfig:
    """What the slave says about itself."""

    a2l_name: str                  # GET_ID IDT_ASAM_NAME: the A2L file name without path and extension
    ident: str                     # GET_ID IDT_ASCII: ASCII text
    secret: bytes
    rng_seed: int = 0              # 0: seeds from the operating system
    epk: str = ""                  # the memory layout's EPK, ASCII, at EPK_ADDRESS (the A2L's ADDR_EPK) and
                                   # GET_ID IDT_ASAM_EPK ("": no EPK, that type refused)


class XcpSlave:
    """One XCP slave. ``commit(char, value)`` applies a complete characteristic written to the
    working page (False: refused); ``ecu_page(page)`` switches the page the ECU runs on (False:
    that page is unusable); either may answer :data:`PENDING` (see the module docs).
    ``on_connect()`` is called at each CONNECT of a master that was not connected (the ECU starts
    its controller builder there, before the first calibration write can need it); ``abandon()``
    when SYNCH abandons a command whose response waits (the ECU forgets that change's check and
    puts back the values it took from it)."""

    def __init__(self, config: SlaveConfig, pages: CalibrationPages, daq: D.DaqProcessor,
                 commit: Callable[[Characteristic, object], object], ecu_page: Callable[[int], object],
                 clock: Callable[[], int] = lambda: 0, on_connect: Callable[[], None] = lambda: None,
                 abandon: Callable[[], None] = lambda: None):
        self.config = config
        self.on_connect = on_connect
        self._abandon_cb = abandon
        self.pages = pages
        self.daq = daq
        self._commit = commit
        self._ecu_page_cb = ecu_page
        self._clock = clock
        # a calibrated rng_seed: reproducible seeds (tests); 0: the OS's CSPRNG (ecu/xcp/security.py)
        self._rng = random.Random(config.rng_seed) if config.rng_seed else None
        self._committed = bytearray(pages.working)
        self.connected = False
        self.protection = P.RES_CAL_PAG | P.RES_DAQ
        self.mta = 0
        self.xcp_page = WORKING_PAGE
        self.ecu_page = WORKING_PAGE
        self._seed: tuple[int, bytes] | None = None
        self._key_rx = b""
        self._waiting: _Waiting | None = None   # the command whose response waits
        # information region: the EPK (at EPK_ADDRESS), the other GET_ID texts, the event
        # channel names; (address, length) of each
        epk = config.epk.encode("ascii")
        ids = [(P.IDT_ASCII, config.ident.encode("ascii", "replace")),
               (P.IDT_ASAM_NAME, config.a2l_name.encode("ascii", "replace"))]
        events = [name.encode("ascii") for name, _, _ in D.EVENTS]
        self._info = epk + b"".join(t for _, t in ids) + b"".join(events)
        self._id_at = {P.IDT_ASAM_EPK: (EPK_ADDRESS, len(epk))} if epk else {}
        pos = EPK_ADDRESS + len(epk)
        for kind, text in ids:
            self._id_at[kind] = (pos, len(text))
            pos += len(text)
        self._event_name_at = []
        for text in events:
            self._event_name_at.append((pos, len(text)))
            pos += len(text)
        self.errors = 0

    # -- entry points ----------------------------------------------------------------------
    def handle(self, data: bytes) -> list[bytes]:
        """One command CTO -> the response CTOs."""
        if not data:
            return []
        cmd = data[0]
        if not self.connected and cmd != P.CONNECT:
            return []
        if self._waiting is not None:
            if cmd != P.SYNCH:
                self.errors += 1
                return [bytes((P.PID_ERR, P.ERR_CMD_BUSY))]
            self._abandon()
        try:
            if len(data) < _MIN_LEN.get(cmd, 1):
                raise _Refused(P.ERR_CMD_SYNTAX)
            if cmd in _CAL_COMMANDS and self.protection & P.RES_CAL_PAG:
                raise _Refused(P.ERR_ACCESS_LOCKED)
            if cmd in _DAQ_COMMANDS and self.protection & P.RES_DAQ:
                raise _Refused(P.ERR_ACCESS_LOCKED)
            handler = self._HANDLERS.get(cmd)
            if handler is None:
                raise _Refused(P.ERR_CMD_UNKNOWN)
            return [handler(self, data)]
        except _Waiting as waiting:
            self._waiting = waiting
            return []
        except _Refused as exc:
            self.errors += 1
            return [bytes((P.PID_ERR, exc.code)) + exc.extra]
        except D.DaqError as exc:
            self.errors += 1
            return [bytes((P.PID_ERR, exc.code))]
        except (struct.error, IndexError, ValueError):
            self.errors += 1
            return [bytes((P.PID_ERR, P.ERR_CMD_SYNTAX))]

    def _abandon(self) -> None:
        """SYNCH while a command's response waits: that command is undone and never answered."""
        waiting, self._waiting = self._waiting, None
        self._abandon_cb()
        waiting.abort()

    @property
    def waiting(self) -> bool:
        """A command's response waits for :meth:`resolve`."""
        return self._waiting is not None

    def pending_event(self) -> list[bytes]:
        """EV_CMD_PENDING while a command's response waits ([] when none does): the standard's way
        of asking the master to restart its time-out for that command. The ECU sends it every
        :data:`PENDING_EVENT_S` while a structural change's controller is being built."""
        return [bytes((P.PID_EV, P.EV_CMD_PENDING))] if self._waiting is not None else []

    def resolve(self, ok: bool, defect: bool = False) -> list[bytes]:
        """The ECU has decided on the change the waiting command made: ``ok`` keeps it, else
        the old values come back. Returns that command's response ([] if none waits: the
        session ended meanwhile)."""
        waiting, self._waiting = self._waiting, None
        if waiting is None:
            return []
        if ok:
            waiting.accept()
            if not waiting.refused:
                return [bytes((P.PID_RES,))]
            code = P.ERR_OUT_OF_RANGE           # another characteristic of the same DOWNLOAD was
        else:
            waiting.refuse()
            code = P.ERR_GENERIC if defect else waiting.code
        self.errors += 1
        return [bytes((P.PID_ERR, code))]

    def event(self, channel: int, ticks: int, out: list) -> None:
        """Sample the DAQ lists of ``channel`` at time ``ticks`` (ms); DTOs appended to ``out``."""
        self.daq.event(channel, ticks, out)

    def reset(self) -> None:
        """ECUReset: the working page becomes the reference page again, both page pointers
        point at the working page, DAQ stops, the session ends."""
        self.daq.free()
        self._waiting = None                    # never answered: the session ends
        self.pages.working[:] = self.pages.reference
        self._committed[:] = self.pages.reference
        self.xcp_page = self.ecu_page = WORKING_PAGE
        self._disconnect()

    def committed_value(self, char: Characteristic):
        """A characteristic's value on the working page as the ECU accepted it: not the bytes
        of a write still incomplete (a FLOAT64's first DOWNLOAD) or still being checked."""
        off = char.address - self.pages.base
        return char.decode(bytes(self._committed[off:off + char.size]))

    def accepted_value(self, char: Characteristic, page: int):
        """A characteristic's value on ``page`` as the ECU may run it: the reference page's, or
        the working page's as accepted (:meth:`committed_value`), never bytes not yet checked."""
        return self.committed_value(char) if page == WORKING_PAGE else self.pages.value(char, page)

    def set_value(self, char: Characteristic, value) -> None:
        """A value that reached the ECU another way (UDS): onto the working page."""
        self.pages.set_value(char, value)
        off = char.address - self.pages.base
        self._committed[off:off + char.size] = self.pages.working[off:off + char.size]

    # -- session ---------------------------------------------------------------------------
    def _disconnect(self) -> None:
        """The DISCONNECTED state (DISCONNECT, a wrong key, ECUReset): the resources locked again,
        every DAQ list stopped (a disconnected slave sends no DTOs), their configuration kept."""
        self.daq.stop_all()
        self.connected = False
        self.protection = P.RES_CAL_PAG | P.RES_DAQ
        self._seed = None
        self._key_rx = b""

    def _connect(self, data: bytes) -> bytes:
        if data[1] not in (0, 1):
            raise _Refused(P.ERR_OUT_OF_RANGE)
        if not self.connected:
            self.protection = P.RES_CAL_PAG | P.RES_DAQ
            self.on_connect()
        self.connected = True
        comm_mode_basic = 0x80          # Intel, byte granularity, no slave block mode, optional info
        return struct.pack("<BBBBHBB", P.PID_RES, P.RES_CAL_PAG | P.RES_DAQ, comm_mode_basic, MAX_CTO,
                           D.MAX_DTO, PROTOCOL_VERSION, TRANSPORT_VERSION)

    def _disconnect_cmd(self, data: bytes) -> bytes:
        self._disconnect()
        return bytes((P.PID_RES,))

    def _get_status(self, data: bytes) -> bytes:
        session = P.SESSION_DAQ_RUNNING if self.daq.running else 0
        return struct.pack("<BBBBH", P.PID_RES, session, self.protection, 0, 0)

    def _synch(self, data: bytes) -> bytes:
        raise _Refused(P.ERR_CMD_SYNCH)

    def _comm_mode_info(self, data: bytes) -> bytes:
        return struct.pack("<BBBBBBBB", P.PID_RES, 0, 0x00, 0, 0, 0, 0, DRIVER_VERSION)

    def _get_id(self, data: bytes) -> bytes:
        """GET_ID: the requested identification type's text, ASCII, uploaded from the MTA it sets
        (mode 0: on CAN the 8-byte response has no room for it). Types: ASCII text (the software
        version), ASAM-MC2 filename without path and extension, ASAM-MC2 EPK (the MTA on
        ``ADDR_EPK``: the bytes UPLOAD reads there). Any other type: ERR_OUT_OF_RANGE."""
        kind = data[1]
        if kind not in self._id_at:
            raise _Refused(P.ERR_OUT_OF_RANGE)
        address, length = self._id_at[kind]
        self.mta = address
        return struct.pack("<BBHI", P.PID_RES, 0, 0, length)

    # -- seed and key ----------------------------------------------------------------------
    def _get_seed(self, data: bytes) -> bytes:
        """GET_SEED: mode 0, the seed of one resource (exactly one bit the slave has, else
        ERR_OUT_OF_RANGE); mode 1, its remaining part (none: the seed fits the first), ERR_SEQUENCE
        without a mode 0 before it. There is no other mode: ERR_OUT_OF_RANGE."""
        mode, resource = data[1], data[2]
        if mode not in (0, 1):
            raise _Refused(P.ERR_OUT_OF_RANGE)
        if mode == 1:
            if self._seed is None:
                raise _Refused(P.ERR_SEQUENCE)
            return bytes((P.PID_RES, 0))            # the seed fits the first part
        if resource not in (P.RES_CAL_PAG, P.RES_DAQ):
            raise _Refused(P.ERR_OUT_OF_RANGE)
        if not self.protection & resource:
            self._seed = None
            return bytes((P.PID_RES, 0))            # not protected (any more): no seed
        seed = (bytes(self._rng.randrange(256) for _ in range(SEED_LEN)) if self._rng
                else os.urandom(SEED_LEN))
        self._seed = (resource, seed)
        self._key_rx = b""
        return bytes((P.PID_RES, SEED_LEN)) + seed

    def _unlock(self, data: bytes) -> bytes:
        if self._seed is None:
            raise _Refused(P.ERR_SEQUENCE)
        remaining = data[1]
        part = data[2:2 + min(remaining, MAX_CTO - 2)]
        if remaining == 0 or len(part) < min(remaining, MAX_CTO - 2):
            raise _Refused(P.ERR_CMD_SYNTAX)
        if not self._key_rx and remaining != KEY_LEN:
            self._seed = None
            self._disconnect()
            raise _Refused(P.ERR_ACCESS_LOCKED)
        self._key_rx += part
        if remaining > len(part):
            return bytes((P.PID_RES, self.protection))
        resource, seed = self._seed
        key, self._key_rx, self._seed = self._key_rx, b"", None
        if key != compute_key(self.config.secret, resource, seed):
            self._disconnect()                      # the standard: a wrong key ends the session
            raise _Refused(P.ERR_ACCESS_LOCKED)
        self.protection &= ~resource
        return bytes((P.PID_RES, self.protection))

    # -- memory ----------------------------------------------------------------------------
    def _read(self, address: int, length: int) -> bytes:
        if INFO_BASE <= address and address + length <= INFO_BASE + len(self._info):
            return self._info[address - INFO_BASE:address - INFO_BASE + length]
        if self.pages.contains(address, length):
            return self.pages.read(self.xcp_page, address, length)
        if self.daq.reader.contains(address, length):
            return self.daq.reader.read(address, length)
        raise _Refused(P.ERR_ACCESS_DENIED)

    def _set_mta(self, data: bytes) -> bytes:
        _address_extension(data[3])
        self.mta = struct.unpack_from("<I", data, 4)[0]
        return bytes((P.PID_RES,))

    def _upload(self, data: bytes) -> bytes:
        n = data[1]
        if not 1 <= n <= MAX_CTO - 1:
            raise _Refused(P.ERR_OUT_OF_RANGE)
        out = self._read(self.mta, n)
        self.mta += n
        return bytes((P.PID_RES,)) + out

    def _short_upload(self, data: bytes) -> bytes:
        n = data[1]
        if not 1 <= n <= MAX_CTO - 1:
            raise _Refused(P.ERR_OUT_OF_RANGE)
        _address_extension(data[3])
        address = struct.unpack_from("<I", data, 4)[0]
        out = self._read(address, n)
        self.mta = address + n
        return bytes((P.PID_RES,)) + out

    def _build_checksum(self, data: bytes) -> bytes:
        size = struct.unpack_from("<I", data, 4)[0]
        if not 1 <= size <= MAX_CHECKSUM_BLOCK:
            raise _Refused(P.ERR_OUT_OF_RANGE, struct.pack("<HI", 0, MAX_CHECKSUM_BLOCK))
        crc = zlib.crc32(self._read(self.mta, size)) & 0xFFFFFFFF
        self.mta += size
        return struct.pack("<BBHI", P.PID_RES, P.XCP_CRC_32, 0, crc)

    def _write(self, address: int, payload: bytes) -> None:
        pages = self.pages
        if not pages.contains(address, len(payload)):
            raise _Refused(P.ERR_ACCESS_DENIED)
        if self.xcp_page == REFERENCE_PAGE:
            raise _Refused(P.ERR_WRITE_PROTECTED)
        off, end = address - pages.base, address - pages.base + len(payload)
        before = bytes(pages.working[off:end])
        pages.working[off:end] = payload
        refused = False
        waiting: list[tuple[int, int, bytes]] = []
        completed = pages.completed(address, len(payload))
        # the payload's bytes outside the characteristics it completes (the next one's first
        # bytes): a refused DOWNLOAD takes no data, so they go back with it
        rest, pos = [], off
        for char in completed:
            a = char.address - pages.base
            if a > pos:
                rest.append((pos, a))
            pos = max(pos, a + char.size)
        if pos < end:
            rest.append((pos, end))

        def restore_rest() -> None:
            for a, b in rest:
                pages.working[a:b] = before[a - off:b - off]
        for char in completed:
            a, b = char.address - pages.base, char.address - pages.base + char.size
            raw = bytes(pages.working[a:b])
            verdict = self._commit(char, char.decode(raw)) if char.check(raw) else False
            if verdict is PENDING:
                waiting.append((a, b, raw))
            elif verdict:
                self._committed[a:b] = raw
            else:
                pages.working[a:b] = self._committed[a:b]
                refused = True
        if waiting:
            def accept() -> None:
                for a, b, raw in waiting:
                    self._committed[a:b] = raw

            def refuse() -> None:
                for a, b, _ in waiting:
                    pages.working[a:b] = self._committed[a:b]
                restore_rest()
            def abort() -> None:                # the bytes of this DOWNLOAD only: the earlier ones
                for a, b, _ in waiting:         # of a characteristic stay, as before it
                    lo, hi = max(a, off), min(b, end)
                    pages.working[lo:hi] = before[lo - off:hi - off]
                restore_rest()
            if refused:                         # the response is ERR_OUT_OF_RANGE whatever the build
                restore_rest()
            raise _Waiting(accept, refuse, P.ERR_OUT_OF_RANGE, refused, abort)
        if refused:
            restore_rest()
            raise _Refused(P.ERR_OUT_OF_RANGE)

    def _download(self, data: bytes) -> bytes:
        n = data[1]
        if not 1 <= n <= MAX_CTO - 2:
            raise _Refused(P.ERR_OUT_OF_RANGE)
        if len(data) < 2 + n:
            raise _Refused(P.ERR_CMD_SYNTAX)
        address = self.mta
        # the MTA is post-incremented by the data taken: a refused DOWNLOAD takes none, the MTA
        # stays (a master repeating it writes the same bytes); a waiting one advances when accepted
        try:
            self._write(address, bytes(data[2:2 + n]))
        except _Waiting as exc:
            accept, refused = exc.accept, exc.refused

            def advance() -> None:
                accept()
                if not refused:
                    self.mta = address + n
            exc.accept = advance
            raise
        self.mta = address + n
        return bytes((P.PID_RES,))

    def _short_download(self, data: bytes) -> bytes:
        n = data[1]
        if n > MAX_CTO - 8 or n == 0:              # on classic CAN the header fills the frame
            raise _Refused(P.ERR_OUT_OF_RANGE)
        return bytes((P.PID_RES,))                  # unreachable with MAX_CTO 8

    # -- paging ----------------------------------------------------------------------------
    def _check_page(self, segment: int, page: int) -> None:
        if segment != 0:
            raise _Refused(P.ERR_SEGMENT_NOT_VALID)
        if page not in (REFERENCE_PAGE, WORKING_PAGE):
            raise _Refused(P.ERR_PAGE_NOT_VALID)

    def _set_cal_page(self, data: bytes) -> bytes:
        mode, segment, page = data[1], data[2], data[3]
        if mode & P.PAG_ALL:
            segment = 0
        self._check_page(segment, page)
        if not mode & (P.PAG_ECU | P.PAG_XCP) or mode & ~(P.PAG_ECU | P.PAG_XCP | P.PAG_ALL):
            raise _Refused(P.ERR_MODE_NOT_VALID)

        def switch() -> None:                   # all or nothing
            if mode & P.PAG_XCP:
                self.xcp_page = page
            if mode & P.PAG_ECU:
                self.ecu_page = page
        if mode & P.PAG_ECU and page != self.ecu_page:
            verdict = self._ecu_page_cb(page)
            if verdict is PENDING:
                raise _Waiting(switch, lambda: None, P.ERR_PAGE_NOT_VALID)   # (abandoned: no switch)
            if not verdict:
                raise _Refused(P.ERR_PAGE_NOT_VALID)
        switch()
        return bytes((P.PID_RES,))

    def _get_cal_page(self, data: bytes) -> bytes:
        mode, segment = data[1], data[2]
        if segment != 0:
            raise _Refused(P.ERR_SEGMENT_NOT_VALID)
        if mode not in (P.PAG_ECU, P.PAG_XCP):
            raise _Refused(P.ERR_MODE_NOT_VALID)
        return bytes((P.PID_RES, 0, 0, self.ecu_page if mode == P.PAG_ECU else self.xcp_page))

    def _pag_processor_info(self, data: bytes) -> bytes:
        return bytes((P.PID_RES, 1, 0))             # one segment, no freeze

    def _copy_cal_page(self, data: bytes) -> bytes:
        src_seg, src, dst_seg, dst = data[1:5]
        self._check_page(src_seg, src)
        self._check_page(dst_seg, dst)
        if dst == REFERENCE_PAGE:
            raise _Refused(P.ERR_WRITE_PROTECTED)
        if src == dst:
            return bytes((P.PID_RES,))
        working, committed = bytes(self.pages.working), bytes(self._committed)

        def restore() -> None:
            self.pages.working[:] = working
            self._committed[:] = committed
        self.pages.working[:] = self.pages.reference
        self._committed[:] = self.pages.reference
        if self.ecu_page == WORKING_PAGE:
            verdict = self._ecu_page_cb(WORKING_PAGE)   # the ECU runs the copied values from now
            if verdict is PENDING:
                raise _Waiting(lambda: None, restore, P.ERR_PAGE_NOT_VALID)
            if not verdict:
                restore()
                raise _Refused(P.ERR_PAGE_NOT_VALID)
        return bytes((P.PID_RES,))

    # -- DAQ -------------------------------------------------------------------------------
    def _daq_processor_info(self, data: bytes) -> bytes:
        # dynamic, prescaler, timestamps, PID_OFF; identification field: absolute ODT number
        properties = 0x01 | 0x02 | 0x10 | 0x20
        return struct.pack("<BBHHBB", P.PID_RES, properties, D.MAX_DAQ, len(D.EVENTS), 0, 0x00)

    def _daq_resolution_info(self, data: bytes) -> bytes:
        ts_mode = D.TIMESTAMP_SIZE | (P.UNIT_1MS << 4)          # 2 bytes, not fixed, 1 ms unit
        return struct.pack("<BBBBBBH", P.PID_RES, 1, D.MAX_ODT_ENTRY_SIZE, 1, 0, ts_mode, 1)

    def _daq_event_info(self, data: bytes) -> bytes:
        number = struct.unpack_from("<H", data, 2)[0]
        if number >= len(D.EVENTS):
            raise _Refused(P.ERR_OUT_OF_RANGE)
        name, cycle_ms, _ = D.EVENTS[number]
        address, length = self._event_name_at[number]
        self.mta = address
        return struct.pack("<BBBBBBB", P.PID_RES, 0x04, 0xFF, length, cycle_ms, P.UNIT_1MS, 0)

    def _free_daq(self, data: bytes) -> bytes:
        self.daq.free()
        return bytes((P.PID_RES,))

    def _alloc_daq(self, data: bytes) -> bytes:
        self.daq.alloc_daq(struct.unpack_from("<H", data, 2)[0])
        return bytes((P.PID_RES,))

    def _alloc_odt(self, data: bytes) -> bytes:
        self.daq.alloc_odt(struct.unpack_from("<H", data, 2)[0], data[4])
        return bytes((P.PID_RES,))

    def _alloc_odt_entry(self, data: bytes) -> bytes:
        self.daq.alloc_odt_entry(struct.unpack_from("<H", data, 2)[0], data[4], data[5])
        return bytes((P.PID_RES,))

    def _set_daq_ptr(self, data: bytes) -> bytes:
        self.daq.set_ptr(struct.unpack_from("<H", data, 2)[0], data[4], data[5])
        return bytes((P.PID_RES,))

    def _write_daq(self, data: bytes) -> bytes:
        _address_extension(data[3])
        self.daq.write(data[1], data[2], struct.unpack_from("<I", data, 4)[0])
        return bytes((P.PID_RES,))

    def _set_daq_list_mode(self, data: bytes) -> bytes:
        daq, event = struct.unpack_from("<HH", data, 2)
        self.daq.set_mode(data[1], daq, event, data[6], data[7])
        return bytes((P.PID_RES,))

    def _get_daq_list_mode(self, data: bytes) -> bytes:
        lst = self.daq.get_mode(struct.unpack_from("<H", data, 2)[0])
        status = (P.DAQ_STATUS_SELECTED if lst.selected else 0) | (P.DAQ_STATUS_RUNNING if lst.running else 0)
        status |= lst.mode & (P.DAQ_MODE_TIMESTAMP | P.DAQ_MODE_PID_OFF)
        return struct.pack("<BBHHBB", P.PID_RES, status, 0, lst.event if lst.event is not None else 0xFFFF,
                           lst.prescaler, lst.priority)

    def _start_stop_daq_list(self, data: bytes) -> bytes:
        first = self.daq.start_stop(data[1], struct.unpack_from("<H", data, 2)[0])
        return bytes((P.PID_RES, first))

    def _start_stop_synch(self, data: bytes) -> bytes:
        self.daq.synch(data[1])
        return bytes((P.PID_RES,))

    def _get_daq_clock(self, data: bytes) -> bytes:
        """The DAQ clock when the command came, 32 bits: the clock of the DTO timestamps (1 ms
        per tick, GET_DAQ_RESOLUTION_INFO and the A2L's TIMESTAMP_SUPPORTED), the control step
        count. Between two steps it is the last step's, the timestamp the DTOs of that step
        carry, and at full width: a DTO carries its low 2 bytes (TIMESTAMP_SIZE, wrapping after
        65.536 s), which a master extends with this value."""
        return struct.pack("<BBBBI", P.PID_RES, 0, 0, 0, self._clock() & 0xFFFFFFFF)

    _HANDLERS = {
        P.CONNECT: _connect, P.DISCONNECT: _disconnect_cmd, P.GET_STATUS: _get_status,
        P.SYNCH: _synch, P.GET_COMM_MODE_INFO: _comm_mode_info, P.GET_ID: _get_id,
        P.GET_SEED: _get_seed, P.UNLOCK: _unlock, P.SET_MTA: _set_mta, P.UPLOAD: _upload,
        P.SHORT_UPLOAD: _short_upload, P.BUILD_CHECKSUM: _build_checksum, P.DOWNLOAD: _download,
        P.SHORT_DOWNLOAD: _short_download, P.SET_CAL_PAGE: _set_cal_page,
        P.GET_CAL_PAGE: _get_cal_page, P.GET_PAG_PROCESSOR_INFO: _pag_processor_info,
        P.COPY_CAL_PAGE: _copy_cal_page, P.GET_DAQ_PROCESSOR_INFO: _daq_processor_info,
        P.GET_DAQ_RESOLUTION_INFO: _daq_resolution_info, P.GET_DAQ_EVENT_INFO: _daq_event_info,
        P.FREE_DAQ: _free_daq, P.ALLOC_DAQ: _alloc_daq, P.ALLOC_ODT: _alloc_odt,
        P.ALLOC_ODT_ENTRY: _alloc_odt_entry, P.SET_DAQ_PTR: _set_daq_ptr, P.WRITE_DAQ: _write_daq,
        P.SET_DAQ_LIST_MODE: _set_daq_list_mode, P.GET_DAQ_LIST_MODE: _get_daq_list_mode,
        P.START_STOP_DAQ_LIST: _start_stop_daq_list, P.START_STOP_SYNCH: _start_stop_synch,
        P.GET_DAQ_CLOCK: _get_daq_clock,
    }
