"""deploy/prometheus and deploy/grafana: promtool checks, metric names, a real Prometheus scraping
a real ``mintrl up`` with the shipped configuration, and every dashboard query run against it."""

import json
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.parse
import urllib.request

import pytest
import yaml

from mintrl.metrics import ActorMetrics, EvaluatorMetrics, LearnerMetrics, run_info
from tests.external import Proc, tool
from tests.procs import ROOT, free_port, free_ports, wait_for

PROM_DIR = ROOT / "deploy" / "prometheus"
DASHBOARD = ROOT / "deploy" / "grafana" / "dashboards" / "mintrl.json"
SUFFIXES = {"counter": ("_total", "_created"), "histogram": ("_bucket", "_sum", "_count", "_created"),
            "gauge": ("",), "summary": ("_sum", "_count", "_created")}
# panels whose query must return data once a small run has trained and evaluated for a while
MUST_HAVE_DATA = {
    "Env steps (learner)", "Updates", "Actors alive", "Mean eval success", "Update-to-data ratio",
    "Env steps/s per task (actors)", "Transitions received/s per task (learner)", "Updates/s",
    "Replay size per task", "Policy lag (updates)", "Eval success rate per task",
    "Alpha (temperature) per task", "Losses", "Update time", "Params version lag (updates)"}


def exported_names():
    """Every sample name the services can export (from the metric definitions themselves)."""
    names = set()
    for cls in (LearnerMetrics, ActorMetrics, EvaluatorMetrics):
        registry = cls().registry
        run_info(registry, "role", "run")  # every service adds it
        for fam in registry.collect():
            names.update(fam.name + s for s in SUFFIXES[fam.type])
    return names


def dashboard_queries():
    dash = json.loads(DASHBOARD.read_text())
    return [(p["title"], t["expr"]) for p in dash["panels"] for t in p["targets"]]


def rule_exprs():
    groups = yaml.safe_load((PROM_DIR / "alerts.yml").read_text())["groups"]
    return [r for g in groups for r in g["rules"]]


def test_dashboard_and_alerts_use_only_exported_metric_names():
    known = exported_names()
    records = {r["record"] for r in rule_exprs() if "record" in r}
    exprs = [e for _t, e in dashboard_queries()] + [r["expr"] for r in rule_exprs()]
    used = {m for e in exprs for m in re.findall(r"\bmintrl[_:][a-z0-9_:]*", e)}
    assert used, "no mintrl metric referenced at all"
    unknown = sorted(m for m in used if m not in known and m not in records)
    assert not unknown, f"not exported by any service (shared/mintrl/metrics.py): {unknown}"
    # the dashboard covers what it promises
    for must in ("mintrl_env_steps_total", "mintrl_learner_run_updates", "mintrl_replay_size",
                 "mintrl_policy_lag_bucket", "mintrl_transitions_lost_total",
                 "mintrl_messages_rejected_total", "mintrl_eval_success_rate", "mintrl_alpha"):
        assert any(must in e for _t, e in dashboard_queries()), must
    dash = json.loads(DASHBOARD.read_text())
    assert all(p["datasource"]["uid"] == "${datasource}" for p in dash["panels"])


@pytest.mark.slow
def test_promtool_checks_config_rules_and_rule_tests():
    promtool = tool("promtool")
    for args in (["check", "config", "prometheus.yml"], ["check", "config", "prometheus-local.yml"],
                 ["check", "rules", "alerts.yml"], ["test", "rules", "alerts_test.yml"]):
        r = subprocess.run([promtool, *args], cwd=PROM_DIR, capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0, f"promtool {' '.join(args)}:\n{r.stdout}\n{r.stderr}"
        assert "SUCCESS" in r.stdout + r.stderr


def query(port, expr):
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=10) as r:
        body = json.loads(r.read())
    assert body["status"] == "success", body
    return body["data"]["result"]


def api(port, path):
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
            return json.loads(r.read())
    except OSError:
        return None


