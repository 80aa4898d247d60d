"""Reward-model throughput: VARP updates/s, relabel-style ``predict`` throughput, and what one
feedback session costs to hand the preference buffer to ``reward_model.train`` (time and peak host
memory, the whole buffer padded and uploaded vs the incremental device copy).

``python -m benchmarks.bench_reward [--full]``; ``--budget N``: only the cost of one feedback
session's reward training at 1k/4k/8k labels, B-Pref's epochs against ``N`` minibatches.
Default sizes are small (CPU friendly); ``--full`` uses the B-Pref preset net (3 x 256) at
1M-transition relabels. Prints a table and writes JSON.
Also reports the loss/gradient scale of L_VLM for 50- vs 500-step segments, with and without
length normalisation. Never asserts a time.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import time
from dataclasses import replace
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import compiled_flops, print_table, timeit, write_json
from varp_jax import reward_model as rm

OBS, ACT = 17, 6  # cheetah


def _prefs(rng, b, t, obs: int = OBS, act: int = ACT):
    f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
    m = jnp.ones((b, t))
    return rm.PrefBatch(f(b, t, obs), f(b, t, act), m, f(b, t, obs), f(b, t, act), m,
                        jnp.asarray(rng.integers(0, 2, b), jnp.float32), jnp.ones(b))


def _run_updates(state, prefs, pol, cfg, n) -> None:
    for i in range(n):
        state, _ = rm.update(state, prefs, pol, jax.random.key(i), cfg)
    jax.block_until_ready(state.params)


def _run_predict(params, o, a) -> None:
    jax.block_until_ready(rm.predict(params, o, a))


def bench_updates(cfg: rm.RewardConfig, seg_lens, repeats: int,
                  dtypes=("float32", "bfloat16")) -> list[dict]:
    """Reward-model updates per second at each segment length, with float32 layers and with
    ``--reward-dtype bfloat16`` (bf16 layers, float32 parameters), in one process so they compare."""
    rows, rng = [], np.random.default_rng(0)
    for t in seg_lens:
        prefs = _prefs(rng, cfg.batch_size, t)
        pol = rm.Segments(*_prefs(rng, cfg.agent_num_segments, t)[:3])
        for dt in dtypes:
            c = cfg if dt == "float32" else replace(cfg, net=rm.bf16_net(tuple(cfg.hidden)))
            state = rm.init(jax.random.key(0), OBS, ACT, c)
            n = 5
            sec = timeit(partial(_run_updates, state, prefs, pol, c, n), repeats=repeats)
            rows.append({"what": "update (VARP)", "dtype": dt, "T": t, "batch": cfg.batch_size,
                         "per_s": n / sec,
                         "transitions_per_s": n * t * (2 * cfg.batch_size + cfg.agent_num_segments) / sec})
    return rows


def bench_predict(cfg: rm.RewardConfig, sizes, repeats: int) -> list[dict]:
    rows, rng = [], np.random.default_rng(1)
    params = rm.init(jax.random.key(0), OBS, ACT, cfg).params
    for n in sizes:
        o = jnp.asarray(rng.normal(size=(n, OBS)), jnp.float32)
        a = jnp.asarray(rng.normal(size=(n, ACT)), jnp.float32)
        sec = timeit(partial(_run_predict, params, o, a), repeats=repeats)
        rows.append({"what": "predict (relabel)", "T": 1, "batch": n, "per_s": 1 / sec,
                     "transitions_per_s": n / sec})
    return rows


def _session_child(path: str, n_pairs: int, t: int, sessions: int, q: mp.Queue) -> None:
    """In a fresh process: fill a buffer with ``n_pairs`` soccer-sized pairs, then run ``sessions``
    feedback sessions (50 new pairs each) that hand the buffer to ``rm.train`` with 0 epochs, so only
    the data movement is timed. Reports ms/session (after two warm-up sessions) and the peak RSS growth
    over the filled buffer (including the warm-up sessions: compiles and the first upload)."""
    from varp_jax.preferences import PreferenceBuffer

    obs, act, add = 39, 4, 50
    rng = np.random.default_rng(0)
    buf = PreferenceBuffer(10_000)  # soccer's max_feedback; the sizes below never cross a power of 2
    pairs = lambda m: [rng.normal(size=(m, t, d)).astype(np.float32) for d in (obs, act, obs, act)]
    for i in range(0, n_pairs, 500):
        buf.add(*pairs(min(500, n_pairs - i)), rng.integers(0, 2, min(500, n_pairs - i)))
    cfg = rm.RewardConfig(hidden=(8,))
    state = rm.init(jax.random.key(0), obs, act, cfg)

    def session():
        if path == "whole buffer":
            out, _ = rm.train(state, buf.arrays(), None, jax.random.key(0), cfg, epochs=0)
        else:
            dev, n = buf.device_arrays()
            out, _ = rm.train(state, dev, None, jax.random.key(0), cfg, epochs=0, n_valid=n)
        jax.block_until_ready(out.params)

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # the filled buffer
    session()  # compile, first upload
    buf.add(*pairs(add), rng.integers(0, 2, add))
    session()  # compile the scatter of a session's new rows
    times = []
    for _ in range(sessions):
        buf.add(*pairs(add), rng.integers(0, 2, add))
        t0 = time.perf_counter()
        session()
        times.append(time.perf_counter() - t0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    buffer_mb = sum(v[: buf.n_rows].nbytes for v in buf.segments.values()) / 2**20
    q.put({"what": f"session hand-off ({path})", "pairs": n_pairs, "T": t,
           "ms_per_session": 1e3 * float(np.median(times)), "buffer_MB": buffer_mb,
           "peak_rss_growth_MB": (peak - rss0) / 1024})


def bench_sessions(sizes, t: int = 500, sessions: int = 3) -> list[dict]:
    """Each path in its own process (``ru_maxrss`` is a high-water mark)."""
    rows, ctx = [], mp.get_context("spawn")
    for n in sizes:
        for path in ("whole buffer", "incremental device copy"):
            q = ctx.Queue()
            p = ctx.Process(target=_session_child, args=(path, n, t, sessions, q))
            p.start()
            rows.append(q.get())
            p.join()
    return rows


def bench_table(sessions: int, t: int = 500, per_session: int = 50, new_eps: int = 10,
                store: int = 100, obs: int = 39, act: int = 4) -> list[dict]:
    """The preference buffer over MetaWorld's schedule with whole-episode pairs: each session draws
    ``per_session`` pairs from the last ``store`` episodes, ``new_eps`` of them new (soccer: 16 envs
    x 500 steps, a session every 5,000 steps). Keyed segments (what the trainer stores) against the
    copy of both segments per pair that the buffer held before (computed, not allocated). Soccer's
    sizes (obs 39, act 4)."""
    from varp_jax.preferences import PreferenceBuffer

    rng = np.random.default_rng(0)
    buf = PreferenceBuffer(sessions * per_session)
    eps: list[tuple[np.ndarray, np.ndarray]] = []  # the store: the last ``store`` episodes
    first = 0  # the id of eps[0]
    t0 = time.perf_counter()
    for _session in range(sessions):
        eps += [(rng.normal(size=(t, obs)).astype(np.float32), rng.normal(size=(t, act)).astype(np.float32))
                for _ in range(new_eps)]
        first += max(0, len(eps) - store)
        eps = eps[-store:]  # the older ones left the store (the buffer keeps its own copy)
        ia, ib = rng.choice(len(eps), per_session), rng.choice(len(eps), per_session)
        buf.add(np.stack([eps[e][0] for e in ia]), np.stack([eps[e][1] for e in ia]),
                np.stack([eps[e][0] for e in ib]), np.stack([eps[e][1] for e in ib]),
                rng.integers(0, 2, per_session), key_a=[(first + int(e), 0, t) for e in ia],
                key_b=[(first + int(e), 0, t) for e in ib])
    add_s = time.perf_counter() - t0
    row_bytes = t * (obs + act + 1) * 4
    return [{"layout": "segment table (keyed)", "pairs": len(buf), "segments_stored": buf.n_rows,
             "MB": buf.n_rows * row_bytes / 2**20, "add_s": add_s},
            {"layout": "a copy per pair", "pairs": len(buf), "segments_stored": 2 * len(buf),
             "MB": 2 * len(buf) * row_bytes / 2**20, "add_s": float("nan")}]


def _budget_child(n_pairs: int, t: int, hidden: tuple[int, ...], budget: int | None, epochs: int,
                  repeats: int, q: mp.Queue) -> None:
    """In a fresh process: one feedback session's ``rm.train`` over ``n_pairs`` labelled pairs of
    ``t``-step segments already on the device (the trainer's padded table, ``n_valid``), VARP's agent
    term on, labels from a linear true return (learnable, so B-Pref's early stop can fire). Best of
    ``repeats`` sessions from the same state after one warm-up session (the compile)."""
    obs, act = 39, 4  # soccer
    rng = np.random.default_rng(0)
    n_pad = rm.pad_size(n_pairs)
    f = lambda *s: rng.normal(size=s).astype(np.float32)
    oa, ob = f(n_pad, t, obs), f(n_pad, t, obs)
    w_true = f(obs)
    y = ((ob @ w_true).sum(-1) > (oa @ w_true).sum(-1)).astype(np.float32)
    m = np.ones((n_pad, t), np.float32)
    table = rm.as_table(rm.PrefBatch(*(jnp.asarray(x) for x in (
        oa, f(n_pad, t, act), m, ob, f(n_pad, t, act), m, y, np.ones(n_pad, np.float32)))))
    cfg = rm.RewardConfig(hidden=hidden, session_minibatches=budget)
    pol = rm.Segments(jnp.asarray(f(256, 50, obs)), jnp.asarray(f(256, 50, act)), jnp.ones((256, 50)))
    state = rm.init(jax.random.key(0), obs, act, cfg)
    info: dict = {}

    def session():
        out, i = rm.train(state, table, pol, jax.random.key(1), cfg, epochs=epochs, n_valid=n_pairs)
        jax.block_until_ready(out.params)
        info.update(steps=int(out.step), epochs=float(i["epochs"]), train_acc=float(i["train_acc"]))

    t0 = time.perf_counter()
    session()
    first = time.perf_counter() - t0
    sec = timeit(session, repeats=repeats, warmup=0)
    q.put({"training": "epochs (B-Pref)" if budget is None else f"{budget} minibatches",
           "labels": n_pairs, "T": t, "s_per_session": sec, "steps": info["steps"],
           "ms_per_step": 1e3 * sec / max(info["steps"], 1), "epochs_run": info["epochs"],
           "train_acc": info["train_acc"], "first_session_s(compile)": first})


def bench_budget(sizes=(1000, 4000, 8000), t: int = 50, hidden=(64, 64), budget: int = 200,
                 epochs: int = 10, repeats: int = 1) -> list[dict]:
    """A feedback session's reward training as labels accumulate: B-Pref's epochs (MetaWorld's
    ``reward_epochs = 10``, early stop at 97%) against a fixed budget of ``budget`` minibatches
    (``--reward-minibatches``), batch 128, ensemble 3. Each row in its own process."""
    rows, ctx = [], mp.get_context("spawn")
    for n in sizes:
        for b in (None, budget):
            q = ctx.Queue()
            p = ctx.Process(target=_budget_child, args=(n, t, tuple(hidden), b, epochs, repeats, q))
            p.start()
            rows.append(q.get())
            p.join()
    return rows


def bench_group(k: int = 4, labelled=(150, 600, 1100), pad: int = 2048, t: int = 50, hidden=(64, 64),
                epochs: int = 5, repeats: int = 2) -> list[dict]:
    """A run group's feedback session (``reward_model.train_runs``) against one run's (``train``), at
    ``labelled`` pairs in a device copy padded to ``pad`` pairs (as ``PreferenceBuffer.device_arrays``
    pads them: a power of two, at least 1,024), batch 128, ensemble 3, ``epochs`` epochs without early
    stop, the agent term on (``relative``, 0.01). ``group_s``: the runs vmapped; ``group_in_sequence_s``:
    mapped one after another in the one call (``batched=False``, a CPU's default). ``ratio`` and
    ``ratio_in_sequence``: those over one run's time; K identical runs cost at most K times one run."""
    rows, rng = [], np.random.default_rng(4)
    cfg = rm.RewardConfig(hidden=tuple(hidden), batch_size=128, epochs=epochs, early_stop_acc=1.01,
                          lam=0.01, agent_term="relative")
    for n in labelled:
        table = rm.as_table(_prefs(rng, pad, t))
        table = table._replace(weight=(jnp.arange(pad) < n).astype(jnp.float32))
        pol = rm.Segments(*_prefs(rng, 64, t)[:3])
        sessions = [rm.RunSession(rm.init(jax.random.key(i), OBS, ACT, cfg), table, n, pol,
                                  jax.random.key(10 + i), cfg) for i in range(k)]
        one = lambda s=sessions[0]: jax.block_until_ready(rm.train_session(s)[0].params)
        grp = lambda ss=sessions, b=True: jax.block_until_ready(
            [st.params for st, _ in rm.train_runs(ss, batched=b)])
        t1, tk = timeit(one, repeats=repeats), timeit(grp, repeats=repeats)
        ts = timeit(lambda g=grp: g(b=False), repeats=repeats)
        rows.append({"runs": k, "labelled": n, "padded_to": pad, "minibatches": -(-n // 128),
                     "padded_minibatches": pad // 128, "one_run_s": round(t1, 4), "group_s": round(tk, 4),
                     "ratio": round(tk / t1, 2), "group_in_sequence_s": round(ts, 4),
                     "ratio_in_sequence": round(ts / t1, 2)})
    return rows


def bench_group_stop(k: int = 4, labelled: tuple[int, int] = (300, 1000), pad: int = 1024, t: int = 50,
                     hidden=(64, 64), epochs: int = 50, repeats: int = 1) -> list[dict]:
    """A run group's feedback session WITH the early stop (97 % training accuracy, at most ``epochs``
    epochs, as the ``--scale cpu`` sessions; lr 3e-3): half the runs get ``labelled[0]`` pairs with
    labels a reward can fit (the sign of a feature's segment sum), which stop early; the others
    ``labelled[1]`` pairs of random labels, which stop late or not at all. Vmapped, every run is
    computed until the slowest stops; in sequence each stops at its own epoch. One row per mode, with
    each run's epochs and the time of the same runs trained one after another, each alone."""
    rng = np.random.default_rng(6)
    cfg = rm.RewardConfig(hidden=tuple(hidden), batch_size=128, epochs=epochs, early_stop_acc=0.97,
                          lam=0.01, agent_term="relative", lr=3e-3)
    pol = rm.Segments(*_prefs(rng, 64, t)[:3])
    sessions = []
    for i in range(k):
        b, n = _prefs(rng, pad, t), labelled[i % 2]
        if i % 2 == 0:
            b = b._replace(label=(b.obs_b[..., 0].sum(-1) > b.obs_a[..., 0].sum(-1)).astype(jnp.float32))
        table = rm.as_table(b)._replace(weight=(jnp.arange(pad) < n).astype(jnp.float32))
        sessions.append(rm.RunSession(rm.init(jax.random.key(i), OBS, ACT, cfg), table, n, pol,
                                      jax.random.key(40 + i), cfg))
    alone = lambda: jax.block_until_ready([rm.train_session(s)[0].params for s in sessions])
    t_alone = timeit(alone, repeats=repeats)
    rows = []
    for batched in (True, False):
        run = lambda b=batched: rm.train_runs(sessions, batched=b)
        out = run()
        tk = timeit(lambda r=run: jax.block_until_ready([st.params for st, _ in r()]), repeats=repeats)
        rows.append({"runs": k, "labelled": [x.n_valid for x in sessions],
                     "mode": "vmapped" if batched else "in sequence",
                     "epochs_each": [int(inf["epochs"]) for _, inf in out], "group_s": round(tk, 4),
                     "runs_alone_s": round(t_alone, 4), "ratio": round(tk / t_alone, 2)})
    return rows


def _surf_tables(rng, n_lab: int, n_unl: int, t: int, obs: int, act: int):
    """A labelled table of ``n_lab`` pairs padded as the trainer pads it (a power of two, at least
    1,024) and an unlabelled one of ``n_unl`` pairs, ``t``-step segments, on the device."""
    def table(n, pad):
        b = _prefs(rng, pad, t, obs, act)
        return rm.as_table(b)._replace(weight=(jnp.arange(pad) < n).astype(jnp.float32))
    return table(n_lab, max(1024, rm.pad_size(n_lab))), table(n_unl, rm.pad_size(n_unl))


def surf_step_flops(cfg: rm.RewardConfig, state: rm.RewardState, lab: rm.PrefTable, unl: rm.PrefTable,
                    n_unl: int) -> float:
    """Floating-point operations of ONE SURF reward step of one run (all members: the cropped labelled
    pairs, the unlabelled minibatch scored once and its cropped cross-entropy, the Adam step), as XLA's
    cost analysis of the compiled step counts them on this backend (nan where none is given)."""
    from varp_jax import reward_model as rmod
    from varp_jax import surf

    def step(st, lab, unl, n_unl):
        u = surf.prepare(unl, n_unl, jax.random.key(1), cfg, st.step)
        idx = jnp.broadcast_to(jnp.arange(cfg.batch_size), (cfg.ensemble_size, cfg.batch_size))
        return rmod._step(st, lab.pairs(idx), None, cfg, u)

    return compiled_flops(step, state, lab, unl, jnp.asarray(n_unl))


SURF_VARIANTS = {"float32": ("float32", None), "float32, highest": ("float32", "highest"),
                 "float32, tf32": ("float32", "tensorfloat32"), "bfloat16": ("bfloat16", None)}
"""Layer dtype and matmul precision of each row of :func:`bench_surf`: the default (float32 layers at
XLA's default precision, which JAX documents as allowing TF32 on recent NVIDIA cards), float32 at the
highest precision (true float32 products), float32 with TF32 products asked for explicitly, and
``--reward-dtype bfloat16``. Default against highest says whether the default takes the TF32 path."""


def bench_surf(runs=(1, 3, 6), variants=tuple(SURF_VARIANTS), labelled: int = 700, unlabelled: int = 8192,
               t: int = 60, hidden=(256, 256, 256), epochs: int = 2, obs: int = 24, act: int = 6,
               repeats: int = 2, progress: bool = False) -> list[dict]:
    """SURF's reward training at walker's sizes (obs 24, act 6; windows of 50 + 2 x 5 steps; batch 128
    with ``mu = 4`` times as many unlabelled pairs a step; ensemble 3; lam 0, as the ``surf`` cells):
    ``epochs`` epochs over ``labelled`` pairs of a run group of each size in ``runs`` (one call,
    :func:`varp_jax.reward_model.train_runs`; one run alone is :func:`~varp_jax.reward_model.train`),
    for each layer dtype / matmul precision in ``variants`` (:data:`SURF_VARIANTS`). Per row: ms a
    reward step (all the group's runs), XLA's FLOP count of one run's step and the rate it implies,
    and what one feedback session at ``labelled`` pairs costs at SURF's 1,000 epochs (the ms a step
    times the steps). The unlabelled store's size does not enter a step's arithmetic (each step
    gathers ``mu x 128`` pairs from it), so a small one stands in for the 100,000 a run keeps.
    ``progress`` prints each row's line as soon as it is measured (the command line does)."""
    from varp_jax.surf import SurfConfig

    rows, rng = [], np.random.default_rng(5)
    lab, unl = _surf_tables(rng, labelled, unlabelled, t, obs, act)
    w = SurfConfig().dataaug_window  # stored windows are the labelled ones plus w steps each side
    scfg = SurfConfig(threshold_u=0.99, mu=4, inv_label_ratio=100, segment_length=t - 2 * w)
    steps = epochs * -(-labelled // 128)
    for name in variants:
        dtype, precision = SURF_VARIANTS[name]
        net = None if dtype == "float32" else rm.bf16_net(tuple(hidden))
        cfg = rm.RewardConfig(hidden=tuple(hidden), batch_size=128, early_stop_acc=1.0, surf=scfg, net=net)
        with jax.default_matmul_precision(precision):
            flops = surf_step_flops(cfg, rm.init(jax.random.key(0), obs, act, cfg), lab, unl, unlabelled)
            for k in runs:
                sessions = [rm.RunSession(rm.init(jax.random.key(i), obs, act, cfg), lab, labelled, None,
                                          jax.random.key(20 + i), cfg, (unl, unlabelled)) for i in range(k)]
                run = lambda ss=sessions: jax.block_until_ready(
                    [st.params for st, _ in rm.train_runs(ss, epochs=epochs)])
                t0 = time.perf_counter()
                run()
                first = time.perf_counter() - t0
                sec = timeit(run, repeats=repeats, warmup=0)
                ms = 1e3 * sec / steps
                rows.append({"variant": name, "runs": k, "labelled": labelled, "T": t, "steps": steps,
                             "ms_per_step": round(ms, 3), "gflop_per_run_step": round(flops / 1e9, 3),
                             "gflop_s": round(k * flops / (ms * 1e-3) / 1e9, 1),
                             "session_s_at_1000_epochs": round(ms * 1e-3 * 1000 * steps / epochs, 1),
                             "first_call_s(compile)": round(first, 2)})
                if progress:  # a row as soon as it is measured: a command cut short keeps what it measured
                    r = rows[-1]
                    print(f"[surf] {name}, {k} run(s): {r['ms_per_step']:.2f} ms a step, {r['gflop_s']} "
                          f"GFLOP/s (first call {first:.1f} s)", flush=True)
    return rows


def scale_study(cfg: rm.RewardConfig, seg_lens=(50, 500), pairs: int = 64) -> list[dict]:
    """L_VLM and its gradient norm at init (one member) vs segment length, plain vs normalised."""
    rows, rng = [], np.random.default_rng(2)
    p = jax.tree.map(lambda x: x[0], rm.init(jax.random.key(3), OBS, ACT, cfg).params)
    for t in seg_lens:
        prefs = _prefs(rng, pairs, t)
        for norm in (False, True):
            loss, g = jax.value_and_grad(rm.varp_loss)(p, prefs, None, 0.0, norm)
            gn = float(jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree.leaves(g))))
            logit = rm.segment_returns(p, prefs.obs_b, prefs.act_b, None, norm) - rm.segment_returns(
                p, prefs.obs_a, prefs.act_a, None, norm)
            pol = rm.Segments(prefs.obs_a, prefs.act_a, prefs.mask_a)
            no_pairs = prefs._replace(weight=0 * prefs.weight)
            ga = jax.grad(rm.varp_loss)(p, no_pairs, pol, 1.0, norm)
            gan = float(jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree.leaves(ga))))
            rows.append({"T": t, "normalise": norm, "bt_loss": float(loss), "bt_grad_norm": gn,
                         "std_logit": float(jnp.std(logit)), "agent_grad_norm(lam=1)": gan})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--full", action="store_true", help="preset net 3x256, 1M relabel")
    ap.add_argument("--tiny", action="store_true", help="smoke-test sizes (the tests): one segment length, "
                                                       "10k relabel, one repeat")
    ap.add_argument("--budget", type=int, default=None, metavar="N",
                    help="only the session-training study: B-Pref's epochs vs N minibatches a session "
                         "at 1k/4k/8k labels of 50-step segments (64x64 net; 3x256 with --full)")
    ap.add_argument("--group", type=int, default=None, metavar="K",
                    help="only a run group's feedback session: K runs' reward training in one call "
                         "(vmapped, and in sequence) against one run's, at 150/600/1,100 labelled pairs "
                         "padded to 2,048, then with the early stop")
    ap.add_argument("--surf", type=int, nargs="+", default=None, metavar="K",
                    help="only SURF's reward training at walker's sizes: run groups of K runs (e.g. 1 3 6), "
                         "float32 (default, highest and TF32 precision) and bfloat16 layers "
                         "(3x256 with --full, else 64x64 and fewer labels)")
    args = ap.parse_args()
    if args.surf is not None:
        kw = {} if args.full else dict(hidden=(64, 64), labelled=300, unlabelled=2048, epochs=1, repeats=1)
        rows = bench_surf(runs=tuple(args.surf), progress=True, **kw)
        print_table(rows, f"SURF's reward training per step (walker sizes), {jax.default_backend()}")
        write_json("bench_reward_surf" + ("_full" if args.full else ""), rows,
                   config={"hidden": kw.get("hidden", (256, 256, 256)), "ensemble": 3, "batch": 128, "mu": 4,
                           "T": 60, "labelled": kw.get("labelled", 700)})
        return
    if args.group is not None:
        hidden = rm.RewardConfig().hidden if args.full else (64, 64)
        rows = bench_group(k=args.group, hidden=hidden)
        print_table(rows, f"a run group's reward training per feedback session, hidden {hidden}, "
                          f"{jax.default_backend()}")
        stop = bench_group_stop(k=args.group, hidden=hidden)
        print_table(stop, "the same with the early stop (97 %, at most 50 epochs; half the runs fit "
                          "their labels)")
        write_json("bench_reward_group" + ("_full" if args.full else ""), rows,
                   config={"hidden": hidden, "ensemble": 3, "batch": 128, "epochs": 5, "T": 50},
                   early_stop=stop)
        return
    if args.budget is not None:
        hidden = rm.RewardConfig().hidden if args.full else (64, 64)
        rows = bench_budget(hidden=hidden, budget=args.budget)
        print_table(rows, f"reward training per feedback session, hidden {hidden}, {jax.default_backend()}")
        write_json("bench_reward_budget" + ("_full" if args.full else ""), rows,
                   config={"hidden": hidden, "ensemble": 3, "batch": 128, "budget": args.budget})
        return
    preset = rm.RewardConfig()
    cfg = preset if args.full else rm.RewardConfig(hidden=(64, 64))
    sizes = (100_000, 1_000_000) if args.full else (10_000,) if args.tiny else (100_000,)
    reps = 1 if args.tiny else 2
    rows = (bench_updates(cfg, (50,) if args.tiny else (50, 500), repeats=reps)
            + bench_predict(cfg, sizes, repeats=reps))
    print_table(rows, f"reward model, ensemble {cfg.ensemble_size}, hidden {cfg.hidden}, "
                      f"{jax.default_backend()}")
    sessions = bench_sessions((2500, 9000) if args.full else (300,), t=500 if args.full else 50)
    print_table(sessions, "feedback session: handing the preference buffer to train (0 epochs)")
    table = bench_table(200 if args.full else 20)
    print_table(table, "preference buffer, whole-episode pairs on MetaWorld's schedule (T = 500)")
    scale = scale_study(preset, seg_lens=(50,) if args.tiny else (50, 500))
    print_table(scale, "L_VLM scale at init vs segment length (preset net)")
    write_json("bench_reward" + ("_full" if args.full else ""), rows, scale_study=scale, sessions=sessions,
               table=table,
               config={"hidden": cfg.hidden, "ensemble": cfg.ensemble_size, "batch": cfg.batch_size})


if __name__ == "__main__":
    main()
