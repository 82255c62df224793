"""XCP on CAN for the ECU: measurement (DAQ) and calibration (paging) by a calibration tool.

:func:`attach` builds the slave of an :class:`ecu.node.EcuCore` from the calibration's
``[xcp]`` section (CAN identifiers, secret, seed PRNG) and the one characteristic and
measurement list (:mod:`ecu.xcp.memory`, :mod:`ecu.xcp.signals`); :mod:`ecu.xcp.a2l` writes
the A2L that describes the same address space.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Mapping

from ecu.calibration import check_can_ids, whole_number
from ecu.diagnostics.uds import UdsIds
from ecu.xcp.daq import MAX_DAQ, DaqProcessor, MeasurementReader
from ecu.xcp.memory import CalibrationPages, characteristics, epk
from ecu.xcp.security import load_secret
from ecu.xcp.signals import MEASUREMENTS
from ecu.xcp.slave import PENDING, SlaveConfig, XcpSlave  # noqa: F401 (PENDING: what a commit hook returns)

#: GET_ID IDT_ASAM_NAME (the A2L's file name without path and extension: ecu/etc.a2l).
A2L_NAME = "etc"


@dataclass(frozen=True)
class XcpIds:
    """CAN identifiers (11-bit): master -> slave, slave -> master, first DAQ list (list n on
    ``daq + n``, n < :data:`~ecu.xcp.daq.MAX_DAQ`)."""

    cmd: int = 0x600
    res: int = 0x601
    daq: int = 0x602

    @classmethod
    def from_calibration(cls, sec: dict[str, Any], taken: Mapping[int, str] | None = None) -> "XcpIds":
        """The ``[xcp]`` identifiers, checked: every one (CMD, RES, each DAQ list's) an 11-bit
        identifier, all distinct, none of ``taken`` (ID -> its user, :func:`ids_in_use`); else a
        one-line ValueError naming the key (:func:`ecu.calibration.check_can_ids`)."""
        raw = {name: sec.get(name, default) for name, default in (("cmd_id", 0x600), ("res_id", 0x601), ("daq_id", 0x602))}
        check_can_ids("xcp", raw, taken, {"daq_id": (MAX_DAQ, "DAQ lists")})
        return cls(int(raw["cmd_id"]), int(raw["res_id"]), int(raw["daq_id"]))

    @classmethod
    def of(cls, cal: dict[str, Any], db: Any) -> "XcpIds":
        """The identifiers of a calibration's ``[xcp]`` as the ECU checks them at start:
        :meth:`from_calibration` against the identifiers the DBC ``db`` and ``[uds]`` use
        (:func:`ids_in_use`). The master (bench.xcp) takes them from here too."""
        return cls.from_calibration(cal.get("xcp", {}), ids_in_use(cal, db))


def ids_in_use(cal: dict[str, Any], db: Any) -> dict[int, str]:
    """The 11-bit identifiers XCP must not use (ID -> its user): the DBC's standard-frame
    messages and the UDS physical request, response and functional request (``[uds]``,
    checked against the DBC's first: :meth:`ecu.diagnostics.uds.UdsIds.from_calibration`)."""
    out = {m.frame_id: f"the DBC's {m.name}" for m in db.messages if not m.is_extended_frame}
    out.update(UdsIds.from_calibration(cal.get("uds", {}), out).users())
    return out


def attach(core: Any, ident: str) -> tuple[XcpSlave, str]:
    """The XCP slave of ``core`` and where its secret came from ("development": the default)."""
    sec = core.cal.get("xcp", {})
    secret, source = load_secret(sec.get("secret_file") or None)
    ids = core.xcp_ids
    pages = CalibrationPages(characteristics(core.cal), core.cal)
    daq = DaqProcessor(MeasurementReader(MEASUREMENTS, core), ids.daq)
    config = SlaveConfig(A2L_NAME, ident, secret, whole_number("xcp", "rng_seed", sec.get("rng_seed", 0)),
                         epk(pages.chars, MEASUREMENTS))
    # the clock as a partial, not a closure: a copy of the core (copy.deepcopy, pickle) then
    # reads its own step count, not the original's
    slave = XcpSlave(config, pages, daq, core.commit_characteristic, core.select_page,
                     clock=functools.partial(getattr, core, "steps"), abandon=core.abandon_calibration_change)
    return slave, source