def write_targets(prom_dir, base):
    """This run's ports in the shipped files: the learner's and evaluator's targets, and the
    learner's ``/sd/actors`` (Prometheus finds the actors through it)."""
    for name, port in {"learner": base, "evaluator": base + 1}.items():
        (prom_dir / "targets" / f"{name}.yml").write_text(
            yaml.safe_dump([{"targets": [f"127.0.0.1:{port}"]}]))
    config = prom_dir / "prometheus-local.yml"
    shipped = "http://127.0.0.1:7460/sd/actors"
    assert shipped in config.read_text()
    config.write_text(config.read_text().replace(shipped, f"http://127.0.0.1:{base}/sd/actors"))


@pytest.mark.slow
def test_prometheus_scrapes_mintrl_up_with_the_shipped_config(tmp_path):
    prometheus = tool("prometheus")
    base, zport, pport = free_ports(4), free_port(), free_port()
    prom_dir = tmp_path / "prometheus"
    shutil.copytree(PROM_DIR, prom_dir)  # the shipped files; only the targets are this run's
    write_targets(prom_dir, base)
    up = Proc("mintrl-up", [
        sys.executable, "-m", "mintrl.cli", "up", "--suite", "custom", "--tasks",
        "reach-v3,push-v3", "--actors", "2", "--run", "prom", "--runs-dir", str(tmp_path / "runs"),
        "--port", str(zport), "--metrics-port", str(base), "--eval-period", "50",
        "--eval-episodes", "1", "--no-ui", "--learner-arg=--hidden=32", "--learner-arg=--depth=1",
        "--learner-arg=--batch-per-task=16", "--learner-arg=--warmup-steps=100",
        "--learner-arg=--capacity=20000", "--learner-arg=--param-period=5"], tmp_path)
    prom = Proc("prometheus", [
        prometheus, f"--config.file={prom_dir / 'prometheus-local.yml'}",
        f"--storage.tsdb.path={tmp_path / 'tsdb'}", f"--web.listen-address=127.0.0.1:{pport}"],
        tmp_path, cwd=tmp_path)
    procs = [up, prom]
    try:
        def series(expr, n):
            try:
                result = query(pport, expr)
            except OSError:
                return None
            return result if len(result) >= n else None

        wait_for(lambda: series('up{job=~"mintrl-.*"} == 1', 4), 180,
                 "learner, evaluator and both actors scraped", procs)
        # the actors came from the learner's discovery, each labelled with its id
        actors = query(pport, 'up{job="mintrl-actor"}')
        assert sorted(r["metric"]["instance"] for r in actors) == [
            f"127.0.0.1:{base + 2}", f"127.0.0.1:{base + 3}"]
        assert {r["metric"]["actor"] for r in actors} == {"prom-actor0", "prom-actor1"}
        got = wait_for(lambda: series("mintrl_transitions_received_total", 2), 180,
                       "mintrl_transitions_received_total of both tasks", procs)
        assert {r["metric"]["task"] for r in got} == {"reach-v3", "push-v3"}
        assert {r["metric"]["job"] for r in got} == {"mintrl-learner"}
        got = wait_for(lambda: series("mintrl_eval_mean_success", 1), 240,
                       "mintrl_eval_mean_success", procs)
        assert got[0]["metric"]["job"] == "mintrl-evaluator"
        # rates need two scrapes after the eval: then every dashboard query answers, with data
        wait_for(lambda: series("rate(mintrl_env_steps_total[1m]) > 0", 2), 120, "actor rates",
                 procs)
        time.sleep(12)
        empty = []
        for title, expr in dashboard_queries():
            result = query(pport, expr.replace("$__rate_interval", "1m"))
            if title in MUST_HAVE_DATA and not result:
                empty.append((title, expr))
        assert not empty, f"dashboard queries without data: {empty}"
        rules = api(pport, "/api/v1/rules")["data"]["groups"][0]["rules"]
        assert len(rules) == len(rule_exprs())
        assert all(r["health"] == "ok" for r in rules), [(r["name"], r.get("lastError")) for r in rules]
        assert query(pport, "mintrl:actors_expected")[0]["value"][1] == "2"
    finally:
        prom.stop()
        up.stop(signal.SIGINT, timeout=120)
