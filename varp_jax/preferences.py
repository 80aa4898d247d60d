"""Preference data on the host: labelled-pair buffer, recent-episode store, query selection, schedule.

Labels follow :mod:`varp_jax.labelling.base` (0 = a, 1 = b, 0.5 equal, -1 discarded, never stored).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from varp_jax.labelling.base import NO_PREFERENCE, QueryPair
from varp_jax.replay import scatter_rows
from varp_jax.reward_model import PrefBatch, Segments, pad_size

_PAIR_KEYS = ("obs_a", "act_a", "mask_a", "obs_b", "act_b", "mask_b")


_BATCH_KEYS = (*_PAIR_KEYS, "label")


@partial(jax.jit, static_argnums=0)
def _padded(size: int, rows: jax.Array) -> jax.Array:
    return jnp.zeros((size, *rows.shape[1:]), rows.dtype).at[: rows.shape[0]].set(rows)


class PreferenceBuffer:
    """FIFO ring of labelled pairs ``[capacity, T, ...]`` (numpy). ``T`` is fixed at the first ``add``
    (shorter segments are zero-padded with mask 0). True returns are kept for metrics only.

    :meth:`device_arrays` keeps a padded copy on the accelerator for ``reward_model.train`` and
    uploads only the pairs added since the last call, so a feedback session moves its ~50 new pairs
    to the device instead of padding and uploading the whole buffer (10k pairs of 500 steps: 1.7 GB)."""

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self.data: dict[str, np.ndarray] = {}
        self.labeller: np.ndarray = np.empty(self.capacity, dtype=object)
        self.index, self.full = 0, False
        self._dev: PrefBatch | None = None  # [pow2 >= len, T, ...] on the device
        self._dirty: list[int] = []  # ring slots written since the device copy was last synced

    def __len__(self) -> int:
        return self.capacity if self.full else self.index

    def add(self, obs_a: np.ndarray, act_a: np.ndarray, obs_b: np.ndarray, act_b: np.ndarray,
            label: np.ndarray, *, mask_a: np.ndarray | None = None, mask_b: np.ndarray | None = None,
            labeller: str = "", true_return_a: np.ndarray | None = None,
            true_return_b: np.ndarray | None = None) -> int:
        """Store pairs ``[n, T, ...]`` whose label is 0, 1 or 0.5; -1 pairs are dropped. Returns #stored."""
        label = np.asarray(label, np.float32).reshape(-1)
        if not np.all(np.isin(label, (0.0, 1.0, 0.5, NO_PREFERENCE))):
            raise ValueError(f"labels must be in {{0, 1, 0.5, -1}}, got {np.unique(label)}")
        keep = label != NO_PREFERENCE
        n, t = np.shape(obs_a)[:2]
        nan = np.full(n, np.nan, np.float32)
        cols = {"obs_a": obs_a, "act_a": act_a, "obs_b": obs_b, "act_b": act_b,
                "mask_a": np.ones((n, t), np.float32) if mask_a is None else mask_a,
                "mask_b": np.ones((n, t), np.float32) if mask_b is None else mask_b, "label": label,
                "true_return_a": nan if true_return_a is None else true_return_a,
                "true_return_b": nan if true_return_b is None else true_return_b}
        cols = {k: np.asarray(v, np.float32)[keep] for k, v in cols.items()}
        m = int(keep.sum())
        if not self.data:
            self.data = {k: np.zeros((self.capacity, *v.shape[1:]), np.float32) for k, v in cols.items()}
        tmax = self.data["obs_a"].shape[1]
        for k in _PAIR_KEYS:
            if cols[k].shape[1] > tmax:
                raise ValueError(f"segment length {cols[k].shape[1]} > buffer length {tmax}")
            widths = ((0, 0), (0, tmax - cols[k].shape[1])) + ((0, 0),) * (cols[k].ndim - 2)
            cols[k] = np.pad(cols[k], widths)
        for j in range(m):  # ring write; m is small (one feedback session)
            for k, v in cols.items():
                self.data[k][self.index] = v[j]
            self.labeller[self.index] = labeller
            self._dirty.append(self.index)
            self.index = (self.index + 1) % self.capacity
            self.full = self.full or self.index == 0
        return m

    def arrays(self) -> PrefBatch:
        """The stored pairs as a :class:`PrefBatch` (weight 1) for ``reward_model.train``."""
        n = len(self)
        d = {k: v[:n] for k, v in self.data.items()} if self.data else {}
        if not d:
            return PrefBatch(*(np.zeros((0,)) for _ in range(8)))
        return PrefBatch(d["obs_a"], d["act_a"], d["mask_a"], d["obs_b"], d["act_b"], d["mask_b"],
                         d["label"], np.ones(n, np.float32))

    def device_arrays(self) -> tuple[PrefBatch, int]:
        """``(pairs, n)``: the stored pairs on the device, padded to a power of two (rows past ``n``
        are padding), for ``reward_model.train(..., n_valid=n)``. The device copy is rebuilt from
        the host only when the buffer outgrows its power of two (log2(capacity) times in a run);
        otherwise only the pairs written since the last call are uploaded and scattered into it."""
        n = len(self)
        if n == 0:
            raise ValueError("the preference buffer is empty")
        size = pad_size(n)  # as reward_model.train pads host arrays: the same run, bit for bit
        if self._dev is None or self._dev.label.shape[0] != size:
            self._dev = None  # free the old copy before the new one is made
            # column by column, padded on the device: no padded copy of the buffer on the host
            cols = [_padded(size, self.data[k][:n]) for k in _BATCH_KEYS]
            self._dev = PrefBatch(*cols, (jnp.arange(size) < n).astype(jnp.float32))
        elif self._dirty:
            slots = np.unique(np.asarray(self._dirty, np.int64))
            pad = pad_size(len(slots)) - len(slots)  # bucketed: the scatter compiles log2 times
            take = np.concatenate([slots, np.full(pad, slots[-1])])
            idx = np.concatenate([slots, np.full(pad, size)])  # padding rows land past the end: dropped
            rows = PrefBatch(*(self.data[c][take] for c in _BATCH_KEYS), np.ones(len(take), np.float32))
            self._dev = scatter_rows(self._dev, jnp.asarray(idx), rows)
        self._dirty = []
        return self._dev, n

    def true_returns(self) -> tuple[np.ndarray, np.ndarray]:
        """``([N], [N])`` true returns of a and b (metrics only; never for training)."""
        n = len(self)
        return self.data["true_return_a"][:n], self.data["true_return_b"][:n]

    def state_dict(self, copy: bool = True) -> dict:
        """The stored rows only (``len(self)``, not ``capacity``: copying the whole ring would make
        its untouched pages resident, 1.7 GB for 10k pairs of 500 steps). ``copy=False``: views,
        valid until the next ``add`` (for a checkpoint that pickles them at once)."""
        n = len(self)
        take = (lambda v: v[:n].copy()) if copy else (lambda v: v[:n])
        return {"capacity": self.capacity, "index": self.index, "full": self.full,
                "data": {k: take(v) for k, v in self.data.items()}, "labeller": self.labeller.copy()}

    def load_state_dict(self, sd: dict) -> None:
        self.capacity, self.index, self.full = int(sd["capacity"]), int(sd["index"]), bool(sd["full"])
        self.data = {}
        for k, v in sd["data"].items():  # rows as saved; older checkpoints saved the whole ring
            v = np.asarray(v, np.float32)
            self.data[k] = np.zeros((self.capacity, *v.shape[1:]), np.float32)
            self.data[k][: len(v)] = v[: self.capacity]
        self.labeller = np.array(sd["labeller"], dtype=object)
        self._dev, self._dirty = None, []


