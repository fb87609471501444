"""crowdpilot.provenance: the code digest changes with the code, not with its docs or layout."""

from pathlib import Path

import pytest

import crowdpilot
from crowdpilot.provenance import (
    DIGEST_CHARS,
    RUN_CODE_FILE,
    code_digest,
    script_digest,
    set_aside,
    source_digest,
    stamp_run,
)

MODULE = '''"""A module."""

LIMIT = 1.0


class Config:
    """Options."""

    speed: float = 0.5
    """Metres per second."""

    def g(self):
        """Nested."""

        def h():
            """Innermost."""
            return f"{self.speed}"

        return h


def f(x):
    """Twice x."""
    return 2 * x
'''


def _tree(root: Path, text: str = MODULE, name: str = "m.py") -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / name).write_text(text, encoding="utf-8")
    return root


def test_docs_comments_and_layout_do_not_change_the_digest(tmp_path):
    base = source_digest(_tree(tmp_path / "a"))
    assert len(base) == DIGEST_CHARS and int(base, 16) >= 0
    reworded = MODULE.replace('"""Twice x."""', '"""Double x, in metres."""')
    commented = MODULE.replace("LIMIT = 1.0", "LIMIT = 1.0  # the cost limit\n\n")
    reformatted = MODULE.replace("return 2 * x", "return (2 *\n            x)")
    undocumented = MODULE.replace('    """Twice x."""\n', "")
    attribute = MODULE.replace('"""Metres per second."""', '"""Speed, m/s."""')
    nested = MODULE.replace('"""Innermost."""', '"""Deep inside."""')
    klass = MODULE.replace('    """Options."""\n', "")
    texts = (reworded, commented, reformatted, undocumented, attribute, nested, klass)
    for i, text in enumerate(texts):
        assert source_digest(_tree(tmp_path / f"b{i}", text)) == base
    _tree(tmp_path / "a" / "__pycache__", "x = (", name="stale.py")  # not a source: skipped
    assert source_digest(tmp_path / "a") == base


def test_code_changes_change_the_digest(tmp_path):
    base = source_digest(_tree(tmp_path / "a"))
    changed = [
        MODULE.replace("LIMIT = 1.0", "LIMIT = 2.0"),
        MODULE.replace("2 * x", "3 * x"),
        MODULE.replace("def f(x):", "def f(x=1):"),
        MODULE.replace('f"{self.speed}"', 'f"{self.speed:.1f}"'),  # not a docstring
        MODULE.replace("speed: float = 0.5", "speed: float = 0.25"),
    ]
    for i, text in enumerate(changed):
        assert source_digest(_tree(tmp_path / f"b{i}", text)) != base
    assert source_digest(_tree(tmp_path / "renamed", name="n.py")) != base
    extra = _tree(tmp_path / "extra")
    (extra / "other.py").write_text("y = 1\n", encoding="utf-8")
    assert source_digest(extra) != base
    data = _tree(tmp_path / "data")
    (data / "open.toml").write_text("[map]\nwidth = 10.0\n", encoding="utf-8")
    with_data = source_digest(data)
    assert with_data != base
    (data / "open.toml").write_text("[map]\nwidth = 12.0\n", encoding="utf-8")
    now = source_digest(data)
    assert now != with_data  # scenario files change what the envs do
    (data / ".#m.py").write_text("x = (", encoding="utf-8")  # an editor's lock file
    (data / "m.pyc").write_bytes(b"\0")
    assert source_digest(data) == now  # skipped: not sources


def test_bad_sources_are_named(tmp_path):
    broken = _tree(tmp_path / "a", MODULE + "\ndef (:\n", name="broken.py")
    with pytest.raises(ValueError, match=r"broken\.py: cannot digest"):
        source_digest(broken)
    with pytest.raises(FileNotFoundError, match="not a directory"):
        source_digest(tmp_path / "missing")


def test_code_digest_is_the_same_in_any_clone_and_follows_its_code(tmp_path):
    """A run trained in one clone is reused in another (CI's, a user's): paths do not count."""
    import shutil

    here = Path(crowdpilot.__file__).resolve().parent
    clone = tmp_path / "elsewhere" / "crowdpilot"
    shutil.copytree(here, clone, ignore=shutil.ignore_patterns("__pycache__"))
    assert source_digest(clone) == code_digest()
    (clone / "__pycache__").mkdir(exist_ok=True)
    (clone / "__pycache__" / "x.cpython-311.pyc").write_bytes(b"\0")  # compiled: skipped
    assert source_digest(clone) == code_digest()
    provenance = clone / "provenance.py"
    text = provenance.read_text(encoding="utf-8")
    assert "DIGEST_CHARS = 12" in text
    provenance.write_text(text.replace("DIGEST_CHARS = 12", "DIGEST_CHARS = 13"), "utf-8")
    assert source_digest(clone) != code_digest()


def test_runs_record_every_code_that_trained_them(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    assert stamp_run(run, continues=False) == code_digest()
    assert stamp_run(run, continues=True) == code_digest()  # resumed by the same code
    (run / RUN_CODE_FILE).write_text('{"code_digests": ["aaaaaaaaaaaa"]}', encoding="utf-8")
    assert stamp_run(run, continues=True) == f"aaaaaaaaaaaa+{code_digest()}"
    assert stamp_run(run, continues=False) == code_digest()  # trained again from scratch
    (run / RUN_CODE_FILE).unlink()
    assert stamp_run(run, continues=True) == f"unknown+{code_digest()}"  # older run
    (run / RUN_CODE_FILE).write_text('{"code_digests": "abc"}', encoding="utf-8")
    with pytest.raises(ValueError, match="code_digests must be a list"):
        stamp_run(run, continues=True)


def test_set_aside_keeps_every_old_run(tmp_path):
    run = tmp_path / "Goal1_ppo"
    for k in (1, 2):
        run.mkdir()
        (run / "metrics.json").write_text(str(k), encoding="utf-8")
        assert set_aside(run) == tmp_path / f"Goal1_ppo.stale{k}"
    assert not run.exists()
    assert (tmp_path / "Goal1_ppo.stale2" / "metrics.json").read_text() == "2"


def test_script_digest_ignores_docs_and_layout_but_not_code(tmp_path):
    a = tmp_path / "a.py"
    a.write_text('"""Doc."""\n\nX = 1\n\n\ndef f():\n    """Doc."""\n    return X  # why\n')
    base = script_digest(a)
    a.write_text('"""Other doc."""\nX = 1\ndef f():\n    return X\n')
    assert script_digest(a) == base  # docstrings, comments and blank lines
    a.write_text('"""Doc."""\nX = 2\ndef f():\n    return X\n')
    assert script_digest(a) != base  # a constant
    b = tmp_path / "b.py"
    b.write_text("X = 1\n")
    assert script_digest(a, b) != script_digest(a)
    b.write_text("def (:\n")
    with pytest.raises(ValueError, match=r"b\.py: cannot digest this"):
        script_digest(a, b)
    with pytest.raises(ValueError, match=r"missing\.py"):
        script_digest(tmp_path / "missing.py")
