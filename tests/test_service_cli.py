"""Bad settings on a service's command line: one clear message, exit status 2, no traceback,
whether one field is wrong or a combination the service finds while building."""

import os
import re
import subprocess
import sys

import pytest

from tests.procs import free_port

CASES = [
    ("learner", ["--suite", "MT11"], "unknown suite 'MT11'"),
    ("learner", ["--hidden", "-5"], "hidden must be >= 1, got -5"),
    # what every actor's policy would refuse: the learner would train for no actor
    ("learner", ["--depth", "65"], "depth must be in [1, 64], got 65"),
    ("learner", ["--method", "superposition", "--hidden", "5000"],
     "superposition's hidden must be <= 4096 (its rotations), got 5000"),
    # each legal alone: the evaluator's policy would build 5 GB of rotations for 50 tasks
    ("learner", ["--suite", "MT50", "--method", "superposition", "--hidden", "2048"],
     "bytes of rotations in the evaluator's policy"),
    # checked against the memory available before it is allocated (lazily: it would fail
    # hours later, as it fills)
    ("learner", ["--capacity", "10000000000"], "does not fit in 90% of the"),
    ("learner", ["--batch-per-task", "0"], "batch_per_task must be >= 1"),
    ("learner", ["--suite", "push", "--method", "mint"], "is goal-conditioned"),
    ("learner", ["--capacity", "-1"], "capacity must be >= 0"),
    ("learner", ["--reward-version", "v3"], "invalid choice: 'v3'"),
    # the SAC hyperparameters, settable since they are LearnerConfig fields, checked as SACConfig's
    ("learner", ["--gamma", "1.5"], "gamma must be in [0, 1], got 1.5"),
    ("learner", ["--actor-lr", "nan"], "actor_lr must be finite, got nan"),
    ("actor", ["--slots", "-1"], "slots must be in [1, 65536], got -1"),
    ("actor", ["--slots", "70000"], "slots must be in [1, 65536], got 70000"),
    ("actor", ["--connect", "garbage"], "connect endpoint 'garbage' is not <protocol>/<address>"),
    ("evaluator", ["--metrics-port", "70000"], "metrics_port must be in [0, 65535]"),
    ("evaluator", ["--episodes", "51"], "episodes must be in [1, 50], got 51"),
    ("evaluator", ["--max-steps", "0"], "max_steps"),
    # checked before the bus opens: no connecting to a learner first (there is none here)
    ("actor", ["--ident", "bad ident!"], "invalid actor 'bad ident!'"),
    ("actor", ["--security", "/nonexistent.json5"], "nonexistent"),
    ("evaluator", ["--run", "bad/run"], "invalid run name"),
    ("learner", ["--replay-on", "gpu"], "invalid choice: 'gpu'"),
    # a port out of range: the actor waited for ever (the learner failed with a traceback)
    ("actor", ["--connect", "tcp/127.0.0.1:70000"], "the port must be in [0, 65535]"),
    ("evaluator", ["--runs-dir", "/etc/hostname"], "is not a directory"),
    # no abbreviations: mintrl experiment sets --seed itself, and refuses it in --learner-arg
    ("learner", ["--see", "3"], "unrecognized arguments: --see 3"),
    ("actor", ["--slot", "3"], "unrecognized arguments: --slot 3"),
]


@pytest.mark.parametrize(("role", "args", "needle"), CASES)
def test_bad_setting_is_a_usage_error(tmp_path, role, args, needle):
    proc = subprocess.run(
        [sys.executable, "-m", f"services.{role}", "--run", "t", "--metrics-port", "0", *args,
         *(["--listen", f"tcp/127.0.0.1:{free_port()}"] if role == "learner" else [])],
        capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert needle in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]


def test_log_levels_by_their_logging_names():
    """Each name sets its level (in a fresh interpreter: pytest's own handlers make
    ``logging.basicConfig`` a no-op here)."""
    code = ("import logging, sys; from mintrl import logs; logs.setup('t', sys.argv[1]); "
            "print(logging.getLogger().level)")
    for name, level in (("debug", 10), ("WARN", 30), ("warning", 30), ("FATAL", 50)):
        out = subprocess.run([sys.executable, "-c", code, name], capture_output=True, text=True,
                             timeout=60, check=True).stdout
        assert int(out) == level, name


