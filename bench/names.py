"""The names etc-bench's options accept, in one light module: the argument parsers of every
subcommand import it (``etc-bench --help`` and a one-line error for an unknown name load no
simulation, plotting or compiler), and the modules that run them take the names from here."""

#: The experiment's tests (plant/scenarios.py), and those it runs by default.
EXPERIMENT_TESTS = ("test1", "test2", "step", "close")
EXPERIMENT_DEFAULT_TESTS = ("test1", "test2")

#: The scenarios a sweep can run on its variants, and those it runs by default.
SWEEP_TESTS = ("test1", "test2", "tune", "step", "test1-quick", "test2-quick")
SWEEP_DEFAULT_TESTS = ("test1", "test2")

#: The most plant variants ``etc-bench sweep --n`` and ``tune --sweep`` take: a sweep holds its
#: tasks and every run's record in memory (about 1.4 million runs of the seven controllers on
#: two tests here; the README's sweeps have 500 variants), and --n 1000000000 had the host's
#: memory run out before the first run.
MAX_VARIANTS = 100_000

#: The quantiles of J over sweep variants that ``etc-bench tune --sweep`` can minimise.
QUANTILES = ("median", "p95")

#: ``etc-bench attack NAME``.
ATTACKS = ("spoof", "replay", "flood", "fuzz", "garble", "sync", "bruteforce")
