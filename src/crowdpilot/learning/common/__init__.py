"""Small pieces shared by the learners (cost-aware SB3 vector env, files)."""

from __future__ import annotations

import json
import os
import pickle
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray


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


def read_json_object(path: Path, what: str, required: Iterable[str] = ()) -> dict[str, Any]:
    """The JSON object (with the ``required`` keys) in the file ``path``, a ``what``.

    Raises:
        ValueError: naming ``path``: not UTF-8 text, not JSON, not an object, a key missing.
        OSError: the file cannot be read.
    """
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{path}: corrupt {what}: not UTF-8 text ({exc.reason} at byte {exc.start})"
        ) from exc
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: corrupt {what}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(
            f"{path}: corrupt {what}: expected a JSON object, got {type(data).__name__}"
        )
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{path}: corrupt {what}: missing key(s) {', '.join(missing)}")
    return data


def check_resume_config(out: Path, config: dict[str, Any], budget_key: str) -> None:
    """Refuse to resume the run in ``out`` with a config other than its ``config.json``.

    ``budget_key`` (``"steps"`` or ``"episodes"``) may change: a resumed run may train longer.

    Raises:
        ValueError: naming the run and the keys that differ (or a corrupt ``config.json``).
    """
    old = read_json_object(out / "config.json", "run config")
    a = {k: v for k, v in old.items() if k != budget_key}
    b = {k: v for k, v in config.items() if k != budget_key}
    if a != b:
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        raise ValueError(f"{out}: --resume with a different config than the run's ({diff})")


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
