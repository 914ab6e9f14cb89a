"""Every Prometheus metric of mintrl, defined once (names are a contract: README "Metrics",
docs/protocol.md section 6).

Each service process serves its own registry on its own port (``serve``); the ``task`` label is
the task's name (``reach-v3``). Metrics are grouped per role so a process only exports its own.
"""

from __future__ import annotations

import errno
import json
import logging
import socket
import socketserver
import threading
from collections.abc import Callable, Mapping
from typing import Any
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, make_wsgi_app

from mintrl.config import SettingError

log = logging.getLogger("mintrl.metrics")

_LAG_BUCKETS = (0, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 5000)
_UPDATE_BUCKETS = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)


class LearnerMetrics:
    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        r = self.registry = registry or CollectorRegistry()
        self.transitions_received = Counter(
            "mintrl_transitions_received_total", "Transitions accepted into replay", ["task"],
            registry=r)
        self.messages_rejected = Counter(
            "mintrl_messages_rejected_total", "Messages dropped by validation", ["reason"],
            registry=r)
        self.transitions_lost = Counter(
            "mintrl_transitions_lost_total", "Missing seq numbers per task (unit: messages)", ["task"],
            registry=r)
        self.updates = Counter("mintrl_learner_updates_total", "SAC gradient updates of this "
                               "process (counters start at 0 in each process, as Prometheus "
                               "expects; the run's totals are gauges)", registry=r)
        self.run_updates = Gauge("mintrl_learner_run_updates", "SAC gradient updates of the run "
                                 "so far, those before a resume included", registry=r)
        self.updates_skipped = Counter(
            "mintrl_learner_updates_skipped_total",
            "Updates discarded by a rollback to the last good state (a non-finite loss or actor "
            "parameter within them)", registry=r)
        self.replay_size = Gauge("mintrl_replay_size", "Transitions held per task", ["task"],
                                 registry=r)
        self.update_seconds = Histogram("mintrl_update_seconds",
                                        "Wall time of one SAC update (on CUDA: the time to queue "
                                        "it; the device's share shows in the next params check)",
                                        buckets=_UPDATE_BUCKETS, registry=r)
        self.policy_lag = Histogram(
            "mintrl_policy_lag", "Learner version minus a chunk's policy_version (updates)",
            buckets=_LAG_BUCKETS, registry=r)
        self.alpha = Gauge("mintrl_alpha", "SAC temperature per task", ["task"], registry=r)
        self.loss = Gauge("mintrl_loss", "Latest SAC losses", ["name"], registry=r)
        self.utd = Gauge("mintrl_update_to_data_ratio",
                         "Measured updates per env step per task since warm-up", registry=r)
        self.utd_target = Gauge("mintrl_update_to_data_target", "Target of that ratio",
                                registry=r)
        self.params_version = Gauge("mintrl_params_version", "Latest published params version",
                                    registry=r)
        self.env_steps = Gauge("mintrl_learner_env_steps", "Env steps received by the run, all "
                               "tasks, those before a resume included",
                               registry=r)
        self.actors = Gauge("mintrl_actors_alive", "Actors with a liveliness token", registry=r)
        self.waiting = Counter("mintrl_learner_wait_seconds_total",
                               "Time the learner waited for fresh data", registry=r)
        self.checkpoints = Counter("mintrl_checkpoints_total", "Checkpoints written", registry=r)
        self.checkpoint_failures = Counter(
            "mintrl_checkpoint_failures_total",
            "Periodic checkpoints that could not be written (the learner went on)", registry=r)
        self.threads = Gauge("mintrl_learner_threads", "Torch CPU threads the update runs on",
                             registry=r)
        self.compiled = Gauge("mintrl_learner_update_compiled",
                              "1 if the update runs torch.compile'd, 0 if eager", registry=r)
        self.compile_seconds = Gauge("mintrl_learner_compile_seconds",
                                     "Wall time of the updates that compiled, in all", registry=r)


class ActorMetrics:
    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        r = self.registry = registry or CollectorRegistry()
        self.env_steps = Counter("mintrl_env_steps_total", "Env steps taken", ["task"],
                                 registry=r)
        self.episodes = Counter("mintrl_episodes_total", "Episodes finished", ["task"],
                                registry=r)
        self.episode_success = Counter("mintrl_episode_success_total",
                                       "Episodes with success at any step", ["task"], registry=r)
        self.chunks_sent = Counter("mintrl_chunks_sent_total", "Transition chunks published",
                                   ["task"], registry=r)
        self.policy_version = Gauge("mintrl_actor_policy_version", "Params version acting",
                                    registry=r)
        self.tasks_hosted = Gauge("mintrl_actor_tasks", "Tasks hosted by this actor", registry=r)
        self.throttled = Counter("mintrl_actor_throttled_seconds_total",
                                 "Time spent waiting for step allowance", registry=r)
        self.params_rejected = Counter(
            "mintrl_actor_params_rejected_total", "Params this actor cannot act with, by reason: "
            "decode, unusable (does not build or fit the hosted envs), act (failed stepping)",
            ["reason"], registry=r)


