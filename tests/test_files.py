"""crowdpilot.files: atomic writes, JSON objects read with named errors, stored results."""

import json
import os
import stat

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdpilot.files import (
    KEY,
    read_json_object,
    store_result,
    stored_result,
    write_atomic,
    write_gif_atomic,
    write_json_atomic,
    write_text_atomic,
)


def test_a_failed_write_leaves_the_old_file_and_no_temporary_file(tmp_path):
    path = tmp_path / "page.md"
    path.write_text("old", encoding="utf-8")

    def half_then_fail(f):
        f.write("new and half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        write_atomic(path, half_then_fail)
    assert path.read_text(encoding="utf-8") == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["page.md"]


def test_binary_and_json_writes_replace_the_file_whole(tmp_path):
    path = tmp_path / "blob.bin"
    write_atomic(path, lambda f: f.write(b"\x00\xff"), "wb")
    assert path.read_bytes() == b"\x00\xff"
    write_json_atomic(tmp_path / "a.json", {"x": [1, 2.5, None]})
    assert (tmp_path / "a.json").read_text(encoding="utf-8").endswith("\n")
    assert json.loads((tmp_path / "a.json").read_text(encoding="utf-8")) == {"x": [1, 2.5, None]}
    with pytest.raises(ValueError, match="mode"):
        write_atomic(path, lambda f: None, "a")


def test_a_gif_reads_back_frame_for_frame_and_bad_frames_leave_no_file(tmp_path):
    import imageio.v3 as iio

    frames = np.zeros((3, 8, 10, 3), dtype=np.uint8)
    for k in range(3):
        frames[k, :, : 3 * (k + 1)] = (255, 0, 0)  # a red bar growing frame by frame
    path = tmp_path / "a.gif"
    write_gif_atomic(path, frames, duration_ms=100.0)
    back = iio.imread(path)
    assert back.shape == frames.shape
    np.testing.assert_array_equal(back, frames)
    with pytest.raises(ValueError, match=r"b\.gif.*\(F, H, W, 3\)"):
        write_gif_atomic(tmp_path / "b.gif", frames[..., 0], duration_ms=100.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif"]


@settings(max_examples=30, deadline=None)
@given(st.text())
def test_text_written_atomically_reads_back_unchanged(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("t") / "f.txt"
    write_text_atomic(path, text)
    assert path.read_bytes().decode("utf-8") == text


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (b"\xff\xfe{", "not UTF-8"),
        (b'{"a": ', "not valid JSON"),
        (b"[1, 2]", "expected a JSON object, got list"),
        (b'{"a": 1}', "missing key"),
    ],
)
def test_a_damaged_json_object_is_an_error_naming_the_file(tmp_path, content, reason):
    path = tmp_path / "run.json"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=reason) as err:
        read_json_object(path, "run config", required=("b",))
    assert str(path) in str(err.value) and "run config" in str(err.value)


def test_a_stored_result_is_reused_only_for_the_same_inputs(tmp_path):
    path = tmp_path / "eval.json"
    key = {"episodes": 4, "seed": 10_000, "code_digest": "abc", "options": [1, 2]}
    assert stored_result(path, key) is None  # nothing stored yet
    stored = store_result(path, key, {"eval": {"success_rate": 0.5}})
    assert stored == {KEY: key, "eval": {"success_rate": 0.5}}
    assert stored_result(path, key) == stored
    assert stored_result(path, {**key, "code_digest": "def"}) is None
    assert stored_result(path, {**key, "episodes": 5}) is None
    with pytest.raises(ValueError, match="own"):
        store_result(path, key, {KEY: 1})


def test_a_stored_result_laid_out_by_another_writer_is_matched_by_key_of(tmp_path):
    path = tmp_path / "eval.json"
    write_json_atomic(path, {"episodes": 4, "seed": 1, "success_rate": 1.0})

    def inputs(d):
        return [d.get("episodes"), d.get("seed")]

    assert stored_result(path, [4, 1], key_of=inputs)["success_rate"] == 1.0
    assert stored_result(path, [4, 2], key_of=inputs) is None


def test_a_damaged_store_is_an_error_not_a_silent_recomputation(tmp_path):
    path = tmp_path / "first_second.json"
    path.write_text('{"key": {"episodes": 3}, "lower": [', encoding="utf-8")
    with pytest.raises(ValueError, match=r"oracle result.*delete the file") as err:
        stored_result(path, {"episodes": 3}, "oracle result")
    assert str(path) in str(err.value)


@pytest.mark.parametrize(("umask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_an_atomic_write_gets_the_mode_a_plain_open_would(tmp_path, monkeypatch, umask, mode):
    import crowdpilot.files

    monkeypatch.setattr(crowdpilot.files, "_UMASK", umask)  # the mask read at import
    old = os.umask(umask)
    try:
        write_json_atomic(tmp_path / "r.json", {"a": 1})
        (tmp_path / "plain").write_text("x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "r.json").stat().st_mode) == mode
    assert stat.S_IMODE((tmp_path / "plain").stat().st_mode) == mode
