"""Does VARP's agent term lift the learned reward to its ceiling, and which of its forms keeps the reward
fitted? A diagnostic on real drawer-open data.

    python scripts/agent_term_diag.py [--forms paper penalise relative] [--lams 0 0.001 0.01 0.1]
        [--steps 400] [--pairs 64] [--hidden 64] [--out results/agent_term_diag]

Collects 40 drawer-open episodes (500 steps each) whose actions mix MetaWorld's scripted expert and
uniform noise in per-episode proportions (a wide spread of true returns). 30 are the labelled set:
``--pairs`` random pairs of whole episodes, labelled by true return (the scripted teacher). The other
10, with a 30 % expert share, play the current policy: L_agent draws 50-step segments from them. For
each form of the agent term (``RewardConfig.agent_term``) and each lam it trains one reward ensemble (3
members, tanh head, the package's own ``reward_model.train``) for ``--steps`` gradient steps, and reports,
every quarter of the way: the mean learned reward per step on the policy's states and on the labelled
episodes, the training accuracy, and the rank correlation of learned and true episode returns over all 40
episodes. lam = 0 is the same run for every form (PEBBLE), trained once. Smaller nets than the preset
(``--hidden``) keep it to minutes; the mechanism does not depend on the width.

Writes ``rows.jsonl`` (one row per form, lam and report step), ``choice.json`` (the lam chosen for each
form, by the rule of :func:`choose`), ``table.md`` and ``reward_level.png`` into ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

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


def choose(rows: list[dict], tol_acc: float = 0.02, tol_corr: float = 0.02, tol_level: float = 0.2) -> dict:
    """The lam to bring to learning runs for each form: the largest lam of the grid whose final training
    accuracy and rank correlation stay within ``tol_acc`` / ``tol_corr`` of lam = 0's and whose mean learned
    reward on the policy's states moved less than ``tol_level`` from lam = 0's (no drift toward a tanh
    bound): the strongest regularisation that still leaves the reward fitted. A form with no such lam > 0
    gets the smallest lam > 0 of the grid, marked ``"passes": False``."""
    last = max(r["step"] for r in rows)
    final = {(r["form"], r["lam"]): r for r in rows if r["step"] == last}
    base = final[("pebble", 0.0)]
    out = {}
    for form in sorted({f for f, _ in final} - {"pebble"}):
        lams = sorted(lam for f, lam in final if f == form)
        ok = [lam for lam in lams
              if final[(form, lam)]["train_acc"] >= base["train_acc"] - tol_acc
              and final[(form, lam)]["rank_corr"] >= base["rank_corr"] - tol_corr
              and abs(final[(form, lam)]["r_policy"] - base["r_policy"]) < tol_level]
        out[form] = {"lam": max(ok), "passes": True} if ok else {"lam": min(lams), "passes": False}
    return out


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    forms = [f for f in ("paper", "penalise", "relative") if any(r["form"] == f for r in rows)]
    fig, axes = plt.subplots(1, len(forms), figsize=(4.2 * len(forms), 3.4), sharey=True, squeeze=False)
    base = [r for r in rows if r["form"] == "pebble"]
    for ax, form in zip(axes[0], forms, strict=True):
        ax.plot([r["step"] for r in base], [r["r_policy"] for r in base], "k--", label="lam 0 (PEBBLE)")
        for lam in sorted({r["lam"] for r in rows if r["form"] == form}):
            rs = [r for r in rows if r["form"] == form and r["lam"] == lam]
            ax.plot([r["step"] for r in rs], [r["r_policy"] for r in rs], marker="o", label=f"lam {lam:g}")
        ax.set_title(f"agent term: {form}")
        ax.set_xlabel("reward gradient steps")
        ax.axhline(1.0, color="grey", lw=0.5)
        ax.axhline(-1.0, color="grey", lw=0.5)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("mean learned reward per step, policy's states")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table(rows: list[dict], choice: dict) -> str:
    last = max(r["step"] for r in rows)
    steps = sorted({r["step"] for r in rows})
    head = ("| form | lam | " + " | ".join(f"r/step on policy at {s}" for s in steps)
            + f" | r/step labelled at {last} | train acc at {last} | rank corr at {last} |")
    lines = [head, "|" + "---|" * (len(steps) + 5)]
    keys = sorted({(r["form"], r["lam"]) for r in rows}, key=lambda k: (k[0] != "pebble", k[0], k[1]))
    for form, lam in keys:
        rs = {r["step"]: r for r in rows if (r["form"], r["lam"]) == (form, lam)}
        mark = " (chosen)" if form in choice and choice[form]["lam"] == lam else ""
        lines.append(f"| {form if form != 'pebble' else 'none (PEBBLE)'} | {lam:g}{mark} | "
                     + " | ".join(f"{rs[s]['r_policy']:.3f}" for s in steps)
                     + f" | {rs[last]['r_labelled']:.3f} | {rs[last]['train_acc']:.3f}"
                     + f" | {rs[last]['rank_corr']:.3f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--forms", nargs="+", default=list(rm.AGENT_TERMS), choices=rm.AGENT_TERMS)
    ap.add_argument("--lams", type=float, nargs="+", default=[0.0, 0.001, 0.01, 0.1])
    ap.add_argument("--steps", type=int, default=400, help="gradient steps per lam")
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--pairs", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/agent_term_diag", help="folder for rows.jsonl, choice.json, "
                    "table.md and reward_level.png ('' writes nothing)")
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
    print("form      lam      step  r/step on policy  r/step labelled  train acc  rank corr (40 eps)")
    runs = [("pebble", 0.0)] if 0.0 in a.lams else []
    runs += [(f, lam) for f in a.forms for lam in a.lams if lam > 0]
    rows = []
    for form, lam in runs:
        cfg = dataclasses.replace(rm.RewardConfig(), hidden=(a.hidden,) * 3, lam=lam, early_stop_acc=2.0,
                                  agent_term=form if form != "pebble" else "paper")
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
            row = dict(form=form, lam=lam, step=done, r_policy=float(r[30:].mean()),
                       r_labelled=float(r[:30].mean()), train_acc=float(info["train_acc"]),
                       rank_corr=rank_corr(r.sum(1), R))
            rows.append(row)
            print(f"{form:<9} {lam:<7g} {done:>5}  {row['r_policy']:>16.3f}  {row['r_labelled']:>15.3f}  "
                  f"{row['train_acc']:>9.3f}  {row['rank_corr']:>18.3f}", flush=True)
    choice = choose(rows) if ("pebble", 0.0) in runs and len(runs) > 1 else {}
    print("chosen lam per form:", json.dumps(choice))
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        (out / "choice.json").write_text(json.dumps(dict(choice=choice, args=vars(a)), indent=2))
        (out / "table.md").write_text(table(rows, choice))
        plot(rows, out / "reward_level.png")
        print(f"wrote {out}/rows.jsonl, choice.json, table.md, reward_level.png")
    print(f"total {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