class EvaluatorMetrics:
    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        r = self.registry = registry or CollectorRegistry()
        self.success_rate = Gauge("mintrl_eval_success_rate", "Latest eval success rate",
                                  ["task"], registry=r)
        self.mean_success = Gauge("mintrl_eval_mean_success", "Latest mean success over tasks",
                                  registry=r)
        self.returns = Gauge("mintrl_eval_return", "Latest mean eval return", ["task"],
                             registry=r)
        self.version = Gauge("mintrl_eval_version", "Params version of the latest eval",
                             registry=r)
        self.final_distance = Gauge("mintrl_eval_final_distance", "Goal-conditioned runs: mean "
                                    "final puck-to-goal distance of the latest eval (m)",
                                    registry=r)
        self.evaluations = Counter("mintrl_evaluations_total", "Evaluations completed",
                                   registry=r)
        self.params_rejected = Counter(
            "mintrl_eval_params_rejected_total", "Params messages the evaluator could not use "
            "(a wire reason, or unusable: the network does not build or evaluate)", ["reason"],
            registry=r)
        self.eval_seconds = Histogram("mintrl_eval_seconds", "Wall time of one evaluation",
                                      buckets=(1, 5, 10, 30, 60, 120, 300, 600, 1800),
                                      registry=r)


def run_info(registry: CollectorRegistry, role: str, run: str) -> None:
    """``mintrl_run_info{run, role} 1`` in ``registry``: which run a process serves. Its other
    metrics carry no run label (one process, one run); a query joins on this to tell apart the
    runs one target served one after the other (``mintrl experiment`` reuses its ports)."""
    Gauge("mintrl_run_info", "The run this process serves (always 1)", ["run", "role"],
          registry=registry).labels(run, role).set(1)


class _Server(socketserver.ThreadingMixIn, WSGIServer):
    daemon_threads = True

    def close(self) -> None:
        """Stop serving and free the port (a service closed and built again in one process)."""
        self.shutdown()
        self.server_close()


_BIND_SETTINGS = (errno.EADDRINUSE, errno.EADDRNOTAVAIL, errno.EACCES)


class _NotServing:
    """What :func:`serve` returns for port 0."""

    def close(self) -> None:
        pass


class _QuietHandler(WSGIRequestHandler):
    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base's name
        pass  # one line per scrape otherwise


def serve(registry: CollectorRegistry, port: int, addr: str = "127.0.0.1",
          routes: Mapping[str, Callable[[], Any]] | None = None) -> _Server | _NotServing:
    """Serve ``/metrics`` for ``registry`` on ``addr:port`` (port 0: nothing), on a daemon thread
    until the returned server's ``close()``.

    ``routes``: more paths, each answered with its function's value as JSON (the learner's
    Prometheus service discovery, ``/sd/actors``); every other path is the metrics page.
    """
    if port <= 0:
        return _NotServing()
    metrics_app, extra = make_wsgi_app(registry), dict(routes or {})

    def app(environ: dict[str, Any], start_response: Callable[..., Any]) -> list[bytes]:
        route = extra.get(environ.get("PATH_INFO", "").rstrip("/") or "/")
        if route is None:
            return metrics_app(environ, start_response)
        if environ.get("REQUEST_METHOD") not in ("GET", "HEAD"):
            status, body = "405 Method Not Allowed", b'{"error": "GET only"}'
        else:
            try:
                status, body = "200 OK", json.dumps(route()).encode()
            except Exception:  # noqa: BLE001 - one bad answer, the server goes on
                log.exception("answering %s", environ.get("PATH_INFO"))
                status, body = "500 Internal Server Error", b'{"error": "see the service log"}'
        headers = [("Content-Type", "application/json"), ("Content-Length", str(len(body)))]
        start_response(status, headers + [("Allow", "GET, HEAD")] * status.startswith("405"))
        return [] if environ.get("REQUEST_METHOD") == "HEAD" else [body]

    try:
        family = socket.getaddrinfo(addr, port, type=socket.SOCK_STREAM)[0][0]
        server_cls = type("MetricsServer", (_Server,), {"address_family": family})
        httpd = make_server(addr, port, app, server_cls, handler_class=_QuietHandler)
    except OSError as e:  # a port in use, an address not on this host: a restart cannot mend it
        setting = (e.errno != socket.EAI_AGAIN if isinstance(e, socket.gaierror)  # DNS passes
                   else e.errno in _BIND_SETTINGS)
        if setting:
            raise SettingError(f"cannot serve /metrics on {addr}:{port} (--metrics-addr, "
                               f"--metrics-port): {e.strerror or e}") from e
        raise
    threading.Thread(target=httpd.serve_forever, name="mintrl-metrics", daemon=True).start()
    return httpd
