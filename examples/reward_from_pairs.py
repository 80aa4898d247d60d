"""Train a reward model from a file of preference pairs and plot its held-out accuracy.

    python examples/reward_from_pairs.py make pairs.npz          # cheetah rollouts + oracle labels
    python examples/reward_from_pairs.py train pairs.npz --plot acc.png
    python examples/reward_from_pairs.py all --tiny --dir out/    # both, small (CI)

``make`` rolls out cheetah-run with random and sine policies of several amplitudes and
frequencies, cuts segments, pairs them and labels each pair with the scripted oracle (the segment
with the higher true return is preferred). ``train`` loads the file -- any ``.npz`` with
``obs_a, act_a, obs_b, act_b [N, T, .]`` and ``label [N]`` (0: a preferred, 1: b preferred,
0.5: equal) works -- trains the ensemble with the VARP/PEBBLE loss (``lam = 0``: no policy
segments here) one epoch at a time and plots the accuracy on held-out pairs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np

import varp_jax


def make_pairs(path: Path, episodes: int, steps: int, segment: int, pairs: int, seed: int = 0) -> Path:
    """Roll out ``episodes`` of ``steps`` steps, cut ``segment``-step segments, label ``pairs`` pairs."""
    rng = np.random.default_rng(seed)
    env = varp_jax.make_env("cheetah")
    obs_l, act_l, rew_l = [], [], []
    try:
        for ep in range(episodes):
            amp, freq = rng.uniform(0.2, 1.0), rng.uniform(0.05, 0.6)
            obs = env.reset(seed=seed + ep)
            o, a, r = [], [], []
            for t in range(steps):
                if ep % 2:  # random actions
                    act = rng.uniform(-1, 1, env.act_dim)
                else:  # a sine gait with this episode's amplitude and frequency
                    act = amp * np.sin(freq * t + np.arange(env.act_dim))
                nobs, rew, *_ = env.step(act)
                o.append(obs), a.append(act), r.append(rew)
                obs = nobs
            obs_l.append(o), act_l.append(a), rew_l.append(r)
    finally:
        env.close()
    obs_e, act_e = np.asarray(obs_l, np.float32), np.asarray(act_l, np.float32)
    rew_e = np.asarray(rew_l, np.float32)

    def segments(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ep, start = rng.integers(0, episodes, n), rng.integers(0, steps - segment + 1, n)
        idx = start[:, None] + np.arange(segment)
        return obs_e[ep[:, None], idx], act_e[ep[:, None], idx], rew_e[ep[:, None], idx]

    (oa, aa, ra), (ob, ab, rb) = segments(pairs), segments(pairs)
    teacher = varp_jax.make_teacher("oracle")
    labels = teacher.label([varp_jax.QueryPair("cheetah", true_rewards_a=x, true_rewards_b=y)
                            for x, y in zip(ra, rb, strict=True)])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, obs_a=oa, act_a=aa, obs_b=ob, act_b=ab, label=labels,
                        true_return_a=ra.sum(1), true_return_b=rb.sum(1))
    print(f"{pairs} labelled pairs of {segment}-step segments -> {path}")
    return path


def heldout_accuracy(params: dict, test: dict[str, np.ndarray]) -> float:
    """Fraction of hard-labelled held-out pairs whose predicted preference matches the label."""
    def ret(o: np.ndarray, a: np.ndarray) -> np.ndarray:
        n, t = o.shape[:2]
        return np.asarray(varp_jax.reward_predict(params, o.reshape(n * t, -1), a.reshape(n * t, -1))
                          ).reshape(n, t).sum(1)

    hard = test["label"] != 0.5
    pred_b = ret(test["obs_b"], test["act_b"]) > ret(test["obs_a"], test["act_a"])
    return float((pred_b == (test["label"] > 0.5))[hard].mean())


def train_from_file(path: Path, epochs: int, plot: Path, hidden: tuple[int, ...] = (64, 64),
                    seed: int = 0) -> list[float]:
    """Train on 80% of the file's pairs, one epoch at a time; plot held-out accuracy vs epochs."""
    data = dict(np.load(path))
    n = len(data["label"])
    perm = np.random.default_rng(seed).permutation(n)
    tr, te = perm[: int(0.8 * n)], perm[int(0.8 * n):]
    buf = varp_jax.PreferenceBuffer(capacity=len(tr))
    buf.add(data["obs_a"][tr], data["act_a"][tr], data["obs_b"][tr], data["act_b"][tr], data["label"][tr])
    test = {k: v[te] for k, v in data.items()}
    cfg = varp_jax.RewardConfig(hidden=hidden, batch_size=32, lam=0.0, early_stop_acc=1.0)
    key, k0 = jax.random.split(jax.random.PRNGKey(seed))
    state = varp_jax.reward_init(k0, data["obs_a"].shape[-1], data["act_a"].shape[-1], cfg)
    accs = [heldout_accuracy(state.params, test)]
    for _ in range(epochs):
        key, k = jax.random.split(key)
        state, info = varp_jax.reward_train(state, buf.arrays(), None, k, cfg, epochs=1)
        accs.append(heldout_accuracy(state.params, test))
    print(f"held-out accuracy: {accs[0]:.2f} at init -> {accs[-1]:.2f} after {epochs} epochs "
          f"(train acc {float(info['train_acc']):.2f})")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(range(epochs + 1), accs, marker="o")
    ax.set(xlabel="epoch", ylabel="held-out preference accuracy", ylim=(0, 1),
           title=f"{len(tr)} train / {len(te)} held-out pairs")
    ax.axhline(0.5, color="grey", lw=0.8, ls="--")
    fig.tight_layout()
    plot.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(plot, dpi=100)
    plt.close(fig)
    plot.with_suffix(".json").write_text(json.dumps({"epoch": list(range(epochs + 1)), "heldout_acc": accs}))
    print(f"plot -> {plot}")
    return accs


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("make", "train", "all"))
    p.add_argument("pairs", nargs="?", default="pairs.npz", help="the .npz file of pairs")
    p.add_argument("--dir", default=None, help="put pairs.npz and heldout_acc.png here (overrides paths)")
    p.add_argument("--plot", default="heldout_acc.png")
    p.add_argument("--episodes", type=int, default=24)
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--segment", type=int, default=50)
    p.add_argument("--num-pairs", type=int, default=1000)
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--tiny", action="store_true", help="8 episodes of 100 steps, 300 pairs, 8 epochs (CI)")
    a = p.parse_args(argv)
    if a.tiny:
        a.episodes, a.steps, a.segment, a.num_pairs, a.epochs = 8, 100, 20, 300, 8
    pairs, plot = Path(a.pairs), Path(a.plot)
    if a.dir is not None:
        pairs, plot = Path(a.dir) / "pairs.npz", Path(a.dir) / "heldout_acc.png"
    if a.what in ("make", "all"):
        make_pairs(pairs, a.episodes, a.steps, a.segment, a.num_pairs)
    if a.what in ("train", "all"):
        train_from_file(pairs, a.epochs, plot)


if __name__ == "__main__":
    main()
