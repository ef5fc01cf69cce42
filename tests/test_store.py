"""Tests of diffsusp.store: chunk files written and read back, every check of a bad file (one ConfigError naming
the file), the refusal of a folder with chunks without resume, the plan file and the cleaning of temporary
files. Pure NumPy: nothing is simulated."""

import json
import os

import numpy as np
import pytest

from diffsusp.io import store as S
from diffsusp.errors import ConfigError

SPEC = {"seed": 3, "cases": ["a", "b"]}


def _store(folder, spec=SPEC, n_items=10, chunk_size=4, **kw):
    return S.ChunkStore(str(folder), "toy", spec, n_items, chunk_size, names=["x", "flag"], **kw)


def _arrays(start, stop):
    return {"x": np.arange(start, stop) * 0.5, "flag": np.zeros(stop - start, dtype=np.int8)}


def _fill(store):
    for a, b in store.chunks:
        store.write(a, b, _arrays(a, b))


def _error(store, path):
    with pytest.raises(ConfigError) as e:
        store.read(path)
    assert e.value.key == "--resume" and e.value.value == path
    return str(e.value)


def test_ranges_and_round_trip(tmp_path):
    store = _store(tmp_path)
    assert store.chunks == [(0, 4), (4, 8), (8, 10)] == S.ranges(10, 4)
    store.prepare(extra={"chunk_size": 4})
    assert store.todo({}) == store.chunks
    _fill(store)
    assert [os.path.basename(p) for p in store.files()] == ["chunk_000000000-000000004.npz",
                                                           "chunk_000000004-000000008.npz",
                                                           "chunk_000000008-000000010.npz"]
    done = store.done()
    assert store.todo(done) == [] and set(done) == set(store.chunks)
    joined = store.concatenate(done, ["x", "flag"])
    np.testing.assert_array_equal(joined["x"], np.arange(10) * 0.5)
    assert joined["flag"].dtype == np.int8 and joined["flag"].shape == (10,)
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert plan == {"spec_hash": S.digest(SPEC), "code_hash": S.code_hash(), "spec": SPEC,
                    "extra": {"chunk_size": 4}}
    assert S.chunk_format("toy") == store.format == "diffsusp-toy-chunk/1"


def test_the_spec_hash_ignores_key_order():
    assert S.digest({"a": 1, "b": [1, 2]}) == S.digest({"b": [1, 2], "a": 1}) != S.digest({"a": 1, "b": [2, 1]})


def test_a_folder_with_chunks_needs_resume(tmp_path):
    store = _store(tmp_path)
    assert store.done(resume=False) == {}
    store.write(0, 4, _arrays(0, 4))
    with pytest.raises(ConfigError) as e:
        store.done(resume=False)
    assert e.value.key == "--out" and "--resume" in str(e.value)


def test_prepare_removes_temporary_files_of_a_killed_run(tmp_path):
    store = _store(tmp_path)
    os.makedirs(store.chunk_folder)
    tmp = os.path.join(store.chunk_folder, ".chunk_000000004-000000008.npz.999.tmp")
    with open(tmp, "wb") as f:
        f.write(b"partial")
    store.prepare()
    assert not os.path.exists(tmp) and store.files() == []


def test_every_bad_file_is_refused_with_its_name(tmp_path):
    store = _store(tmp_path, plan_hint="toy.chunk_size = 4")
    _fill(store)
    first, second = store.files()[:2]

    with open(second, "rb") as f:
        good = f.read()
    with open(second, "r+b") as f:
        f.truncate(len(good) // 2)
    assert "corrupt or truncated" in _error(store, second)

    with open(second, "wb") as f:
        f.write(good)
    with np.load(second) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(second, **{**arrays, "x": arrays["x"] + 1e-12})
    msg = _error(store, second)
    assert "SHA-256" in msg and "corrupt" in msg

    _store(tmp_path, spec={**SPEC, "seed": 4}).write(4, 8, _arrays(4, 8))
    assert "another study" in _error(store, second)

    _store(tmp_path, code="other code").write(4, 8, _arrays(4, 8))
    assert "another (the sources of the model modules changed since)" in _error(store, second)

    os.remove(second)
    _store(tmp_path, chunk_size=2).write(4, 6, _arrays(4, 6))
    misaligned = store.path(4, 6)
    msg = _error(store, misaligned)
    assert "items 4..5 are not one of its chunks (toy.chunk_size = 4 changed" in msg
    os.remove(misaligned)

    S.ChunkStore(str(tmp_path), "toy", SPEC, 10, 4).write(4, 8, {"x": np.zeros(4)})
    assert "its arrays differ" in _error(store, second)

    os.replace(first, os.path.join(store.chunk_folder, "renamed.npz"))
    assert "named after its items (chunk_000000000-000000004.npz)" in _error(
        store, os.path.join(store.chunk_folder, "renamed.npz"))

    stray = os.path.join(store.chunk_folder, "notes.npz")
    np.savez(stray, x=np.zeros(3))
    assert "no valid header" in _error(store, stray)
    with pytest.raises(ConfigError):  # done() reads every file
        store.done()
