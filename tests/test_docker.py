"""The Docker images and docker-compose.yml, for real: a base image made with debootstrap (no
registry), both images built from it, a small configuration of the *same* compose file brought up
(host networking on loopback, deploy/compose.test.yml), transitions and eval reports observed on the
services' ports, scaling and a crashed container's restart, then ``down -v``.

The defaults of the compose file (no variables set) are the MT50 experiment; that is checked on
``docker compose config``. Needs docker (dockerd running), docker-compose and, unless the base
image or its cached root file system exists, debootstrap; ``.ci/run`` provides them.
"""

import json
import os
import re
import signal
import subprocess
import time

import pytest
import yaml

from tests.external import missing, tool
from tests.procs import ROOT, by_task, free_port, metrics, received_by_task, total, wait_for

pytestmark = [pytest.mark.docker, pytest.mark.slow]

BASE = "mintrl-base:bookworm"
LEARNER_IMAGE, ACTOR_IMAGE = "mintrl-learner:test", "mintrl-actor:test"
TASKS = ["reach-v3", "push-v3", "window-open-v3"]
CA_BUNDLE = os.environ.get("PIP_CERT") or "/etc/ssl/certs/ca-certificates.crt"
COMPOSE_FILES = ("docker-compose.yml", "docker-compose.override.yml", "deploy/compose.gpu.yml")


def sh(argv, timeout=600, check=True, env=None, **kw):
    r = subprocess.run([str(a) for a in argv], capture_output=True, text=True, timeout=timeout,
                       cwd=ROOT, env=env, **kw)
    if check and r.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, argv))} failed ({r.returncode}):\n"
                             f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    return r


def compose_cli():
    """``docker compose`` (the v2 plugin) where there is one, else ``docker-compose`` (v1)."""
    return ["docker", "compose"] if _has_compose_plugin() else [tool("docker-compose")]


def _has_compose_plugin():
    try:
        return subprocess.run(["docker", "compose", "version"], capture_output=True,
                              timeout=30).returncode == 0
    except OSError:
        return False


def clean_env(**extra):
    """The environment without any compose setting of the developer, plus ``extra``."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("MINTRL_", "COMPOSE_", "GRAFANA_", "PROMETHEUS_", "TORCH_INDEX"))}
    env.update({k: str(v) for k, v in extra.items()})
    return env


def config(files, tmp_path, env_file=None, **variables):
    empty = tmp_path / "empty.env"
    empty.write_text("")
    argv = [*compose_cli(), "--env-file", env_file or empty, "-p", "mintrlcfg"]
    for f in files:
        argv += ["-f", f]
    return yaml.safe_load(sh([*argv, "config"], env=clean_env(**variables)).stdout)["services"]


def test_compose_defaults_are_the_mt50_experiment(tmp_path):
    svc = config(COMPOSE_FILES[:2], tmp_path)
    learner, actor, evaluator = svc["learner"]["command"], svc["actor"], svc["evaluator"]["command"]
    for opt in ("--suite MT50", "--method mint", "--preset paper", "--device auto",
                "--listen tcp/0.0.0.0:7447", "--resume true"):
        assert opt in learner, (opt, learner)
    replicas, slots = actor["deploy"]["replicas"], int(re.search(r"--slots (\d+)", actor["command"])[1])
    assert (replicas, slots) == (10, 7)  # fair share 5 each; one actor's tasks fit in the others
    assert (replicas - 1) * slots >= 50 and -(-50 // replicas) < slots
    assert "--connect tcp/learner:7447" in actor["command"]
    assert "--episodes 50" in evaluator and "--max-steps 500" in evaluator
    assert any("7447" in str(p) for p in svc["learner"]["ports"])
    assert svc["prometheus"]["profiles"] == svc["grafana"]["profiles"] == ["monitoring"]
    assert all(s.get("healthcheck") for s in svc.values())
    assert svc["learner"]["build"]["target"] == "learner"
    assert svc["actor"]["build"]["target"] == svc["evaluator"]["build"]["target"] == "actor"
    # the GPU variant: CUDA torch and a GPU reserved for the learner, nothing else changes
    gpu = config(COMPOSE_FILES, tmp_path)
    devices = gpu["learner"]["deploy"]["resources"]["reservations"]["devices"]
    assert devices[0]["capabilities"] == ["gpu"]
    assert gpu["learner"]["build"]["args"]["TORCH_INDEX_URL"] == "https://pypi.org/simple"
    assert gpu["learner"]["command"] == learner and gpu["actor"] == actor
    # the test variant: the same services on the host network, no published ports
    test = config(["docker-compose.yml", "deploy/compose.test.yml"], tmp_path)
    assert all(s["network_mode"] == "host" and "ports" not in s for s in test.values())


def test_env_example_documents_every_variable_with_its_default(tmp_path):
    example = (ROOT / ".env.example").read_text()
    used = {v for f in COMPOSE_FILES for v in re.findall(r"\$\{([A-Z0-9_]+)", (ROOT / f).read_text())}
    documented = set(re.findall(r"^# ([A-Z0-9_]+)=", example, re.M))
    assert used - documented == set(), "variables missing in .env.example"
    assert documented - used - {"COMPOSE_FILE"} == set(), ".env.example documents unused variables"
    # uncommenting every line (but COMPOSE_FILE) changes nothing: the shown values are the defaults
    env_file = tmp_path / ".env"
    env_file.write_text("\n".join(line[2:] for line in example.splitlines()
                                  if re.match(r"# [A-Z0-9_]+=", line)
                                  and "COMPOSE_FILE" not in line))
    assert config(COMPOSE_FILES, tmp_path, env_file) == config(COMPOSE_FILES, tmp_path)


def docker_cli():
    """A docker CLI that builds with BuildKit: Debian's 20.10 (built in) or one with buildx."""
    for cand in ("/usr/bin/docker", "docker"):
        try:
            v = subprocess.run([cand, "version", "--format", "{{.Client.Version}}"],
                               capture_output=True, text=True, timeout=30).stdout.strip()
        except OSError:
            continue
        if v.startswith("20.") or subprocess.run([cand, "buildx", "version"], capture_output=True,
                                                timeout=30).returncode == 0:
            return cand
    missing("a docker CLI that builds with BuildKit")


