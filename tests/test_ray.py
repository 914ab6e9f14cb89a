"""``mintrl ray-actors`` on a real Ray cluster: a head and a worker node on this machine (loopback
127.0.0.2, token auth), actors placed on the worker stream into a learner over Zenoh, and an actor
process killed with SIGKILL is restarted by Ray and rejoins."""

import json
import os
import re
import secrets
import shutil
import signal
import socket
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest
import yaml

from mintrl import ray_actors
from tests.external import Proc, missing
from tests.procs import (
    ROOT,
    Service,
    by_task,
    free_port,
    free_ports,
    metrics,
    received_by_task,
    sd_actors,
    total,
    wait_for,
)

NODE_IP = "127.0.0.2"  # Ray would pick the machine's external address; stay on loopback
TASKS = "reach-v3,push-v3,window-open-v3"
SMALL_LEARNER = ["--hidden", 32, "--depth", 1, "--batch-per-task", 16, "--warmup-steps", 100,
                 "--param-period", 5, "--checkpoint-minutes", 0, "--capacity", 20000]
RUNNING = re.compile(r"actor (\d+): running, pid (\d+) on (\S+) .* tasks (\S+)")


def ray_cli():
    path = Path(sys.executable).with_name("ray")
    if not path.exists():
        missing("Ray (pip install -e '.[dev]' installs it)")
    return path


def ray_env(token):
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    # token auth with a token of this test only (nothing written to ~/.ray)
    env.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=token, RAY_USAGE_STATS_ENABLED="0",
               PYTHONUNBUFFERED="1")
    return env


def port_open(host, port):
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex((host, port)) == 0


def running(driver):
    """The newest ``running`` line of each actor index: {index: (pid, node_ip, tasks)}."""
    out = {}
    for m in RUNNING.finditer(driver.text()):
        out[int(m.group(1))] = (int(m.group(2)), m.group(3), m.group(4))
    return out


def session_of(pid):
    try:
        return os.getsid(pid)
    except ProcessLookupError:
        return None


def leftovers(sessions):
    """Processes still alive in the given sessions (the Ray nodes this test started)."""
    pids = []
    for d in os.listdir("/proc"):
        if d.isdigit() and session_of(int(d)) in sessions:
            pids.append(int(d))
    return pids


def stop_node(node):
    node.stop(signal.SIGTERM, timeout=60)  # `ray start --block` stops its processes on SIGTERM
    deadline = time.monotonic() + 30
    while leftovers({node.pid}) and time.monotonic() < deadline:
        time.sleep(0.5)
    for pid in leftovers({node.pid}):  # only processes of the session this test created
        os.kill(pid, signal.SIGKILL)


def test_ray_actors_options():
    args = ray_actors.parse(["--num-actors", "3", "--slots", "2", "--learner", "tcp/h:7447",
                             "--run", "r1", "--metrics-port", "9200",
                             "--actor-arg=--chunk-size=100"])
    argv = ray_actors.actor_argv(args, 2)
    assert argv[argv.index("--connect") + 1] == "tcp/h:7447"
    assert argv[argv.index("--slots") + 1] == "2"
    assert argv[argv.index("--metrics-port") + 1] == "9202"
    assert argv[-1] == "--chunk-size=100"
    with pytest.raises(SystemExit):
        ray_actors.parse(["--num-actors", "2"])  # no --learner


def test_actor_memory_is_reserved_with_room_by_default():
    args = ray_actors.parse(["--learner", "tcp/h:7447", "--slots", "7"])
    assert args.memory_mb == ray_actors.actor_memory_mb(7) >= 227 + 2 * 22  # measured: 5 tasks
    assert ray_actors.parse(["--learner", "tcp/h:7447", "--memory-mb", "0"]).memory_mb == 0
    with pytest.raises(SystemExit):
        ray_actors.parse(["--learner", "tcp/h:7447", "--memory-mb", "-1"])


