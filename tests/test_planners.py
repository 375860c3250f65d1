"""Planners: legal hops, episodes that finish, reproducibility, batched == looped."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dare_jax.env import env as E
from dare_jax.evaluation.harness import episode_keys
from dare_jax.graph import lattice
from dare_jax.planners import available, get_planner
from dare_jax.planners.rollout import rollout
from tests.helpers import TINY, tiny_maps

PLANNERS = ["nearest", "utility", "nbvp", "tare"]


def test_registry():
    assert set(PLANNERS) <= set(available())


@pytest.mark.parametrize("name", PLANNERS)
def test_planner_explores_tiny_maps(name):
    free, start = tiny_maps(4)
    planner = get_planner(name, TINY)
    keys = episode_keys(0, 4)
    st, tr = rollout(planner, keys, jnp.asarray(free), jnp.asarray(start), TINY, TINY.max_steps, True)
    assert bool(st.done.all()), f"{name} did not finish: steps {st.steps}"
    assert int(st.refused.sum()) == 0 and bool(tr.accepted.all())
    assert not bool(st.overflow.any())
    # every recorded hop is along an edge of the graph the robot saw: distances add up
    lengths = lattice.edge_lengths(TINY)
    assert (np.asarray(st.distance) <= np.asarray(st.steps) * lengths.max() + 1e-3).all()
    assert (np.asarray(st.distance) >= np.asarray(st.steps) * lengths[lengths > 0].min() - 1e-3).all()
    # the plan starts with the hop taken
    plan0 = np.asarray(tr.plan)[0]
    node0 = np.asarray(tr.node)[0]
    assert ((plan0[:, 0] == node0) | (plan0[:, 0] < 0)).all()
    # same keys, same result
    st2, _ = rollout(planner, keys, jnp.asarray(free), jnp.asarray(start), TINY, TINY.max_steps, True)
    np.testing.assert_array_equal(np.asarray(st.distance), np.asarray(st2.distance))


@pytest.mark.parametrize("name", ["nearest", "nbvp"])
def test_an_episode_is_independent_of_its_batch(name):
    """An episode's result depends on its map, start and key alone, not on the episodes
    beside it or on its slot: the batch reversed, and one episode in every slot, give the
    same distances and steps. (The batch shape of test_planner_explores_tiny_maps: its
    compiled rollout runs again.)"""
    free, start = tiny_maps(4)
    planner = get_planner(name, TINY)
    keys = episode_keys(0, 4)
    batch, _ = rollout(planner, keys, jnp.asarray(free), jnp.asarray(start), TINY, TINY.max_steps, True)
    dist, steps = np.asarray(batch.distance), np.asarray(batch.steps)
    for order in ([3, 2, 1, 0], [2] * 4):
        got, _ = rollout(planner, keys[np.array(order)], jnp.asarray(free[order]), jnp.asarray(start[order]), TINY,
                         TINY.max_steps, True)
        np.testing.assert_allclose(np.asarray(got.distance), dist[order], atol=1e-4)
        np.testing.assert_array_equal(np.asarray(got.steps), steps[order])


def test_stream_refills_slots_and_gives_each_episode_its_rollout():
    """``stream``: seven episodes through three slots (a slot takes the next episode as its
    own ends) give each episode what the batched rollout gives it; a step cap ends episodes
    at exactly that many steps."""
    from dare_jax.planners.rollout import stream

    free, start = tiny_maps(4)
    planner = get_planner("nearest", TINY)
    keys = episode_keys(0, 4)
    batch, tr = rollout(planner, keys, jnp.asarray(free), jnp.asarray(start), TINY, TINY.max_steps, True)
    which = np.array([0, 1, 2, 3, 2, 0, 1])  # the batch's episodes, some twice

    def setup(pos):
        e = which[pos]
        return keys[e], jnp.asarray(free[e]), jnp.asarray(start[e])

    for cap in (TINY.max_steps, 10):
        got = list(stream(planner, setup, len(which), TINY, cap, batch=3, chunk=8))
        assert sorted(i for i, _, _ in got) == list(range(len(which)))
        for i, final, trace in got:
            e = which[i]
            t = min(int(batch.steps[e]), cap)
            assert int(final["steps"]) == t and bool(final["done"]) == (t == int(batch.steps[e]))
            if t == int(batch.steps[e]):
                assert float(final["distance"]) == float(batch.distance[e])
            assert trace.node.shape[0] >= t and (cap > t or trace.node.shape[0] == cap)
            np.testing.assert_array_equal(trace.node[:t], np.asarray(tr.node)[:t, e])
            np.testing.assert_array_equal(trace.plan[:t], np.asarray(tr.plan)[:t, e])
            assert set(trace.graph) >= {"valid", "action"} and trace.graph["action"].shape[0] == trace.node.shape[0]


def test_nearest_goes_to_nearest_utility_node():
    free, start = tiny_maps(1)
    st = jax.jit(E.reset, static_argnums=3)(jax.random.PRNGKey(0), jnp.asarray(free[0]), jnp.asarray(start[0]), TINY)
    hop, _, plan = jax.jit(get_planner("nearest", TINY).act)((), st)
    g = jax.tree_util.tree_map(np.asarray, st.graph)
    target = plan[plan >= 0][-1]
    d = np.where((g.utility > 0) & (g.dist < 1e8), g.dist, np.inf)
    assert g.dist[target] == pytest.approx(d.min())
    assert g.edges[g.robot][list(lattice.neighbour_table(TINY)[0][g.robot]).index(int(hop))]


def test_takeover_switches_planner_at_the_drawn_step():
    """DAgger takeover: the first planner's hops up to the switch step, the second's after;
    ``switch_steps`` recomputes each episode's switch from the rollout keys."""
    from dare_jax.planners.takeover import make_takeover, switch_steps

    free, start = tiny_maps(4)
    keys = episode_keys(3, 4)
    f, s = jnp.asarray(free), jnp.asarray(start)
    nearest, utility = get_planner("nearest", TINY), get_planner("utility", TINY)
    both = make_takeover(nearest, utility, 6)
    st, tr = rollout(both, keys, f, s, TINY, TINY.max_steps, True)
    _, tr_n = rollout(nearest, keys, f, s, TINY, TINY.max_steps, True)
    assert bool(st.done.all()) and bool(tr.accepted.all())
    sw = np.asarray(switch_steps(keys, 6))
    assert ((sw >= 1) & (sw <= 6)).all() and len(set(sw.tolist())) > 1
    node, node_n = np.asarray(tr.node), np.asarray(tr_n.node)
    for j in range(4):
        assert (node[:sw[j], j] == node_n[:sw[j], j]).all()
    # and after the switch the second planner drives: the paths part somewhere
    diverged = [j for j in range(4) if not (node[:, j] == node_n[:, j]).all()]
    assert diverged, "utility never chose differently from nearest after the switch"
    with pytest.raises(Exception, match="takeover step cap"):
        make_takeover(nearest, utility, 0)


def test_nbvp_discounts_gain_with_the_reference_lambda():
    """NBVP's default gain discount is the reference implementation's 0.25 / m, the setting a
    measured sweep chose (docs/experiments/nbvp-settings.md); others stay available."""
    import inspect

    from dare_jax.planners.nbvp import make_nbvp

    assert inspect.signature(make_nbvp).parameters["lam"].default == 0.25
    assert "lambda=0.25/m" in get_planner("nbvp", TINY).description
    assert "lambda=0.1/m" in get_planner("nbvp", TINY, lam=0.1).description
