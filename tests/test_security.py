"""Access control: mutual TLS plus user/password; an uncredentialed process gets nothing through."""

import dataclasses
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from mintrl import wire
from mintrl.bus import BusConfig, BusError, ZenohBus
from mintrl.security import Security
from tests.procs import ROOT, Service, by_task, free_port, metrics, total, wait_for

pytestmark = pytest.mark.slow
RUN = "sec"


def _chunk(actor, seq):
    n = 20
    return wire.Transitions(
        run=RUN, actor=actor, task=0, seq=seq, policy_version=0,
        obs=np.zeros((n, 39), np.float32), action=np.zeros((n, 4), np.float32),
        reward=np.zeros(n, np.float32), next_obs=np.zeros((n, 39), np.float32),
        terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
        success=np.zeros(n, bool)).encode()


def _client(endpoint, security):
    return ZenohBus(BusConfig(mode="client", connect=(endpoint,),
                              zenoh_json5=security.zenoh_settings(listening=False)))


def _try(endpoint, security, wait_s=4.0):
    """(bus or None, params seen within ``wait_s``) for a client with ``security``."""
    try:
        bus = _client(endpoint, security)
    except BusError:
        return None, False
    latest = bus.subscribe_latest(wire.params_key(RUN))
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline and latest.take() is None:
        time.sleep(0.1)
    else:
        return bus, time.monotonic() < deadline
    return bus, True


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    subprocess.run(["bash", str(ROOT / "deploy/zenoh/make-certs.sh"), str(d)], check=True,
                   capture_output=True)
    return d


def test_credentials_required_to_publish_or_read(tmp_path, certs):
    port, mport = free_port(), free_port()
    endpoint = f"tls/localhost:{port}"
    learner = Service("learner", [
        "--run", RUN, "--suite", "custom", "--tasks", "reach-v3", "--listen", endpoint,
        "--security", certs / "learner.json", "--metrics-port", mport, "--runs-dir", tmp_path,
        "--hidden", 16, "--depth", 1, "--warmup-steps", 100000, "--checkpoint-minutes", 0,
        "--param-period", 1], tmp_path).start()
    good = Security.load(certs / "actor.json")
    no_password = dataclasses.replace(good, user="", password="")
    wrong_password = dataclasses.replace(good, password="not-the-password")
    no_client_cert = dataclasses.replace(good, key="", cert="")
    buses = []
    try:
        wait_for(lambda: metrics(mport), 60, "learner metrics", [learner])
        bus, saw_params = _try(endpoint, good, wait_s=15.0)  # re-sent every 2 s: room for load
        buses.append(bus)
        assert bus is not None and saw_params, "a credentialed client must work"
        bus.publisher(wire.transitions_key(RUN, 0), block=True).put(_chunk("good", 0))
        wait_for(lambda: by_task(metrics(mport), "mintrl_transitions_received_total")
                 .get("reach-v3") == 20, 20, "the credentialed chunk", [learner])
        for name, sec in [("no password", no_password), ("wrong password", wrong_password),
                          ("no client certificate", no_client_cert), ("no TLS at all", Security())]:
            bad, saw = _try(endpoint if sec.root_ca else f"tcp/127.0.0.1:{port}", sec)
            if bad is not None:
                buses.append(bad)
                bad.publisher(wire.transitions_key(RUN, 0), block=False).put(_chunk(name, 0))
            assert not saw, f"{name}: read params"
        time.sleep(2)
        m = metrics(mport)
        assert by_task(m, "mintrl_transitions_received_total")["reach-v3"] == 20
        assert total(m, "mintrl_messages_rejected_total") == 0
        assert learner.alive()
    finally:
        for b in buses:
            if b is not None:
                b.close()
        learner.stop(30)


