"""Files written whole or not at all, read with errors that name them, and stored results.

Design:
    Every file crowdpilot writes (run records, checkpoints' JSON, evaluations, trace sets,
    the result scripts' caches and pages) goes through :func:`write_atomic`: the content is
    written to a temporary sibling in the same directory and renamed over the target
    (``os.replace``, atomic on POSIX), so a reader sees the old file or the complete new one,
    never a half-written one, and a failed write removes its temporary file. Animations
    (:func:`write_gif_atomic`) and figures go the same way in binary mode.

    JSON files read back are objects with known keys; :func:`read_json_object` turns a
    damaged one (not UTF-8, not JSON, not an object, a key missing) into a ``ValueError``
    that names the file and what it was meant to be.

    Stored results: a long computation (an evaluation, an oracle table) is kept as a JSON
    object with a ``key``, the inputs that made it (episodes, seeds, options and the
    :func:`~crowdpilot.provenance.code_digest`). :func:`stored_result` returns it only when
    the key is equal to the caller's; :func:`store_result` writes it. A damaged store is an
    error, not a silent recomputation (it may be the only copy of hours of work).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO, Any

#: The member of a stored result holding the inputs that made it.
KEY = "key"


def write_atomic(path: str | Path, write: Callable[[IO[Any]], object], mode: str = "w") -> None:
    """Call ``write(f)`` on a temporary sibling of ``path`` opened with ``mode``, then rename.

    ``mode`` is ``"w"`` (UTF-8 text) or ``"wb"``. On any exception the temporary file is
    removed and ``path`` is left as it was. The file gets the permissions of a new file
    (``0666`` less the umask at import), not the temporary file's private ``0600``.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        # mkstemp makes the file private (0600); a result gets a new file's mode instead
        with contextlib.suppress(OSError):  # file systems without modes (vfat, SMB) keep theirs
            os.fchmod(fd, 0o666 & ~_UMASK)
        if mode == "w":
            with os.fdopen(fd, mode, encoding="utf-8") as f:
                write(f)
        else:
            with os.fdopen(fd, mode) as f:
                write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _read_umask() -> int:
    """The process's file-creation mask (read once, at import: reading it means setting it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`write_atomic`)."""
    write_atomic(path, lambda f: f.write(text))


def write_gif_atomic(path: str | Path, frames: Any, duration_ms: float) -> None:
    """Write ``frames`` (``(F, H, W, 3)`` uint8 RGB) to ``path`` as a looping GIF, atomically.

    ``duration_ms`` is each frame's display time in milliseconds (imageio's pillow plugin).
    """
    import imageio.v3 as iio
    import numpy as np

    images = np.asarray(frames)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"{path}: GIF frames must have shape (F, H, W, 3), got {images.shape}")
    write_atomic(
        path,
        lambda f: iio.imwrite(f, images, extension=".gif", duration=duration_ms, loop=0),
        "wb",
    )


def write_json_atomic(path: str | Path, data: Any) -> None:
    """Write ``data`` as indented JSON (and a final newline) to ``path`` atomically."""
    write_text_atomic(path, json.dumps(data, indent=2) + "\n")


def read_json_object(path: str | Path, what: str, required: Iterable[str] = ()) -> dict[str, Any]:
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


def stored_result(
    path: str | Path,
    key: Any,
    what: str = "stored result",
    key_of: Callable[[dict[str, Any]], Any] | None = None,
) -> dict[str, Any] | None:
    """The result stored at ``path`` if the inputs that made it equal ``key``, else None.

    ``key`` is any JSON value (compared after a round trip, so use lists, not tuples). The
    stored inputs are the object's :data:`KEY` member, or ``key_of(object)`` for files
    another writer laid out (e.g. ``crowdpilot evaluate``'s JSON, whose inputs are top-level
    members). A missing file is None (nothing stored yet).

    Raises:
        ValueError: the file exists but is not a JSON object (named, with ``what``; delete it
            to compute the result again).
    """
    path = Path(path)
    if not path.is_file():
        return None
    try:
        data = read_json_object(path, what)
    except ValueError as exc:
        raise ValueError(f"{exc}; delete the file to compute it again") from exc
    stored = data.get(KEY) if key_of is None else key_of(data)
    return data if stored == key else None


def store_result(path: str | Path, key: Any, result: dict[str, Any]) -> dict[str, Any]:
    """Write ``result`` with its inputs ``key`` to ``path`` atomically; returns what was stored.

    The stored object is ``result`` with :data:`KEY` set to ``key``
    (:func:`stored_result` reads it back).
    """
    if KEY in result:
        raise ValueError(f"a result to store must not have a {KEY!r} member of its own")
    data = {KEY: key, **result}
    write_json_atomic(path, data)
    return data