def build_images(docker):
    """The base image (debootstrap, cached) and both project images from it."""
    env = {**os.environ, "DOCKER_BUILDKIT": "1", "DOCKER": docker}
    sh(["bash", ROOT / "deploy/docker/base-image.sh", BASE], timeout=900, env=env)
    secret = ["--secret", f"id=pip_cert,src={CA_BUNDLE}"] if os.path.exists(CA_BUNDLE) else []
    for target, tag, extra in (("actor", ACTOR_IMAGE, []), ("learner", LEARNER_IMAGE,
                               ["--build-arg", "TORCH_INDEX_URL=https://pypi.org/simple"])):
        # host network: pip reaches the package index the way the host does
        sh([docker, "build", "--network", "host", "--build-arg", f"BASE_IMAGE={BASE}", *extra,
            *secret, "--target", target, "-t", tag, "."], timeout=1500, env=env)
    sh([docker, "image", "prune", "-f", "--filter", "label=org.opencontainers.image.title=mintrl"],
       check=False)


def check_images(docker):
    """Non-root, no torch in the actor image, no trace of the build secret."""
    for image in (ACTOR_IMAGE, LEARNER_IMAGE):
        info = json.loads(sh([docker, "image", "inspect", image]).stdout)[0]["Config"]
        assert info["User"] == "mintrl", image
        assert not [e for e in info["Env"] if e.startswith(("PIP_CERT", "PIP_CLIENT_CERT"))]
        sh([docker, "run", "--rm", "--network", "none", "--user", "root", image, "sh", "-c",
            'test ! -e /run/secrets/pip_cert && test -z "$(ls -A /root/.cache/pip 2>/dev/null)"'
            " && ! pip config list | grep -i cert"])
    r = sh([docker, "run", "--rm", "--network", "none", ACTOR_IMAGE, "python", "-c",
            "import torch"], check=False)
    assert r.returncode != 0, "the actor image must not contain torch"


class Compose:
    def __init__(self, env):
        self.env = env
        self.argv = [*compose_cli(), "-p", env["COMPOSE_PROJECT_NAME"], "-f", "docker-compose.yml",
                     "-f", "deploy/compose.test.yml"]

    def __call__(self, *args, timeout=600, check=True):
        return sh([*self.argv, *args], timeout=timeout, check=check, env=self.env)

    def ids(self, service):
        return self("ps", "-q", service).stdout.split()

    # the interface of tests.procs.wait_for's ``services``: the logs come with a timeout
    name = "docker compose"

    def alive(self):
        return True

    def tail(self):
        return self("logs", "--tail", "40", check=False).stdout[-8000:]


def inspect(docker, cid, fmt):
    return sh([docker, "inspect", "-f", fmt, cid]).stdout.strip()