@pytest.mark.parametrize("level", ["bogus", "5"])
def test_a_bad_log_level_is_a_usage_error(tmp_path, level):
    proc = subprocess.run(
        [sys.executable, "-m", "services.evaluator", "--run", "t", "--metrics-port", "0"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
        env={**os.environ, "MINTRL_LOG": level})
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert f"MINTRL_LOG='{level.upper()}' is not a log level" in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]


def test_endpoints_of_every_protocol_form_are_taken():
    from services.actor.config import ActorConfig

    ActorConfig(connect=("tcp/127.0.0.1:7447", "tls/learner.example:7447", "tcp/[::1]:7447",
                         "unixsock-stream//tmp/zenoh.sock", "quic/10.0.0.5:7447#iface=eth0"))


def test_a_run_whose_checkpoints_do_not_read_is_a_usage_error(tmp_path):
    """A checkpoint that does not read is set aside (kept) and the one before it tried; with
    none left, restarting cannot mend it: exit 2 with one message (``mintrl up`` then ends the
    run naming the learner), not a traceback restarted for ever."""
    ckpts = tmp_path / "t" / "checkpoints"
    ckpts.mkdir(parents=True)
    (ckpts / "ckpt-000000000001.pt").write_bytes(b"not a checkpoint")
    proc = subprocess.run(
        [sys.executable, "-m", "services.learner", "--run", "t", "--metrics-port", "0",
         "--runs-dir", str(tmp_path), "--resume", "true", "--suite", "custom", "--tasks",
         "reach-v3", "--listen", f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "no checkpoint of run t reads (unreadable-ckpt-000000000001.pt set aside" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert [p.name for p in ckpts.iterdir()] == ["unreadable-ckpt-000000000001.pt"]


def test_a_second_learner_of_a_run_is_a_usage_error(tmp_path):
    """Two learners of one run would write the same checkpoints and prune each other's."""
    from mintrl.rundir import RunLock

    lock = RunLock(tmp_path / "t", "learner")
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "services.learner", "--run", "t", "--metrics-port", "0",
             "--runs-dir", str(tmp_path), "--suite", "custom", "--tasks", "reach-v3",
             "--listen", f"tcp/127.0.0.1:{free_port()}"],
            capture_output=True, text=True, timeout=120, cwd=tmp_path)
    finally:
        lock.release()
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert f"is in use by another learner (pid {os.getpid()})" in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr


LEARNER = ["--run", "t", "--suite", "custom", "--tasks", "reach-v3", "--hidden", "16", "--depth",
           "1", "--metrics-addr", "127.0.0.1"]


