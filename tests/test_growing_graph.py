"""dare-jax's rebuilt-every-step graph against the authors' growing graph (docs/semantics.md, "The informative graph").

dare-jax deviates on purpose from the authors' growing node dictionary (see
``dare_jax/graph/lattice.py``); these tests show that this does not change travel
distances by more than noise. ``tests/reference_growing.py`` implements the growing
rules (assumptions listed there) with the Nearest planner.

- fast: on one real map, the first 15 hops of both. They are identical as long as the
  growing graph equals the rebuilt one; they may only part at a step where the two
  graphs legitimately differ (stale utility of nodes outside the updating window, or an
  edge clear in one direction only), and then both runs must still be valid episodes.
- slow (``pytest -m slow``): Nearest on 20 real maps both ways; means within 3 % and a
  paired t-test that does not reject at p < 0.01.
"""

from __future__ import annotations

import math
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import reference as ref  # noqa: E402
import reference_growing as rg  # noqa: E402

from dare_jax.core.config import EnvConfig  # noqa: E402
from dare_jax.planners.rollout import rollout  # noqa: E402
from dare_jax.graph import lattice  # noqa: E402
from dare_jax.maps.io import load_maps  # noqa: E402
from dare_jax.planners import get_planner  # noqa: E402
from tests.helpers import experiment  # noqa: E402

FAST_STEPS = 15


def _hop_len(a: int, b: int, cfg: EnvConfig) -> float:
    ia, ja = divmod(int(a), cfg.lattice_w)
    ib, jb = divmod(int(b), cfg.lattice_w)
    return math.hypot(ib - ia, jb - ja) * cfg.node_resolution


def _lattice_neighbours(a: int, b: int, cfg: EnvConfig) -> bool:
    ia, ja = divmod(int(a), cfg.lattice_w)
    ib, jb = divmod(int(b), cfg.lattice_w)
    return max(abs(ia - ib), abs(ja - jb)) <= cfg.neighbour_radius


def _rebuild_hop(belief, start, robot, visited, cfg):
    """The hop of Nearest on the graph rebuilt from the belief (dare-jax's rule)."""
    g = ref.reference_graph(belief, start, robot, visited, cfg)
    if g["target"] is None:
        return robot, g
    return ref.reference_path(g["nodes"], g["edges"], g["dist"], g["target"], cfg)[1], g


def test_growing_and_rebuilt_graph_take_the_same_first_hops(dare_maps_dir):
    cfg = EnvConfig()
    names, free, start = load_maps(dare_maps_dir, cfg, limit=1)

    # dare-jax, recorded
    states, trace = rollout(get_planner("nearest", cfg), jax.random.split(jax.random.PRNGKey(0), 1),
                            jnp.asarray(free), jnp.asarray(start), cfg, FAST_STEPS, record=True)
    jax_nodes = np.asarray(trace.node[:, 0]).tolist()
    jax_done = np.asarray(trace.done[:, 0])
    assert np.asarray(trace.accepted).all(), "dare-jax Nearest proposed a non-edge hop"

    # growing reference, with the rebuilt graph of the same belief at every step
    rebuilt = []

    def on_step(env, rec):
        hop, g = _rebuild_hop(env.belief, start[0], env.robot, env.visited, cfg)
        same_graph = (g["utility"] == env.utility) and (g["edges"] == env.edge_pairs())
        # with the documented sensor the growing node set is every free lattice point
        assert set(env.nodes) == set(g["nodes"]), f"step {len(rebuilt)}: node sets differ"
        rebuilt.append(dict(hop=hop, same_graph=same_graph))
        if same_graph:
            assert hop == rec["hop"], f"step {len(rebuilt) - 1}: same graph, different hop"

    gr = rg.run_nearest_growing(free[0], start[0], cfg, FAST_STEPS, trace=True, on_step=on_step)
    gr_nodes = gr["nodes_path"][1:]
    n = min(len(gr_nodes), FAST_STEPS)
    assert n >= 3, "episode too short for this check"

    diverge = next((t for t in range(n) if gr_nodes[t] != jax_nodes[t]), None)
    if diverge is not None:
        # up to `diverge` both robots saw the same beliefs; dare-jax followed the rebuilt graph
        assert rebuilt[diverge]["hop"] == jax_nodes[diverge]
        assert not rebuilt[diverge]["same_graph"], (
            f"{names[0]}: hops differ at step {diverge} although the graphs agree")
    else:
        # map 1.png: the first hops are identical, as for the whole episode (checked by
        # the slow test through the distances)
        assert gr_nodes[:n] == jax_nodes[:n]

    # both runs are valid episodes: lattice-neighbour hops along edges, distances add up
    prev, d = gr["nodes_path"][0], 0.0
    for rec, node in zip(gr["trace"], gr_nodes):
        assert node == rec["robot"] or node in rec["adj"][rec["robot"]]
        d += _hop_len(prev, node, cfg)
        prev = node
    assert gr["distance_m"] == pytest.approx(d)
    assert gr["steps"] == len(gr_nodes)

    root = int(lattice.cell_to_node(jnp.asarray(start[0]), jnp.asarray(start[0]), cfg)[0])
    assert root == gr["nodes_path"][0]
    prev, d, steps = root, 0.0, 0
    for t, node in enumerate(jax_nodes):
        assert _lattice_neighbours(prev, node, cfg)
        if t == 0 or not jax_done[t - 1]:
            d += _hop_len(prev, node, cfg)
            steps += 1
        prev = node
    assert float(states.distance[0]) == pytest.approx(d, abs=1e-2)
    assert int(states.steps[0]) == steps


@pytest.mark.slow
def test_growing_graph_changes_nearest_distance_by_noise_only(dare_maps_dir):
    check = experiment("growing_graph_check")
    res = check.compare(dare_maps_dir, n=20, max_steps=256, log=None)
    assert res["n_maps"] >= 20
    rel = res["relative_diff_of_means"]
    msg = (f"dare-jax {res['dare_jax']['mean_distance_m']:.1f} m vs growing "
           f"{res['growing']['mean_distance_m']:.1f} m, mean diff {res['mean_diff_m']:.2f} m, "
           f"p = {res['ttest_rel_p']:.3g}")
    assert abs(rel) < 0.03, msg
    assert res["ttest_rel_p"] >= 0.01, msg
