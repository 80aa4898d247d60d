"""Preference and reward-alignment metrics (host-side numpy; labels as in ``labelling.base``)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np


def true_labels(ret_a: np.ndarray, ret_b: np.ndarray) -> np.ndarray:
    """``[N]`` oracle labels: 1 if ``ret_b > ret_a``, 0 if ``ret_a > ret_b``, 0.5 on exact ties."""
    ret_a, ret_b = np.asarray(ret_a, np.float64), np.asarray(ret_b, np.float64)
    return np.where(ret_b > ret_a, 1.0, np.where(ret_a > ret_b, 0.0, 0.5))


def preference_accuracy(pred_labels: np.ndarray, true_returns_a: np.ndarray,
                        true_returns_b: np.ndarray) -> float:
    """Fraction of decided pairs (pred in {0, 1}, true returns not tied) whose label matches the true
    return order. Pairs labelled -1 or 0.5 are excluded; NaN if none is left."""
    y = np.asarray(pred_labels, np.float64)
    t = true_labels(true_returns_a, true_returns_b)
    ok = ((y == 0) | (y == 1)) & (t != 0.5)
    return float(np.mean(y[ok] == t[ok])) if ok.any() else float("nan")


def accuracy_by_gap(labels: np.ndarray, ret_a: np.ndarray, ret_b: np.ndarray,
                    bins: Sequence[float] | np.ndarray) -> dict[str, np.ndarray]:
    """Labeller accuracy binned by ``|ret_a - ret_b|`` (as the paper's "Impact of trajectory
    sketches" curves). ``bins`` are ``K+1`` edges; a gap equal to the last edge falls in the last bin.

    Returns ``{"edges": [K+1], "accuracy": [K] (decided pairs only, NaN if none), "count": [K] (all
    pairs), "decided": [K], "no_pref_frac": [K] (fraction labelled -1), "equal_frac": [K]}``.
    """
    y = np.asarray(labels, np.float64)
    ra, rb = np.asarray(ret_a, np.float64), np.asarray(ret_b, np.float64)
    edges = np.asarray(bins, np.float64)
    gap = np.abs(ra - rb)
    k = len(edges) - 1
    which = np.clip(np.searchsorted(edges, gap, side="right") - 1, 0, k - 1)
    inside = (gap >= edges[0]) & (gap <= edges[-1])
    t = true_labels(ra, rb)
    decided = ((y == 0) | (y == 1)) & (t != 0.5)
    out = {k_: np.zeros(k) for k_ in ("accuracy", "count", "decided", "no_pref_frac", "equal_frac")}
    for i in range(k):
        m = inside & (which == i)
        out["count"][i] = m.sum()
        out["decided"][i] = (m & decided).sum()
        out["accuracy"][i] = np.mean(y[m & decided] == t[m & decided]) if (m & decided).any() else np.nan
        out["no_pref_frac"][i] = np.mean(y[m] == -1) if m.any() else np.nan
        out["equal_frac"][i] = np.mean(y[m] == 0.5) if m.any() else np.nan
    out["edges"] = edges
    return out


def misalignment(reward_predict: Callable[[np.ndarray, np.ndarray], np.ndarray],
                 segments_a: tuple[np.ndarray, ...], segments_b: tuple[np.ndarray, ...],
                 true_returns: tuple[np.ndarray, np.ndarray]) -> float:
    """Fraction of pairs on which the learned reward's preference disagrees with the true reward's.

    ``segments_*`` are ``(obs [N,T,d], act [N,T,a])`` or ``(obs, act, mask [N,T])`` drawn from the
    current policy's recent episodes; ``reward_predict(obs [K,d], act [K,a]) -> [K]`` (e.g.
    ``functools.partial(reward_model.predict, params)``); ``true_returns = (ret_a [N], ret_b [N])``.
    Pairs with tied true returns are excluded.
    """
    def learned(seg):
        obs, act = np.asarray(seg[0]), np.asarray(seg[1])
        n, t = obs.shape[:2]
        mask = np.asarray(seg[2]) if len(seg) > 2 else np.ones((n, t))
        r = np.asarray(reward_predict(obs.reshape(n * t, -1), act.reshape(n * t, -1))).reshape(n, t)
        return np.sum(r * mask, axis=1)

    la, lb = learned(segments_a), learned(segments_b)
    ta, tb = (np.asarray(x, np.float64) for x in true_returns)
    ok = ta != tb
    if not ok.any():
        return float("nan")
    return float(np.mean((lb > la)[ok] != (tb > ta)[ok]))