@dataclass
class Episode:
    """One complete episode: obs ``[T,d]``, act ``[T,a]``, true_rewards ``[T]``, success, extras."""

    obs: np.ndarray
    act: np.ndarray
    true_rewards: np.ndarray
    success: bool = False
    extras: dict | None = None


@dataclass
class SegmentPairs:
    """Candidate pairs: a/b segments ``[n,T,...]``, masks, true rewards ``[n,T]``, episode ids/starts."""

    a: dict
    b: dict

    def __len__(self) -> int:
        return len(self.a["ep"])

    def take(self, idx: np.ndarray) -> SegmentPairs:
        return SegmentPairs({k: v[idx] for k, v in self.a.items()}, {k: v[idx] for k, v in self.b.items()})

    def query_pairs(self, task: str, store: EpisodeStore | None = None) -> list[QueryPair]:
        """:class:`QueryPair` list for a labeller (true rewards; episode extras in ``meta``)."""
        out = []
        for i in range(len(self)):
            meta = {"ep_a": int(self.a["ep"][i]), "ep_b": int(self.b["ep"][i]),
                    "start_a": int(self.a["start"][i]), "start_b": int(self.b["start"][i])}
            sa = sb = None
            if store is not None:
                ea, eb = store.get(meta["ep_a"]), store.get(meta["ep_b"])
                meta["extras_a"], meta["extras_b"] = ea.extras, eb.extras
                sa, sb = ea.success, eb.success
            ta = self.a["true_rewards"][i][self.a["mask"][i] > 0]
            tb = self.b["true_rewards"][i][self.b["mask"][i] > 0]
            out.append(QueryPair(task=task, true_rewards_a=ta, true_rewards_b=tb, success_a=sa,
                                 success_b=sb, meta=meta))
        return out