@pytest.mark.parametrize(("extra", "needle"), [
    ("--actor-arg=--chunk-size=0", "chunk_size must be in [1, 10000]"),
    ("--actor-arg=--bogus=1", "unrecognized arguments: --bogus=1"),
    ("--actor-arg=--ident=bad id", "each Ray actor gets its own id"),  # it was ignored
    ("--resources=[1]", "--resources must be a JSON object of amounts"),
    ("--num-cpus=nan", "--num-cpus must be >= 0 and finite"),
    ("--status-seconds=0", "--status-seconds must be > 0"),
    ("--actor-arg=--metrics-advertise=a b", "metrics_advertise 'a b' is not a host"),
])
def test_a_bad_actor_option_is_a_usage_error_before_ray_places_anything(capsys, extra, needle):
    """Inside a Ray actor it would end the process, restarted by Ray for ever."""
    with pytest.raises(SystemExit) as info:
        ray_actors.parse(["--learner", "tcp/h:7447", extra])
    assert info.value.code == 2 and needle in capsys.readouterr().err


def test_actor_files_are_the_cluster_nodes_and_not_looked_for_on_the_driver():
    args = ray_actors.parse(["--learner", "tcp/h:7447",
                             "--actor-arg=--security=/etc/mintrl/on-the-nodes-only.json"])
    assert "--security=/etc/mintrl/on-the-nodes-only.json" in ray_actors.actor_argv(args, 0)


def test_an_actor_killed_for_good_elsewhere_ends_the_driver(monkeypatch):
    """``--stop`` from another shell kills the actors for good: the foreground driver sees them
    gone and ends, instead of waiting for ever."""
    import ray
    import ray.exceptions

    class Handle:
        def __init__(self, answer):
            self.status = type("M", (), {"remote": staticmethod(lambda: answer)})()

    def get(ref):
        if isinstance(ref, Exception):
            raise ref
        return ref

    monkeypatch.setattr(ray, "wait", lambda refs, num_returns, timeout: (refs, []))
    monkeypatch.setattr(ray, "get", get)
    st = {"index": 0, "state": "finished", "pid": 1, "node_ip": "n", "node_id": "x" * 12,
          "ident": "a", "tasks": [], "argv": []}
    placement = ray_actors.Placement([Handle(st), Handle(ray.exceptions.ActorDiedError())])
    lines = placement.poll(timeout=1)
    assert placement.states == {0: "finished", 1: "gone"} and placement.all_done()
    assert any("gone for good" in line for line in lines)


def test_rejected_actors_count_as_done_and_are_named():
    placement = ray_actors.Placement([object(), object()])
    placement.states = {0: "finished", 1: "rejected: no such file"}
    assert placement.all_done() and placement.rejected() == [1]
    placement.states[1] = "running"
    assert not placement.all_done() and placement.rejected() == []


def test_an_actor_host_with_a_bad_setting_stays_and_says_why(tmp_path):
    """A bad setting fails again on every restart: the Ray actor does not exit (Ray would
    restart it at once, for ever); its status says why."""
    host = ray_actors.ActorHost(0, ["--run", "r", "--connect", "tcp/127.0.0.1:9",
                                    "--security", str(tmp_path / "missing.json")])
    # checked as the actor starts: the driver's first status call sees it (--detach exits 2)
    assert not host.thread.is_alive()
    assert host.state.startswith("rejected: ") and "missing.json" in host.state, host.state
    assert host.stop() == host.state  # nothing started, nothing to wait for


def test_an_actor_host_checks_its_settings_as_the_service_does(tmp_path):
    """``python -m services.actor``'s own check (``check_common``) runs in a Ray actor too: a
    TLS security file with a tcp/ endpoint went in the clear there, or sat connecting for ever
    to a TLS-only learner, instead of saying why."""
    (tmp_path / "ca.pem").write_text("not checked here")
    (tmp_path / "tls.json").write_text(json.dumps({"root_ca": str(tmp_path / "ca.pem")}))
    host = ray_actors.ActorHost(0, ["--run", "r", "--connect", "tcp/127.0.0.1:9",
                                    "--security", str(tmp_path / "tls.json")])
    assert not host.thread.is_alive()
    assert "is not a tls/ endpoint" in host.state, host.state


def test_an_actor_host_whose_start_fails_otherwise_exits_for_ray_to_restart_it(monkeypatch):
    """Not a setting (an import failing on a node): the process ends for Ray to restart it,
    as a failure of the service does; raised from the constructor, Ray would not restart it."""
    exits = []

    def broken(self):
        raise ImportError("no module named mujoco on this node")
    monkeypatch.setattr(ray_actors.ActorHost, "_settings", broken)
    monkeypatch.setattr(ray_actors.ActorHost, "_exit_for_restart",
                        lambda self, e: exits.append(e))
    host = ray_actors.ActorHost(0, ["--run", "r", "--connect", "tcp/127.0.0.1:9"])
    host.thread.join(10)
    assert [type(e) for e in exits] == [ImportError] and host.state == "connecting"


