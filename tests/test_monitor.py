"""The live monitor's figures (shared/mintrl/monitor.py), scrapes replaced by fixed samples."""

import json

from mintrl import monitor


def _learner(steps, updates):
    return {"mintrl_transitions_received_total": {(("task", "reach-v3"),): float(steps)},
            "mintrl_learner_updates_total": {(): float(updates)}}


def test_rates_and_totals_survive_the_learner_going_down(tmp_path, monkeypatch):
    answers = iter([_learner(100, 10), _learner(300, 30), {}, {}, _learner(500, 50)])
    monkeypatch.setattr(monitor, "scrape", lambda port: next(answers))
    clock = iter([0.0, 2.0, 4.0, 6.0, 8.0])
    monkeypatch.setattr(monitor.time, "monotonic", lambda: next(clock))
    m = monitor.Monitor("run", {"learner": 1}, tmp_path / "eval.jsonl")
    m.snapshot()
    s = m.snapshot()
    assert (s["env_steps"], s["env_steps_per_s"], s["updates_per_s"]) == (300, 100.0, 10.0)
    for _ in range(2):  # down: the last counts, no rate (not the drop to zero)
        s = m.snapshot()
        assert s["up"] == {"learner": False}
        assert (s["env_steps"], s["updates"], s["env_steps_per_s"], s["updates_per_s"]) == \
            (300, 30, 0.0, 0.0)
    s = m.snapshot()  # back (resumed from its checkpoint): rates over the window again
    assert s["env_steps"] == 500 and s["env_steps_per_s"] == 50.0


def test_latest_eval_skips_a_line_being_written(tmp_path):
    log = tmp_path / "eval.jsonl"
    m = monitor.Monitor("run", {}, log)
    assert m.latest_eval() is None
    log.write_text(json.dumps({"version": 1}) + "\n" + '{"version": 2, "succ')
    assert m.latest_eval() == {"version": 1}
    log.write_text('{"vers')
    assert m.latest_eval() is None
