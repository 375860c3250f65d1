"""Pictures of episodes: belief, graph, frontiers, trajectory and planned path.

Frames are drawn straight into RGB arrays (no figure per frame), so a GIF of a whole
episode takes a fraction of a second; ``replay`` rebuilds each step's belief and graph
from a rollout's node trace in one jitted scan.
"""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from dare_jax.belief.sensor import sense
from dare_jax.core.cells import FREE, OCCUPIED, UNKNOWN
from dare_jax.core.config import EnvConfig
from dare_jax.core.lines import line_cells
from dare_jax.graph import lattice
from dare_jax.graph.graph import build_graph

C_UNKNOWN = (150, 150, 150)
C_FREE = (255, 255, 255)
C_OCC = (40, 40, 40)
C_GT_FREE = (215, 225, 235)
C_FRONTIER = (230, 30, 30)
C_EDGE = (170, 200, 240)
C_NODE = (60, 110, 200)
C_UTIL = (240, 160, 0)
C_TRAJ = (20, 60, 200)
C_PLAN = (0, 170, 60)
C_ROBOT = (200, 0, 160)
C_TEXT = (20, 20, 20)
# what each colour of a frame means, in the order of the legend under it
LEGEND = (("free, seen", C_FREE), ("wall, seen", C_OCC), ("unknown", C_UNKNOWN), ("free, not yet seen", C_GT_FREE),
          ("graph edge", C_EDGE), ("node", C_NODE), ("node with utility", C_UTIL), ("frontier", C_FRONTIER),
          ("path so far", C_TRAJ), ("plan", C_PLAN), ("robot", C_ROBOT))


@functools.partial(jax.jit, static_argnames=("cfg",))
def replay(free_gt, start, nodes, cfg: EnvConfig):
    """Beliefs and graphs along a node sequence (first entry: the start node)."""
    cells, _ = lattice.node_cells(start, cfg)
    n = cfg.n_nodes

    def body(carry, node):
        belief, visited = carry
        visited = visited.at[node].set(True)
        belief = sense(belief, free_gt, cells[node], cfg)
        g = build_graph(belief, start, node, visited, cfg)
        return (belief, visited), (belief, g)

    belief0 = jnp.full(free_gt.shape, UNKNOWN, jnp.int8)
    _, (beliefs, graphs) = jax.lax.scan(body, (belief0, jnp.zeros(n, jnp.bool_)), nodes)
    return beliefs, graphs