def test_security_file_validation(tmp_path, certs):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"user": "x"}))
    with pytest.raises(ValueError, match="together"):
        Security.load(bad)
    bad.write_text(json.dumps({"usr": "x"}))
    with pytest.raises(ValueError, match="unknown security settings"):
        Security.load(bad)
    bad.write_text(json.dumps({"root_ca": str(tmp_path / "missing.pem")}))
    with pytest.raises(ValueError, match="not a file"):
        Security.load(bad)
    for raw, needle in [({"mtls": "false"}, "mtls must be a JSON true or false"),
                        ({"user": 123, "password": "x"}, "user must be a JSON string"),
                        ({"key": str(certs / "actor.json")}, "key and cert go together"),
                        ({"mtls": True}, "mtls needs root_ca, key and cert"),
                        ({"mtls": True, "root_ca": str(certs / "ca.pem")}, "mtls needs")]:
        bad.write_text(json.dumps(raw))
        with pytest.raises(ValueError, match=needle):
            Security.load(bad)
    assert "password" not in repr(Security.load(certs / "actor.json"))


def test_the_password_never_reaches_a_bus_error():
    """A client that cannot open its session (no learner yet, a wrong password) logs the
    error, which named the whole config: the password was in every such log line."""
    sec = Security(user="actor", password="S3CRET-pw")
    config = BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",),
                       zenoh_json5=sec.zenoh_settings(listening=False))
    with pytest.raises(BusError) as info:
        ZenohBus(config)
    assert "S3CRET-pw" not in str(info.value) and "usrpwd/password" in str(info.value)


@pytest.mark.parametrize(("raw", "listen", "needle"), [
    ("tls", ["tcp/127.0.0.1:7447"], "tcp/127.0.0.1:7447 is not a tls/ endpoint"),
    ("auth", ["tcp/127.0.0.1:7447"], "no dictionary_file"),
])
def test_a_security_file_the_endpoints_would_not_honour_is_refused(tmp_path, certs, raw, listen,
                                                                    needle):
    """TLS set in the file but a tcp/ endpoint: the traffic went in the clear, mutual TLS
    unenforced, with nothing said; user and password on a learner without dictionary_file:
    no one's credentials checked."""
    files = {"tls": certs / "learner.json", "auth": tmp_path / "auth.json"}
    (tmp_path / "auth.json").write_text(json.dumps({"user": "u", "password": "p"}))
    proc = subprocess.run(
        [sys.executable, "-m", "services.learner", "--run", RUN, "--security", str(files[raw]),
         "--metrics-port", "0", "--runs-dir", str(tmp_path), *[a for e in listen
                                                              for a in ("--listen", e)]],
        capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 2 and needle in proc.stderr, proc.stderr[-2000:]
    sec = Security.load(certs / "actor.json")
    with pytest.raises(ValueError, match="is not a tls/ endpoint"):
        sec.check_endpoints(("tcp/learner:7447",), listening=False)
    sec.check_endpoints(("tls/learner:7447",), listening=False)
    Security.load(certs / "learner.json").check_endpoints(("tls/0.0.0.0:7447",), listening=True)


def test_make_certs_names_addresses_as_ip_and_keeps_an_existing_ca(tmp_path):
    """A learner reached as tls/10.0.0.5:7447 needs an IP entry (it was DNS:10.0.0.5, which
    no client accepts), and running the script again must not replace the CA every
    certificate it signed depends on."""
    d = tmp_path / "c"
    script = str(ROOT / "deploy/zenoh/make-certs.sh")
    subprocess.run(["bash", script, str(d), "10.0.0.5", "learner.lan"], check=True,
                   capture_output=True)
    text = subprocess.run(["openssl", "x509", "-in", str(d / "learner.pem"), "-noout", "-ext",
                           "subjectAltName"], capture_output=True, text=True, check=True).stdout
    assert "IP Address:10.0.0.5" in text and "DNS:learner.lan" in text
    assert "IP Address:127.0.0.1" in text and "DNS:localhost" in text
    before = (d / "ca-key.pem").read_bytes()
    again = subprocess.run(["bash", script, str(d)], capture_output=True, text=True)
    assert again.returncode == 1 and "already holds a CA" in again.stderr
    assert (d / "ca-key.pem").read_bytes() == before
