"""Top-down pictures and animations of scenarios and recorded crowds (matplotlib + imageio).

Rendering reads :class:`~crowdpilot.trajectories.Trajectories`, so any model's run (or a
replayed file) renders the same way. Agents are drawn as discs of their true radius coloured
by group; obstacles grey; spawn/goal regions as dashed outlines; optional density shading
(agents per m^2 on a 0.5 m grid, Gaussian-smoothed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from crowdpilot.files import write_gif_atomic
from crowdpilot.trajectories import Trajectories
from crowdpilot.world.geometry import Circle, Polygon, Rect
from crowdpilot.world.scenario import Scenario


def _figure(scenario: Scenario, pixels: int) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x0, y0, x1, y1 = scenario.map.bounds
    aspect = (y1 - y0) / (x1 - x0)
    dpi = 100
    fig = plt.figure(figsize=(pixels / dpi, max(2.0, pixels * aspect / dpi + 0.4)), dpi=dpi)
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.90))
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    return fig, ax


def draw_scenario(ax: Any, scenario: Scenario) -> None:
    """Draw obstacles, map border and group spawn/goal regions on a matplotlib axis."""
    from matplotlib import patches

    x0, y0, x1, y1 = scenario.map.bounds
    ax.add_patch(patches.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=2, ec="k"))
    for shape in scenario.map.obstacles:
        if isinstance(shape, Rect):
            ax.add_patch(
                patches.Rectangle(
                    shape.lo,
                    shape.hi[0] - shape.lo[0],
                    shape.hi[1] - shape.lo[1],
                    fc="0.55",
                    ec="0.3",
                )
            )
        elif isinstance(shape, Circle):
            ax.add_patch(patches.Circle(shape.center, shape.radius, fc="0.55", ec="0.3"))
        elif isinstance(shape, Polygon):
            ax.add_patch(patches.Polygon(np.asarray(shape.vertices), fc="0.55", ec="0.3"))
    colors = _group_colors(len(scenario.groups))
    for g, spec in enumerate(scenario.groups):
        for region, style in ((spec.spawn, ":"), (spec.goal, "--")):
            ax.add_patch(
                patches.Rectangle(
                    region.lo,
                    region.hi[0] - region.lo[0],
                    region.hi[1] - region.lo[1],
                    fill=False,
                    ls=style,
                    ec=colors[g],
                    lw=1,
                )
            )


def _group_colors(n: int) -> NDArray[np.float64]:
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    return np.asarray([cmap(i % 10) for i in range(max(n, 1))])


def density_image(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    scenario: Scenario,
    cell: float = 0.5,
    sigma_cells: float = 1.0,
) -> NDArray[np.float64]:
    """Smoothed crowd density, agents per m^2, shape ``(ny, nx)`` on a ``cell``-metre grid."""
    from scipy.ndimage import gaussian_filter

    x0, y0, x1, y1 = scenario.map.bounds
    nx, ny = max(1, round((x1 - x0) / cell)), max(1, round((y1 - y0) / cell))
    hist, _, _ = np.histogram2d(y, x, bins=(ny, nx), range=((y0, y1), (x0, x1)))
    return np.asarray(gaussian_filter(hist, sigma_cells) / (cell * cell))


def render_gif(
    traj: Trajectories,
    scenario: Scenario,
    path: str | Path,
    *,
    max_frames: int = 150,
    fps: int = 10,
    pixels: int = 640,
    density: bool = False,
) -> Path:
    """Animate recorded trajectories over the scenario and write a GIF atomically.

    Args:
        traj: Recorded run.
        scenario: Scenario it ran on (for the map).
        path: Output ``.gif`` path.
        max_frames: At most this many frames (recorded frames are subsampled evenly).
        fps: Frames per second of the animation.
        pixels: Width of the image in pixels.
        density: Shade the crowd density (agents per m^2) under the agents.

    Returns:
        The written path.
    """
    from matplotlib.collections import EllipseCollection

    path = Path(path)
    n_frames = max(traj.num_frames, 1)
    frames_idx = np.unique(np.linspace(0, n_frames - 1, min(max_frames, n_frames)).astype(int))
    fig, ax = _figure(scenario, pixels)
    draw_scenario(ax, scenario)
    colors = _group_colors(len(traj.group_names))
    x0, y0, x1, y1 = scenario.map.bounds
    dens_artist = None
    if density:
        dens_artist = ax.imshow(
            np.zeros((2, 2)),
            origin="lower",
            extent=(x0, x1, y0, y1),
            cmap="Reds",
            vmin=0.0,
            vmax=2.0,
            alpha=0.6,
            zorder=0,
        )
    discs = EllipseCollection(
        [], [], [], units="xy", offsets=np.zeros((0, 2)), offset_transform=ax.transData, zorder=3
    )
    ax.add_collection(discs)
    title = ax.set_title("", fontsize=9)
    images = []
    cols = traj.columns
    order = np.argsort(cols["frame"], kind="stable")
    frame_sorted = cols["frame"][order]
    for f in frames_idx:
        lo, hi = np.searchsorted(frame_sorted, [f, f + 1])
        rows = order[lo:hi]
        xy = np.stack([cols["x"][rows], cols["y"][rows]], axis=-1)
        d = 2.0 * cols["radius"][rows]
        discs.set_offsets(xy)
        discs.set_widths(d)
        discs.set_heights(d)
        discs.set_angles(np.zeros_like(d))
        discs.set_facecolor(colors[cols["group"][rows] % len(colors)])
        if dens_artist is not None:
            dens_artist.set_data(density_image(cols["x"][rows], cols["y"][rows], scenario))
        t = float(cols["t"][rows[0]]) if rows.size else float(f) * float(traj.meta.get("dt", 0))
        title.set_text(
            f"{traj.meta.get('scenario', '')} - {traj.meta.get('model', '')}  "
            f"t = {t:5.1f} s   agents = {rows.size}"
        )
        fig.canvas.draw()
        images.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    import matplotlib.pyplot as plt

    plt.close(fig)
    write_gif_atomic(path, np.stack(images), duration_ms=1000.0 / fps)
    return path
