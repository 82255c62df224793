"""The recorder's .mf4 logs: every frame recorded is in the file python-can's MF4 writer makes,
field for field, and the node's ``record`` call never reaches that writer (about 0.1 ms a frame,
with stalls of tens of ms: docs/speed.md), which runs at :meth:`Recorder.stop`."""

from __future__ import annotations

import gc
import re
import random
import weakref

import can
import numpy as np
import pytest

from dbc.recorder import Recorder

asammdf = pytest.importorskip("asammdf")
from can.io.mf4 import MF4Writer  # noqa: E402  (needs asammdf)

T0 = 1_766_620_800.123456          # 25 December 2026, a wall-clock timestamp as the nodes log


def frames(n: int = 600, seed: int = 1) -> list[can.Message]:
    """``n`` frames with known fields: 11- and 29-bit IDs, DLC 0-8, both directions, a few
    channels, remote frames, timestamps 1 ms apart with jitter (a few out of order)."""
    rng = random.Random(seed)
    out = []
    for k in range(n):
        ext = k % 7 == 3
        remote = k % 50 == 17
        dlc = rng.randrange(9)
        out.append(can.Message(
            timestamp=T0 + k * 1e-3 + rng.uniform(-2e-4, 2e-4) + (-5e-3 if k % 97 == 50 else 0.0),
            arbitration_id=rng.randrange(1 << 29) if ext else rng.randrange(1 << 11),
            is_extended_id=ext, is_remote_frame=remote, is_rx=k % 3 != 0, dlc=dlc,
            data=None if remote else bytes(rng.randrange(256) for _ in range(dlc)),
            channel=("can0", 1, "239.74.163.2", None)[k % 4]))
    return out


def fields(msg: can.Message) -> tuple:
    return (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_rx, msg.dlc,
            bytes(msg.data), msg.channel)


def read(path) -> list[can.Message]:
    with can.MF4Reader(str(path)) as reader:
        return sorted(reader, key=lambda m: m.timestamp)


def test_an_mf4_log_holds_every_frame_recorded(tmp_path):
    sent = frames()
    with Recorder(tmp_path / "run.mf4") as rec:
        for msg in sent:
            rec.record(msg)
        assert rec.spool.exists()
    assert not rec.spool.exists()                    # converted, then deleted
    # what python-can's own MF4 writer makes of the same frames, read back the same way
    direct = MF4Writer(tmp_path / "direct.mf4")
    for msg in sent:
        direct.on_message_received(msg)
    direct.stop()
    got, want = read(tmp_path / "run.mf4"), read(tmp_path / "direct.mf4")
    expected = sorted(sent, key=lambda m: m.timestamp)
    assert len(got) == len(want) == len(sent)
    for g, w, e in zip(got, want, expected):
        assert fields(g) == fields(w)
        assert fields(g)[:6] == fields(e)[:6]
        # BLF keeps nanoseconds; a float of today's epoch seconds keeps a quarter microsecond
        assert abs(g.timestamp - e.timestamp) < 1e-6 and abs(g.timestamp - w.timestamp) < 1e-6
    # asammdf reads the same file: the data frames' IDs, directions and bytes, in recording order
    data = [m for m in sent if not m.is_remote_frame]
    with asammdf.MDF(str(tmp_path / "run.mf4")) as mdf:
        ids = mdf.get("CAN_DataFrame.ID").samples.astype(np.int64)
        direction = mdf.get("CAN_DataFrame.Dir").samples
        dlc = mdf.get("CAN_DataFrame.DLC").samples
        stamps = mdf.get("CAN_DataFrame.ID").timestamps + mdf.header.start_time.timestamp()
        payload = mdf.get("CAN_DataFrame.DataBytes").samples
    assert list(ids & 0x1FFFFFFF) == [m.arbitration_id for m in data]
    assert list(direction) == [0 if m.is_rx else 1 for m in data]
    assert list(dlc) == [m.dlc for m in data]
    assert np.allclose(stamps, [m.timestamp for m in data], rtol=0, atol=1e-6)
    assert [bytes(row[:m.dlc]) for row, m in zip(payload, data)] == [bytes(m.data) for m in data]


