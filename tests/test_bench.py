"""The benchmark functions run and report what they claim (tiny worlds; no timing asserted)."""

from dare_jax.bench import bench_env, bench_planners
from tests.helpers import TINY


def test_bench_env_reports_every_batch_size():
    res = bench_env(batch_sizes=(1, 2), steps=2, maps="generated:2:0", cfg=TINY, warmup=2)
    assert [r["batch"] for r in res["results"]] == [1, 2]
    for r in res["results"]:
        assert r["env_steps_per_s"] > 0 and r["state_bytes_per_env"] > TINY.map_h * TINY.map_w


def test_bench_planners_runs_whole_episodes():
    res = bench_planners(planners=("nearest",), batch=2, maps="generated:2:0", max_steps=6, cfg=TINY)
    (row,) = res["results"]
    assert row["planner"] == "nearest" and row["episodes_per_s"] > 0
    assert 0 < row["mean_steps"] <= 6
    assert res["graph_step_only"]["env_steps_per_s"] > 0