def _draw_line(img, a, b, color, scale):
    for x, y in line_cells(int(a[0]) * scale + scale // 2, int(a[1]) * scale + scale // 2,
                           int(b[0]) * scale + scale // 2, int(b[1]) * scale + scale // 2):
        if 0 <= y < img.shape[0] and 0 <= x < img.shape[1]:
            img[y, x] = color


def _dot(img, c, color, scale, r=1):
    x, y = int(c[0]) * scale + scale // 2, int(c[1]) * scale + scale // 2
    img[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1] = color


def render_belief(belief: np.ndarray, free_gt: np.ndarray | None = None, scale: int = 2) -> np.ndarray:
    belief = np.asarray(belief)
    img = np.empty(belief.shape + (3,), np.uint8)
    img[...] = C_UNKNOWN
    if free_gt is not None:
        img[np.asarray(free_gt) & (belief == UNKNOWN)] = C_GT_FREE
    img[belief == FREE] = C_FREE
    img[belief == OCCUPIED] = C_OCC
    return np.repeat(np.repeat(img, scale, 0), scale, 1)


def render_frame(free_gt, belief, graph, traj_cells, plan_cells=None, scale: int = 2,
                 cfg: EnvConfig | None = None, edges: bool = True) -> np.ndarray:
    """One RGB frame. ``graph`` is a single (unbatched) Graph with NumPy leaves."""
    img = render_belief(belief, free_gt, scale)
    g = jax.tree_util.tree_map(np.asarray, graph)
    if edges and cfg is not None:
        nbr = lattice.neighbour_table(cfg)[0]
        for n in np.nonzero(g.valid)[0]:
            for k in np.nonzero(g.edges[n])[0]:
                m = nbr[n, k]
                if m > n:
                    _draw_line(img, g.cells[n], g.cells[m], C_EDGE, scale)
    fr = g.frontiers
    for c in fr.cells[fr.mask]:
        _dot(img, c, C_FRONTIER, scale, r=1)
    for n in np.nonzero(g.valid)[0]:
        _dot(img, g.cells[n], C_UTIL if g.utility[n] > 0 else C_NODE, scale, r=1)
    traj = np.asarray(traj_cells)
    for a, b in zip(traj[:-1], traj[1:]):
        _draw_line(img, a, b, C_TRAJ, scale)
    if plan_cells is not None and len(plan_cells):
        pts = [g.cells[g.robot]] + list(plan_cells)
        for a, b in zip(pts[:-1], pts[1:]):
            _draw_line(img, a, b, C_PLAN, scale)
    _dot(img, g.cells[g.robot], C_ROBOT, scale, r=3)
    return img


def path_distances(nodes, cfg: EnvConfig) -> np.ndarray:
    """Metres travelled at each entry of a node sequence (0 at the first): the sum of the
    lattice edge lengths of its hops, the episode metric of the environment."""
    nodes = np.asarray(nodes)
    nbr = lattice.neighbour_table(cfg)[0]
    length = lattice.edge_lengths(cfg)
    hops = [0.0]
    for a, b in zip(nodes[:-1], nodes[1:]):
        k = np.nonzero(nbr[a] == b)[0]
        hops.append(float(length[k[0]]) if len(k) and a != b else 0.0)
    return np.cumsum(hops)


@functools.lru_cache(maxsize=None)
def _font():
    return ImageFont.load_default()


def _text_height() -> int:
    box = ImageDraw.Draw(Image.new("RGB", (1, 1))).textbbox((0, 0), "Ag", font=_font())
    return box[3] - box[1] + 4


def legend(width: int) -> np.ndarray:
    """A strip of colour swatches with what they mean (``LEGEND``), wrapped to ``width``."""
    h = _text_height()
    im = Image.new("RGB", (width, 1), (255, 255, 255))
    rows, x, row = [[]], 4, 0
    draw = ImageDraw.Draw(im)
    for label, _ in LEGEND:
        w = 14 + int(draw.textlength(label, font=_font())) + 10
        if x + w > width and rows[-1]:
            rows.append([])
            x = 4
        rows[-1].append((x, label))
        x += w
    im = Image.new("RGB", (width, h * len(rows) + 4), (255, 255, 255))
    draw = ImageDraw.Draw(im)
    colours = dict(LEGEND)
    for row, items in enumerate(rows):
        y = 2 + row * h
        for x, label in items:
            draw.rectangle([x, y + 2, x + 9, y + 11], fill=colours[label], outline=C_TEXT)
            draw.text((x + 14, y), label, fill=C_TEXT, font=_font())
    return np.asarray(im)


def labelled(frame: np.ndarray, title: str, key: np.ndarray | None = None) -> np.ndarray:
    """``frame`` with a line of text above it and, optionally, a legend strip under it."""
    h = _text_height()
    top = Image.new("RGB", (frame.shape[1], h + 4), (255, 255, 255))
    ImageDraw.Draw(top).text((4, 2), title, fill=C_TEXT, font=_font())
    parts = [np.asarray(top), frame] + ([key] if key is not None else [])
    return np.concatenate(parts, axis=0)


def frame_title(planner: str | None, map_name: str | None, step: int, last: int, metres: float) -> str:
    """The line above a frame: planner, map, step of the episode, metres travelled so far."""
    return " | ".join([x for x in (planner, map_name) if x] + [f"step {step}/{last}", f"{metres:.1f} m"])


def episode_frames(free_gt, start, nodes, plans, cfg: EnvConfig, scale: int = 2, stride: int = 1,
                   planner: str | None = None, map_name: str | None = None):
    """Frames of one episode: ``nodes`` int[T+1] (start node first), ``plans`` int[T+1, P] (-1 pad).

    Each frame carries a title (planner, map, step, metres so far) and the legend."""
    nodes = np.asarray(nodes)
    beliefs, graphs = replay(jnp.asarray(free_gt), jnp.asarray(start), jnp.asarray(nodes), cfg)
    beliefs = np.asarray(beliefs)
    cells = np.asarray(lattice.node_cells(jnp.asarray(start), cfg)[0])
    dist = path_distances(nodes, cfg)
    key = None
    frames = []
    last = len(nodes) - 1
    for t in list(range(0, len(nodes), stride)) + ([last] if last % stride else []):
        g = jax.tree_util.tree_map(lambda x: np.asarray(x[t]), graphs)
        plan = plans[t] if plans is not None else None
        plan_cells = cells[plan[plan >= 0]] if plan is not None else None
        img = render_frame(free_gt, beliefs[t], g, cells[nodes[: t + 1]], plan_cells, scale, cfg)
        key = legend(img.shape[1]) if key is None else key
        frames.append(labelled(img, frame_title(planner, map_name, t, last, dist[t]), key))
    return frames


def write_gif(path, frames, fps: float = 6.0) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ims = [Image.fromarray(f) for f in frames]
    ims[0].save(path, save_all=True, append_images=ims[1:], duration=int(1000 / fps), loop=0, optimize=True)


def write_png(path, img) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(img, np.uint8)).save(path)


def side_by_side(images, pad: int = 4, color=(255, 255, 255)) -> np.ndarray:
    h = max(i.shape[0] for i in images)
    cols = []
    for i in images:
        canvas = np.empty((h, i.shape[1], 3), np.uint8)
        canvas[...] = color
        canvas[: i.shape[0]] = i
        cols.append(canvas)
        cols.append(np.full((h, pad, 3), 255, np.uint8))
    return np.concatenate(cols[:-1], axis=1)


def grid(rows, pad: int = 4) -> np.ndarray:
    """Stack rows (each a list of images) into one image."""
    lines = [side_by_side(r, pad) for r in rows]
    w = max(l.shape[1] for l in lines)
    out = []
    for l in lines:
        canvas = np.full((l.shape[0], w, 3), 255, np.uint8)
        canvas[:, : l.shape[1]] = l
        out += [canvas, np.full((pad, w, 3), 255, np.uint8)]
    return np.concatenate(out[:-1], axis=0)
