"""The benchmark functions run and report what they claim (tiny worlds; no timing asserted)."""

import pytest

from dare_jax.evaluation.bench import bench_env, bench_planners, bench_stream
from tests.helpers import TINY, experiment


@pytest.mark.slow  # two compiles of the env step, ~45 s
def test_bench_env_reports_every_batch_size():
    res = bench_env(batch_sizes=(1, 2), steps=2, maps="generated:2:0", cfg=TINY, warmup=2, repeats=2)
    assert [r["batch"] for r in res["results"]] == [1, 2]
    for r in res["results"]:
        assert r["env_steps_per_s"] > 0 and r["state_bytes_per_env"] > TINY.map_h * TINY.map_w
        assert len(r["runs_env_steps_per_s"]) == 2 and r["env_steps_per_s"] == max(r["runs_env_steps_per_s"])
        assert r["compile_s"] > 0 and r["run_s"] > 0
        assert r["state_bytes_total"] >= r["batch"] * r["state_bytes_per_env"]
        assert r["step_temp_bytes"] is None or r["step_temp_bytes"] >= 0


@pytest.mark.slow  # a benchmark run, ~55 s
def test_bench_planners_runs_whole_episodes():
    res = bench_planners(planners=("nearest",), batch=2, maps="generated:2:0", max_steps=6, cfg=TINY)
    (row,) = res["results"]
    assert row["planner"] == "nearest" and row["episodes_per_s"] > 0
    assert 0 < row["mean_steps"] <= 6
    assert res["graph_step_only"]["env_steps_per_s"] > 0


@pytest.mark.slow  # a stream and a rollout compiled, ~60 s
def test_bench_stream_times_the_same_episodes_both_ways():
    res = bench_stream("nearest", batch=2, episodes=5, maps="generated:3:0", max_steps=8, cfg=TINY)
    assert res["episodes"] == 5 and 0 < res["mean_steps"] <= 8  # the same step total both ways, or it raises
    for way in ("streamed", "batched"):
        assert res[way]["wall_s"] > 0 and res[way]["episodes_per_hour"] > 0
    b, st = res["batched"]["wall_s"], res["streamed"]["wall_s"]  # rounded to 10 ms
    assert (b - 0.005) / (st + 0.005) <= res["speedup"] <= (b + 0.005) / max(st - 0.005, 1e-9)
    # no more episodes than slots: the warm-up's extra episode is one of the timed ones again
    res = bench_stream("nearest", batch=2, episodes=2, maps="generated:3:0", max_steps=8, cfg=TINY)
    assert res["episodes"] == 2 and 0 < res["mean_steps"] <= 8


@pytest.mark.slow  # three compiles of a whole RL iteration: ~2 min on 2 cores
def test_bench_rl_times_packed_lattice_and_collection():
    from dare_jax.rl.bench import bench_rl

    res = bench_rl("test", n_envs=(2,), iters=1, pre_iters=2)
    rows = res["results"]
    assert [(r["updates"] > 0, r["pack_rows"] > 0) for r in rows] == [(True, True), (True, False), (False, True)]
    for r in rows:
        assert r["env_steps_per_s"] > 0 and r["replay_nodes_per_graph"] > 1


@pytest.mark.slow  # the full-size env step compiled, ~40 s
def test_bench_onboard_times_the_planner_beside_its_teacher(tmp_path):
    from dare_jax.core.errors import DareError
    from dare_jax.evaluation.onboard_bench import bench_onboard

    res = bench_onboard(config="cpu", map="generated:1:0", warm_steps=2, calls=2)
    assert res["size"] == "cpu" and res["ddim_steps"] == 1 and res["teacher"]["ddim_steps"] == 10
    for side in (res, res["teacher"]):
        ms = side["ms_per_call"]
        assert min(ms.values()) > 0 and ms["total"] >= ms["graph"] + ms["encoder"]
    assert res["speedup_vs_teacher"] == round(res["teacher"]["ms_per_call"]["total"] / res["ms_per_call"]["total"], 2)
    assert res["target_ms"] == 4.0 and res["within_target"] == (res["ms_per_call"]["total"] <= 4.0)
    # fresh weights: a student with a quarter of the preset's noise-model layers and half of its
    # encoder layers (as the shipped one), against the full preset at 10 steps
    assert res["noise_layers"] == 1 and res["teacher"]["noise_layers"] == 4
    assert res["encoder_layers"] == 2 and res["teacher"]["encoder_layers"] == 4

    full = bench_onboard(config="cpu", map="generated:1:0", warm_steps=2, calls=2, noise_layers=4, encoder_layers=4)
    assert full["size"] == "cpu" and full["noise_layers"] == 4 and full["ddim_steps"] == 1
    assert full["encoder_layers"] == 4 and full["teacher"]["encoder_layers"] == 4
    assert full["teacher"]["noise_layers"] == 4 and full["teacher"]["ddim_steps"] == 10
    assert full["params"] > res["params"]
    for flag in ("noise_layers", "encoder_layers"):
        with pytest.raises(DareError, match="--" + flag.replace("_", "-")):
            bench_onboard(weights=str(tmp_path / "w.npz"), **{flag: 2})


@pytest.mark.slow  # two worker processes, each compiling the expert: ~50 s
def test_bench_expert_workers_run_their_shares_side_by_side():
    """Two single-threaded worker processes: each compiles, then both run their share of the
    episodes together; the rate is all episodes over the slower worker's time."""
    from dare_jax.core.errors import DareError
    from dare_jax.evaluation.bench import bench_expert_workers

    res = bench_expert_workers(2, batch=1, episodes=3, maps="generated:2:0", max_steps=5, cfg=TINY)
    assert res["workers"] == 2 and [w["episodes"] for w in res["per_worker"]] in ([1, 2], [2, 1])
    assert 0 < res["mean_steps"] <= 5 and res["wall_s"] == max(w["wall_s"] for w in res["per_worker"])
    assert res["episodes_per_hour"] > 0
    with pytest.raises(DareError, match="--workers must be between 1 and --episodes"):
        bench_expert_workers(4, episodes=3, cfg=TINY)


@pytest.mark.slow  # one compile of the test preset's train step, ~20 s
def test_profile_train_accounts_for_the_traced_step():
    mod = experiment("profile_train")
    res = mod.profile("test", batch=2, steps=1, diffusion_batch=2, top=5)
    assert res["s_per_step"] > 0 and res["traced_ms_per_step"] > 0 and len(res["ops"]) == 5
    # every traced operation is counted in exactly one part, forward or backward
    assert sum(res["parts_ms"].values()) == pytest.approx(res["traced_ms_per_step"], abs=0.1 * len(res["parts_ms"]))
    assert {"encoder attention / fwd", "encoder attention / bwd", "noise model / fwd"} <= set(res["parts_ms"])
    assert all(p.endswith((" / fwd", " / bwd")) for p in res["parts_ms"])
    assert [r["ms"] for r in res["ops"]] == sorted((r["ms"] for r in res["ops"]), reverse=True)
    assert mod.part_of("jit(f)/transpose(jvp(DarePolicy.encode))/encoder/layer0/attn/dot_general") == \
        "encoder attention / bwd"
