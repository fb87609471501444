"""Small pieces shared by the learners (cost-aware SB3 vector env, files)."""

from __future__ import annotations

import os
import pickle
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from crowdpilot.files import read_json_object


def save_model_atomic(model: Any, path: str | Path) -> None:
    """``model.save`` to ``path`` atomically: a temp sibling in the same directory, renamed.

    The temp name keeps ``path``'s suffix (SB3 appends ``.zip`` to names without it); it is
    removed if the save fails, so ``path`` is either the old file or the complete new one.
    """
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    try:
        model.save(str(tmp))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def load_error_reason(exc: BaseException, limit: int = 300) -> str:
    """Why a model file did not load, on one line (at most ``limit`` characters).

    torch's multi-line ``weights_only`` refusal (which suggests unpickling the file) becomes a
    short statement; any other message has its whitespace collapsed and is cut.
    """
    if isinstance(exc, pickle.UnpicklingError):
        return "not a torch weights file that loads with weights_only=True"
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def check_resume_config(out: Path, config: dict[str, Any], *budget_keys: str) -> None:
    """Refuse to resume the run in ``out`` with a config other than its ``config.json``.

    The ``budget_keys`` (``"steps"`` and ``"max_wall_s"``, or ``"episodes"``) may change: a
    resumed run may train longer.

    Raises:
        ValueError: naming the run and the keys that differ (or a corrupt ``config.json``).
    """
    old = read_json_object(out / "config.json", "run config")
    if diff := config_diff(old, config, ignore=budget_keys):
        raise ValueError(f"{out}: --resume with a different config than the run's ({diff})")


def config_diff(old: dict[str, Any], new: dict[str, Any], ignore: Iterable[str] = ()) -> list[str]:
    """The keys (sorted) whose values differ between two run configs.

    A key only one of them has counts as ``None`` in the other. Keys in ``ignore`` are not
    compared (e.g. the training budget, which a resume may raise).
    """
    keys = (set(old) | set(new)) - set(ignore)
    return sorted(k for k in keys if old.get(k) != new.get(k))


def load_npz(path: Path, what: str) -> dict[str, NDArray[Any]]:
    """Every array of the ``.npz`` archive ``path``, a ``what`` (never unpickles).

    Raises:
        ValueError: naming ``path``: missing, not an ``.npz`` archive, unreadable entries.
    """
    if not Path(path).is_file():
        raise ValueError(f"{path}: {what} not found")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: corrupt {what}: not an .npz archive")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"{path}: corrupt {what} ({exc})") from exc
