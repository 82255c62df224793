"""Write a copy of a .blf log without some frames: drop(msg, k) decides per frame (k its tick)."""
import can

DT = 1e-3


def copy_without(src, dst, drop):
    t0 = None
    with can.BLFWriter(dst) as w:
        for m in can.LogReader(src):
            if t0 is None:
                t0 = m.timestamp
            k = int(round((m.timestamp - t0) / DT - 0.1))
            if not drop(m, k):
                w.on_message_received(m)