def test_record_never_calls_the_mf4_writer_nor_keeps_the_frames(tmp_path, monkeypatch):
    calls = []
    real = MF4Writer.on_message_received
    monkeypatch.setattr(MF4Writer, "on_message_received", lambda self, msg: (calls.append(1), real(self, msg)))
    n = 20_000
    rec = Recorder(tmp_path / "run.mf4")
    alive = []
    for msg in frames(n):
        rec.record(msg)
        alive.append(weakref.ref(msg))
    del msg
    gc.collect()
    assert calls == []                                # the node's loop: the spool only
    assert not any(ref() for ref in alive)            # no frame held in memory: bounded for hours
    assert rec.spool.stat().st_size > 100_000         # on disk as it goes
    rec.stop()
    assert len(calls) == n and len(read(tmp_path / "run.mf4")) == n
    rec.stop()                                        # once
    assert len(calls) == n


def test_a_failed_conversion_is_one_error_and_keeps_every_frame_in_the_spool(tmp_path):
    from dbc.bus import BusError

    sent = frames(50)
    rec = Recorder(tmp_path / "run.mf4")
    for msg in sent:
        rec.record(msg)

    def broken(msg):
        raise ValueError("disk full\nsecond line")

    rec._mf4.on_message_received = broken
    with pytest.raises(BusError, match=r"^converting .*run\.mf4\.blf to run\.mf4 failed \(disk full\); "
                                       r"its frames are kept there") as err:
        rec.stop()
    assert "\n" not in str(err.value)
    kept = list(can.BLFReader(rec.spool))                # python-can's reader, not the recorder
    assert [(m.arbitration_id, bytes(m.data)) for m in kept] == [(m.arbitration_id, bytes(m.data)) for m in sent]


def test_an_earlier_spool_is_never_written_over(tmp_path):
    # a node killed before its exit leaves run.mf4.blf, the README's way back to its frames; the
    # next recorder of run.mf4 wrote its own spool over it, converted and deleted it: all lost
    from dbc.bus import BusError

    spool = tmp_path / "run.mf4.blf"
    with can.BLFWriter(spool) as w:
        for msg in frames(50):
            w.on_message_received(msg)
    before = spool.read_bytes()
    with pytest.raises(BusError, match=r"run\.mf4\.blf is there: the frames of an earlier run\.mf4 whose node "
                                       r"never reached its exit \(python -m can\.logconvert "):
        Recorder(tmp_path / "run.mf4")
    assert spool.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["run.mf4.blf"]


def test_a_frame_stamped_before_the_first_one_recorded_keeps_its_timestamp(tmp_path):
    """A node records a frame when its loop gets to it: a frame received (and stamped) before
    the first one recorded, and recorded after it, is earlier than the log's first frame. python-
    can's MF4 writer keeps its time; the spool's BLF writer measured every time from its first
    frame's millisecond and clamped an earlier one to that (5 ms before it: 0.4 ms before, so the
    converted .mf4 moved the frame by 4.6 ms). asammdf and python-can's reader see every frame at
    the time it was stamped, to the microsecond."""
    stamps = [T0, T0 - 5e-3, T0 + 1e-3, T0 - 2e-4, T0 - 1.5]
    sent = [can.Message(timestamp=t, arbitration_id=0x100 + k, data=bytes((k,)), is_rx=True)
            for k, t in enumerate(stamps)]
    with Recorder(tmp_path / "run.mf4") as rec:
        for msg in sent:
            rec.record(msg)
    direct = MF4Writer(tmp_path / "direct.mf4")
    for msg in sent:
        direct.on_message_received(msg)
    direct.stop()
    for path in (tmp_path / "run.mf4", tmp_path / "direct.mf4"):
        got = {m.arbitration_id: m.timestamp for m in read(path)}
        assert sorted(got) == [m.arbitration_id for m in sent], path.name
        for msg in sent:
            assert abs(got[msg.arbitration_id] - msg.timestamp) < 1e-6, (path.name, msg.arbitration_id)
        with asammdf.MDF(str(path)) as mdf:
            ids = mdf.get("CAN_DataFrame.ID").samples.astype(np.int64)
            stamps_mdf = mdf.get("CAN_DataFrame.ID").timestamps + mdf.header.start_time.timestamp()
        by_id = dict(zip(ids.tolist(), stamps_mdf.tolist()))
        assert np.allclose([by_id[m.arbitration_id] for m in sent], stamps, rtol=0, atol=1e-6), path.name