class EpisodeStore:
    """Ring of the last ``max_size`` complete episodes (B-Pref ``max_size = 100``). Episode ids are
    global and increasing, so ``get(id)`` works while the episode is still held."""

    def __init__(self, max_size: int = 100):
        self.max_size = int(max_size)
        self.episodes: list[Episode] = []
        self.first_id = 0

    def __len__(self) -> int:
        return len(self.episodes)

    def add(self, obs: np.ndarray, act: np.ndarray, true_rewards: np.ndarray, success: bool = False,
            extras: dict | None = None) -> int:
        """Append one episode; returns its id."""
        self.episodes.append(Episode(np.asarray(obs, np.float32), np.asarray(act, np.float32),
                                     np.asarray(true_rewards, np.float32), bool(success), extras))
        if len(self.episodes) > self.max_size:
            self.episodes.pop(0)
            self.first_id += 1
        return self.first_id + len(self.episodes) - 1

    def get(self, ep_id: int) -> Episode:
        return self.episodes[ep_id - self.first_id]

    def _segments(self, eps: np.ndarray, length: int | None, rng: np.random.Generator) -> dict:
        """Cut one segment per episode index: a window of ``length`` (random start), or the whole
        episode (``length=None``), zero-padded to the longest with ``mask``."""
        sel = [self.episodes[i] for i in eps]
        lens = np.array([len(e.true_rewards) for e in sel])
        if length is None:
            starts, seg_len, t = np.zeros(len(sel), int), lens, int(lens.max())
        else:
            seg_len = np.minimum(lens, length)
            starts = rng.integers(0, lens - seg_len + 1)
            t = int(length)
        d, a = sel[0].obs.shape[-1], sel[0].act.shape[-1]
        z = lambda *shape: np.zeros((len(sel), t, *shape), np.float32)
        out = {"obs": z(d), "act": z(a), "true_rewards": z(), "mask": z()}
        for j, (e, s, n) in enumerate(zip(sel, starts, seg_len, strict=True)):
            out["obs"][j, :n], out["act"][j, :n] = e.obs[s:s + n], e.act[s:s + n]
            out["true_rewards"][j, :n], out["mask"][j, :n] = e.true_rewards[s:s + n], 1.0
        out["ep"] = np.asarray(eps) + self.first_id
        out["start"] = starts
        return out

    def sample_pairs(self, n: int, length: int | None, rng: np.random.Generator) -> SegmentPairs:
        """``n`` pairs of segments from episodes drawn uniformly with replacement (B-Pref
        ``get_queries``): ``length=50`` fixed windows (PEBBLE) or ``None`` whole episodes (VARP)."""
        ia = rng.integers(0, len(self), n)
        ib = rng.integers(0, len(self), n)
        if len(self) > 1:  # never pair an episode with itself (an identical pair only teaches noise)
            ib = np.where(ib == ia, (ib + rng.integers(1, len(self), n)) % len(self), ib)
        return SegmentPairs(self._segments(ia, length, rng), self._segments(ib, length, rng))

    def policy_segments(self, n: int, length: int | None, recent_episodes: int,
                        rng: np.random.Generator) -> Segments:
        """``n`` segments from the ``recent_episodes`` most recent episodes (current policy) for L_agent."""
        lo = max(0, len(self) - int(recent_episodes))
        s = self._segments(rng.integers(lo, len(self), n), length, rng)
        return Segments(s["obs"], s["act"], s["mask"])

    def state_dict(self) -> dict:
        return {"max_size": self.max_size, "first_id": self.first_id,
                "episodes": [dict(e.__dict__) for e in self.episodes]}

    def load_state_dict(self, sd: dict) -> None:
        self.max_size, self.first_id = int(sd["max_size"]), int(sd["first_id"])
        self.episodes = [Episode(**e) for e in sd["episodes"]]


Selection = Literal["uniform", "disagreement", "entropy"]


