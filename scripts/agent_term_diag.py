"""Does VARP's agent term lift the learned reward to its ceiling? A CPU diagnostic on real drawer-open data.

    python scripts/agent_term_diag.py [--lams 0 0.001 0.01 0.1] [--steps 400] [--pairs 64] [--hidden 64]

Collects 40 drawer-open episodes (500 steps each) whose actions mix MetaWorld's scripted expert and
uniform noise in per-episode proportions (a wide spread of true returns). 30 are the labelled set:
``--pairs`` random pairs of whole episodes, labelled by true return (the scripted teacher). The other
10, with a 30 % expert share, play the current policy: L_agent draws 50-step segments from them. For
each lam it trains one reward ensemble (3 members, tanh head, the package's own ``reward_model.train``) for
``--steps`` gradient steps, and prints, every quarter of the way: the mean learned reward per step on the
policy's states and on the labelled episodes, the training accuracy, and the rank correlation of learned
and true episode returns over all 40 episodes. Smaller nets than the preset (``--hidden``) keep it to
minutes on 2 cores; the mechanism does not depend on the width.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np

from varp_jax import reward_model as rm
from varp_jax.envs import make_env


def collect(n_eps: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    env = make_env("drawer-open")
    rng = np.random.default_rng(seed)
    share = np.concatenate([rng.uniform(0, 1, n_eps - 10), np.full(10, 0.3)])  # the last 10: "the policy"
    Ob, A, R = [], [], []
    for i in range(n_eps):
        obs, o_ep, a_ep, ret = env.reset(seed=seed + i), [], [], 0.0
        for _ in range(env.max_episode_steps):
            a = env.expert_action(obs) if rng.uniform() < share[i] else rng.uniform(-1, 1, env.act_dim)
            a = np.clip(np.asarray(a, np.float32) + rng.normal(0, 0.1, env.act_dim), -1, 1).astype(np.float32)
            o_ep.append(obs)
            a_ep.append(a)
            obs, r, term, trunc, _ = env.step(a)
            ret += r
            if term or trunc:
                break
        Ob.append(np.stack(o_ep))
        A.append(np.stack(a_ep))
        R.append(ret)
    env.close()
    return np.stack(Ob).astype(np.float32), np.stack(A), np.asarray(R)


def rank_corr(x: np.ndarray, y: np.ndarray) -> float:
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    return float(np.corrcoef(rx, ry)[0, 1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lams", type=float, nargs="+", default=[0.0, 0.001, 0.01, 0.1])
    ap.add_argument("--steps", type=int, default=400, help="gradient steps per lam")
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--pairs", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    t0 = time.time()
    Ob, A, R = collect(40, a.seed)
    print(f"40 drawer-open episodes in {time.time() - t0:.0f} s; true returns {R.min():.0f} to {R.max():.0f} "
          f"(the 10 policy episodes: {R[30:].min():.0f} to {R[30:].max():.0f})", flush=True)
    rng = np.random.default_rng(a.seed)
    ia, ib = rng.integers(0, 30, a.pairs), rng.integers(0, 30, a.pairs)
    ib = np.where(ia == ib, (ib + 1) % 30, ib)
    T = Ob.shape[1]
    ones = np.ones((a.pairs, T), np.float32)
    prefs = rm.PrefBatch(Ob[ia], A[ia], ones, Ob[ib], A[ib], ones, (R[ib] > R[ia]).astype(np.float32),
                         np.ones(a.pairs, np.float32))
    L = 50  # policy segments: every 50-step window of the 10 policy episodes
    pol_o = Ob[30:].reshape(-1, L, Ob.shape[-1])
    pol_a = A[30:].reshape(-1, L, A.shape[-1])
    policy = rm.Segments(pol_o, pol_a, np.ones(pol_o.shape[:2], np.float32))
    per_epoch = -(-a.pairs // 128)
    print(f"{a.pairs} labelled pairs of whole episodes (T = {T}); {len(pol_o)} policy segments of {L} steps; "
          f"3 members of {a.hidden}x3, tanh head; {a.steps} gradient steps per lam", flush=True)
    print("lam      step  r/step on policy  r/step labelled  train acc  rank corr (40 eps)")
    for lam in a.lams:
        cfg = dataclasses.replace(rm.RewardConfig(), hidden=(a.hidden,) * 3, lam=lam, early_stop_acc=2.0)
        state = rm.init(jax.random.PRNGKey(a.seed), Ob.shape[-1], A.shape[-1], cfg)
        key = jax.random.PRNGKey(a.seed + 1)
        done, report = 0, [a.steps // 4 * k for k in (1, 2, 3)] + [a.steps]
        for target in report:
            key, k = jax.random.split(key)
            state, info = rm.train(state, prefs, policy if lam > 0 else None, k, cfg,
                                   epochs=max(1, (target - done) // per_epoch))
            done = target
            r = np.asarray(rm.predict(state.params, Ob.reshape(-1, Ob.shape[-1]), A.reshape(-1, A.shape[-1])))
            r = r.reshape(Ob.shape[0], T)
            print(f"{lam:<7g} {done:>5}  {r[30:].mean():>16.3f}  {r[:30].mean():>15.3f}  "
                  f"{info['train_acc']:>9.3f}  {rank_corr(r.sum(1), R):>18.3f}", flush=True)
    print(f"total {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
