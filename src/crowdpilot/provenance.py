"""Which code produced a result: a digest of crowdpilot's code, blind to docs and layout.

Design:
    The result scripts (``scripts/*_results.py``) reuse stored runs and evaluations whose
    configuration matches, so a result computed by older code could be presented as the
    current code's. :func:`code_digest` names the code instead: the SHA-256 of the Python
    version (``major.minor``: :func:`ast.dump` differs between versions) and, over the
    package's files in path order, each path with, for a ``.py`` file, the ``ast.dump`` of its
    syntax tree without string statements (docstrings of modules, classes, functions and
    attributes) and, for any other file (the scenario TOML files the envs load), its bytes.
    Comments, docstrings, blank lines and formatting of the Python code do not change it;
    anything else does: a statement, a constant, a default, a scenario file, a new or renamed
    module, anywhere in the package (so any edit of code outside ``irl`` invalidates the IRL
    caches too: coarse, but never stale). Hidden files and ``__pycache__`` are skipped.

    Training runs record the digests of the code that trained them in ``code.json``
    (:func:`stamp_run`, one more per ``--resume`` under other code) and the result in
    ``metrics.json``; evaluations record theirs in their JSON (``code_digest``). The result
    scripts compute a stored row again when its digest differs from the current one.

    It is a digest of crowdpilot only: the versions of numpy, torch, Stable-Baselines3 and
    the CPU's kernels can still change a result (docs/grid_results.md has an example).
"""

from __future__ import annotations

import ast
import functools
import hashlib
import sys
from pathlib import Path

#: Hex digits of the digest kept in results (48 bits: collisions are not a concern here).
DIGEST_CHARS = 12
#: Name of the file in a run directory listing the digests of the code that trained it.
RUN_CODE_FILE = "code.json"


class _DropStringStatements(ast.NodeTransformer):
    """Removes every statement that is a bare string (what docstrings are)."""

    def generic_visit(self, node: ast.AST) -> ast.AST:
        for name, value in ast.iter_fields(node):
            if isinstance(value, list) and value and isinstance(value[0], ast.stmt):
                kept = [
                    s
                    for s in value
                    if not (
                        isinstance(s, ast.Expr)
                        and isinstance(s.value, ast.Constant)
                        and isinstance(s.value.value, str)
                    )
                ]
                setattr(node, name, kept)
        return super().generic_visit(node)


def _skipped(rel: Path) -> bool:
    return any(p == "__pycache__" or p.startswith(".") for p in rel.parts) or rel.suffix == ".pyc"


def source_digest(root: Path) -> str:
    """Digest (:data:`DIGEST_CHARS` hex digits) of the package under ``root``.

    See the module docstring for what it covers.

    Raises:
        ValueError: a file under ``root`` cannot be read or a ``.py`` file is not valid
            Python (the file is named).
        FileNotFoundError: ``root`` is not a directory.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: not a directory of Python sources")
    h = hashlib.sha256(f"python {sys.version_info.major}.{sys.version_info.minor}\0".encode())
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = path.relative_to(root)
        if _skipped(rel):
            continue
        h.update(rel.as_posix().encode() + b"\0" + _digested_bytes(path) + b"\0")
    return h.hexdigest()[:DIGEST_CHARS]


def _digested_bytes(path: Path) -> bytes:
    """What a digest covers of one file (``ValueError`` naming a file it cannot read).

    A ``.py`` file's syntax tree without string statements; any other file's bytes.
    """
    try:
        data = path.read_bytes()
        if path.suffix == ".py":
            tree = _DropStringStatements().visit(ast.parse(data, filename=str(path)))
            data = ast.dump(tree).encode()
    except (OSError, SyntaxError, ValueError) as exc:
        raise ValueError(f"{path}: cannot digest this source file ({exc})") from exc
    return data


def script_digest(*paths: str | Path) -> str:
    """Digest (:data:`DIGEST_CHARS` hex digits) of files outside the package.

    For the ``scripts/`` whose own code computes a cached result (:func:`code_digest` does
    not cover them), by the rules of :func:`source_digest`: docstrings, comments and layout
    do not change it. The files are named by their file names, not their directories.

    Raises:
        ValueError: a file cannot be read or is not valid Python (named).
    """
    h = hashlib.sha256(f"python {sys.version_info.major}.{sys.version_info.minor}\0".encode())
    for path in map(Path, paths):
        h.update(path.name.encode() + b"\0" + _digested_bytes(path) + b"\0")
    return h.hexdigest()[:DIGEST_CHARS]


@functools.cache
def code_digest() -> str:
    """:func:`source_digest` of the installed ``crowdpilot`` package, computed once.

    Computed at the first call, so callers call it before they start working.
    """
    return source_digest(Path(__file__).resolve().parent)


def stamp_run(out: Path, continues: bool) -> str:
    """Record this code in run directory ``out``; returns the run's ``code_digest``.

    The record is :data:`RUN_CODE_FILE`; the result goes to the run's ``metrics.json``.
    A run that starts from scratch gets ``[code_digest()]``. A run that ``continues`` from
    stored weights (``--resume``) keeps its list and appends this code's digest if it is new
    (``"unknown"`` first for a run trained before runs recorded it), so a run trained by
    several versions reports them joined by ``+`` and matches none.

    Raises:
        ValueError: ``code.json`` exists but is damaged (named).
    """
    from crowdpilot.files import read_json_object, write_json_atomic

    path = Path(out) / RUN_CODE_FILE
    digests: list[str] = []
    if continues and path.is_file():
        digests = read_json_object(path, "run code record", required=("code_digests",))[
            "code_digests"
        ]
        if not isinstance(digests, list) or not all(isinstance(d, str) for d in digests):
            raise ValueError(f"{path}: code_digests must be a list of strings, got {digests!r}")
    elif continues:
        digests = ["unknown"]
    if code_digest() not in digests:
        digests = [*digests, code_digest()]
    write_json_atomic(path, {"code_digests": digests})
    return "+".join(digests)


def set_aside(run: Path) -> Path:
    """Rename run directory ``run`` to the first free ``<name>.stale<k>``; the new path.

    The run can then be trained again without losing the old one.
    """
    run = Path(run)
    k = 1
    while (aside := run.with_name(f"{run.name}.stale{k}")).exists():
        k += 1
    run.rename(aside)
    return aside
