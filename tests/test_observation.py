"""The DARE observation and its conversion to the authors' 360-padded layout."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dare_jax.env import env as E
from dare_jax.graph import lattice
from dare_jax.graph.observation import AUTHORS_PAD, observe, to_authors_layout
from dare_jax.planners import get_planner
from tests.helpers import TINY, tiny_maps


@functools.lru_cache(maxsize=None)
def _state_after(n_steps=6):
    """The state after ``n_steps`` hops of Nearest (jitted: an eager env step dispatches every op)."""
    free, start = tiny_maps(1)
    reset = jax.jit(functools.partial(E.reset, cfg=TINY))
    nearest = get_planner("nearest", TINY)
    step = jax.jit(lambda st: E.step(st, nearest.act((), st)[0], TINY)[0])
    st = reset(jax.random.PRNGKey(0), jnp.asarray(free[0]), jnp.asarray(start[0]))
    for _ in range(n_steps):
        st = step(st)
    return st


def test_features_follow_the_spec():
    st = _state_after()
    obs = jax.tree_util.tree_map(np.asarray, observe(st.graph, TINY))
    g = jax.tree_util.tree_map(np.asarray, st.graph)
    v = g.valid
    rel = (g.cells - g.cells[g.robot]) * TINY.cell_size / 192.0
    np.testing.assert_allclose(obs.node_features[v, :2], rel[v], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(obs.node_features[v, 2], g.utility[v] / 39.0, rtol=1e-6)
    np.testing.assert_array_equal(obs.node_features[v, 3], g.guidepost[v].astype(np.float32))
    occ = np.zeros(TINY.n_nodes)
    occ[g.robot] = -1
    np.testing.assert_array_equal(obs.node_features[:, 4], np.where(v, occ, 0))
    assert (obs.node_features[~v] == 0).all()
    np.testing.assert_array_equal(obs.robot_nbr, lattice.neighbour_table(TINY)[0][g.robot])


def test_authors_layout_round_trip():
    st = _state_after()
    obs = observe(st.graph, TINY)
    a = jax.tree_util.tree_map(np.asarray, jax.jit(to_authors_layout)(obs))
    o = jax.tree_util.tree_map(np.asarray, obs)
    slots = np.nonzero(o.node_mask)[0]
    n = len(slots)
    assert a["node_inputs"].shape == (AUTHORS_PAD, 5) and a["edge_mask"].shape == (AUTHORS_PAD, AUTHORS_PAD)
    assert not a["overflow"]
    np.testing.assert_array_equal(a["node_inputs"][:n], o.node_features[slots])
    assert (a["node_inputs"][n:] == 0).all()
    np.testing.assert_array_equal(a["node_padding_mask"][0], np.arange(AUTHORS_PAD) >= n)
    compact = {s: i for i, s in enumerate(slots)}
    want = np.ones((AUTHORS_PAD, AUTHORS_PAD), np.int32)
    for s in slots:
        for k in np.nonzero(o.edge_mask[s])[0]:
            want[compact[s], compact[o.nbr[s, k]]] = 0
    np.testing.assert_array_equal(a["edge_mask"], want)
    assert slots[a["current_index"]] == int(o.robot)
    ne = int((~a["edge_padding_mask"][0]).sum())
    got = sorted(slots[a["current_edge"][:ne, 0]].tolist())
    assert got == sorted(o.robot_nbr[o.robot_edge].tolist())
    assert int(o.robot) in got  # the self edge


def test_record_and_both_feature_backends():
    """The compact record keeps what the features need: its JAX features (eager and jit)
    and the NumPy ones of core.features give observe's node features bit for bit."""
    from dare_jax.core.features import lattice_node_features
    from dare_jax.graph import record as R

    st = _state_after()
    obs = observe(st.graph, TINY)
    rec = R.record(st.graph)
    assert tuple(rec) == R.NAMES
    empty = R.empty(TINY, (3,))
    for name, dtype, axes in R.FIELDS:
        assert rec[name].dtype == dtype and rec[name].shape == R.field_shape(axes, TINY), name
        assert empty[name].dtype == dtype and empty[name].shape == (3,) + R.field_shape(axes, TINY), name
    want = np.asarray(obs.node_features)
    np.testing.assert_array_equal(np.asarray(R.features(rec, TINY)), want)
    np.testing.assert_array_equal(np.asarray(jax.jit(R.features, static_argnums=1)(rec, TINY)), want)
    np.testing.assert_array_equal(np.asarray(jax.jit(observe, static_argnums=1)(st.graph, TINY).node_features), want)
    r = jax.tree_util.tree_map(np.asarray, rec)
    np.testing.assert_array_equal(lattice_node_features(r["valid"], r["utility"], r["guidepost"], r["robot"], TINY),
                                  want)
