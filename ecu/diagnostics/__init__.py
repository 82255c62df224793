"""The ECU's diagnostics and safety: the safety monitor and its states (:mod:`.safety`), the
fault memory (:mod:`.dtc`), E-Gas level 2/3 monitoring (:mod:`.monitoring`, :mod:`.flow`), UDS
(:mod:`.uds`, its DIDs :mod:`.dids`), intrusion detection (:mod:`.ids`) and software fault
injection (:mod:`.inject`). Pure logic: no bus, no clock."""