@dataclass(frozen=True)
class FeedbackConfig:
    """When and how to query (defaults: B-Pref ``train_PEBBLE.yaml``)."""

    num_interact: int = 5000
    """Environment steps between feedback sessions."""
    first_query_step: int = 6000
    """Step of the first session: ``num_seed_steps (1000) + num_unsup_steps (5000)``."""
    reward_batch: int = 128
    """Queries per session (B-Pref ``reward_batch``/``mb_size``)."""
    max_feedback: int = 1400
    """Total query budget (counts queries asked, including ones labelled -1, as B-Pref)."""
    segment_kind: Literal["window", "episode"] = "window"
    """``"window"``: fixed-length windows (PEBBLE); ``"episode"``: whole episodes (VARP)."""
    segment_length: int = 50
    """Window length for ``segment_kind="window"`` (B-Pref ``segment``)."""
    selection: Selection = "uniform"
    """Query selection rule; B-Pref always uses ``uniform`` for the first session."""
    large_batch_factor: int = 10
    """Candidates drawn = ``large_batch_factor * n`` for disagreement/entropy (B-Pref ``large_batch``)."""


def selection_scores(rule: Selection, probs: np.ndarray) -> np.ndarray:
    """Score candidate pairs from per-member ``P(b > a)`` ``[E, N]``: disagreement = std over members,
    entropy = binary entropy of the ensemble-mean probability. Higher = query first."""
    probs = np.asarray(probs, np.float64)
    if rule == "disagreement":
        return probs.std(axis=0)
    if rule == "entropy":
        p = np.clip(probs.mean(axis=0), 1e-12, 1 - 1e-12)
        return -(p * np.log(p) + (1 - p) * np.log(1 - p))
    raise ValueError(f"no scores for rule {rule!r}")


def select_queries(store: EpisodeStore, n: int, cfg: FeedbackConfig, rng: np.random.Generator,
                   prob_fn: Callable[..., np.ndarray] | None = None, rule: Selection | None = None
                   ) -> SegmentPairs:
    """Draw ``n`` pairs (uniform) or ``large_batch_factor * n`` candidates and keep the top ``n`` by
    ``selection_scores``. ``prob_fn(obs_a, act_a, mask_a, obs_b, act_b, mask_b) -> [E, N]``, e.g.
    ``functools.partial(reward_model.pref_probs, params)``."""
    rule = rule or cfg.selection
    length = cfg.segment_length if cfg.segment_kind == "window" else None
    if rule == "uniform":
        return store.sample_pairs(n, length, rng)
    if prob_fn is None:
        raise ValueError(f"rule {rule!r} needs prob_fn")
    cand = store.sample_pairs(cfg.large_batch_factor * n, length, rng)
    probs = np.asarray(prob_fn(*(cand.a[k] for k in ("obs", "act", "mask")),
                               *(cand.b[k] for k in ("obs", "act", "mask"))))
    top = np.argsort(-selection_scores(rule, probs), kind="stable")[:n]
    return cand.take(top)


class FeedbackSchedule:
    """Says when to query and how many (PEBBLE: at ``first_query_step``, then every ``num_interact``
    steps, ``reward_batch`` queries, truncated so the total never exceeds ``max_feedback``)."""

    def __init__(self, cfg: FeedbackConfig):
        self.cfg = cfg
        self.total_feedback = 0
        self.total_labelled = 0
        self.sessions = 0
        self.next_step = cfg.first_query_step

    def due(self, step: int) -> bool:
        return step >= self.next_step and self.total_feedback < self.cfg.max_feedback

    def num_queries(self) -> int:
        return max(0, min(self.cfg.reward_batch, self.cfg.max_feedback - self.total_feedback))

    def rule(self) -> Selection:
        """Selection rule for the coming session (uniform for the first, as B-Pref)."""
        return "uniform" if self.sessions == 0 else self.cfg.selection

    def record(self, step: int, n_asked: int, n_labelled: int) -> None:
        self.total_feedback += int(n_asked)
        self.total_labelled += int(n_labelled)
        self.sessions += 1
        self.next_step = step + self.cfg.num_interact

    def state_dict(self) -> dict:
        return {"total_feedback": self.total_feedback, "total_labelled": self.total_labelled,
                "sessions": self.sessions, "next_step": self.next_step}

    def load_state_dict(self, sd: dict) -> None:
        for k in ("total_feedback", "total_labelled", "sessions", "next_step"):
            setattr(self, k, int(sd[k]))
