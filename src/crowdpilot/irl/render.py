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

#: The paths of an evaluation file, each as ``<key>_offsets`` ``(N+1,)`` and ``<key>_cells``.
PATH_KEYS = ("human", "learned", "shortest")


def load_eval_paths(path: str | Path) -> dict[str, Any]:
    """Load and check an evaluation ``.npz`` (written by :func:`~crowdpilot.irl.pipeline.evaluate`).

    Contents (``N`` runs, an ``(ny, nx)`` grid): ``blocked`` ``(ny, nx)`` bool; ``origin``
    ``(2,)`` finite float, metres; ``cell_size`` a finite float > 0, metres; ``density``
    ``(N, ny, nx)`` finite float >= 0, people per cell; for each of :data:`PATH_KEYS`,
    ``<key>_offsets`` ``(N+1,)`` int64 from 0, growing by >= 1 per run, ending at the rows
    of ``<key>_cells`` ``(C, 2)`` int64 cells ``(iy, ix)`` inside the grid.

    Raises:
        ValueError: naming the file and the array: missing, unreadable, or any check above.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: evaluation file not found (run `crowdpilot irl evaluate` first)")
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"{p}: not a readable evaluation file ({exc})") from exc
    need: tuple[str, ...] = ("blocked", "origin", "cell_size", "density")
    need += tuple(f"{k}_{s}" for k in PATH_KEYS for s in ("offsets", "cells"))
    missing = [k for k in need if k not in data]
    if missing:
        raise ValueError(f"{p}: missing array(s) {', '.join(missing)}")
    _check_eval(p, data)
    return data


def _check_eval(p: Path, data: dict[str, Any]) -> None:
    """The checks of :func:`load_eval_paths` on the loaded arrays."""
    blocked = data["blocked"]
    if blocked.dtype != bool or blocked.ndim != 2 or blocked.size == 0:
        raise ValueError(
            f"{p}: blocked must be a non-empty (ny, nx) bool mask, got {blocked.dtype} "
            f"{blocked.shape}"
        )
    ny, nx = blocked.shape
    origin = data["origin"]
    if origin.shape != (2,) or origin.dtype.kind not in "fi" or not np.all(np.isfinite(origin)):
        raise ValueError(f"{p}: origin must be (2,) finite metres, got {origin.dtype} {origin}")
    h = data["cell_size"]
    if h.shape != () or h.dtype.kind not in "fi" or not (np.isfinite(h) and h > 0):
        raise ValueError(f"{p}: cell_size must be one finite number > 0 (m), got {h}")
    dens = data["density"]
    if dens.dtype.kind != "f" or dens.ndim != 3:
        raise ValueError(
            f"{p}: density must be float of shape (runs, ny, nx), got {dens.dtype} {dens.shape}"
        )
    if dens.shape[1:] != blocked.shape:
        raise ValueError(
            f"{p}: blocked {blocked.shape} and density {dens.shape} (runs, ny, nx) disagree on "
            "the grid"
        )
    n = None
    for key in PATH_KEYS:
        off, cells = data[f"{key}_offsets"], data[f"{key}_cells"]
        if off.dtype.kind not in "iu" or off.ndim != 1 or off.shape[0] < 2:
            raise ValueError(
                f"{p}: {key}_offsets must be (N+1,) integers, N >= 1 runs, got {off.dtype} "
                f"{off.shape}"
            )
        if n is not None and off.shape[0] - 1 != n:
            raise ValueError(f"{p}: {key}_offsets holds {off.shape[0] - 1} runs, human_offsets {n}")
        n = off.shape[0] - 1
        if cells.dtype.kind not in "iu" or cells.ndim != 2 or cells.shape[1] != 2:
            raise ValueError(
                f"{p}: {key}_cells must be (C, 2) integer cells (iy, ix), got {cells.dtype} "
                f"{cells.shape}"
            )
        if off[0] != 0 or off[-1] != cells.shape[0] or np.any(np.diff(off) < 1):
            raise ValueError(
                f"{p}: {key}_offsets must start at 0, grow by >= 1 per run and end at the "
                f"{cells.shape[0]} rows of {key}_cells, got {off.tolist()}"
            )
        out = (cells < 0) | (cells >= np.array([ny, nx]))
        if np.any(out):
            k = int(np.flatnonzero(out.any(axis=1))[0])
            raise ValueError(
                f"{p}: {key}_cells[{k}] = {cells[k].tolist()} is outside the {ny}x{nx} grid"
            )
    if dens.shape[0] != n:
        raise ValueError(f"{p}: density holds {dens.shape[0]} frame(s) for the {n} runs")
    if not (np.all(np.isfinite(dens)) and np.all(dens >= 0)):
        raise ValueError(f"{p}: density must be finite and >= 0 (people per cell)")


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

    Raises:
        ValueError: a bad picture name, ``frames`` < 2, a bad evaluation file
            (:func:`load_eval_paths`), or ``index`` out of range.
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
