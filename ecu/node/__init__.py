"""The ECU node: the core between received frames and frames to send (:mod:`ecu.node.core`), its
ETC_TPS watchdog (:mod:`ecu.node.watchdog`) and the bus I/O (:mod:`ecu.node.io`)."""

from ecu.node.core import (SAFE_COMMAND, STATE_DEGRADED, STATE_INIT, STATE_LIMP_HOME, STATE_NAMES,
                           STATE_NORMAL, EcuCore, Faults)
from ecu.node.io import DiagLink, EcuNode

__all__ = ["STATE_INIT", "STATE_NORMAL", "STATE_DEGRADED", "STATE_LIMP_HOME", "STATE_NAMES",
           "Faults", "EcuCore", "EcuNode", "DiagLink", "SAFE_COMMAND"]
