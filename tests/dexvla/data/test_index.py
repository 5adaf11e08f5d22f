"""index_cache.json: built once, reused while fresh, rebuilt when stale (sizes/mtimes) or corrupt."""

from __future__ import annotations

import json
import os

import pytest

from dexvla.data.index import read_cache
from dexvla.data.reader import DexdataReader

from .helpers import make_dataset


@pytest.fixture()
def ds(tmp_path):
    return make_dataset(tmp_path / "ds", episodes=3, length=6, size=(16, 16))


def cache_path(ds):
    return ds / "jsonl" / "index_cache.json"


def test_writer_leaves_a_fresh_dexbotic_style_cache(ds):
    cache, problem = read_cache(ds)
    assert problem is None
    assert cache["data"] == {"ep_000001.jsonl": 6, "ep_000002.jsonl": 6, "ep_000003.jsonl": 6}
    md = cache["meta_data"]
    assert (md["total_samples"], md["total_jsonl_files"], md["fps"]) == (18, 3, 10.0)
    assert md["cameras"][0]["name"] == "cam_high" and md["non_delta_dims"] == [6]


def test_fresh_cache_is_reused_not_rewritten(ds):
    before = cache_path(ds).stat().st_mtime_ns
    DexdataReader(ds)
    assert cache_path(ds).stat().st_mtime_ns == before


def test_same_line_count_but_edited_file_is_stale(ds):
    """An edit that keeps the number of lines is still noticed (size and mtime, not only counts)."""
    jl = ds / "jsonl" / "ep_000002.jsonl"
    lines = jl.read_text().splitlines()
    lines[0] = lines[0].replace('"is_robot":true', '"is_robot":true,"note":"edited"')
    jl.write_text("\n".join(lines) + "\n")
    assert read_cache(ds)[1].startswith("stale: ep_000002.jsonl changed")
    r = DexdataReader(ds)
    assert read_cache(ds)[1] is None and len(r) == 18


def test_appended_lines_and_removed_episodes_are_picked_up(ds):
    jl = ds / "jsonl" / "ep_000001.jsonl"
    first = jl.read_text().splitlines()[0]
    with open(jl, "a") as f:
        f.write(first + "\n")
    assert len(DexdataReader(ds)) == 19
    (ds / "jsonl" / "ep_000003.jsonl").unlink()
    r = DexdataReader(ds)
    assert (r.num_episodes, len(r)) == (2, 13)


def test_meta_json_change_makes_the_cache_stale(ds):
    meta = json.loads((ds / "meta.json").read_text())
    meta["robot"] = "renamed"
    (ds / "meta.json").write_text(json.dumps(meta))
    assert "meta.json changed" in read_cache(ds)[1]
    DexdataReader(ds)
    assert json.loads(cache_path(ds).read_text())["meta_data"]["robot"] == "renamed"


@pytest.mark.parametrize("content, reason", [
    ("{not json", "corrupt: cache is not valid JSON"),
    ('{"data": []}', "corrupt: expected"),
    ('{"meta_data": {}, "data": {"ep_000001.jsonl": 6, "ep_000002.jsonl": 6, "ep_000003.jsonl": 6}}',
     "stale: written by a tool that records no file stats"),
])
def test_corrupt_or_foreign_cache_is_rebuilt(ds, content, reason):
    cache_path(ds).write_text(content)
    assert read_cache(ds)[1].startswith(reason)
    assert len(DexdataReader(ds)) == 18
    assert read_cache(ds)[1] is None


def test_wrong_counts_are_caught(ds):
    cache = json.loads(cache_path(ds).read_text())
    cache["data"]["ep_000001.jsonl"] = 7
    cache_path(ds).write_text(json.dumps(cache))
    os.utime(cache_path(ds))
    assert read_cache(ds)[1].startswith("corrupt: total_samples")


def test_write_cache_false_and_read_only_datasets(ds, monkeypatch):
    cache_path(ds).unlink()
    DexdataReader(ds, write_cache=False)
    assert not cache_path(ds).exists()
    os.chmod(ds / "jsonl", 0o555)
    try:
        if os.access(ds / "jsonl", os.W_OK):  # root ignores permissions: fail the write as EROFS would
            import dexvla.data.index as index

            def refuse(*a, **k):
                raise PermissionError(30, "Read-only file system")

            monkeypatch.setattr(index, "write_json_atomic", refuse)
        assert len(DexdataReader(ds)) == 18
        assert not cache_path(ds).exists()
    finally:
        os.chmod(ds / "jsonl", 0o755)


def test_frame_count_disagreeing_with_the_index_is_an_error(ds):
    r = DexdataReader(ds)
    jl = ds / "jsonl" / "ep_000001.jsonl"
    jl.write_text("\n".join(jl.read_text().splitlines()[:4]) + "\n")
    from dexvla.data.errors import DexdataError

    with pytest.raises(DexdataError, match="has 4 frames, the index says 6"):
        r.table(0)