@pytest.mark.parametrize("name", ["run.blf", "run.asc", "run.log"])     # (.mf4: its spool is refused)
def test_a_log_another_recorder_is_writing_is_refused_and_left_whole(tmp_path, name):
    # ecu --log run.blf beside plant --log run.blf: both wrote into the one file (python-can's
    # writers open it for writing), which held neither node's record whole; the second is refused
    from dbc.bus import BusError

    path = tmp_path / name
    first = Recorder(path)
    sent = frames(50)
    for msg in sent:
        first.record(msg)
    with pytest.raises(BusError, match=rf"cannot write log {re.escape(str(path))}: another process is writing it"):
        Recorder(path)
    first.stop()
    with can.LogReader(path) as reader:
        assert [(m.arbitration_id, bytes(m.data)) for m in reader] == [(m.arbitration_id, bytes(m.data)) for m in sent]
    Recorder(path).stop()                                # the file free again once the first stopped


def test_a_log_that_cannot_be_written_leaves_no_file(tmp_path):
    # an .mf4 log on a folder's name: its (empty) spool stayed, and the next start took it for the
    # frames of an earlier run ("run.mf4.blf is there")
    from dbc.bus import BusError

    (tmp_path / "run.mf4").mkdir()
    for _ in range(2):
        with pytest.raises(BusError, match="cannot write log .*run.mf4: Is a directory"):
            Recorder(tmp_path / "run.mf4")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mf4"]


def _blf_containers(path) -> list[tuple[int, int]]:
    """(zlib's FLEVEL, uncompressed size) of every LOG_CONTAINER object of a BLF file, read by
    hand from the format (a 144-byte "LOGG" header, then "LOBJ" objects: header size u16,
    version u16, object size u32, type u32, padded to 4 bytes; a container, type 10, holds
    compression method u16, 6 reserved bytes, the uncompressed size u32 and 4 reserved bytes
    before its data) and RFC 1950 (FLEVEL, bits 6-7 of the zlib stream's second byte: 0 the
    fastest compression, 2 the default)."""
    import struct

    raw = open(path, "rb").read()
    assert raw[:4] == b"LOGG"
    pos, out = struct.unpack_from("<L", raw, 4)[0], []
    while pos + 16 <= len(raw):
        sig, head, _, size, kind = struct.unpack_from("<4sHHLL", raw, pos)
        assert sig == b"LOBJ"
        if kind == 10:
            method, uncompressed = struct.unpack_from("<H6xL", raw, pos + head)
            assert method == 2                         # zlib deflate
            out.append((raw[pos + head + 16 + 1] >> 6, uncompressed))
        pos += size + size % 4
    return out


def test_a_blf_log_is_written_in_small_fast_containers_and_reads_back_whole(tmp_path):
    """A .blf log is written as the .mf4 spool is: containers of at most 32 KiB at zlib's
    fastest level (python-can's default, 128 KiB at level 6, compresses a container in about
    1 ms, a stall a node's 1 ms loop feels: docs/speed.md); every frame reads back."""
    path = tmp_path / "run.blf"
    sent = frames(20_000)
    with Recorder(path) as rec:
        for msg in sent:
            rec.record(msg)
    containers = _blf_containers(path)
    assert len(containers) >= 10
    assert all(level == 0 and size <= 32 * 1024 for level, size in containers), containers[:3]
    with can.BLFReader(str(path)) as reader:
        got = list(reader)
    assert [(m.arbitration_id, m.is_extended_id, m.dlc, bytes(m.data)) for m in got] == \
        [(m.arbitration_id, m.is_extended_id, m.dlc, bytes(m.data)) for m in sent]
