"""Every bench runs in its quick mode and reports its keys; no timing is asserted (CI machines
differ and are shared). The FLOP counter is checked against the closed form."""

import json
import socket

import pytest
import torch

from bench import flops
from bench.cli import main
from mintrl.sac.config import SACConfig
from mintrl.sac.learning import Batch, init_state, update

COMMON = {"bench", "date", "command", "machine", "loadavg_start", "loadavg_end"}


def _port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(capsys, *argv):
    assert main([*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(out) >= COMMON
    return out


def test_learner_bench_quick(capsys):
    out = _run(capsys, "learner", "--seconds", "1", "--hidden", "32", "--batch-per-task", "16",
               "--threads", "1", "--per-sample-reference")
    assert {"updates_per_s", "flops_per_update", "gemm_flops_per_s", "utilisation",
            "reference_updates_per_s", "speedup", "sample_ms", "per_sample_updates_per_s",
            "speedup_vs_per_sample", "speedup_bound_products_only"} <= set(out)
    assert out["speedup_bound_products_only"] == pytest.approx(
        out["gemm_ms_per_update"] ** -1 * out["reference_update_ms"])
    # the fast update folds Mint's per-task maps into the next layers: fewer FLOPs
    assert out["flops_per_update"] < out["reference_flops_per_update"] == out["flops_closed_form"]
    # eager, the profiler sees every product the dispatch recorder does
    assert out["gemm_calls_per_update"] == out["products_per_update"]
    assert out["flops_outside_gemms_per_update"] == 0


@pytest.mark.slow
def test_learner_bench_compiled_times_the_eager_update_too(capsys):
    torch._dynamo.reset()
    out = _run(capsys, "learner", "--seconds", "1", "--hidden", "16", "--batch-per-task", "8",
               "--threads", "1", "--no-reference", "--compile", "on", "--profile",
               "--profile-kernels")
    assert out["compiled"] and out["compile_s"] > 0
    assert {"eager_updates_per_s", "speedup_vs_eager", "eager_utilisation"} <= set(out)
    # compiled on a CPU, outer products and one-column batched products are element-wise
    # work in the generated kernels: not in the GEMM mix the update is measured against
    assert out["gemm_calls_per_update"] < out["products_per_update"]
    assert 0 < out["flops_outside_gemms_per_update"] < 0.05 * out["flops_per_update"]
    # the generated kernels timed one by one; the setting ends with the bench
    assert out["profile_parts"]["generated kernels"]["ms_per_update"] > 0
    import torch._inductor.config as inductor_config

    assert not inductor_config.cpp.enable_kernel_profile


def test_learner_bench_two_suites_and_profile(capsys):
    out = _run(capsys, "learner", "--suite", "MT10,MT50", "--seconds", "1", "--hidden", "16",
               "--batch-per-task", "8", "--no-reference", "--profile", "--threads", "1")
    assert set(out["suites"]) == {"MT10", "MT50"} and "MT50" in out["cost_ratio"]
    assert out["profile"] and {"op", "ms_per_update", "share"} <= set(out["profile"][0])
    parts = out["profile_parts"]  # all of the profiled time, in parts
    assert sum(p["share"] for p in parts.values()) == pytest.approx(1.0)
    assert parts["matrix products"]["share"] > 0 and parts["adam"]["share"] > 0


@pytest.mark.parametrize("kind", ["mint", "concat"])
def test_recorded_flops_match_the_closed_form(kind, monkeypatch):
    """The closed form is the unfolded update's: the reference's, and the fast update's with
    the learner's folded maps turned off; with them, Mint's update issues fewer."""
    from bench import reference
    from mintrl.sac import twin

    cfg = SACConfig(method=kind, hidden=24, depth=3, batch_per_task=8, compile="off")
    state = init_state(cfg, obs_dim=39, act_dim=4, num_tasks=3)
    u, b = 3, 8
    batch = Batch(obs=torch.randn(u, b, 39), action=torch.rand(u, b, 4), reward=torch.randn(u, b),
                  next_obs=torch.randn(u, b, 39), terminated=torch.zeros(u, b))
    closed = flops.mlp_update_flops(kind, 39, 4, 24, 3, u * b)
    ref = reference.from_state(state)
    assert flops.flops(flops.record_gemms(lambda: reference.update(ref, batch))) == closed
    shapes = flops.record_gemms(lambda: update(state, batch))
    assert sorted(flops.record_issued(lambda: update(state, batch))) == sorted(shapes)
    run, total = flops.gemm_mix(shapes)
    assert run() == 1 and total == flops.flops(shapes)
    with monkeypatch.context() as m:
        m.setattr(twin.TorchOps, "fold_maps", False)
        unfolded = flops.flops(flops.record_gemms(lambda: update(state, batch)))
    assert unfolded == closed
    if kind == "mint":  # the fold's saving: the folded maps' products, forward and backward
        assert flops.flops(shapes) < closed
    else:
        assert flops.flops(shapes) == closed


@pytest.mark.slow
def test_actor_bench_quick(capsys):
    out = _run(capsys, "actor", "--seconds", "1", "--phase-seconds", "0.5", "--port", str(_port()))
    assert {"overhead", "rss_mb_one_task", "env_steps_per_s", "bare_steps_per_s",
            "policy_steps_per_s", "overhead_policy", "overhead_bookkeeping",
            "overhead_median_round", "loop_us_per_step_instant_env"} <= set(out)
    for p in out["processes"].values():  # the overhead splits into policy and bookkeeping
        total = (1 + p["overhead_policy"]) * (1 + p["overhead_bookkeeping"]) - 1
        assert total == pytest.approx(p["overhead"])
        assert p["rounds"] >= 1 and p["chunks_sent"] > 0
        assert p["loop_us_per_step_instant_env"] > 0  # measured (no timing is asserted)
        assert all(p[f"policy_call_us_{k}"] > 0 for k in (
            "paper_hot", "paper_cold", "width16_hot", "width16_cold"))
    assert not any(p["torch_imported"] for p in out["processes"].values())


@pytest.mark.slow
def test_transport_bench_quick(capsys):
    out = _run(capsys, "transport", "--publishers", "1,2", "--seconds", "1", "--capacity", "5000",
               "--port", str(_port()))
    assert {"transitions_per_s", "lost", "rejected", "by_publishers"} <= set(out)
    assert out["rejected"] == 0 and out["replay_bytes"] == out["replay_bytes_expected"]


@pytest.mark.slow
def test_params_bench_quick(capsys):
    out = _run(capsys, "params", "--actors", "2", "--count", "3", "--period", "0.1",
               "--port", str(_port()))
    assert {"publish_ms", "latency_ms_p50", "latency_ms_p99", "missed"} <= set(out)


@pytest.mark.slow
def test_e2e_bench_quick(capsys):
    out = _run(capsys, "e2e", "--seconds", "3", "--warmup-updates", "1", "--port", str(_port()),
               "--metrics-port", str(_port()), "--up-arg=--learner-arg=--warmup-steps=50",
               "--up-arg=--learner-arg=--batch-per-task=16")
    assert {"busy_fraction", "updates_per_s", "env_steps_per_s", "update_to_data_ratio",
            "update_to_data_ratio_window"} <= set(out)


def test_loop_bench_quick(capsys):
    out = _run(capsys, "loop", "--hidden", "16", "--depth", "1", "--batch-per-task", "8",
               "--updates", "6", "--param-period", "2", "--rows", "64", "--threads", "1")
    assert out["updates"] == 6 and not out["compiled"]
    assert {"step_ms", "update_ms", "outside_ms", "outside_share", "check_ms",
            "check_isfinite_ms", "check_speedup", "check_whole_ms", "keep_ms"} <= set(out)
    assert 0 < out["update_ms"] < out["step_ms"]


def test_checkpoint_bench_quick(capsys):
    out = _run(capsys, "checkpoint", "--capacity", "2000")
    assert {"replay_mb", "save_peak_mb", "save_s", "load_s", "save_peak_mb_pickled",
            "save_peak_ratio", "load_anon_mb", "load_anon_mb_read", "load_s_read"} <= set(out)
    assert out["restored_equal"] and set(out["ways"]) == {"streamed", "pickled"}


def test_pacing_bench_quick(capsys):
    out = _run(capsys, "pacing", "--seconds", "3", "--cases", "50:100,1000:100")
    assert set(out["updates_per_s"]) == {"chunk50_lead100", "chunk1000_lead100"}
    assert set(out["updates_per_s_time_rule"]) == set(out["updates_per_s"])
    assert all(v > 0 for v in out["updates_per_s"].values())
    # with acks a chunk is freed once counted: faster than the time rule at the defaults
    assert out["updates_per_s"]["chunk50_lead100"] > 2 * out["updates_per_s_time_rule"]["chunk50_lead100"]


@pytest.mark.parametrize("argv, needle", [
    (["learner", "--suite", "MT99"], "--suite"), (["learner", "--seconds", "-1"], "> 0"),
    (["learner", "--seconds", "nan"], "> 0"), (["learner", "--method", "nope"], "--method"),
    (["learner", "--batch-per-task", "0"], ">= 1"), (["loop", "--suite", "MT10,MT50"], "--suite"),
    (["loop", "--updates", "0"], ">= 1"), (["actor", "--tasks", "1,1"], "distinct"),
    (["actor", "--tasks", "0"], ">= 1"), (["actor", "--chunk-size", "10001"], "10000"),
    (["transport", "--publishers", "x"], "not a number"), (["params", "--port", "0"], ">= 1"),
    (["e2e", "--metrics-port", "65536"], "[1, 65535]"), (["checkpoint", "--suite", "MT5"], "--suite"),
    (["pacing", "--cases", "50"], "chunk:lead"), (["pacing", "--latency", "-0.1"], ">= 0"),
])
def test_a_bench_refuses_a_bad_option_with_a_usage_error(argv, needle, capsys):
    """Every bench checks its options up front: exit 2 and one line naming the option, not a
    traceback from deep in the bench (a KeyError for an unknown suite, a hang for 0 rows)."""
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert f"mintrl bench {argv[0]}: error:" in err and needle in err, err


@pytest.mark.parametrize("argv, needle", [
    (["--sac-hidden", "-1"], "hidden must be >= 1"), (["--suite", "MT99"], "unknown suite"),
    (["--suite", "custom", "--tasks", "nosuch-v3"], "nosuch-v3"), (["--eval-every", "0"], "eval_every"),
    (["--suite", "push"], "goal-conditioned"), (["--updates-per-step", "inf"], "updates_per_step"),
])
def test_mintrl_train_refuses_bad_settings_before_it_builds_anything(argv, needle, capsys):
    from mintrl.cli import main as mintrl

    with pytest.raises(SystemExit) as info:
        mintrl(["train", *argv])
    assert info.value.code == 2 and needle in capsys.readouterr().err
