"""The names etc-bench's options accept, in one light module: the argument parsers of every
subcommand import it (``etc-bench --help`` and a one-line error for an unknown name load no
simulation, plotting or compiler), and the modules that run them take the names from here."""

#: The experiment's tests (plant/scenarios.py), and those it runs by default.
EXPERIMENT_TESTS = ("test1", "test2", "step", "close")
EXPERIMENT_DEFAULT_TESTS = ("test1", "test2")

#: The scenarios a sweep can run on its variants, and those it runs by default.
SWEEP_TESTS = ("test1", "test2", "tune", "step", "test1-quick", "test2-quick")
SWEEP_DEFAULT_TESTS = ("test1", "test2")

#: The quantiles of J over sweep variants that ``etc-bench tune --sweep`` can minimise.
QUANTILES = ("median", "p95")

#: ``etc-bench attack NAME``.
ATTACKS = ("spoof", "replay", "flood", "fuzz", "garble", "bruteforce")
