"""Paired statistics and the evaluation harness outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from dare_jax.core.config import EnvConfig
from dare_jax.core.errors import DareError
from dare_jax.evaluation.harness import evaluate
from dare_jax.evaluation.stats import (
    gap,
    paired_comparison,
    path_anatomy,
    seed_averaged_comparison,
)
from tests.helpers import experiment


def test_paired_comparison_against_hand_computation():
    a = np.array([500.0, 520, 610, 480, 555])
    b = np.array([510.0, 530, 600, 500, 560])
    r = paired_comparison(a, b)
    diff = a - b
    t = diff.mean() / (diff.std(ddof=1) / np.sqrt(len(diff)))
    assert r["t"] == pytest.approx(t)
    assert r["p_value"] == pytest.approx(stats.t.cdf(t, df=len(diff) - 1))
    assert r["win_rate"] == pytest.approx(0.8)
    assert gap(563.0, 499.0) == pytest.approx(0.12826, abs=1e-4)
    with pytest.raises(ValueError):
        paired_comparison(a, b[:3])


def test_seed_averaged_comparison():
    """Per-map means over seeds, then the paired test; seed means reported row by row."""
    rng = np.random.default_rng(0)
    base = rng.normal(600, 90, 50)
    a = base - 10 + rng.normal(0, 20, (3, 50))  # A is 10 m shorter, three noisy seeds
    b = base + rng.normal(0, 20, (2, 50))
    r = seed_averaged_comparison(a, b)
    d = a.mean(0) - b.mean(0)
    assert r["mean_diff_m"] == pytest.approx(d.mean()) and r["se_m"] == pytest.approx(d.std(ddof=1) / np.sqrt(50))
    assert r["p_value"] == pytest.approx(stats.ttest_rel(a.mean(0), b.mean(0), alternative="less").pvalue)
    assert r["p_value"] < 0.01 and (r["seeds_a"], r["seeds_b"]) == (3, 2)
    assert r["seed_means_a_m"] == pytest.approx(list(a.mean(1))) and r["mean_b_m"] == pytest.approx(b.mean())
    assert r["diff_quantiles_m"]["50%"] == pytest.approx(np.median(d))
    assert list(r["diff_quantiles_m"].values()) == sorted(r["diff_quantiles_m"].values())
    assert r["diff_quantiles_m"]["10%"] == pytest.approx(np.percentile(d, 10))
    assert seed_averaged_comparison(a[0], b[0])["p_value"] == pytest.approx(paired_comparison(a[0], b[0])["p_value"])
    with pytest.raises(ValueError, match="same >= 2 maps"):
        seed_averaged_comparison(a, b[:, :10])


def test_compare_seeds_script_pairs_results_and_names_a_bad_file(tmp_path, capsys):
    """experiments/compare_seeds.py: the seed-averaged comparison of two sides' results.json
    files, and one line naming the file when one is missing or not a results file."""
    mod = experiment("compare_seeds")

    def results(name, dist, planner="dare"):
        f = tmp_path / f"{name}.json"
        eps = [{"map": f"{i}.png", "distance_m": d} for i, d in enumerate(dist)]
        f.write_text(json.dumps({"planners": {planner: {"episodes": eps}}}))
        return str(f)

    a = [results("a0", [500, 510, 600]), results("a1", [502, 508, 590])]
    b = [results("b0", [520, 515, 610])]
    mod.main(["compare_seeds.py", *a, "--vs", *b])
    out = json.loads(capsys.readouterr().out)
    assert out["maps"] == 3 and out["seeds_a"] == 2 and out["mean_diff_m"] == pytest.approx(np.mean([501 - 520, 509 - 515, 595 - 610]))
    assert out["worst_maps_m"] == {"1.png": -6.0, "2.png": -15.0, "0.png": -19.0}  # A's longest against B first
    mod.main(["compare_seeds.py", *a, "--worst", "1", "--vs", *b])
    assert json.loads(capsys.readouterr().out)["worst_maps_m"] == {"1.png": -6.0}
    with pytest.raises(SystemExit, match="--worst takes a number"):
        mod.main(["compare_seeds.py", *a, "--worst", "x", "--vs", *b])
    # another planner on side B (DARE against TARE Local)
    t = [results("t0", [490, 530, 600], "tare")]
    mod.main(["compare_seeds.py", *a, "--vs-planner", "tare", "--vs", *t])
    out = json.loads(capsys.readouterr().out)
    assert out["vs_planner"] == "tare" and out["mean_diff_m"] == pytest.approx(np.mean([501 - 490, 509 - 530, 595 - 600]))
    with pytest.raises(SystemExit, match="no planner 'tare'"):
        mod.main(["compare_seeds.py", *a, "--vs-planner", "tare", "--vs", *b])
    (tmp_path / "bad.json").write_text("{")
    for bad, says in ((str(tmp_path / "none.json"), "cannot read it"), (str(tmp_path / "bad.json"), "not JSON")):
        with pytest.raises(SystemExit, match=says):
            mod.main(["compare_seeds.py", bad, "--vs", *b])


def test_path_anatomy_splits_new_and_revisit_hops():
    # 5-wide lattice, 4 m spacing: 0 -> 1 -> 2 (new), back to 1 (revisit, A-B-A reversal),
    # a repeated slot (no hop), 1 -> 6 (new), 6 -> 0 (diagonal revisit, not a reversal)
    r = path_anatomy([0, 1, 2, 1, 1, 6, 0], lattice_w=5, node_resolution=4.0)
    assert (r["new_hops"], r["revisit_hops"], r["reversals"]) == (3, 2, 1)
    assert r["new_m"] == pytest.approx(12.0)
    assert r["revisit_m"] == pytest.approx(4.0 + 4.0 * np.sqrt(2.0))
    assert r["distance_m"] == pytest.approx(r["new_m"] + r["revisit_m"])
    assert path_anatomy([7], 5, 4.0)["distance_m"] == 0.0
    with pytest.raises(ValueError, match="start slot"):
        path_anatomy([], 5, 4.0)


def test_results_name_the_weights_a_learned_planner_ran(tmp_path):
    """A learned planner's options in results.json name its weight file, the shipped one when
    none was given, and that file's SHA-256; a weight-free planner's hold only what was given."""
    from dare_jax.core.shipped import shipped_weights
    from dare_jax.evaluation.harness import recorded_options
    from dare_jax.train.loop import file_sha256

    ran = recorded_options("dare", {"dare": {"weights": None, "votes": 3, "pick": None}})
    assert ran == {"votes": 3, "weights": str(shipped_weights("dare")),
                   "weights_sha256": file_sha256(shipped_weights("dare"))}
    w = tmp_path / "w.npz"
    w.write_bytes(b"one")
    other = recorded_options("ariadne", {"ariadne": {"weights": str(w)}})
    assert other["weights"] == str(w) and other["weights_sha256"] != ran["weights_sha256"]
    assert recorded_options("tare", {"dare": {"votes": 3}}) == {}


# The evaluation tests share one small world and map set, so the maps compile once for the file
# (a 6-step cap cannot finish an episode).
CFG6 = EnvConfig(map_h=100, map_w=100, max_steps=6, max_frontiers=96)
MAPS3 = "generated:3:0"


def test_evaluate_writes_outputs(tmp_path):
    cfg = CFG6
    res = evaluate(["nearest", "utility"], MAPS3, tmp_path, cfg, seed=0, gif=True, gif_limit=1)
    data = json.loads((tmp_path / "results.json").read_text())
    for name in ("nearest", "utility"):
        p = data["planners"][name]
        assert len(p["episodes"]) == 3 and {"map", "distance_m", "steps", "success"} <= set(p["episodes"][0])
        d = [e["distance_m"] for e in p["episodes"]]
        assert p["mean_m"] == pytest.approx(np.mean(d), abs=1e-3)
        assert p["description"] and p["options"] == {}  # what ran, for whoever reads the file later
        # a 6-step cap cannot finish: failures are counted, not dropped
        assert p["success_rate"] == 0.0 and all(e["steps"] == 6 for e in p["episodes"])
        assert p["capped"] == 3 and all(e["capped"] for e in p["episodes"])  # marked, not "distance to finish"
    table = (tmp_path / "table.md").read_text()
    assert "nearest" in table and "win rate" in table
    assert "(3 capped)" in table and "not the distance to finish" in table
    assert (tmp_path / "distances.png").stat().st_size > 1000
    assert (tmp_path / "gifs" / "nearest" / "gen0_0.gif").stat().st_size > 1000
    assert data["config"]["max_steps"] == 6 and res["config"]["n_maps"] == 3


def test_evaluate_resume_takes_the_planners_results_json_holds(tmp_path):
    """``resume``: a planner results.json holds for the same settings is taken from it (not run
    again), a new one runs, the file's other planners stay; other settings are refused."""
    cfg = CFG6
    evaluate(["nearest"], MAPS3, tmp_path, cfg, seed=0)
    path = tmp_path / "results.json"
    data = json.loads(path.read_text())
    data["planners"]["nearest"]["wall_s"] = -1.0  # a mark: a planner run again loses it
    path.write_text(json.dumps(data))
    res = evaluate(["utility", "nearest"], MAPS3, tmp_path, cfg, seed=0, resume=True)
    assert res["planners"]["nearest"]["wall_s"] == -1.0 and res["planners"]["utility"]["wall_s"] > 0
    assert json.loads(path.read_text())["planners"]["nearest"]["wall_s"] == -1.0
    res = evaluate(["utility"], MAPS3, tmp_path, cfg, seed=0, resume=True)
    assert set(res["planners"]) == {"nearest", "utility"}  # nothing written is lost
    assert evaluate(["nearest"], MAPS3, tmp_path, cfg, seed=0)["planners"]["nearest"]["wall_s"] > 0
    with pytest.raises(DareError, match=r"--resume: .*results.json was made with other settings \(seed\)"):
        evaluate(["nearest"], MAPS3, tmp_path, cfg, seed=1, resume=True)
    path.write_text("{ cut")
    with pytest.raises(DareError, match="is not a results file"):
        evaluate(["nearest"], MAPS3, tmp_path, cfg, seed=0, resume=True)


