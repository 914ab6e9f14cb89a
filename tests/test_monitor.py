"""The live monitor's figures (shared/mintrl/monitor.py), scrapes replaced by fixed samples."""

import json

from mintrl import monitor


def _learner(steps, updates):
    return {"mintrl_learner_env_steps": {(): float(steps)},
            "mintrl_learner_run_updates": {(): float(updates)}}


def _monitor(tmp_path, monkeypatch, answers):
    answers, clock = iter(answers), iter(float(2 * i) for i in range(100))
    monkeypatch.setattr(monitor, "scrape", lambda port: next(answers))
    return monitor.Monitor("run", {"learner": 1}, tmp_path / "eval.jsonl",
                           clock=lambda: next(clock))


def _figures(s):
    return s["env_steps"], s["updates"], s["env_steps_per_s"], s["updates_per_s"]


def test_rates_and_totals_survive_the_learner_going_down(tmp_path, monkeypatch):
    m = _monitor(tmp_path, monkeypatch,
                 [_learner(100, 10), _learner(300, 30), {}, {}, _learner(500, 50)])
    m.snapshot()
    assert _figures(m.snapshot()) == (300, 30, 100.0, 10.0)
    for _ in range(2):  # down: the last counts, no rate (not the drop to zero)
        s = m.snapshot()
        assert s["up"] == {"learner": False} and _figures(s) == (300, 30, 0.0, 0.0)
    assert _figures(m.snapshot()) == (500, 50, 50.0, 5.0)  # back: rates over the window


def test_rates_start_from_what_a_resumed_or_fresh_learner_reports(tmp_path, monkeypatch):
    # still starting at the first scrape, then resumed with 10000 steps: no rate from zero
    m = _monitor(tmp_path, monkeypatch, [{}, _learner(10_000, 900), _learner(10_100, 910),
                                         _learner(50, 5), _learner(150, 15)])
    assert _figures(m.snapshot()) == (0, 0, 0.0, 0.0)
    assert _figures(m.snapshot()) == (10_000, 900, 0.0, 0.0)
    assert _figures(m.snapshot()) == (10_100, 910, 50.0, 5.0)
    # restarted without its checkpoint: counts fall, rates start again (never negative)
    assert _figures(m.snapshot()) == (50, 5, 0.0, 0.0)
    assert _figures(m.snapshot()) == (150, 15, 50.0, 5.0)


def test_latest_eval_skips_a_line_being_written(tmp_path):
    log = tmp_path / "eval.jsonl"
    m = monitor.Monitor("run", {}, log)
    assert m.latest_eval() is None
    log.write_text(json.dumps({"version": 1}) + "\n" + '{"version": 2, "succ')
    assert m.latest_eval() == {"version": 1}
    log.write_text('{"vers')
    assert m.latest_eval() is None


def _serve_once(reply: bytes):
    """A loopback server that answers one request with ``reply`` and closes; returns its port."""
    import socket
    import threading

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def answer():
        conn, _ = srv.accept()
        with conn:
            conn.recv(65536)
            conn.sendall(reply)
        srv.close()

    threading.Thread(target=answer, daemon=True).start()
    return srv.getsockname()[1]


def test_a_scrape_cut_short_or_malformed_is_no_answer():
    """A service exiting mid-scrape closes the reply early (an ``IncompleteRead``, which once
    crashed ``mintrl up`` at the end of a run); a reply not in the text format counts as down."""
    head = b"HTTP/1.0 200 OK\r\nContent-Type: text/plain\r\nContent-Length: %d\r\n\r\n"
    body = b"# TYPE mintrl_x_total counter\nmintrl_x_total 3.0\n"
    assert monitor.scrape(_serve_once(head % len(body) + body), timeout=5) == {
        "mintrl_x_total": {(): 3.0}}
    assert monitor.scrape(_serve_once(head % (len(body) + 2749) + body), timeout=5) == {}
    bad = b"mintrl_x_total{task=\"a\" 3.0\n"
    assert monitor.scrape(_serve_once(head % len(bad) + bad), timeout=5) == {}
    assert monitor.scrape(_serve_once(b"\x00garbage\r\n\r\n"), timeout=5) == {}


def test_endpoints_are_scraped_at_once(tmp_path, monkeypatch):
    """Each scrape waits until all three have started: one after the other, the first would
    wait for ever (here: until the barrier times out, and the service reads as down)."""
    import threading

    barrier = threading.Barrier(3, timeout=5)

    def scrape(port):
        try:
            barrier.wait()
        except threading.BrokenBarrierError:
            return {}
        return _learner(port, port) if port == 1 else {"mintrl_replay_size": {(): 1.0}}

    monkeypatch.setattr(monitor, "scrape", scrape)
    m = monitor.Monitor("run", {"learner": 1, "actor0": 2, "evaluator": 3}, tmp_path / "e.jsonl")
    assert m.snapshot()["up"] == {"learner": True, "actor0": True, "evaluator": True}