def test_metrics_ports_of_every_actor_must_exist(capsys):
    with pytest.raises(SystemExit) as info:
        ray_actors.parse(["--learner", "tcp/h:7447", "--metrics-port", "65530",
                          "--num-actors", "10"])
    assert info.value.code == 2 and "runs past port 65535" in capsys.readouterr().err
    ray_actors.parse(["--learner", "tcp/h:7447", "--metrics-port", "65526", "--num-actors", "10"])
    ray_actors.parse(["--learner", "tcp/h:7447", "--metrics-port", "0", "--num-actors", "100"])


def test_cluster_config_is_valid_for_ray_up():
    try:
        from ray.autoscaler._private.util import prepare_config, validate_config
    except ImportError:
        missing("Ray (pip install -e '.[dev]' installs it)")

    cfg = prepare_config(yaml.safe_load((ROOT / "deploy/ray/cluster.yaml").read_text()))
    validate_config(cfg)
    assert cfg["provider"]["type"] == "local"
    assert "--num-cpus=0" in " ".join(cfg["head_start_ray_commands"])  # actors go to workers
    assert any("RAY_AUTH_MODE=token" in c for c in cfg["worker_start_ray_commands"])
    # one Ray version on every node, at least the ray extra's floor (token authentication)
    pins = re.findall(r'"ray==(\d+)\.(\d+)\.\d+"', " ".join(cfg["setup_commands"]))
    floor = re.search(r'ray = \["ray>=(\d+)\.(\d+)"\]', (ROOT / "pyproject.toml").read_text())
    assert len(pins) == 1 and floor, cfg["setup_commands"]
    assert tuple(map(int, pins[0])) >= tuple(map(int, floor.groups()))


