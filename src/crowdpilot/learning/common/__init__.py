"""Small pieces shared by the learners (cost-aware SB3 vector env, files)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any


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
