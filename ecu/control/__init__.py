"""The ECU's control: the controllers it runs, selected by name (:mod:`ecu.control.registry`:
``make``, ``CONTROLLERS``), their classes (:mod:`.backstepping`, :mod:`.fuzzy_pid`, :mod:`.pid`,
on :mod:`.base`), the fuzzy self-tuning and its gain map (:mod:`.fuzzy`), and the control laws'
per-step maths written once as numba kernels over plain data (:mod:`ecu.control.kernels`), as
ecu/estimation is for the estimators.

The controller classes and the gain map wrap the kernels; the compiled sweep step (ecu/fast.py)
calls the same functions. This package's ``__init__`` imports nothing, so the kernels load
without the controller classes (and the classes can import the kernels).
"""
