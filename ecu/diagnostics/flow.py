"""E-Gas level 3, the computer: program flow and the time budget of each control step.

Level 2 (ecu/diagnostics/monitoring.py) is only worth what the computer running it is worth. Each control
step (:meth:`ecu.node.EcuCore._control_step`) passes its checkpoints, in this order::

    CP_INPUT    the safety monitor's decision (measurement, state)
    CP_TARGET   the target
    CP_CONTROL  the controller step (only when the motor is driven)
    CP_MONITOR  the level 2 monitor
    CP_OUTPUT   the status and the motor command

:meth:`FlowMonitor.end` checks that the step passed exactly one of the two allowed sequences
(with or without CP_CONTROL) and that it finished within the step budget,
``[monitoring] step_budget_fraction`` of the control period (1: the whole 1 ms, when the next
ETC_TPS frame is due; ``etc-bench perf`` prints what a step takes). The time is the step's wall time
(``time.perf_counter_ns``, the cheaper clock), counted in :attr:`missed_budget` when over. A
step the operating system merely preempted (a loaded host) must not condemn the computer, so
after a step over the budget the following steps also read the thread's CPU time
(``time.thread_time_ns``, a system call, several times dearer: not in every step; the two
reads are measured in docs/kernels.md): one of them over the wall
budget but not over it in CPU time is a preemption, and ends the run of bad steps. A wrong
checkpoint sequence is counted in :attr:`missed_sequence`. ``flow_confirm`` bad steps in a
row (the first over budget, the rest confirmed in CPU time, or out of sequence) confirm P0606
and the ECU goes to LimpHome (the bridge open: the computer can no longer be trusted to drive
it); ``flow_confirm`` good steps in a row heal it (the latch holds for the operation cycle,
as every plausibility fault), and from the start they complete the test: P0606 reports its pass
(ISO 14229-1 D.2: testNotCompleted reset), again after each run of bad steps that did not
confirm. A P0606 of a software fault (:meth:`ecu.node.EcuCore.software_fault`, an exception in
the loop: :meth:`FlowMonitor.software_fault`) is no failure of this test, so no pass of it
heals it: the good steps after it report no pass for the rest of the operation cycle, and
testFailed (the STATUS frame's ActiveDtcCount) stands with the limp-home it latched. The counts
are UDS DID 0x0130.
"""

from __future__ import annotations

import time

CP_INPUT, CP_TARGET, CP_CONTROL, CP_MONITOR, CP_OUTPUT = 1, 2, 3, 4, 5

#: ("P0606", description, warning lamp, [confirm, heal]): debounced here, hence [1, 1].
FLOW_DTCS = (("P0606", "Control module processor fault (program flow or step time budget)", True, (1, 1)),)


def signature(checkpoints) -> int:
    """The order-sensitive signature of a checkpoint sequence (base 8 digits)."""
    sig = 0
    for cp in checkpoints:
        sig = sig * 8 + cp
    return sig


#: The two sequences a step may take: with the controller step, and with the motor off.
SIG_RUN = signature((CP_INPUT, CP_TARGET, CP_CONTROL, CP_MONITOR, CP_OUTPUT))
SIG_OFF = signature((CP_INPUT, CP_TARGET, CP_MONITOR, CP_OUTPUT))


class FlowMonitor:
    """Checkpoints and the time budget of each control step (see the module docstring)."""

    def __init__(self, budget_s: float, confirm: int, dtcs, wall=time.perf_counter_ns,
                 cpu=time.thread_time_ns):
        self.budget_ns = int(budget_s * 1e9)
        self.confirm = int(confirm)
        self.dtcs = dtcs
        self._wall = wall
        self._cpu = cpu
        self._sig = 0
        self._t0 = 0
        self._cpu0 = 0
        self._bad_run = 0
        self._good_run = 0
        self.failed = False
        #: a software fault confirmed P0606 in this operation cycle (:meth:`software_fault`)
        self.software = False
        #: steps over the budget (wall time) and steps with a wrong checkpoint sequence
        self.missed_budget = 0
        self.missed_sequence = 0
        #: the longest step seen, ns (wall)
        self.longest_ns = 0

    def begin(self) -> None:
        self._sig = 0
        if self._bad_run:
            self._cpu0 = self._cpu()
        self._t0 = self._wall()

    def software_fault(self) -> None:
        """A software fault confirmed P0606 (EcuCore.software_fault): this monitor's good steps
        no longer report a pass, which would heal what they did not detect, until the next
        operation cycle or a clear (a new FlowMonitor)."""
        self.software = True

    def checkpoint(self, cp: int) -> None:
        self._sig = self._sig * 8 + cp

    def end(self) -> None:
        """The step is complete: check its sequence and its time; debounce P0606."""
        wall = self._wall() - self._t0
        if wall > self.longest_ns:
            self.longest_ns = wall
        bad = False
        if self._sig != SIG_RUN and self._sig != SIG_OFF:
            self.missed_sequence += 1
            bad = True
        if wall > self.budget_ns:
            self.missed_budget += 1
            # the first step over budget is bad on its wall time; the following ones read the
            # CPU time too, and one the scheduler only held up ends the run
            bad = bad or not self._bad_run or self._cpu() - self._cpu0 > self.budget_ns
        if bad:
            self._good_run = 0
            self._bad_run += 1
            if self._bad_run >= self.confirm and not self.failed:
                self.failed = True
                self.dtcs.report("P0606", True)
        else:
            if not self.failed:
                self._bad_run = 0
            if self._good_run < self.confirm:     # not completed since the start or the last bad step
                self._good_run += 1
                if self._good_run == self.confirm:
                    self.failed = False
                    self._bad_run = 0
                    if not self.software:
                        self.dtcs.report("P0606", False)
