"""Test automation: start the nodes, record the bus, score a log, report and plot (``etc-bench``)."""
