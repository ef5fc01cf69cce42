"""The one chunk store for resumable work: a plan of N items cut into chunks, each finished chunk one file.

A study that computes many independent items (Monte-Carlo roads, the paper's stage runs, a grid of designs)
cuts them into chunks of ``chunk_size`` items, ``[(0, c), (c, 2c), ..., (.., n_items)]`` (the last one
shorter), and keeps every finished chunk in ``FOLDER/chunks/chunk_<start>-<stop>.npz``, so that a killed run
continues where it stopped. :class:`ChunkStore` ``(folder, kind, spec, n_items, chunk_size, ...)`` owns
those files:

- :meth:`~ChunkStore.write` ``(start, stop, arrays)``: one chunk, any named arrays with a leading item axis
  ``(stop - start, ...)``, written under a temporary name and renamed (:func:`diffsusp.io.files.atomic_write`),
  so a killed run leaves only whole chunks. The file records its item range (and an ``item`` array), the
  chunk format ``diffsusp-<kind>-chunk/1``, the SHA-256 of the study's specification ``spec`` (a JSON
  document of everything that sets an item's numbers, not the chunk size nor the item count), the SHA-256 of
  the model's sources (:func:`code_hash`) and the SHA-256 of its own arrays.
- :meth:`~ChunkStore.read` ``(path)``: one chunk back after every check; a corrupt, truncated, foreign
  (other spec), stale (other model code), misaligned (not a chunk of this plan) or misnamed file raises
  :class:`~diffsusp.errors.ConfigError` naming the file with the remedy, in one line.
- :meth:`~ChunkStore.done` ``(resume=True)``: ``{(start, stop): arrays}`` of every chunk file present, each
  read and checked; without ``resume`` a folder that holds chunks is refused. On several hosts process 0's
  view is broadcast, so the processes never disagree on what is done.
- :meth:`~ChunkStore.prepare` ``(**extra)``: the folder, temporary files of a killed run removed, and
  ``FOLDER/plan.json`` (the spec, its hash and the code hash, plus ``extra``).
- :meth:`~ChunkStore.todo` ``(done)``, :meth:`~ChunkStore.concatenate` ``(done)``: the chunks still to
  compute, and the finished chunks' arrays joined in item order ``(n_items, ...)``.

On several hosts only process 0 writes (the others return the path); every process reads.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import zipfile
from typing import Optional, Sequence

import numpy as np

from ..errors import ConfigError
from ..runtime import MODEL_MODULES, code_hash  # noqa: F401  (the model's sources, which chunks record)
from .files import atomic_write, to_json, write_text


def digest(doc) -> str:
    """SHA-256 of a JSON document, keys sorted (the hash of a specification)."""
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def data_hash(arrays: dict) -> str:
    """SHA-256 of named arrays: names, dtypes, shapes and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode() + a.tobytes())
    return h.hexdigest()


def chunk_format(kind: str) -> str:
    """The format string of a kind's chunk files."""
    return f"diffsusp-{kind}-chunk/1"


def ranges(n_items: int, chunk_size: int) -> list:
    """[(start, stop)] of the chunks of ``n_items`` items, ``chunk_size`` each (the last one shorter)."""
    return [(a, min(a + chunk_size, n_items)) for a in range(0, n_items, chunk_size)]


def is_writer() -> bool:
    """Whether this process writes files: process 0 of a multi-host run (the only one otherwise)."""
    import jax

    return jax.process_index() == 0


