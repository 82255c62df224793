"""The paper's reported results (Liu, Li and Sun 2023), for the columns beside ours.

Table 4 (MAX, RMS), Table 5 (SSEB, test 1), Table 6 (TEB: trapezium, medium- and
high-frequency sine) and the response times of section 4.3 (rising stage after 15 s of test 1;
none is given for the fuzzy PID). Degrees and seconds.

Note: the text of section 4.3 gives the SSEB of kf-stbc and stbc as 2.3 and 2.8 deg, Table 5 as
2.8 and 2.3; the table is used here.
"""

from __future__ import annotations

from pathlib import Path

NAN = float("nan")

PAPER: dict[str, dict[str, dict[str, float]]] = {
    "sbcklf": {"test1": {"max_deg": 1.7446, "rms_deg": 0.4108, "sseb_deg": 0.9, "teb_deg": 1.7, "response_s": 0.02},
               "test2": {"max_deg": 2.3497, "rms_deg": 0.5158, "teb_medium_deg": 1.7, "teb_high_deg": 2.3}},
    "kf-stbc": {"test1": {"max_deg": 2.9144, "rms_deg": 0.7303, "sseb_deg": 2.8, "teb_deg": 2.9, "response_s": 0.03},
                "test2": {"max_deg": 2.9990, "rms_deg": 0.5921, "teb_medium_deg": 3.0, "teb_high_deg": 2.6}},
    "stbc": {"test1": {"max_deg": 3.3230, "rms_deg": 0.7379, "sseb_deg": 2.3, "teb_deg": 3.3, "response_s": 0.07},
             "test2": {"max_deg": 3.8513, "rms_deg": 1.1401, "teb_medium_deg": 2.8, "teb_high_deg": 3.9}},
    "bc": {"test1": {"max_deg": 4.6724, "rms_deg": 1.6385, "sseb_deg": 3.2, "teb_deg": 4.7, "response_s": 0.09},
           "test2": {"max_deg": 6.2302, "rms_deg": 2.8291, "teb_medium_deg": 4.5, "teb_high_deg": 6.2}},
    "fuzzy-pid-ff": {"test1": {"max_deg": 4.5629, "rms_deg": 1.4842, "sseb_deg": 2.6, "teb_deg": 4.6, "response_s": NAN},
                     "test2": {"max_deg": 3.6892, "rms_deg": 2.8442, "teb_medium_deg": 3.3, "teb_high_deg": 3.7}},
    "pid": {"test1": {"max_deg": 5.0027, "rms_deg": 2.3035, "sseb_deg": 3.9, "teb_deg": 5.0, "response_s": 0.16},
            "test2": {"max_deg": 6.3145, "rms_deg": 2.8279, "teb_medium_deg": 5.1, "teb_high_deg": 6.3}},
}


#: The paper's trapezium tests, where Remark 5 applies.
TRAPEZIUM_TESTS = ("test1", "test1-quick")
#: The controllers of the paper's experiment (sbcklf-ma is this project's, outside it).
PAPER_CONTROLLERS = tuple(PAPER)


def protocol(controller: str, scenario: str) -> dict[str, str]:
    """Calibration overrides the paper's experiment sets for a controller on a scenario.

    Remark 5: "When the reference value is the trapezium signal, since the values before and
    after the trapezium signal are constant and the trapezium moment is not differentiable, its
    derivative is always considered to be 0". Our reading: the trapezium is piecewise linear,
    its ramps have the derivative of their slope, and what is not differentiable are its
    corners, where the reconstruction's theta_r'' lives (ecu/sensing.py: the spline rounds each
    corner over two pedal periods); so on the trapezium tests the paper's controllers get
    theta_r' and not theta_r'' (``reference_feedforward = "first"``). On the sine the paper says
    nothing, and Eq. 24 takes both. Of the three readings (the other: theta_r' = 0 on the ramps
    too) only "first" lands near the paper's figures (docs/interpretations.md). An ECU cannot tell a trapezium from other pedal motion, so this is
    the bench's protocol, not ECU behaviour; the variant sbcklf-ma is outside the paper's
    experiment and always takes both.
    """
    if controller in PAPER_CONTROLLERS and Path(scenario).stem in TRAPEZIUM_TESTS:
        return {f"{controller}.reference_feedforward": "first"}
    return {}


def with_protocol(controller: str, scenario: str, ecu_set: dict | None) -> dict[str, str]:
    """The protocol's overrides under the caller's own (which win)."""
    return {**protocol(controller, scenario), **(ecu_set or {})}


def paper(controller: str, test: str, key: str) -> float:
    """The paper's figure for a controller, test and metric key (NaN where it gives none)."""
    return PAPER.get(controller, {}).get(test.removesuffix("-quick"), {}).get(key, NAN)
