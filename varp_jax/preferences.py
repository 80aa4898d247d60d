"""Preference data on the host: the labelled-pair buffer (:class:`PreferenceBuffer`, a table of
distinct segments and a FIFO ring of pairs, mirrored on the device). The recent-episode store, query
selection and the feedback schedule are :mod:`varp_jax.queries`, re-exported here, so
``varp_jax.preferences.EpisodeStore``, ``.FeedbackConfig``, ... are where they always were (and
checkpoints that name them still load).

Labels follow :mod:`varp_jax.labelling.base` (0 = a, 1 = b, 0.5 equal, -1 discarded, never stored).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from varp_jax.labelling.base import NO_PREFERENCE
from varp_jax.queries import (
    Episode,
    EpisodeStore,
    FeedbackConfig,
    FeedbackSchedule,
    SegmentPairs,
    Selection,
    select_queries,
    selection_scores,
)
from varp_jax.replay import scatter_rows
from varp_jax.reward_objective import PrefBatch, PrefTable, pad_size

_SEG_KEYS = ("obs", "act", "mask")
_PAIR_KEYS = ("seg_a", "seg_b", "label", "true_return_a", "true_return_b")
__all__ = ["DEVICE_PAD_FLOOR", "Episode", "EpisodeStore", "FeedbackConfig", "FeedbackSchedule",
           "PreferenceBuffer", "SegmentPairs", "Selection", "select_queries", "selection_scores"]

DEVICE_PAD_FLOOR = 1024
"""The fewest pairs (and table rows) the device copy is padded to (at most the capacity): below it
every session would train on a new shape, and each new shape compiles the reward-model training
again (3-4 s on the CPU, about 3 s on the H200; 12-20). With 1,000 labels (walker's budget) that was
four compilations, now one."""


@partial(jax.jit, static_argnums=0)
def _padded(size: int, rows: jax.Array) -> jax.Array:
    return jnp.zeros((size, *rows.shape[1:]), rows.dtype).at[: rows.shape[0]].set(rows)


class PreferenceBuffer:
    """FIFO ring of labelled pairs whose segments live in a table of distinct segments (numpy).

    A segment is stored once however many pairs hold it: ``add`` takes a hashable key per segment
    (the trainer passes ``(episode id, start, length)``), and a segment whose key is already in the
    table is not stored again. Whole-episode pairs at MetaWorld's schedule reuse each episode about
    ten times (10,000 pairs over some 2,000 episodes), so this holds ~0.17 GB where a copy per pair
    held 1.7 GB. Without keys every segment gets its own row. Rows no stored pair refers to any more
    (after the ring wraps) are reused. ``T`` is fixed at the first ``add`` (shorter segments are
    zero-padded with mask 0). True returns are kept for metrics only.

    :meth:`arrays` gives the pairs as a :class:`PrefBatch` (both segments copied per pair);
    :meth:`device_arrays` keeps the table and the pairs on the accelerator for ``reward_model.train``
    and uploads only the rows written since the last call; ``pad_floor`` (default
    :data:`DEVICE_PAD_FLOOR`) is the fewest pairs and rows that copy holds."""

    def __init__(self, capacity: int, pad_floor: int = DEVICE_PAD_FLOOR):
        self.capacity = int(capacity)
        if pad_floor < 1:
            raise ValueError(f"pad_floor must be >= 1, got {pad_floor}")
        self.pad_floor = int(pad_floor)
        self.pairs: dict[str, np.ndarray] = {}  # [capacity] per key of _PAIR_KEYS
        self.segments: dict[str, np.ndarray] = {}  # [rows, T, ...] per key of _SEG_KEYS
        self.labeller: np.ndarray = np.empty(self.capacity, dtype=object)
        self.index, self.full = 0, False
        self._refs = np.zeros(0, np.int32)  # stored pairs holding each table row
        self._keys: list = []  # each row's key (None: no key)
        self._row_of: dict = {}  # key -> row
        self._free: list[int] = []  # rows no pair holds, below n_rows
        self.n_rows = 0  # rows ever used (the table's high-water mark)
        self._dev: PrefTable | None = None  # pairs and segments on the device, sized by device_sizes()
        self._dirty_pairs: list[int] = []  # ring slots written since the device copy was last synced
        self._dirty_rows: list[int] = []  # table rows written since then

    def __len__(self) -> int:
        return self.capacity if self.full else self.index

    # ------------------------------------------------------------------ the segment table
    def _grow(self, need: int) -> None:
        cap = self._refs.shape[0]
        if need <= cap:
            return
        new = max(need, 2 * cap, 16)
        for k, v in self.segments.items():
            grown = np.zeros((new, *v.shape[1:]), np.float32)
            grown[:cap] = v
            self.segments[k] = grown
        self._refs = np.concatenate([self._refs, np.zeros(new - cap, np.int32)])
        self._keys += [None] * (new - cap)

    def _row(self, key, obs: np.ndarray, act: np.ndarray, mask: np.ndarray) -> int:
        """The table row of a segment (a new one unless its key is already there); one more holder."""
        if key is not None and key in self._row_of:
            r = self._row_of[key]
        else:
            if self._free:
                r = self._free.pop()
            else:
                r = self.n_rows
                self._grow(r + 1)
                self.n_rows += 1
            for k, v in zip(_SEG_KEYS, (obs, act, mask), strict=True):
                self.segments[k][r] = v
            self._keys[r] = key
            if key is not None:
                self._row_of[key] = r
            self._dirty_rows.append(r)
        self._refs[r] += 1
        return r

    def _release(self, r: int) -> None:
        self._refs[r] -= 1
        if self._refs[r] == 0:
            if self._keys[r] is not None:
                del self._row_of[self._keys[r]]
            self._keys[r] = None
            self._free.append(r)

    # ------------------------------------------------------------------ writing
    def add(self, obs_a: np.ndarray, act_a: np.ndarray, obs_b: np.ndarray, act_b: np.ndarray,
            label: np.ndarray, *, mask_a: np.ndarray | None = None, mask_b: np.ndarray | None = None,
            labeller: str = "", true_return_a: np.ndarray | None = None,
            true_return_b: np.ndarray | None = None, key_a: Sequence | None = None,
            key_b: Sequence | None = None) -> int:
        """Store pairs ``[n, T, ...]`` whose label is 0, 1 or 0.5; -1 pairs are dropped. Returns #stored.

        ``key_a``/``key_b``: ``n`` hashable keys naming each segment (equal keys: equal segments),
        so a segment already in the table is not stored again; ``None``: no sharing."""
        label = np.asarray(label, np.float32).reshape(-1)
        if not np.all(np.isin(label, (0.0, 1.0, 0.5, NO_PREFERENCE))):
            raise ValueError(f"labels must be in {{0, 1, 0.5, -1}}, got {np.unique(label)}")
        keep = np.flatnonzero(label != NO_PREFERENCE)
        n, t = np.shape(obs_a)[:2]
        nan = np.full(n, np.nan, np.float32)
        ones = lambda x: np.ones(np.shape(x)[:2], np.float32)
        segs = {"a": [obs_a, act_a, ones(obs_a) if mask_a is None else mask_a],
                "b": [obs_b, act_b, ones(obs_b) if mask_b is None else mask_b]}
        keys = {s: [None] * n if k is None else list(k) for s, k in (("a", key_a), ("b", key_b))}
        if len(keys["a"]) != n or len(keys["b"]) != n:
            raise ValueError(f"key_a and key_b need one key per pair ({n})")
        if not self.segments:
            d, a = np.shape(obs_a)[-1], np.shape(act_a)[-1]
            self.segments = {"obs": np.zeros((0, t, d), np.float32),
                             "act": np.zeros((0, t, a), np.float32), "mask": np.zeros((0, t), np.float32)}
            self.pairs = {k: np.zeros(self.capacity, np.int32 if k.startswith("seg") else np.float32)
                          for k in _PAIR_KEYS}
        tmax = self.segments["obs"].shape[1]
        for side in ("a", "b"):
            for i, v in enumerate(segs[side]):
                v = np.asarray(v, np.float32)
                if v.shape[1] > tmax:
                    raise ValueError(f"segment length {v.shape[1]} > buffer length {tmax}")
                segs[side][i] = np.pad(v, ((0, 0), (0, tmax - v.shape[1])) + ((0, 0),) * (v.ndim - 2))
        ret = {"a": nan if true_return_a is None else np.asarray(true_return_a, np.float32),
               "b": nan if true_return_b is None else np.asarray(true_return_b, np.float32)}
        for j in keep:  # ring write; a session adds few pairs
            if self.full:  # the pair in this slot leaves: its segments lose a holder
                self._release(int(self.pairs["seg_a"][self.index]))
                self._release(int(self.pairs["seg_b"][self.index]))
            rows = [self._row(keys[s][j], *(x[j] for x in segs[s])) for s in ("a", "b")]
            self.pairs["seg_a"][self.index], self.pairs["seg_b"][self.index] = rows
            self.pairs["label"][self.index] = label[j]
            for s in ("a", "b"):
                self.pairs[f"true_return_{s}"][self.index] = ret[s][j]
            self.labeller[self.index] = labeller
            self._dirty_pairs.append(self.index)
            self.index = (self.index + 1) % self.capacity
            self.full = self.full or self.index == 0
        return len(keep)

    # ------------------------------------------------------------------ reading
    def table(self) -> PrefTable:
        """The stored pairs and the table rows in use so far, on the host (weight 1)."""
        n = len(self)
        if n == 0:
            return PrefTable(*(np.zeros((0,)) for _ in range(7)))
        seg = [self.segments[k][: self.n_rows] for k in _SEG_KEYS]
        return PrefTable(*seg, self.pairs["seg_a"][:n], self.pairs["seg_b"][:n], self.pairs["label"][:n],
                         np.ones(n, np.float32))

    def arrays(self) -> PrefBatch:
        """The stored pairs as a :class:`PrefBatch` (weight 1; both segments copied per pair)."""
        n = len(self)
        if n == 0:
            return PrefBatch(*(np.zeros((0,)) for _ in range(8)))
        return self.table().pairs(np.arange(n))

    def device_arrays(self) -> tuple[PrefTable, int]:
        """``(table, n)``: the stored pairs and the segment table on the device, each padded to a
        power of two, and to at least :meth:`device_sizes`'s floor (pairs past ``n`` are padding,
        weight 0), for ``reward_model.train(..., n_valid=n)``. A part is rebuilt from the host only
        when it outgrows its size (log2(capacity / floor) times in a run, so the training compiles
        that often); otherwise only the pairs and rows written since the last call are uploaded and
        scattered into it."""
        n = len(self)
        if n == 0:
            raise ValueError("the preference buffer is empty")
        p_size, s_size = self.device_sizes()
        dev = self._dev
        if dev is None or dev.obs.shape[0] != s_size:  # none yet, or the table outgrew its size
            self._dev = dev = None  # free the old copy before the new one is made
            # column by column, padded on the device: no padded copy on the host
            seg = {k: _padded(s_size, self.segments[k][: self.n_rows]) for k in _SEG_KEYS}
            dev = PrefTable(**seg, **self._pairs_on_device(p_size, n))
        else:
            if self._dirty_rows:
                dev = dev._replace(**self._scatter(dev, _SEG_KEYS, self._dirty_rows, s_size, self.segments))
            if dev.label.shape[0] != p_size:  # the pairs outgrew theirs: rebuilt, dirty ones included
                dev = dev._replace(**self._pairs_on_device(p_size, n))
            elif self._dirty_pairs:
                cols = {"seg_a": self.pairs["seg_a"], "seg_b": self.pairs["seg_b"],
                        "label": self.pairs["label"], "weight": np.ones(self.capacity, np.float32)}
                dev = dev._replace(**self._scatter(dev, tuple(cols), self._dirty_pairs, p_size, cols))
        self._dev, self._dirty_pairs, self._dirty_rows = dev, [], []
        return dev, n

    def device_sizes(self) -> tuple[int, int]:
        """``(pairs, rows)`` the device copy is padded to now: the next power of two of the stored
        pairs and of the table's rows in use, and at least that of ``min(capacity, pad_floor)``."""
        floor = min(self.capacity, self.pad_floor)
        return pad_size(max(len(self), floor)), pad_size(max(self.n_rows, floor))

    def _pairs_on_device(self, size: int, n: int) -> dict[str, jax.Array]:
        cols = {k: _padded(size, self.pairs[k][:n]) for k in ("seg_a", "seg_b", "label")}
        return {**cols, "weight": (jnp.arange(size) < n).astype(jnp.float32)}

    @staticmethod
    def _scatter(dev: PrefTable, names: tuple[str, ...], dirty: list[int], size: int,
                 host: dict[str, np.ndarray]) -> dict[str, jax.Array]:
        """``dev``'s columns ``names`` with the host rows ``dirty`` written in (one donated scatter)."""
        slots = np.unique(np.asarray(dirty, np.int64))
        pad = pad_size(len(slots)) - len(slots)  # bucketed: the scatter compiles log2 times
        take = np.concatenate([slots, np.full(pad, slots[-1])])
        idx = np.concatenate([slots, np.full(pad, size)])  # padding rows land past the end: dropped
        cur = {k: getattr(dev, k) for k in names}
        return scatter_rows(cur, jnp.asarray(idx), {k: host[k][take] for k in names})

    def true_returns(self) -> tuple[np.ndarray, np.ndarray]:
        """``([N], [N])`` true returns of a and b (metrics only; never for training)."""
        n = len(self)
        return self.pairs["true_return_a"][:n], self.pairs["true_return_b"][:n]

    def state_dict(self, copy: bool = True) -> dict:
        """The stored pairs and the table rows in use (not the whole ring or table: copying those
        would make untouched pages resident). ``copy=False``: views, valid until the next ``add``
        (for a checkpoint that pickles them at once)."""
        n = len(self)
        take = (lambda v: v.copy()) if copy else (lambda v: v)
        return {"capacity": self.capacity, "index": self.index, "full": self.full,
                "pairs": {k: take(v[:n]) for k, v in self.pairs.items()},
                "segments": {k: take(v[: self.n_rows]) for k, v in self.segments.items()},
                "refs": self._refs[: self.n_rows].copy(), "keys": list(self._keys[: self.n_rows]),
                "labeller": self.labeller.copy()}

    def load_state_dict(self, sd: dict) -> None:
        self.__init__(int(sd["capacity"]), self.pad_floor)  # the floor is a setting, not state
        if "data" in sd:  # written before the segment table: one copy of both segments per pair
            d = sd["data"]
            if len(d.get("label", ())):
                self.add(d["obs_a"], d["act_a"], d["obs_b"], d["act_b"], d["label"],
                         mask_a=d["mask_a"], mask_b=d["mask_b"], true_return_a=d["true_return_a"],
                         true_return_b=d["true_return_b"])
                for j, name in enumerate(sd["labeller"][: len(d["label"])]):
                    self.labeller[j] = name
            self.index, self.full = int(sd["index"]), bool(sd["full"])
            return
        self.index, self.full = int(sd["index"]), bool(sd["full"])
        rows = len(sd["refs"])
        if sd["pairs"]:
            self.pairs = {k: np.zeros(self.capacity, v.dtype) for k, v in sd["pairs"].items()}
            for k, v in sd["pairs"].items():
                self.pairs[k][: len(v)] = v
            self.segments = {k: np.array(v, np.float32) for k, v in sd["segments"].items()}
        self._refs = np.asarray(sd["refs"], np.int32).copy()
        self._keys = [None if k is None else (tuple(k) if isinstance(k, list) else k) for k in sd["keys"]]
        self._row_of = {k: r for r, k in enumerate(self._keys) if k is not None}
        self._free = [r for r in range(rows) if self._refs[r] == 0]
        self.n_rows = rows
        self.labeller = np.array(sd["labeller"], dtype=object)
