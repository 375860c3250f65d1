"""The ground-truth planner and demonstration generation on tiny maps."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dare_jax.core.errors import DareError
from dare_jax.data.demos import generate
from dare_jax.data.info import corpus_info
from dare_jax.data.reader import CorpusReader
from dare_jax.planners.rollout import rollout
from dare_jax.evaluation.harness import episode_keys
from dare_jax.graph import lattice
from dare_jax.planners import get_planner
from dare_jax.planners.expert import prepare
from tests.helpers import TINY, tiny_maps


def test_floyd_warshall_matches_bellman_ford():
    from dare_jax.graph.graph import distances_from

    free, start = tiny_maps(1)
    prep = jax.jit(lambda f, s: prepare(f, s, TINY))(jnp.asarray(free[0]), jnp.asarray(start[0]))
    src = jnp.arange(TINY.n_nodes)
    bf = distances_from(prep.edges, src, TINY)
    v = np.asarray(prep.valid)
    np.testing.assert_allclose(np.asarray(prep.apsp)[v][:, v], np.asarray(bf)[v][:, v], rtol=1e-5)
    assert (np.asarray(prep.apsp)[~v] >= 1e8).all()
    assert not bool(prep.overflow)
    # every node observes only real frontier cells, and frontier cells are free cells next to a wall
    cells = np.asarray(prep.f_cells)[np.asarray(prep.f_mask)]
    assert free[0][cells[:, 1], cells[:, 0]].all()


@pytest.mark.slow  # a quality check, ~75 s; the expert runs in the demos tests
def test_expert_beats_nearest_on_tiny_maps():
    """With the single-cell lidar (the documented lidar, the authors' last sensor.py); with the 3 x 3
    footprint these 40 m worlds are seen almost at once and the margin is within noise."""
    import dataclasses

    cfg = dataclasses.replace(TINY, sensor_footprint=1)
    free, start = tiny_maps(4)
    keys = episode_keys(0, 4)
    res = {}
    for name in ("optimal", "nearest"):
        st, tr = rollout(get_planner(name, cfg), keys, jnp.asarray(free), jnp.asarray(start), cfg, cfg.max_steps, True)
        assert bool(st.done.all()) and int(st.refused.sum()) == 0, name
        res[name] = np.asarray(st.distance)
    assert res["optimal"].mean() < 0.85 * res["nearest"].mean()


def test_demos_generate_resume_and_read(tmp_path):
    cfg = TINY
    out = tmp_path / "corpus"
    r1 = generate("generated:3:0", 4, 0, out, cfg, shard="0/2", batch=2, shard_episodes=1)
    assert r1["kept"] + r1["failed"] == 2
    again = generate("generated:3:0", 4, 0, out, cfg, shard="0/2", batch=2, shard_episodes=1)
    assert again["episodes_run"] == 0  # resumed: nothing to redo
    with pytest.raises(DareError, match="batch is 2 in the corpus but 1"):  # the batch size is an argument
        generate("generated:3:0", 4, 0, out, cfg, shard="0/2", batch=1, shard_episodes=1)
    info = corpus_info([out])
    assert info["episodes"] == r1["kept"]
    # the ground-truth planner's episodes themselves, pinned (its covers' draws and its tours)
    m = json.loads((out / "manifest.json").read_text())
    got = {e["index"]: (round(e["distance_m"], 3), e["steps"]) for e in m["episodes"]}
    assert got == {0: (45.657, 8), 1: (65.889, 9)}, got
    reader = CorpusReader([out], cfg, split="all")
    batch = next(reader.batches(4, epochs=1, shuffle=False))
    assert batch["node_features"].shape == (4, 2, cfg.n_nodes, 5)
    assert batch["actions"].shape == (4, 8, 10)
    # hops are lattice neighbours reachable through edges
    nbr = lattice.neighbour_table(cfg)[0]
    for e in reader.episodes:
        ep = reader.read_episode(e["index"])
        for t in range(int(ep["steps"]) - 1):
            assert nbr[ep["robot"][t], ep["action"][t]] == ep["robot"][t + 1]


def test_demos_corpus_without_a_batch_record_resumes_at_its_batch(tmp_path):
    """A corpus whose manifest predates the batch record was made at batch 16: it resumes at
    16 and is refused at another batch size, by name."""
    from dare_jax.data.manifest import DEMOS_LEGACY_BATCH, MANIFEST

    out = tmp_path / "corpus"
    generate("generated:3:0", 0, 0, out, TINY, batch=DEMOS_LEGACY_BATCH)
    m = json.loads((out / MANIFEST).read_text())
    del m["meta"]["batch"]
    (out / MANIFEST).write_text(json.dumps(m))
    assert generate("generated:3:0", 0, 0, out, TINY, batch=DEMOS_LEGACY_BATCH)["episodes_run"] == 0
    with pytest.raises(DareError, match=f"made at --batch {DEMOS_LEGACY_BATCH}.*resume it with --batch"):
        generate("generated:3:0", 0, 0, out, TINY, batch=1)


def test_demos_corpus_of_another_planner_version_is_refused(tmp_path):
    """A corpus records the version of the planner's random draws: one begun by another
    version (here the first, whose manifests hold no version) is refused by name, not
    finished with other draws."""
    from dare_jax.data.manifest import MANIFEST
    from dare_jax.planners.expert import VERSION

    out = tmp_path / "corpus"
    generate("generated:3:0", 0, 0, out, TINY, batch=2)
    m = json.loads((out / MANIFEST).read_text())
    assert m["meta"]["planner_version"] == VERSION
    assert generate("generated:3:0", 0, 0, out, TINY, batch=2)["episodes_run"] == 0
    del m["meta"]["planner_version"]
    (out / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(DareError, match=f"made by version 1 of the optimal planner.*version {VERSION}"):
        generate("generated:3:0", 0, 0, out, TINY, batch=2)


@pytest.mark.slow  # two worker processes, each compiling the expert, three times: ~1.5 min
def test_demos_workers_merge(tmp_path, capsys):
    from dare_jax.cli import main

    out = tmp_path / "c"
    args = ["demos", "--maps", "generated:2:0", "--episodes", "2", "--seed", "0", "--out", str(out),
            "--workers", "2", "--batch", "1", "--max-steps", "6", "--no-random-start"]
    assert main(args) == 0
    m = json.loads((out / "manifest.json").read_text())
    assert len(m["episodes"]) + len(m["failed"]) == 2  # both episodes accounted for, once
    assert main(args) == 0  # rerun: parts resume (nothing to do), merge rebuilt
    m2 = json.loads((out / "manifest.json").read_text())
    assert len(m2["episodes"]) + len(m2["failed"]) == 2
    assert main(args + ["--shard", "0/2"]) == 1  # --workers with --shard is refused
    capsys.readouterr()


def test_demos_skip_maps(tmp_path):
    from dare_jax.core.errors import DareError

    with pytest.raises(DareError, match="leaves none"):
        generate("generated:2:0", 2, 0, tmp_path / "x", TINY, skip_maps=2)
    r = generate("generated:3:0", 1, 0, tmp_path / "y", TINY, skip_maps=2, batch=2)  # the batch of the test above
    m = json.loads((tmp_path / "y" / "manifest.json").read_text())
    assert [e["map"] for e in m["episodes"] + m["failed"]] == ["gen0_2"] and r["episodes_run"] == 1


@pytest.mark.slow  # DARE and the ground truth in one rollout, twice: ~2 min
def test_demos_takeover_keeps_only_the_expert_steps(tmp_path):
    """``demos --takeover``: DARE (here untrained) drives 1..3 steps, the ground truth
    finishes; stored episodes start at the takeover, indices offset by --first-episode."""
    from dare_jax.core.model_config import preset
    from dare_jax.model.export import export_params
    from dare_jax.planners.takeover import switch_steps
    from dare_jax.train.loop import new_states

    mc, tc = preset("test")
    params = jax.tree_util.tree_map(lambda x: x[0], new_states(mc, tc, TINY, [0], [1e-3]).ema)
    w = export_params(params, mc, TINY, tmp_path / "w.npz")
    out = tmp_path / "dagger"
    r = generate("generated:3:0", 4, 5, out, TINY, batch=4, first_episode=1000, takeover=str(w), takeover_max=3)
    assert r["kept"] + r["failed"] == 4
    m = json.loads((out / "manifest.json").read_text())
    assert m["meta"]["takeover"] == str(w) and m["meta"]["takeover_max"] == 3
    assert sorted(e["index"] for e in m["episodes"] + m["failed"]) == [1000, 1001, 1002, 1003]
    # the stored part is the expert's: its first node is where DARE left the robot, which
    # is where the same takeover rollout is at the switch step
    from dare_jax.data.demos import episode_setup
    from dare_jax.model.planner import load_dare
    from dare_jax.planners.takeover import make_takeover

    names_free, starts = tiny_maps(3)
    keys, f, s, _ = episode_setup(5, np.arange(1000, 1004), names_free, starts, True)
    pl = make_takeover(load_dare(str(w), TINY), get_planner("optimal", TINY), 3)
    st, tr = rollout(pl, keys, f, s, TINY, TINY.max_steps, True)
    sw = np.asarray(switch_steps(keys, 3))
    node = np.asarray(tr.node)
    reader = CorpusReader([out], TINY, split="all")
    for e in reader.episodes:
        j = e["index"] - 1000
        ep = reader.read_episode(e["index"])
        assert int(ep["steps"]) == int(st.steps[j]) - sw[j]
        assert ep["robot"][0] == node[sw[j] - 1, j]


def test_ground_truth_frontiers_follow_the_authors_rule():
    """Frontier cells: free with 2..7 non-free 8-neighbours inside the map; a cell stops
    being a target when the belief has it free or has seen all but one of those walls."""
    from dare_jax.core.cells import FREE, OCCUPIED, UNKNOWN
    from dare_jax.planners.expert import ground_truth_frontiers, live_frontiers

    free = np.ones((8, 8), bool)
    free[0, :] = False  # a straight wall along the top row
    free[5, 5] = False  # a single pillar: each cell around it touches 1 wall cell only
    cells, mask, over, nb, wall = jax.jit(lambda f: ground_truth_frontiers(f, 64))(jnp.asarray(free))
    got = {tuple(c) for c in np.asarray(cells)[np.asarray(mask)]}
    n_walls = {(x, y): sum(not free[y + dy, x + dx] for dx in (-1, 0, 1) for dy in (-1, 0, 1)
                           if (dx, dy) != (0, 0) and 0 <= x + dx < 8 and 0 <= y + dy < 8)
               for y in range(8) for x in range(8) if free[y, x]}
    assert got == {c for c, n in n_walls.items() if 2 <= n <= 7}
    assert (1, 1) in got and (4, 4) not in got and (5, 4) not in got and not bool(over)  # a 1-cell pillar: no frontier

    class P:  # the fields live_frontiers reads
        f_cells, f_mask, nb_cells, nb_wall = cells, mask, nb, wall

    belief = np.full((8, 8), UNKNOWN, np.int8)
    live = np.asarray(live_frontiers(P, jnp.asarray(belief)))
    assert live.sum() == mask.sum()  # nothing seen: every frontier cell is a target
    idx = {tuple(c): i for i, c in enumerate(np.asarray(cells)) if mask[i]}
    belief[0, 2:5] = OCCUPIED  # the walls above (3, 1) seen, but not the cell itself
    live = np.asarray(live_frontiers(P, jnp.asarray(belief)))
    assert not live[idx[(3, 1)]]  # no unseen wall left next to it
    assert live[idx[(1, 1)]]  # its walls (0..2, 0) are mostly unseen
    belief[1, 1] = FREE
    assert not np.asarray(live_frontiers(P, jnp.asarray(belief)))[idx[(1, 1)]]  # seen free


def test_expert_hop_tie_break_is_the_longest_hop_and_turns_with_the_lattice():
    """Where shortest paths tie, the planner takes the longest first hop (one 8 m edge, not
    two 4 m ones), and the choice rotates and mirrors with the world, so demonstrations agree
    with their symmetric copies (``augment``, whose slot and hop tables map the case here).
    In open space a path through neighbour k is its edge plus the straight line on."""
    from dare_jax.data import symmetry
    from dare_jax.planners.expert import hop_tie_break

    w = TINY.lattice_w
    tb = symmetry.tables(TINY)
    off = lattice.neighbour_offsets(TINY).astype(np.float32)  # (dj, di)
    length = lattice.edge_lengths(TINY)
    scale = float(length[np.argmax(np.abs(off).sum(1) == 1)])  # metres per lattice unit
    robot = 2 * w + 2
    pick = jax.jit(lambda via, r, t: hop_tie_break(via, r, t, jnp.asarray(off), jnp.asarray(length), w))
    for goal, want in (((4, 0), (2, 0)), ((4, 4), (2, 2)), ((4, 2), (2, 1))):
        via = length + scale * np.linalg.norm(np.array(goal, np.float32)[None, :] - off, axis=1)
        via[lattice.self_slot(TINY)] = 1e9  # no self hop
        target = (2 + goal[1]) * w + (2 + goal[0])
        k0 = int(pick(jnp.asarray(via, jnp.float32), jnp.int32(robot), jnp.int32(target)))
        np.testing.assert_array_equal(off[k0], want, err_msg=f"goal {goal}")
        for s in range(1, symmetry.n_symmetries(TINY)):
            k = int(pick(jnp.asarray(via[tb["k_inv"][s]], jnp.float32), jnp.int32(tb["slot"][s, robot]),
                         jnp.int32(tb["slot"][s, target])))
            assert k == tb["k"][s, k0], f"goal {goal}, symmetry {s}: hop {off[k]} for {off[tb['k'][s, k0]]}"


def test_weighted_index_samples_in_proportion_and_never_a_zero_weight():
    from dare_jax.planners.expert import weighted_index

    w = np.array([0, 3, 0, 1, 6, 0, 0, 10, 2, 0, 0, 7, 0], np.int32)  # 13 weights: a ragged last row
    r = jax.random.bits(jax.random.PRNGKey(3), (200_000,), jnp.uint32)
    pick = jax.jit(jax.vmap(lambda x: weighted_index(jnp.asarray(w), x)))
    picks = np.asarray(pick(r))
    freq = np.bincount(picks, minlength=w.shape[0]) / picks.shape[0]
    assert (freq[w == 0] == 0).all()
    np.testing.assert_allclose(freq, w / w.sum(), atol=0.004)
    # every residue: index k owns exactly w[k] of the sum(w) residues, in index order
    owners = np.asarray(pick(jnp.arange(w.sum(), dtype=jnp.uint32)))
    assert owners.tolist() == np.repeat(np.arange(w.shape[0]), w).tolist()


def _reference_covers(keys, bits, uncovered, candidate, max_viewpoints, min_gain):
    """The set covers written out: every node recounted every pick, the pick's draw mapped
    through the cumulative weights in node order."""
    bits = np.where(candidate[:, None], bits, np.uint32(0))
    count = lambda b: np.array([sum(bin(int(x)).count("1") for x in row) for row in b], np.int64)  # noqa: E731
    out = []
    for key in keys:
        draws = np.asarray(jax.random.bits(key, (max_viewpoints,), jnp.uint32))
        left, chosen = uncovered.copy(), np.zeros(bits.shape[0], bool)
        rem = count(bits & left[None])
        i = 0
        while i < max_viewpoints and rem.max() >= min_gain:
            w = np.where(rem >= min_gain, rem, 0)
            total = int(w.sum())
            target = int(draws[i]) % total
            k = int(np.argmax(np.cumsum(w) > target))
            chosen[k] = True
            left = left & ~bits[k]
            rem = count(bits & left[None])
            i += 1
        out.append(chosen)
    return np.array(out)


@pytest.mark.parametrize("n_nodes,p_candidate,n_words", [(200, 0.6, 5), (200, 1.0, 5), (70, 0.0, 5), (64, 0.5, 5),
                                                         (130, 0.5, 150)])
def test_bitset_covers_equal_the_written_out_covers(n_nodes, p_candidate, n_words):
    """The covers gather the candidates' rows and their words with targets to the front and
    recount them in blocks; they choose exactly what recounting every node every pick would,
    with any number of blocks."""
    from dare_jax.planners.expert import bitset_covers

    rng = np.random.default_rng(n_nodes + int(10 * p_candidate))
    shape = (n_nodes, n_words)
    bits = (rng.integers(0, 2 ** 32, shape, dtype=np.uint64) & rng.integers(0, 2 ** 32, shape, dtype=np.uint64)
            & rng.integers(0, 2 ** 32, shape, dtype=np.uint64)).astype(np.uint32)  # ~1/8 of the bits
    bits[:, 1::3] = 0  # words no node has a target in
    candidate = rng.random(n_nodes) < p_candidate
    uncovered = np.tile(np.array([0xFFFFFFFF, 0xFFFF0000, 0xFFFFFFFF, 0x0F0F0F0F, 0xFFFFFFFF], np.uint32),
                        -(-n_words // 5))[:n_words]
    keys = jax.random.split(jax.random.PRNGKey(n_nodes), 4)
    v = 12 if n_words < 64 else 40
    got = np.asarray(jax.jit(bitset_covers, static_argnums=(4, 5))(
        keys, jnp.asarray(bits), jnp.asarray(uncovered), jnp.asarray(candidate), v, 2))
    want = _reference_covers(keys, bits, uncovered, candidate, v, 2)
    np.testing.assert_array_equal(got, want)
    assert not (got & ~candidate[None]).any()
    if p_candidate > 0:
        assert got.sum(-1).min() >= 1


def test_belief_bits_equal_the_dense_observer_table():
    """The belief frontier points' observer bits, computed a word (32 points) at a time up to
    the real count, equal the dense [node, point] table packed, at the start and mid-episode
    (frontier counts that do and do not fill their last word)."""
    from dare_jax.env import env as E
    from dare_jax.graph.utility import observations
    from dare_jax.planners.expert import belief_bits, dense_cover, pack_bits
    from dare_jax.planners.classic import nearest_act

    free, start = tiny_maps(2)

    @jax.jit
    def both(state):
        g = state.graph
        node, sees = observations(state.belief, g.frontiers, state.start, g.valid, TINY)
        width = 32 * -(-g.frontiers.cells.shape[0] // 32)
        return belief_bits(state, TINY), pack_bits(dense_cover(node, sees, TINY.n_nodes, width))

    step = jax.jit(lambda s: E.step(s, nearest_act((), s)[0], TINY)[0])
    reset = jax.jit(E.reset, static_argnums=3)  # jitted: eager, each call dispatches every op
    counts = set()
    for m in range(2):
        state = reset(jax.random.PRNGKey(m), jnp.asarray(free[m]), jnp.asarray(start[m]), TINY)
        for _ in range(6):
            got, want = both(state)
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
            counts.add(int(state.graph.frontiers.count))
            state = step(state)
    assert len(counts) > 3 and any(c % 32 for c in counts) and max(counts) > 32, counts