class ChunkStore:
    """The chunk files of one plan in ``folder/chunks`` (see the module docstring).

    names: the arrays every chunk must hold (None: any). key: the option a bad file's error names.
    remedy: what to do with a bad file. differs: what a foreign spec may differ in, in words. plan_hint: the
    settings whose change misaligns the chunks, in words. code: the model-source hash (default
    :func:`code_hash`).
    """

    def __init__(self, folder: str, kind: str, spec, n_items: int, chunk_size: int, *,
                 names: Optional[Sequence[str]] = None, key: str = "--resume",
                 remedy: str = "delete it (its items are recomputed) or choose another output folder",
                 differs: str = "a different specification", plan_hint: str = "the chunk size or the item count",
                 code: Optional[str] = None):
        self.folder, self.kind, self.spec = folder, kind, spec
        self.format = chunk_format(kind)
        self.spec_hash = digest(spec)
        self.code_hash = code_hash() if code is None else code
        self.chunks = ranges(n_items, chunk_size)
        self.names = None if names is None else frozenset(names) | {"item"}
        self.key, self.remedy, self.differs, self.plan_hint = key, remedy, differs, plan_hint

    @property
    def chunk_folder(self) -> str:
        return os.path.join(self.folder, "chunks")

    def path(self, start: int, stop: int) -> str:
        return os.path.join(self.chunk_folder, f"chunk_{start:09d}-{stop:09d}.npz")

    def files(self) -> list:
        """The chunk files present, sorted."""
        return sorted(glob.glob(os.path.join(self.chunk_folder, "*.npz")))

    # ----------------------------------------------------------------------------------------- writing
    def prepare(self, **extra):
        """Make the folder, remove the temporary files of a killed run, write plan.json (process 0 only)."""
        if not is_writer():
            return
        os.makedirs(self.chunk_folder, exist_ok=True)
        for tmp in glob.glob(os.path.join(self.chunk_folder, ".*.tmp")):  # left by a run killed mid-write
            os.remove(tmp)
        plan = {"spec_hash": self.spec_hash, "code_hash": self.code_hash, "spec": self.spec, **extra}
        write_text(os.path.join(self.folder, "plan.json"), to_json(plan))

    def write(self, start: int, stop: int, arrays: dict) -> str:
        """Write one finished chunk atomically (process 0 only); returns its path."""
        arrays = {k: np.asarray(v) for k, v in arrays.items()}
        if any(len(a) != stop - start for a in arrays.values()):
            raise ValueError(f"chunk {start}..{stop - 1}: arrays of lengths {[len(a) for a in arrays.values()]}")
        arrays["item"] = np.arange(start, stop, dtype=np.int64)
        meta = {"format": self.format, "spec_hash": self.spec_hash, "code_hash": self.code_hash, "start": start,
                "stop": stop, "data_sha256": data_hash(arrays)}
        path = self.path(start, stop)
        if is_writer():
            atomic_write(path, lambda f: np.savez(f, meta=np.array(json.dumps(meta)), **arrays), "wb")
        return path

    # ----------------------------------------------------------------------------------------- reading
    def _bad(self, path: str, allowed: str):
        return ConfigError(self.key, path, allowed)

    def read(self, path: str) -> tuple:
        """((start, stop), arrays) of a chunk file after every check; ConfigError naming the file otherwise."""
        remedy = self.remedy
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
            raise self._bad(path, f"a readable chunk file: it is corrupt or truncated ({type(e).__name__}: "
                                  f"{' '.join(str(e).split())[:80]}); {remedy}") from None
        try:
            meta = json.loads(str(arrays.pop("meta")[()]))
            assert isinstance(meta, dict) and meta.get("format") == self.format
        except Exception:
            raise self._bad(path, f"a chunk file of diffsusp {self.kind} ({self.format}): it has no valid header; "
                                  f"{remedy}") from None
        if data_hash(arrays) != meta.get("data_sha256"):
            raise self._bad(path, "a chunk file whose arrays match their recorded SHA-256: they do not (the file "
                                  f"is corrupt); {remedy}")
        if meta.get("spec_hash") != self.spec_hash:
            raise self._bad(path, f"a chunk of this study: it belongs to another study ({self.differs}; spec hash "
                                  f"{str(meta.get('spec_hash'))[:12]} != {self.spec_hash[:12]}); {remedy}")
        if meta.get("code_hash") != self.code_hash:
            raise self._bad(path, "a chunk computed by this version of the model code: it was computed by "
                                  "another (the sources of the model modules changed since); " + remedy)
        start, stop = int(meta["start"]), int(meta["stop"])
        if (start, stop) not in set(self.chunks):
            raise self._bad(path, f"a chunk of this plan: items {start}..{stop - 1} are not one of its chunks "
                                  f"({self.plan_hint} changed since it was written); restore them, or " + remedy)
        n = stop - start
        if (self.names is not None and set(arrays) != self.names) or any(len(a) != n for a in arrays.values()) \
                or not np.array_equal(arrays.get("item"), np.arange(start, stop)):
            raise self._bad(path, "a chunk with the arrays of this study: its arrays differ; " + remedy)
        name = os.path.basename(self.path(start, stop))
        if os.path.basename(path) != name:
            raise self._bad(path, f"a chunk file named after its items ({name}); " + remedy)
        return (start, stop), arrays

    def done(self, resume: bool = True) -> dict:
        """{(start, stop): arrays} of the chunk files present, each checked (any bad file raises ConfigError).

        Without ``resume`` a folder holding chunk files is refused. On several hosts every process ends with
        the chunks process 0 found (each process reads them from the shared folder).
        """
        import jax

        found = self.files()
        if found and not resume:
            raise ConfigError("--out", self.folder, f"a folder without chunks of an earlier run ({len(found)} chunk "
                                                    f"file(s) in {self.chunk_folder}): pass --resume to continue "
                                                    "that run, or choose another --out")
        done = dict(self.read(path) for path in found)
        if jax.process_count() > 1:  # every process must agree on what is done: process 0's view wins
            from jax.experimental import multihost_utils

            from .batch import wait_for_hosts

            wait_for_hosts("the list of finished chunks")
            mask = np.array([c in done for c in self.chunks], dtype=np.int32)
            mask = np.asarray(multihost_utils.broadcast_one_to_all(mask))
            done = {c: done[c] for c, m in zip(self.chunks, mask) if m and c in done}
            if len(done) != int(mask.sum()):
                raise ConfigError("--out", self.folder, "the same chunk files on every host (a folder on a shared "
                                                        "file system)")
        return done

    def todo(self, done: dict) -> list:
        """The chunks of the plan not in ``done``, in item order."""
        return [c for c in self.chunks if c not in done]

    def concatenate(self, done: dict, names: Optional[Sequence[str]] = None) -> dict:
        """{name: (n_items, ...)}: the arrays of every chunk of the plan joined in item order (all must be done)."""
        if names is None:
            names = [k for k in done[self.chunks[0]] if k != "item"]
        return {name: np.concatenate([done[c][name] for c in self.chunks]) for name in names}
