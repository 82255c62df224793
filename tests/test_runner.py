"""bench.runner: the node command lines a run's spec gives."""

import pytest

from bench import runner


class Started(Exception):
    pass


def commands(monkeypatch, tmp_path, **spec):
    """(ecu args, plant args) runner.run would start the nodes with; no node starts."""
    seen = {}

    def node_pair(ecu_args, plant_args, label, *args, **kwargs):
        seen["ecu"], seen["plant"] = ecu_args, plant_args
        raise Started

    monkeypatch.setattr(runner, "node_pair", node_pair)
    with pytest.raises(Started):
        runner.run(runner.RunSpec(controller="pid", scenario="test1", **spec), tmp_path)
    return seen["ecu"], seen["plant"]


def settings(args):
    return [args[i + 1] for i, a in enumerate(args) if a == "--set"]


def test_a_lockstep_plant_is_held_to_the_backstop_and_the_users_setting_wins(monkeypatch, tmp_path):
    # a lockstep plant paces ETC_TPS by the ECU's answers: the wall-clock deadline's cyclic guess
    # can take one slowed to real time for a cyclic sender (ecu.node.watchdog)
    ecu, plant = commands(monkeypatch, tmp_path)
    assert plant[plant.index("--mode") + 1] == "lockstep"
    assert "safety.tps_deadline=backstop" in settings(ecu)
    ecu, _ = commands(monkeypatch, tmp_path, ecu_set=("safety.tps_deadline=always",))
    deadlines = [s for s in settings(ecu) if s.startswith("safety.tps_deadline=")]
    assert deadlines[-1] == "safety.tps_deadline=always"       # the last --set is the one in force


def test_a_realtime_plant_keeps_the_ecus_own_deadline(monkeypatch, tmp_path):
    ecu, _ = commands(monkeypatch, tmp_path, mode="realtime")
    assert not [s for s in settings(ecu) if s.startswith("safety.tps_deadline=")]
