"""ARiADNE (discrete SAC): observation, reward, replay, SAC update, masking, planner (training runs:
tests/test_rl_train.py)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dare_jax.env import env as E
from dare_jax.core.errors import DareError
from dare_jax.graph import lattice
from dare_jax.graph.observation import observe
from dare_jax.rl import replay as R
from dare_jax.rl.collect import collect_step, step_reward
from dare_jax.rl.config import rl_preset
from dare_jax.graph.record import features, record
from dare_jax.rl.networks import Encoder, PolicyNet, init_networks, net_inputs, policy_logp
from dare_jax.rl.sac import init_sac, make_update

RC = rl_preset("test")
CFG = RC.env_config()
_reset = jax.jit(jax.vmap(lambda k, f, s: E.reset(k, f, s, CFG)))
_step = jax.jit(lambda s, t: E.step(s, t, CFG))


def _leaves(tree):
    return [np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
            for x in jax.tree_util.tree_leaves(tree)]


@pytest.fixture(scope="module")
def pool():
    from dare_jax.maps.sources import resolve_maps

    _, free, start = resolve_maps(RC.maps, CFG)
    return jnp.asarray(free), jnp.asarray(start, jnp.int32)


@pytest.fixture(scope="module")
def stepped(pool):
    """Two environments after a reset and one hop each (along the first moving edge)."""
    free, start = pool
    st = _reset(jax.random.split(jax.random.key(0), 2), free[:2], start[:2])
    nbr = lattice.neighbour_table(CFG)[0]
    edges = np.asarray(st.graph.edges)[np.arange(2), np.asarray(st.node)]
    edges[:, lattice.self_slot(CFG)] = False
    targets = nbr[np.asarray(st.node), edges.argmax(1)]
    new, ok = jax.vmap(_step)(st, jnp.asarray(targets))
    assert bool(ok.all())
    return new


# one compiled collector for every test of the file (the map pool is an argument, not a constant)
_collect = jax.jit(lambda p, e, b, s, k, free, start: collect_step(RC, CFG, p, e, b, s, k, free, start))


@pytest.fixture(scope="module")
def transitions(pool):
    """(fresh SAC state, a fixed batch) from a replay filled by the real collector (3 calls)."""
    from dare_jax.rl.loop import init_state

    free, start = pool
    st = init_state(RC, CFG, 0, free, start)
    envs, buf, stats = st.envs, st.replay, st.stats
    for i in range(3):
        envs, buf, stats = _collect(st.sac.policy, envs, buf, stats, jax.random.key(i), free, start)
    return st.sac, R.sample(buf, jax.random.key(9), RC.batch_size)


# ---- observation and networks ------------------------------------------------------------------

def test_compact_features_equal_observe_and_encoder_is_dares(stepped):
    from dare_jax.model.encoder import GraphEncoder

    one = jax.tree_util.tree_map(lambda x: x[1], stepped)
    o = record(one.graph)
    np.testing.assert_array_equal(np.asarray(features(o, CFG)), np.asarray(observe(one.graph, CFG).node_features))
    # the RL encoder is DARE's GraphEncoder: same parameters, same robot feature
    mc = RC.model_config()
    g, _, _ = net_inputs(o, CFG, False)
    params = jax.jit(Encoder(mc).init)(jax.random.key(1), g)["params"]  # jitted: eager Flax dispatches every op
    h, r = jax.jit(Encoder(mc).apply)({"params": params}, g)
    want = jax.jit(GraphEncoder(mc).apply)({"params": params}, g)
    np.testing.assert_allclose(np.asarray(r), np.asarray(want), atol=1e-6)
    assert h.shape[0] == g.feats.shape[0]


def test_policy_masks_non_edges(stepped):
    mc = RC.model_config()
    obs = jax.vmap(record)(stepped.graph)
    pol, _ = init_networks(mc, CFG, jax.random.key(3), jax.tree_util.tree_map(lambda x: x[0], obs))
    logp_of = jax.jit(policy_logp, static_argnums=(0, 1, 2))  # eager Flax dispatches every op
    logp, mask = logp_of(mc, CFG, False, pol, obs)
    p = np.exp(np.asarray(logp))
    edges = np.asarray(stepped.graph.edges)[np.arange(2), np.asarray(stepped.node)]
    assert (edges.sum(1) >= 3).all()  # the test means something: a few edges besides the self edge
    want = edges.copy()
    want[:, lattice.self_slot(CFG)] = False
    np.testing.assert_array_equal(np.asarray(mask), want)
    assert (p[~want] == 0).all()  # non-edges (and staying) have probability exactly 0
    assert (p[want] > 0).all()
    np.testing.assert_allclose(p.sum(1), 1.0, rtol=1e-5)
    # allow_stay puts the self edge back
    _, mask2 = logp_of(mc, CFG, True, pol, obs)
    np.testing.assert_array_equal(np.asarray(mask2), edges)


def test_centred_pointer_ignores_a_common_shift_of_the_scores():
    """ARiADNE's 10 tanh clip saturates under a common shift of the scores (every logit at
    -10: a uniform policy with no gradient, what training fell into); centred scores are
    immune to it, and files from before the field keep the uncentred pointer."""
    from dare_jax.rl.config import RLConfig
    from dare_jax.rl.networks import pointer_logp

    score = jax.random.normal(jax.random.key(0), (3, 8))
    mask = jnp.asarray(np.arange(8)[None] < np.array([[8], [5], [2]]))
    for c in (-13.0, 20.0):
        np.testing.assert_allclose(np.asarray(pointer_logp(score + c, mask, True)),
                                   np.asarray(pointer_logp(score, mask, True)), atol=1e-5)
        flat = np.asarray(pointer_logp(score + c, mask, False))
        np.testing.assert_allclose(np.exp(flat)[np.asarray(mask)],
                                   np.repeat(1 / np.array([8, 5, 2]), [8, 5, 2]), atol=1e-4)
    g = jax.grad(lambda s: pointer_logp(s, mask, False)[:, 0].sum())(score - 13.0)
    assert float(jnp.abs(g).max()) < 1e-6  # saturated: nothing to learn from
    assert not RLConfig.from_dict({k: v for k, v in RC.to_dict().items() if k != "pointer_centre"}).pointer_centre
    assert all(rl_preset(n).pointer_centre for n in ("paper", "cpu", "test"))


def test_stacked_batch_equals_graph_by_graph(stepped):
    """policy_logp / twin_q encode the batch as one flat graph: the same numbers as each
    graph on its own under vmap."""
    from dare_jax.rl.networks import TwinQ, twin_q

    mc = RC.model_config()
    obs = jax.vmap(record)(stepped.graph)
    pol, qp = init_networks(mc, CFG, jax.random.key(3), jax.tree_util.tree_map(lambda x: x[0], obs))

    def one(o):
        g, nbr, mask = net_inputs(o, CFG, False)
        return PolicyNet(mc).apply({"params": pol}, g, nbr, mask), TwinQ(mc).apply({"params": qp}, g, nbr)

    want_p, (want_q1, want_q2) = jax.jit(jax.vmap(one))(obs)  # jitted: eager Flax dispatches every op
    logp, _ = jax.jit(policy_logp, static_argnums=(0, 1, 2))(mc, CFG, False, pol, obs)
    q1, q2 = jax.jit(twin_q, static_argnums=(0, 1))(mc, CFG, qp, obs)
    ok = np.asarray(want_p) > -1e8
    np.testing.assert_allclose(np.asarray(logp)[ok], np.asarray(want_p)[ok], atol=1e-5)
    for got, want in ((q1, want_q1), (q2, want_q2)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5)


@pytest.mark.slow  # ~2 min of compiles; test_stacked_batch_equals_graph_by_graph checks the batch layouts
def test_packed_batch_equals_lattice_layout(transitions):
    """pack_rows > 0: only the valid nodes become rows (JAX pack, equal to the NumPy ``pack``
    of DARE's training), with the same policy and Q values on every allowed action; a batch
    with more nodes than its capacity falls back to the lattice layout, same values again."""
    from dare_jax.model.graph_batch import pack, pack_lattice_batch
    from dare_jax.rl.networks import batch_capacity, twin_q

    sac, batch = transitions
    obs = batch["obs"]
    mc = RC.model_config()
    feats = jax.vmap(lambda o: features(o, CFG))(obs)
    edges = obs["edges"] & obs["valid"][..., None]
    counts = np.asarray(obs["valid"]).sum(1)
    cap = batch_capacity(len(counts), int(np.ceil(counts.mean() / 8)) * 8 + 8, CFG)
    assert counts.sum() <= cap
    g, nbr_rows, fits = jax.jit(lambda *a: pack_lattice_batch(*a, CFG, cap))(feats, obs["valid"], edges, obs["robot"])
    want = pack(np.asarray(feats), np.asarray(obs["valid"]), np.asarray(edges), np.asarray(obs["robot"]), CFG,
                capacity=cap)
    assert bool(fits)
    for k, v in want.items():
        np.testing.assert_array_equal(np.asarray(getattr(g, k)), v, err_msg=k)
    lat = lattice.neighbour_table(CFG)[0][np.asarray(obs["robot"])]
    rows = np.asarray(nbr_rows)
    real = rows < cap
    assert real.any() and (np.asarray(g.valid)[rows[real]]).all()
    np.testing.assert_array_equal(np.asarray(g.robot)[:, None].repeat(lat.shape[1], 1)[:, lattice.self_slot(CFG)],
                                  rows[:, lattice.self_slot(CFG)])

    small = int(np.ceil(counts.mean() / 8)) * 8 + 8  # fits; 1 row per graph does not
    for rows_per_graph, fit in ((small, True), (1, False)):
        assert bool(jax.jit(lambda o: pack_lattice_batch(
            jax.vmap(lambda x: features(x, CFG))(o), o["valid"], o["edges"] & o["valid"][..., None], o["robot"], CFG,
            batch_capacity(len(counts), rows_per_graph, CFG))[2])(obs)) == fit
        for allow_stay in (False, True):
            lp0, m0 = policy_logp(mc, CFG, allow_stay, sac.policy, obs)
            lp1, m1 = jax.jit(lambda o: policy_logp(mc, CFG, allow_stay, sac.policy, o, rows_per_graph))(obs)
            np.testing.assert_array_equal(np.asarray(m0), np.asarray(m1))
            ok = np.asarray(m0)
            np.testing.assert_allclose(np.asarray(lp1)[ok], np.asarray(lp0)[ok], atol=1e-5)
            assert (np.asarray(lp1)[~ok] < -1e8).all()
        q0 = twin_q(mc, CFG, sac.q, obs)
        q1 = jax.jit(lambda o: twin_q(mc, CFG, sac.q, o, rows_per_graph))(obs)
        ok = np.asarray(m0)
        for a, b in zip(q0, q1):
            np.testing.assert_allclose(np.asarray(b)[ok], np.asarray(a)[ok], atol=1e-5)


def test_ariadne_planner_never_has_a_hop_refused(pool, stepped):
    from dare_jax.planners.rollout import rollout
    from dare_jax.rl.planner import make_ariadne

    free, start = pool
    mc = RC.model_config()
    g, nbr, mask = net_inputs(record(jax.tree_util.tree_map(lambda x: x[0], stepped.graph)), CFG, False)
    params = PolicyNet(mc).init(jax.random.key(5), g, nbr, mask)["params"]
    pl = make_ariadne(mc, CFG).with_params(params)
    st, tr = rollout(pl, jax.random.split(jax.random.key(0), 4), free, start, CFG, 16, True)
    assert int(np.asarray(st.refused).sum()) == 0 and bool(np.asarray(tr.accepted).all())
    moved = np.asarray(st.steps)
    assert (moved > 0).all() and (np.asarray(st.distance) > 0).all()  # greedy, but it moves (staying is masked)


# ---- reward ----------------------------------------------------------------------------------

def _voxels(fr, start, v):
    cells, mask = np.asarray(fr.cells), np.asarray(fr.mask)
    return {tuple(((c - start) // v).tolist()) for c in cells[mask]}


def test_reward_by_hand_equals_the_collectors(pool):
    from dare_jax.rl.loop import init_state

    free, start = pool
    st = init_state(RC, CFG, 1, free, start)
    envs0 = st.envs
    _, buf, _ = _collect(st.sac.policy, envs0, st.replay, st.stats, jax.random.key(7), free, start)
    b = RC.n_envs
    assert int(buf.size) == b
    actions = np.asarray(buf.data["action"][:b])
    nbr = lattice.neighbour_table(CFG)[0]
    off = lattice.neighbour_offsets(CFG)
    observed_any = False
    rec = jax.jit(record)  # jitted: eager, each call dispatches every op
    reward = jax.jit(lambda o, n: step_reward(o, n, RC, CFG))
    for i in range(b):
        old = jax.tree_util.tree_map(lambda x: x[i], envs0)
        k = int(actions[i])
        new, ok = _step(old, jnp.int32(nbr[int(old.node), k]))  # the environment's own step
        assert bool(ok)
        hop = math.hypot(*(off[k] * CFG.node_resolution))
        s0 = np.asarray(old.start)
        gone = _voxels(old.graph.frontiers, s0, CFG.voxel_cells) - _voxels(new.graph.frontiers, s0, CFG.voxel_cells)
        observed_any |= len(gone) > 0
        bonus = RC.finish_bonus if (bool(new.done) and not bool(old.done)) else 0.0
        want = -hop / RC.hop_scale_m + len(gone) / RC.frontier_scale + bonus
        assert float(buf.data["reward"][i]) == pytest.approx(want, abs=1e-5)
        assert bool(buf.data["done"][i]) == bool(new.done)
        # the stored observations are the graphs before and after the hop
        for key, x in rec(old.graph).items():
            np.testing.assert_array_equal(np.asarray(buf.data["obs"][key][i]), np.asarray(x))
        for key, x in rec(new.graph).items():
            np.testing.assert_array_equal(np.asarray(buf.data["next_obs"][key][i]), np.asarray(x))
        # the completion bonus
        done_r = reward(old, new.replace(done=True)) - reward(old, new.replace(done=False))
        assert float(done_r) == pytest.approx(RC.finish_bonus)
    assert observed_any  # some hop observed frontiers, so that term was checked


# ---- replay ----------------------------------------------------------------------------------

def test_replay_ring_order_and_sampling_filled_slots_under_jit():
    buf = R.init({"x": jnp.int32(0), "y": jnp.zeros(2)}, 5)
    add = jax.jit(R.add)

    def batch(lo, n):
        x = jnp.arange(lo, lo + n, dtype=jnp.int32)
        return {"x": x, "y": jnp.stack([x, -x], 1).astype(jnp.float32)}

    buf = add(buf, batch(1, 3))
    assert int(buf.ptr) == 3 and int(buf.size) == 3
    samp = jax.jit(lambda b, k: R.sample(b, k, 500))
    xs = np.asarray(samp(buf, jax.random.key(0))["x"])
    assert set(xs.tolist()) == {1, 2, 3}  # only the filled slots, all of them
    buf = add(buf, batch(4, 3))  # wraps: 6 overwrites the oldest (slot 0)
    np.testing.assert_array_equal(np.asarray(buf.data["x"]), [6, 2, 3, 4, 5])
    np.testing.assert_array_equal(np.asarray(buf.data["y"][0]), [6, -6])
    assert int(buf.ptr) == 1 and int(buf.size) == 5
    buf = add(buf, batch(7, 5))
    np.testing.assert_array_equal(np.asarray(buf.data["x"]), [11, 7, 8, 9, 10])
    assert int(buf.ptr) == 1 and int(buf.size) == 5
    xs = np.asarray(samp(buf, jax.random.key(1))["x"])
    assert set(xs.tolist()) == {7, 8, 9, 10, 11}
    with pytest.raises(DareError, match="does not fit"):
        R.add(buf, batch(0, 6))


# ---- SAC update -------------------------------------------------------------------------------

# Each RL config is its own compile of the update, so the update tests share two configs:
# targets copied every 3 updates with a target entropy above the largest possible one (alpha
# rises), and targets never copied with target entropy 0 (alpha falls; the Q loss on a fixed
# batch has a fixed target to fall toward).
RC_COPY3_HOT = dataclasses.replace(RC, target_every=3, target_entropy_scale=2.0)
RC_FIXED_COLD = dataclasses.replace(RC, target_every=10_000, target_entropy_scale=0.0)


@pytest.mark.slow  # many SAC update compiles, ~1.5 min
def test_target_copy_exactly_every_target_every_updates(transitions):
    sac, batch = transitions
    upd = make_update(RC_COPY3_HOT, CFG)
    prev_target = _leaves(sac.q_target)
    for n in range(1, 8):
        sac, _ = upd(sac, batch)
        assert int(sac.updates) == n
        tgt, q = _leaves(sac.q_target), _leaves(sac.q)
        if n % 3 == 0:
            assert all(np.array_equal(a, b) for a, b in zip(tgt, q)), n
        else:
            assert all(np.array_equal(a, b) for a, b in zip(tgt, prev_target)), n
            assert not all(np.array_equal(a, b) for a, b in zip(tgt, q)), n
        prev_target = tgt
    # never copied at all when target_every exceeds the updates
    sac, _ = transitions
    for _ in range(4):
        sac, _ = make_update(RC_FIXED_COLD, CFG)(sac, batch)
    assert all(np.array_equal(a, b) for a, b in zip(_leaves(sac.q_target), _leaves(transitions[0].q_target)))


@pytest.mark.slow  # four compiles of the SAC update, ~3 min
def test_update_is_the_same_on_every_node_layout(transitions):
    """The SAC update picks its layout once (smallest packed one that holds obs and
    next_obs, else the lattice): every choice gives the lattice layout's update."""
    from dare_jax.rl.networks import lattice_rows, layout_index, pack_layouts

    sac, batch = transitions
    both = [batch["obs"], batch["next_obs"]]
    need = max(int(np.asarray(o["valid"]).sum()) for o in both)
    b = RC.batch_size
    # a first layout too small for the batch, its double big enough
    rows = next(r for r in range(1, 64) if layout_index(both, CFG, pack_layouts(r, 2, CFG)) == 1)
    assert need > b * rows
    # (pack_rows, pack_levels, expected layout index); the lattice reference is pack_rows 0
    cases = {"first layout": (need, 1, 0), "second layout": (rows, 2, 1), "fallback": (rows, 1, 1)}
    want_sac, want_m = make_update(dataclasses.replace(RC, pack_rows=0), CFG)(sac, batch)
    assert float(want_m["rows_per_graph"]) == lattice_rows(CFG)  # the lattice layout ran
    # the update sees the config's layouts only: pack_rows 0 has none, whatever pack_levels says
    assert pack_layouts(0, 1, CFG) == pack_layouts(0, RC.pack_levels, CFG) == ()
    for name, (r, lev, idx) in cases.items():
        rc = dataclasses.replace(RC, pack_rows=r, pack_levels=lev)
        assert int(layout_index(both, CFG, pack_layouts(r, lev, CFG))) == idx, name
        got_sac, got_m = make_update(rc, CFG)(sac, batch)
        lay = pack_layouts(r, lev, CFG)
        want_rows = lattice_rows(CFG) if idx == len(lay) else lay[idx]
        assert float(got_m["rows_per_graph"]) == want_rows, name  # logged: the layout that ran
        for k in set(want_m) - {"rows_per_graph"}:
            np.testing.assert_allclose(float(got_m[k]), float(want_m[k]), rtol=1e-4, atol=1e-5, err_msg=f"{name} {k}")
        for a, w in zip(_leaves(got_sac.policy) + _leaves(got_sac.q), _leaves(want_sac.policy) + _leaves(want_sac.q)):
            np.testing.assert_allclose(a, w, rtol=1e-4, atol=1e-5, err_msg=name)


@pytest.mark.slow  # two more SAC update compiles, ~2 min; the update runs in every train-rl test
def test_alpha_moves_toward_the_target_entropy(transitions):
    sac, batch = transitions
    la0 = float(sac.log_alpha)
    # target entropy 0: below the policy's entropy -> alpha falls
    lo, m = make_update(RC_FIXED_COLD, CFG)(sac, batch)
    assert float(m["entropy"]) > 0 and float(lo.log_alpha) < la0
    # target above the largest possible entropy log(24) -> alpha rises
    hi, _ = make_update(RC_COPY3_HOT, CFG)(sac, batch)
    assert float(hi.log_alpha) > la0
    assert RC.target_entropy(CFG) == pytest.approx(0.05 * math.log(24))


def test_q_loss_decreases_on_a_fixed_batch(transitions):
    sac, batch = transitions
    upd = make_update(RC_FIXED_COLD, CFG)
    losses = []
    for _ in range(8):
        sac, m = upd(sac, batch)
        losses.append(float(m["q_loss"]))
    assert np.isfinite(losses).all()
    assert losses[-1] < 0.5 * losses[0], losses


def test_init_sac_targets_are_copies():
    from dare_jax.rl.networks import dummy_obs

    sac = init_sac(RC, CFG, jax.random.key(0), dummy_obs(CFG))
    assert all(np.array_equal(a, b) for a, b in zip(_leaves(sac.q_target), _leaves(sac.q)))
    assert float(sac.log_alpha) == pytest.approx(-2.0)
    # the two critics have their own encoders
    assert not np.array_equal(np.asarray(sac.q["q1"]["encoder"]["embed"]["kernel"]),
                              np.asarray(sac.q["q2"]["encoder"]["embed"]["kernel"]))