def test_gif_frames_say_what_they_show(tmp_path):
    """Each frame: a title (planner, map, step, metres so far, which add up to the episode's
    distance) above the map, a legend under it."""
    from PIL import Image

    from dare_jax.evaluation.harness import run_planner, start_nodes
    from dare_jax.evaluation.registry import get_planner
    from dare_jax.evaluation.viz import (
        LEGEND,
        episode_frames,
        frame_title,
        legend,
        path_distances,
        write_gif,
    )
    from dare_jax.maps.sources import resolve_maps

    cfg = CFG6
    names, free, start = resolve_maps(MAPS3, cfg)
    res, traces = run_planner(get_planner("nearest", cfg), free, start, cfg, seed=0, batch=3, record=True)
    nodes = np.concatenate([[start_nodes(start[:1], cfg)[0]], traces[0][0][:, 0]])
    dist = path_distances(nodes, cfg)
    assert dist[0] == 0 and dist[-1] == pytest.approx(res["distance_m"][0], abs=1e-3)
    plans = np.concatenate([traces[0][1][:, 0], np.full((1, traces[0][1].shape[2]), -1)])  # none at the end
    frames = episode_frames(free[0], start[0], nodes, plans, cfg, planner="nearest", map_name=names[0])
    assert len(frames) == len(nodes) and all(f.shape == frames[0].shape for f in frames)
    key = legend(2 * cfg.map_w)
    assert frames[0].shape[0] > 2 * cfg.map_h + key.shape[0] and frames[0].shape[1] == 2 * cfg.map_w
    np.testing.assert_array_equal(frames[-1][-key.shape[0]:], key)  # the legend under every frame
    for _, colour in LEGEND:  # every colour of the legend has its swatch
        assert (key.reshape(-1, 3) == colour).all(-1).any(), colour
    assert not np.array_equal(frames[0][:12], frames[-1][:12])  # the title changes with the step
    assert frame_title("nearest", names[0], 3, 6, 12.25) == f"nearest | {names[0]} | step 3/6 | 12.2 m"
    write_gif(tmp_path / "e.gif", frames)
    assert Image.open(tmp_path / "e.gif").n_frames == len(frames)
