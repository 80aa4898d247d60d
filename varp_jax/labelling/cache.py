"""Append-only, crash-tolerant JSON-lines store of VLM query records (``labels.jsonl``).

Each record is one JSON object on one line, keyed by ``record["key"]`` (a hash of everything
that determines the answer: images, prompt version and texts, model, parameters). Records are
written with a single ``os.write`` on an ``O_APPEND`` descriptor, so a line is either fully
there or (after a crash mid-write) a torn fragment at the very end; fragments and other
unreadable lines are skipped on load and counted in ``n_bad_lines``. Writes are flushed
immediately (``fsync`` optional). Several processes may append to one store (a shared cache):
``get`` re-reads whatever other writers appended since the last read before reporting a miss. A write
that fails (no space, no permission) raises :class:`varp_jax.run_io.RunWriteError`: the records before it
stay as they were, and at most a torn fragment of the failed one is left at the end (skipped on load).

:func:`label_cached` labels a feedback session's queries through it: a scripted teacher's answers are
stored here too (keyed by a hash of the two segments), so a resumed run asks no pair twice.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


def image_digest(image: np.ndarray) -> str:
    """SHA-256 of an image's dtype, shape and bytes."""
    arr = np.ascontiguousarray(image)
    h = hashlib.sha256(f"{arr.dtype.str}{arr.shape}".encode())
    h.update(arr.tobytes())
    return h.hexdigest()


def query_key(payload: dict) -> str:
    """Stable SHA-256 of a JSON-serialisable description of a query."""
    blob = json.dumps(payload, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(blob.encode()).hexdigest()


class LabelStore:
    """A ``labels.jsonl`` file with an in-memory index ``key -> record`` (last record wins)."""

    def __init__(self, path: str | Path, fsync: bool = False, run_dir: str | Path | None = None) -> None:
        """Open (creating parent folders) and index ``path``.

        Args:
            path: the JSON-lines file.
            fsync: ``os.fsync`` after every record (survives power loss, slower).
            run_dir: the run that writes it (named in a failed write's report; default: the file's folder).
        """
        self.path = Path(path).expanduser()
        self.run_dir = Path(run_dir) if run_dir is not None else self.path.parent
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fsync = fsync
        self.n_bad_lines = 0
        self._index: dict[str, dict] = {}
        self._order: list[str] = []
        self._offset = 0
        self._lock = threading.Lock()
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self._repair_tail()
        self._read_new()

    def _repair_tail(self) -> None:
        """End a torn last line with a newline, so the next record starts on a line of its own."""
        size = os.path.getsize(self.path)
        if size == 0:
            return
        with open(self.path, "rb") as f:
            f.seek(size - 1)
            if f.read(1) != b"\n":
                try:
                    os.write(self._fd, b"\n")
                except OSError:  # a full disk: the store stays readable, and put() starts a new line itself
                    pass

    def _read_new(self) -> None:
        """Index complete lines appended since the last read (a trailing partial line is left)."""
        with open(self.path, "rb") as f:
            f.seek(self._offset)
            data = f.read()
        end = data.rfind(b"\n")
        if end < 0:
            return
        self._offset += end + 1
        for line in data[: end + 1].splitlines():
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                key = rec["key"]
            except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
                self.n_bad_lines += 1
                continue
            if key not in self._index:
                self._order.append(key)
            self._index[key] = rec

    def _ends_with_newline(self) -> bool:
        size = os.fstat(self._fd).st_size
        if size == 0:
            return True
        with open(self.path, "rb") as f:
            f.seek(size - 1)
            return f.read(1) == b"\n"

    def get(self, key: str) -> dict | None:
        """The record for ``key``, or ``None`` (after checking for records other writers added)."""
        with self._lock:
            rec = self._index.get(key)
            if rec is None:
                self._read_new()
                rec = self._index.get(key)
            return rec

    def put(self, record: dict) -> None:
        """Append one record (must have a ``"key"``) and flush it to the file."""
        line = (json.dumps(record, ensure_ascii=False, separators=(",", ":")) + "\n").encode("utf-8")
        with self._lock:
            try:
                if not self._ends_with_newline():  # another writer crashed mid-line
                    line = b"\n" + line
                view = memoryview(line)
                while view:  # a short write (a nearly full disk) goes on with the rest
                    view = view[os.write(self._fd, view):]
                if self.fsync:
                    os.fsync(self._fd)
            except OSError as e:
                from varp_jax.run_io import RunWriteError

                raise RunWriteError(f"a label record ({record['key'][:12]}...)", self.path, e,
                                    run_dir=self.run_dir, needed=len(line)) from e
            key = record["key"]
            if key not in self._index:
                self._order.append(key)
            self._index[key] = record

    def __contains__(self, key: str) -> bool:
        return self.get(key) is not None

    def __len__(self) -> int:
        return len(self._index)

    def records(self) -> Iterator[dict]:
        """Indexed records in first-written order."""
        return (self._index[k] for k in list(self._order))

    def close(self) -> None:
        """Close the file descriptor (idempotent)."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


def _pair_key(pairs: Any, i: int, labeller: str) -> str:
    h = hashlib.sha256(labeller.encode())
    for side in (pairs.a, pairs.b):
        for k in ("obs", "act", "mask"):
            h.update(np.ascontiguousarray(side[k][i]).tobytes())
    return h.hexdigest()


def label_cached(labeller: Any, queries: list, pairs: Any, out: Path) -> np.ndarray:
    """Labels for ``queries``. Scripted teachers' answers are stored in ``labels.jsonl`` keyed by a
    hash of the two segments, so a resumed run re-uses them instead of asking again; VLM
    labellers keep their own store (same file) and cache."""
    if getattr(labeller, "needs_images", None) is not None:
        return np.asarray(labeller.label(queries), np.float32)
    store = LabelStore(out / "labels.jsonl")
    keys = [_pair_key(pairs, i, labeller.name) for i in range(len(queries))]
    # one query per distinct missing pair (a batch can hold the same pair twice: ask once)
    first: dict[str, int] = {}
    for i, k in enumerate(keys):
        first.setdefault(k, i)
    todo = [i for k, i in first.items() if store.get(k) is None]
    if todo:
        fresh = np.asarray(labeller.label([queries[i] for i in todo]), np.float32)
        for i, y in zip(todo, fresh, strict=True):
            store.put({"key": keys[i], "labeller": labeller.name, "label": float(y), "time": time.time(),
                       "true_return_a": queries[i].true_return_a, "true_return_b": queries[i].true_return_b})
    labels = np.asarray([store.get(k)["label"] for k in keys], np.float32)
    store.close()
    return labels
