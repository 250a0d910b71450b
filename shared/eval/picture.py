"""A picture of a finished (or running) episode: belief, ground truth, agent paths and viewpoint graph."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shared.world.cells import FREE, OCCUPIED, UNKNOWN
from shared.world.world import ExplorationWorld


def draw_world(world: ExplorationWorld, path: str | Path, title: str = "") -> Path:
    """Save a PNG of the world: known free white, known obstacles black, unknown free space pale red, unknown
    obstacles grey; graph nodes as dots, each agent's path as a coloured line from a circle (start) to a
    triangle (end).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    b, gt = world.belief.belief, world.belief.gt
    img = np.zeros((*b.shape, 3), dtype=np.float32)
    img[(b == UNKNOWN) & (gt == FREE)] = (1.0, 0.82, 0.82)
    img[(b == UNKNOWN) & (gt == OCCUPIED)] = (0.62, 0.62, 0.62)
    img[b == FREE] = (1.0, 1.0, 1.0)
    img[b == OCCUPIED] = (0.1, 0.1, 0.1)
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.imshow(img, interpolation="nearest")
    g = world.graph
    xy = g.xy[: g.n_nodes]
    ax.scatter(xy[:, 0], xy[:, 1], s=3, c="#7a9cc6", zorder=2)
    cmap = plt.get_cmap("tab10")
    track = np.asarray(world.track)
    for i in range(world.n_agents):
        pts = g.xy[track[:, i]]
        ax.plot(pts[:, 0], pts[:, 1], "-", color=cmap(i % 10), lw=1.4, zorder=3,
                label=f"agent {i}: {world.lengths_m[i]:.0f} m")
        ax.plot(pts[0, 0], pts[0, 1], "o", color=cmap(i % 10), ms=6, zorder=4)
        ax.plot(pts[-1, 0], pts[-1, 1], "^", color=cmap(i % 10), ms=8, zorder=4)
    sx, sy = world.grid.start_cell
    ax.plot(sx, sy, "k*", ms=10, zorder=5)
    m = world.metrics
    ax.set_title(title or f"{m.map_name}: {m.explored_rate * 100:.1f} % explored, longest path "
                 f"{m.trajectory_length_m:.0f} m, {m.steps} steps")
    ax.legend(loc="lower left", fontsize=7)
    ax.set_axis_off()
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
