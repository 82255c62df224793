"""The control laws' per-step maths, written once: numba kernels over plain data
(:mod:`ecu.control.kernels`), as ecu/estimation is for the estimators.

The controllers the ECU runs (ecu/controllers) and the fuzzy gain map (ecu/fuzzy.py) wrap
these kernels; the compiled sweep step (ecu/fast.py) calls the same functions. This package
imports nothing of ecu.controllers or ecu.fuzzy, so both can import it.
"""