@pytest.mark.slow
def test_ray_places_actors_on_the_worker_and_restarts_a_killed_one(tmp_path):
    ray = ray_cli()
    env = ray_env(secrets.token_hex(32))
    temp_dir = tempfile.mkdtemp(prefix="mr", dir="/tmp")  # short: Ray's socket paths live here
    run, zport, lport, gcs = "raytest", free_port(), free_port(), free_port()
    mport = free_ports(2)
    endpoint = f"tcp/127.0.0.1:{zport}"
    learner = Service("learner", ["--run", run, "--suite", "custom", "--tasks", TASKS,
                                  "--listen", endpoint, "--metrics-port", lport,
                                  "--runs-dir", tmp_path, *SMALL_LEARNER], tmp_path).start()
    common = ["--node-ip-address", NODE_IP, "--disable-usage-stats", "--block"]
    head = Proc("ray-head", [ray, "start", "--head", "--port", gcs, "--num-cpus", 0,
                             "--include-dashboard=false", "--temp-dir", temp_dir,
                             "--dashboard-agent-listen-port", free_port(), *common],
                tmp_path, env=env, new_session=True)
    nodes, driver = [head], None
    try:
        wait_for(lambda: port_open(NODE_IP, gcs), 120, "the Ray head", [head])
        # the worker node holds every CPU: the head (0 CPUs) cannot host an actor
        worker = Proc("ray-worker", [ray, "start", "--address", f"{NODE_IP}:{gcs}",
                                     "--num-cpus", 2, "--dashboard-agent-listen-port",
                                     free_port(), *common], tmp_path, env=env, new_session=True)
        nodes.append(worker)
        driver = Proc("ray-actors", [sys.executable, "-m", "mintrl.cli", "ray-actors",
                                     "--address", f"{NODE_IP}:{gcs}", "--num-actors", 2,
                                     "--slots", 2, "--learner", endpoint, "--run", run,
                                     "--status-seconds", 1, "--metrics-port", mport,
                                     "--metrics-addr", NODE_IP], tmp_path, env=env)
        everyone = [learner, head, worker, driver]

        # both actors run on the worker node and stream all three tasks into the learner
        wait_for(lambda: len([v for v in by_task(metrics(lport),
                                                 "mintrl_transitions_received_total").values()
                              if v > 0]) == 3, 240, "transitions of all 3 tasks", everyone)
        wait_for(lambda: total(metrics(lport), "mintrl_actors_alive") == 2, 60,
                 "two actors alive at the learner", everyone)
        placed = wait_for(lambda: (r := running(driver)) and len(r) == 2 and r, 60,
                          "both actors reported running", everyone)
        for pid, node_ip, _tasks in placed.values():
            assert node_ip == NODE_IP
            assert session_of(pid) == worker.pid, "actor not placed on the worker node"
        # Prometheus finds them through the learner: each at its node's address, scrapable
        listed = wait_for(lambda: (sd := sd_actors(lport)) and len(sd) == 2 and sd, 30,
                          "both Ray actors in the learner's /sd/actors", everyone)
        assert sorted(listed.values()) == [f"{NODE_IP}:{mport}", f"{NODE_IP}:{mport + 1}"]
        for where in listed.values():
            with urllib.request.urlopen(f"http://{where}/metrics", timeout=10) as r:
                assert f'mintrl_run_info{{role="actor",run="{run}"}} 1.0' in r.read().decode()

        # kill -9 one actor process: Ray starts a new one, which asks for tasks and sends again
        old_pid = placed[0][0]
        os.kill(old_pid, signal.SIGKILL)
        back = wait_for(lambda: (r := running(driver)).get(0, (old_pid,))[0] != old_pid
                        and r[0][2] != "-" and r[0], 120, "actor 0 restarted with tasks",
                        everyone)
        assert session_of(back[0]) == worker.pid
        wait_for(lambda: total(metrics(lport), "mintrl_actors_alive") == 2, 60,
                 "two actors alive again", everyone)
        wait_for(lambda: (sd := sd_actors(lport)) is not None
                 and sorted(sd.values()) == sorted(listed.values()) and set(sd) != set(listed),
                 30, "the restarted actor listed under its new id, at the same address", everyone)
        before = received_by_task(lport)
        wait_for(lambda: all(v > before[t] for t, v in
                             by_task(metrics(lport), "mintrl_transitions_received_total").items()),
                 90, "every task rising after the restart", everyone)
        assert total(metrics(lport), "mintrl_messages_rejected_total") == 0

        # Ctrl-C on the driver stops the actors
        assert driver.stop(signal.SIGINT, timeout=90) == 0, driver.tail()
        assert "actors stopped" in driver.text()
        wait_for(lambda: total(metrics(lport), "mintrl_actors_alive") == 0, 60,
                 "actors gone from the learner", [learner])

        # --detach leaves a named actor running after the command returns; --stop removes it
        cli = [sys.executable, "-m", "mintrl.cli", "ray-actors", "--address", f"{NODE_IP}:{gcs}",
               "--run", run]
        detach = Proc("ray-actors-detach", [*cli, "--num-actors", 1, "--slots", 3, "--learner",
                                            endpoint, "--detach"], tmp_path, env=env)
        assert detach.proc.wait(120) == 0, detach.tail()
        wait_for(lambda: total(metrics(lport), "mintrl_actors_alive") == 1, 60,
                 "the detached actor at the learner", [learner, worker])
        # placing the run's actors again with other settings finds the running one: refused
        # (it used to adopt it, with its old settings, and report the new ones); the second
        # actor this call created goes again, the one it found stays
        other = Proc("ray-actors-other", [*cli, "--num-actors", 2, "--slots", 2, "--learner",
                                          endpoint, "--detach"], tmp_path, env=env)
        assert other.proc.wait(120) == 2, other.tail()
        assert "already with other settings" in other.text()
        wait_for(lambda: total(metrics(lport), "mintrl_actors_alive") == 1, 60,
                 "only the actor found running", [learner, worker])
        stop = Proc("ray-actors-stop", [*cli, "--stop"], tmp_path, env=env)
        assert stop.proc.wait(120) == 0, stop.tail()
        assert "stopped 1 actors" in stop.text()
        wait_for(lambda: total(metrics(lport), "mintrl_actors_alive") == 0, 60,
                 "the detached actor gone", [learner])
    finally:
        if driver is not None:
            driver.stop(signal.SIGINT, timeout=60)
        for node in reversed(nodes):
            stop_node(node)
        learner.stop()
        shutil.rmtree(temp_dir, ignore_errors=True)
