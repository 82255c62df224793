"""A node's own frames coming back: which frames on its transmit IDs it sent itself.

udp_multicast hands every node its own frames too (multicast loopback; a CAN controller whose
``recv_own_messages`` is off hands none). A node remembers each frame it sent, as (ID, data),
and a received frame on one of its transmit IDs that matches an unechoed one is that frame's
echo; any other is a second sender's: a forged or replayed frame, or a second node wrongly on
the ID. Equal frames are matched oldest first. The last ``kept`` sends are remembered, so on a
bus that echoes nothing the oldest are forgotten and memory stays bounded.
"""

from __future__ import annotations

import collections


class EchoFilter:
    """``sent(id, data)`` after each frame sent; ``is_echo(id, data)`` for each frame received
    on a transmit ID (True consumes the oldest matching send)."""

    def __init__(self, kept: int = 4096):
        self.kept = kept
        self._pending: dict[tuple[int, bytes], collections.deque] = {}
        self._order: collections.deque = collections.deque()   # (send number, key), oldest first
        self._n = 0

    def sent(self, arbitration_id: int, data: bytes) -> None:
        key = (arbitration_id, bytes(data))
        self._n += 1
        self._pending.setdefault(key, collections.deque()).append(self._n)
        self._order.append((self._n, key))
        if len(self._order) > self.kept:             # forget the oldest send if still unechoed
            n, old = self._order.popleft()
            pending = self._pending.get(old)
            if pending and pending[0] == n:
                pending.popleft()
                if not pending:
                    del self._pending[old]

    def is_echo(self, arbitration_id: int, data: bytes) -> bool:
        key = (arbitration_id, bytes(data))
        pending = self._pending.get(key)
        if not pending:
            return False
        pending.popleft()                            # the echo of the oldest such frame sent
        if not pending:
            del self._pending[key]
        return True