def test_a_failure_after_wiring_up_exits_instead_of_hanging(tmp_path):
    """A failure once the learner has opened its Zenoh session and declared its subscribers
    (here planted at the end of ``wire_up``): it must exit 1 with the traceback (so ``mintrl
    up`` and compose restart it), not hang on what it opened."""
    code = ("import runpy, sys; from services.learner.service import LearnerService as L; w = L.wire_up\n"
            "def failing(self):\n    w(self)\n    raise RuntimeError('planted after wiring up')\n"
            "L.wire_up = failing; sys.argv = ['learner', *sys.argv[1:]]\n"
            "runpy.run_module('services.learner', run_name='__main__')")
    proc = subprocess.run(
        [sys.executable, "-c", code, *LEARNER, "--runs-dir", str(tmp_path), "--metrics-port",
         str(free_port()), "--listen", f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 1, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" in proc.stderr and "planted after wiring up" in proc.stderr


def test_a_zenoh_port_in_use_is_a_bad_setting(tmp_path):
    """A second run's learner on the first's Zenoh port: restarting cannot free it (it was
    restarted eight times, and the run's actors meanwhile joined the other run's learner)."""
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        proc = subprocess.run(
            [sys.executable, "-m", "services.learner", *LEARNER, "--runs-dir", str(tmp_path),
             "--metrics-port", "0", "--listen", f"tcp/127.0.0.1:{taken.getsockname()[1]}"],
            capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "the address is in use" in proc.stderr and "Traceback" not in proc.stderr


def test_a_metrics_port_in_use_is_a_bad_setting_and_exits_at_once(tmp_path):
    """The port taken by another process: found after the Zenoh session is open, still a
    setting a restart cannot mend (exit 2, one message; a Ray actor is "rejected", not
    restarted in a loop), and no hang on what was opened."""
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        proc = subprocess.run(
            [sys.executable, "-m", "services.learner", *LEARNER, "--runs-dir", str(tmp_path),
             "--metrics-port", str(taken.getsockname()[1]),
             "--listen", f"tcp/127.0.0.1:{free_port()}"],
            capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "cannot serve /metrics on 127.0.0.1" in proc.stderr and "Address already in use" \
        in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]


BAD_VALUES = [
    ("learner", "checkpoint_minutes", -1.0, "checkpoint_minutes must be >= 0 and finite"),
    ("learner", "checkpoint_minutes", float("nan"), "checkpoint_minutes must be >= 0 and finite"),
    ("learner", "checkpoint_keep", -1, "checkpoint_keep must be >= 0 (0: all)"),
    ("learner", "updates_per_step", float("inf"), "updates_per_step must be in [0.001, 1000.0]"),
    ("learner", "updates_per_step", 1e-320, "updates_per_step must be in [0.001, 1000.0]"),
    ("learner", "warmup_steps", 10**20, "warmup_steps must be in [1, 1000000000000]"),
    ("learner", "lead_steps", 10**20, "lead_steps must be in [1, 1000000000000]"),
    ("learner", "threads", -2, "threads must be >= 0 (0: auto)"),
    ("learner", "metrics_port", 70000, "metrics_port must be in [0, 65535] (0: off)"),
    ("learner", "metrics_port", -3, "metrics_port must be in [0, 65535] (0: off)"),
    ("learner", "listen", ("garbage",), "listen endpoint 'garbage' is not <protocol>/<address>"),
    ("learner", "listen", ("tcp/",), "listen endpoint 'tcp/' is not"),
    ("evaluator", "connect", ("127.0.0.1:7447",), "connect endpoint '127.0.0.1:7447' is not"),
    ("actor", "connect", ("tcp/learner:99999",), "the port must be in [0, 65535]"),
    ("learner", "listen", ("tcp/0.0.0.0:7447", "tcp/0.0.0.0:7447"), "names an endpoint twice"),
    ("actor", "reask_seconds", -1.0, "reask_seconds must be > 0 and finite"),
    ("actor", "max_steps_per_s", -5.0, "max_steps_per_s must be >= 0"),
    ("actor", "flush_seconds", float("inf"), "flush_seconds must be > 0 and finite"),
    ("actor", "metrics_advertise", "no such:host", "metrics_advertise 'no such:host' is not a host"),
    ("evaluator", "keep_snapshots", -1, "keep_snapshots must be >= 0"),
]


@pytest.mark.parametrize(("role", "name", "value", "needle"), BAD_VALUES)
def test_bad_values_are_refused_by_the_settings(role, name, value, needle):
    """Values that used to be taken: a negative checkpoint period checkpointed the whole replay
    on every loop pass, NaN never; ``keep_snapshots=-1`` deleted every snapshot."""
    from services.actor.config import ActorConfig
    from services.evaluator.config import EvaluatorConfig
    from services.learner.config import LearnerConfig

    cls = {"learner": LearnerConfig, "actor": ActorConfig, "evaluator": EvaluatorConfig}[role]
    with pytest.raises(ValueError, match=re.escape(needle)):
        cls(**{name: value})
    cls()  # the defaults are fine


def test_the_actor_tells_the_learner_where_its_metrics_are(monkeypatch):
    """For the learner's ``/sd/actors``: the bound address; bound to every interface, the
    address on the route to the learner; on loopback, only with the learner on this machine;
    ``--metrics-advertise`` overrides all."""
    from services.actor import config
    from services.actor.config import ActorConfig, metrics_address, route_towards

    def told(**kw):
        at, guessed = metrics_address(ActorConfig(metrics_port=9200, **kw))
        assert not guessed
        return at

    # the real lookup, on loopback only
    assert told() == "127.0.0.1:9200"  # the learner on this machine too (the default connect)
    assert told(metrics_addr="127.0.0.5") == "127.0.0.5:9200"
    assert told(metrics_addr="0.0.0.0", connect=("tcp/127.0.0.1:7447",)) == "127.0.0.1:9200"
    assert told(metrics_addr="0.0.0.0", metrics_advertise="node7.example") == "node7.example:9200"
    assert told(metrics_advertise="fd00::5") == "[fd00::5]:9200"
    assert metrics_address(ActorConfig(metrics_port=0)) == ("", False)  # no /metrics
    for endpoint in ("tcp/127.0.0.1:7447#iface=lo", "tcp/127.0.0.1:7447?prio=1-7"):
        assert route_towards(endpoint) == ("127.0.0.1", "127.0.0.1")
    for unusable in ("tcp/host.invalid:7447", "tcp/no-port", "no-protocol"):
        assert route_towards(unusable) is None
    with pytest.raises(ValueError, match="without a port"):
        ActorConfig(metrics_advertise="10.0.0.5:9300")
    with pytest.raises(ValueError, match="metrics_port must be in"):
        ActorConfig(metrics_port=70000)
    with pytest.raises(ValueError, match="cannot be told to Prometheus"):
        told(metrics_addr="not_a_host")

    # routes of other machines, as the lookup would find them (no network needed)
    routes = {"tcp/192.0.2.1:7447": ("192.0.2.50", "192.0.2.1"),  # a learner elsewhere
              "tcp/192.0.2.50:7447": ("192.0.2.50", "192.0.2.50"),  # this machine, by address
              "tcp/[fd00::1]:7447": ("fd00::50", "fd00::1")}
    monkeypatch.setattr(config, "route_towards", lambda e, ipv4_only=False: routes.get(e))
    monkeypatch.setattr(config.socket, "gethostname", lambda: "node7")
    far, near, v6 = list(routes)
    assert told(metrics_addr="0.0.0.0", connect=(far,)) == "192.0.2.50:9200"
    assert told(metrics_addr="::", connect=(v6,)) == "[fd00::50]:9200"
    # loopback with the learner elsewhere: a Prometheus there could not reach it (and would
    # scrape whatever serves that address on its own machine): not listed
    assert told(connect=(far,)) == "" and told(metrics_addr="::1", connect=(far,)) == ""
    assert told(connect=(near,)) == "127.0.0.1:9200"  # this machine's learner, by its address
    assert told(metrics_addr="192.0.2.7", connect=(far,)) == "192.0.2.7:9200"
    # the learner's name does not resolve (yet): this machine's name, and a guess
    assert metrics_address(ActorConfig(metrics_port=9200, metrics_addr="0.0.0.0",
                                       connect=("tcp/learner:7447",))) == ("node7:9200", True)
    assert metrics_address(ActorConfig(metrics_port=9200, connect=("tcp/learner:7447",))) \
        == ("", True)  # loopback: nothing until the route says the learner is here


def test_an_actor_whose_learner_resolves_late_tells_its_route_address_then(monkeypatch):
    """Bound to every interface while the learner's name does not resolve yet (an actor
    container up before the learner's): it guesses (here: nothing, its name is no host name)
    and, looking the route up off its env loop, tells it from the next ask on."""
    from mintrl import wire
    from services.actor import config, service

    route = [None]
    monkeypatch.setattr(config, "route_towards", lambda _endpoint, ipv4_only=False: route[0])
    monkeypatch.setattr(config.socket, "gethostname", lambda: "not_a_host_name")
    monkeypatch.setattr(service, "METRICS_RETRY_S", 0.0)
    sent = []

    class Bus:
        def get(self, _key, payload, timeout):
            sent.append(wire.decode_assign_request(payload).metrics)
            return []

    class Loop:
        def tasks(self):
            return ()

    svc = service.ActorService(config.ActorConfig(metrics_port=9200, metrics_addr="0.0.0.0"),
                               Bus())
    svc.loop = Loop()
    svc.ask()
    route[0] = ("10.0.0.9", "10.0.0.1")  # the learner's name resolves now
    svc.resolve_metrics()  # what wire_up starts on a thread while guessed
    svc.ask()
    assert sent == ["", "10.0.0.9:9200"] and not svc._metrics_guessed


def test_resuming_another_runs_checkpoint_is_a_usage_error(tmp_path):
    """Found while the learner builds, but still a bad setting: exit 2 (``mintrl up`` does not
    restart a child that exits 2), the message, no traceback."""
    from tests.helpers import small_learner

    learner = small_learner(tmp_path, "t")  # tasks reach-v3, push-v3
    learner.save_checkpoint()
    learner.close()
    proc = subprocess.run(
        [sys.executable, "-m", "services.learner", "--run", "t", "--metrics-port", "0",
         "--suite", "custom", "--tasks", "push-v3,reach-v3", "--hidden", "16", "--depth", "1",
         "--resume", "true", "--runs-dir", str(tmp_path),
         "--listen", f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True, text=True, timeout=180, cwd=tmp_path)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "saved by a run with other settings" in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]


def test_every_sac_hyperparameter_reaches_the_update_and_bad_ones_are_refused():
    """``--gamma`` and the rest were not learner settings: every distributed run trained with
    SACConfig's defaults whatever a sweep wanted."""
    import dataclasses

    from mintrl.config import as_dict
    from mintrl.sac.config import SACConfig
    from services.learner.config import SAC_FIELDS, LearnerConfig
    from services.learner.settings import sac_config

    wanted = {"gamma": 0.95, "tau": 0.01, "actor_lr": 1e-3, "critic_lr": 2e-3, "alpha_lr": 5e-4,
              "init_alpha": 0.1, "target_entropy_scale": 0.5, "log_std_min": -5.0,
              "log_std_max": 1.0, "grad_clip": 10.0, "matmul_precision": "high"}
    assert set(wanted) == set(SAC_FIELDS)
    sac = as_dict(sac_config(LearnerConfig(**wanted), 10))
    assert {k: sac[k] for k in wanted} == wanted
    defaults = as_dict(sac_config(LearnerConfig(), 10))
    assert {k: defaults[k] for k in SAC_FIELDS} == {
        f.name: f.default for f in dataclasses.fields(SACConfig) if f.name in SAC_FIELDS}
    bad = [({"tau": 0.0}, "tau must be in (0, 1]"), ({"grad_clip": -1.0}, "grad_clip must be >= 0"),
           ({"init_alpha": float("inf")}, "init_alpha must be finite"),
           ({"log_std_min": 3.0}, "log_std_min < log_std_max"),
           ({"log_std_max": 25.0}, "log-std bounds must satisfy -20.0 <= log_std_min"),
           ({"target_entropy_scale": float("nan")}, "target_entropy_scale must be finite")]
    for change, needle in bad:
        with pytest.raises(ValueError, match=re.escape(needle)):
            sac_config(LearnerConfig(**change), 10)


def test_resuming_with_other_losses_is_a_usage_error(tmp_path):
    """A checkpoint resumes only under the hyperparameters it trained with: resumed under
    another gamma or learning rate, the run would be two runs in one, and the optimisers would
    keep the checkpoint's learning rates whatever the flags said."""
    import dataclasses

    from mintrl import checkpoint
    from services.learner.resume import ResumeError, check_same_run
    from tests.helpers import small_learner

    learner = small_learner(tmp_path, "t")
    path = learner.save_checkpoint()
    learner.close()
    payload = checkpoint.load(path)
    same = learner.sac_cfg
    check_same_run(path, payload, learner.cfg, learner.suite.names, same, learner.replay.spec)
    for change in ({"gamma": 0.9}, {"actor_lr": 1e-3}, {"log_std_min": -5.0}):
        with pytest.raises(ResumeError, match=re.escape(f"{next(iter(change))} ")):
            check_same_run(path, payload, learner.cfg, learner.suite.names,
                           dataclasses.replace(same, **change), learner.replay.spec)
    # how it runs may change: precision, compiling, batch size
    check_same_run(path, payload, learner.cfg, learner.suite.names,
                   dataclasses.replace(same, matmul_precision="high", compile="off",
                                       batch_per_task=64), learner.replay.spec)


def test_a_fresh_learner_refuses_a_run_directory_with_checkpoints(tmp_path):
    """Started without --resume on a run that has checkpoints, the learner's pruning deleted
    its own first checkpoints (they have lower update counts) and its first restart with
    --resume continued the older attempt: it exits 2 before its bus opens."""
    from tests.helpers import small_learner

    learner = small_learner(tmp_path, "t")
    learner.save_checkpoint()
    learner.close()
    proc = subprocess.run(
        [sys.executable, "-m", "services.learner", "--run", "t", "--metrics-port", "0",
         "--suite", "custom", "--tasks", "reach-v3,push-v3", "--hidden", "16", "--depth", "1",
         "--runs-dir", str(tmp_path), "--listen", f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True, text=True, timeout=180, cwd=tmp_path)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "holds checkpoints of an earlier attempt of run 't'" in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