@pytest.mark.timeout(2400)  # a first build downloads torch (CUDA build) and debootstraps
def test_compose_up_small_run_then_down(tmp_path):
    docker = docker_cli()
    if sh([docker, "info"], check=False).returncode != 0:
        missing("a running dockerd")
    build_images(docker)
    check_images(docker)
    zport, lport, eport = free_port(), free_port(), free_port()
    project = f"mintrltest{os.getpid()}"
    env = clean_env(
        COMPOSE_PROJECT_NAME=project, MINTRL_LEARNER_IMAGE=LEARNER_IMAGE,
        MINTRL_ACTOR_IMAGE=ACTOR_IMAGE, MINTRL_RUN="ci", MINTRL_SUITE="custom",
        MINTRL_TASKS=",".join(TASKS), MINTRL_ACTORS=2, MINTRL_SLOTS=2,
        MINTRL_LISTEN_ADDR="127.0.0.1", MINTRL_LEARNER_HOST="127.0.0.1",
        MINTRL_METRICS_ADDR="127.0.0.1", MINTRL_ZENOH_PORT=zport,
        MINTRL_LEARNER_METRICS_PORT=lport, MINTRL_EVALUATOR_METRICS_PORT=eport,
        MINTRL_ACTOR_METRICS_PORT=0, MINTRL_CHECKPOINT_MINUTES=0, MINTRL_EVAL_PERIOD=50,
        MINTRL_EVAL_EPISODES=1, MINTRL_EVAL_MAX_STEPS=20,
        MINTRL_LEARNER_ARGS="--hidden 32 --depth 1 --batch-per-task 16 --warmup-steps 100 "
                            "--capacity 20000 --param-period 5 --compile on")
    compose = Compose(env)
    try:
        compose("up", "-d", "--no-build")
        wait_for(lambda: len([v for v in by_task(metrics(lport),
                                                 "mintrl_transitions_received_total").values()
                              if v > 0]) == 3, 300, "transitions of all 3 tasks", [compose])
        assert total(metrics(lport), "mintrl_actors_alive") == 2
        wait_for(lambda: total(metrics(eport), "mintrl_evaluations_total") >= 1, 300,
                 "an eval report", [compose])
        assert set(by_task(metrics(eport), "mintrl_eval_success_rate")) == set(TASKS)
        report = json.loads(compose("exec", "-T", "evaluator", "head", "-n", "1",
                                    "/app/runs/ci/eval.jsonl").stdout)
        assert report["kind"] == "eval" and set(report["success"]) == set(TASKS)
        assert compose("exec", "-T", "learner", "id", "-u").stdout.strip() == "10001"
        # the image carries torch.compile's toolchain: the update runs compiled in the container
        wait_for(lambda: total(metrics(lport), "mintrl_learner_compile_seconds") > 0, 300,
                 "the compiled update", [compose])
        assert total(metrics(lport), "mintrl_learner_update_compiled") == 1
        cached = compose("exec", "-T", "learner", "ls", "/app/runs/.cache/torchinductor").stdout
        assert cached.split(), "inductor's cache is not in the runs volume"
        learner_id = compose.ids("learner")[0]
        wait_for(lambda: inspect(docker, learner_id, "{{.State.Health.Status}}") == "healthy",
                 120, "learner healthy", [compose])

        # --scale: a third replica gets a task from the learner
        compose("up", "-d", "--no-build", "--scale", "actor=3")
        wait_for(lambda: total(metrics(lport), "mintrl_actors_alive") == 3, 120,
                 "three actors", [compose])
        # a crashed actor container (its process killed from outside) is restarted (on-failure)
        victim = compose.ids("actor")[0]
        os.kill(int(inspect(docker, victim, "{{.State.Pid}}")), signal.SIGKILL)
        wait_for(lambda: int(inspect(docker, victim, "{{.RestartCount}}")) >= 1, 60,
                 "the killed actor restarted", [compose])
        wait_for(lambda: inspect(docker, victim, "{{.State.Running}}") == "true"
                 and total(metrics(lport), "mintrl_actors_alive") == 3, 120,
                 "three actors again", [compose])
        before = received_by_task(lport)
        time.sleep(3)
        wait_for(lambda: all(v > before[t] for t, v in
                             by_task(metrics(lport), "mintrl_transitions_received_total").items()),
                 120, "every task rising", [compose])
        assert total(metrics(lport), "mintrl_messages_rejected_total") == 0
    finally:
        compose("down", "-v", "--timeout", "60", timeout=300, check=False)
    left = sh([docker, "volume", "ls", "-q", "--filter", f"name={project}_"]).stdout.split()
    assert not left, f"volumes left after down -v: {left}"
    assert not sh([docker, "ps", "-aq", "--filter", f"name={project}_"]).stdout.split()
