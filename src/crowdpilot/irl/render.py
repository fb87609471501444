"""Pictures of evaluation runs: human, learned and shortest paths over the crowd density.

Reads ``RUN/eval_<scenario>_seed<seed>.npz`` written by :func:`crowdpilot.irl.pipeline.evaluate`
(paths as lattice cells, the density field at the robot's start, the blocked mask).
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from crowdpilot.files import write_atomic, write_gif_atomic


def load_eval_paths(path: str | Path) -> dict[str, Any]:
    """Load an evaluation ``.npz``; raises ValueError naming the file if missing/corrupt."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: evaluation file not found (run `crowdpilot irl evaluate` first)")
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"{p}: not a readable evaluation file ({exc})") from exc
    need: tuple[str, ...] = ("blocked", "origin", "cell_size", "density")
    need += tuple(
        f"{k}_{s}" for k in ("human", "learned", "shortest") for s in ("offsets", "cells")
    )
    missing = [k for k in need if k not in data]
    if missing:
        raise ValueError(f"{p}: missing array(s) {', '.join(missing)}")
    return data


def _cells(data: dict[str, Any], key: str, i: int) -> np.ndarray:
    off = data[f"{key}_offsets"]
    return np.asarray(data[f"{key}_cells"][off[i] : off[i + 1]])


def render_run(
    path: str | Path, index: int, out: str | Path, pixels: int = 900, frames: int = 40
) -> Path:
    """Draw run ``index`` of an evaluation file as a PNG, or animate it as a GIF.

    A ``.png`` shows the three whole paths; a ``.gif`` draws them growing together, from
    the start to the goal in ``frames`` steps (each path at the same fraction of its
    length), over the density at the robot's start.

    Args:
        path: Evaluation ``.npz``.
        index: Run index (0-based, as in ``per_run`` of the JSON).
        out: Output path ending in ``.png`` or ``.gif``.
        pixels: Figure width in pixels.
        frames: GIF frames (>= 2).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    kind = out.suffix.lower()
    if kind not in (".png", ".gif"):
        raise ValueError(f"{out}: the picture must end in .png or .gif")
    if kind == ".gif" and frames < 2:
        raise ValueError(f"frames must be >= 2, got {frames}")
    data = load_eval_paths(path)
    n = data["density"].shape[0]
    if not 0 <= index < n:
        raise ValueError(f"run index {index} out of range (the file has {n} runs)")
    h = float(data["cell_size"])
    ox, oy = (float(v) for v in data["origin"])
    blocked = data["blocked"]
    ny, nx = blocked.shape
    extent = (ox, ox + nx * h, oy, oy + ny * h)
    fig = plt.figure(figsize=(pixels / 100, max(2.5, pixels / 100 * ny / nx + 0.6)), dpi=100)
    ax = fig.add_axes((0.05, 0.05, 0.83, 0.84))
    im = ax.imshow(data["density"][index], origin="lower", extent=extent, cmap="Greens", vmin=0)
    ax.imshow(
        np.where(blocked, 1.0, np.nan),
        origin="lower",
        extent=extent,
        cmap="Greys",
        vmin=0,
        vmax=1.5,
    )
    styles = {
        "human": ("k", "human"),
        "shortest": ("tab:red", "shortest"),
        "learned": ("tab:blue", "learned"),
    }
    lines, points = [], []
    for key, (color, label) in styles.items():
        c = _cells(data, key, index)
        xy = np.stack([ox + (c[:, 1] + 0.5) * h, oy + (c[:, 0] + 0.5) * h], axis=1)
        (line,) = ax.plot(xy[:, 0], xy[:, 1], "-", color=color, lw=2, label=label, alpha=0.85)
        lines.append(line)
        points.append(xy)
    hc = _cells(data, "human", index)
    ax.plot(ox + (hc[0, 1] + 0.5) * h, oy + (hc[0, 0] + 0.5) * h, "ko", ms=7)
    ax.plot(ox + (hc[-1, 1] + 0.5) * h, oy + (hc[-1, 0] + 0.5) * h, "k*", ms=12)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, 1.13), ncol=3, frameon=False)
    fig.colorbar(im, ax=ax, fraction=0.025, pad=0.01, label="density (people per cell)")
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        if kind == ".png":
            write_atomic(out, lambda f: fig.savefig(f, format="png", dpi=100), "wb")
        else:
            images = []
            for k in range(1, frames + 1):
                for line, xy in zip(lines, points, strict=True):
                    m = max(1, round(k / frames * len(xy)))
                    line.set_data(xy[:m, 0], xy[:m, 1])
                fig.canvas.draw()
                rgba = np.asarray(fig.canvas.buffer_rgba())  # type: ignore[attr-defined]
                images.append(rgba[..., :3].copy())
            write_gif_atomic(out, np.stack(images), duration_ms=80)
    finally:
        plt.close(fig)
    return out
