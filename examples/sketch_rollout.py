"""Roll out a policy in a task, sketch the track point's path on the final frame, save the PNG.

    python examples/sketch_rollout.py --task cheetah --steps 300 --out sketch.png
    python examples/sketch_rollout.py --task drawer-open --policy expert   # MetaWorld's scripted expert
    python examples/sketch_rollout.py --tiny                              # 30 steps, 96 px (CI)

The sketch is ``varp_jax.sketch_episode(frame, track, camera)``: the path of ``env.track_point()``
(the robot's end effector, or the torso for dm_control) projected with the camera of the frame.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

import varp_jax


def rollout(env: varp_jax.Env, steps: int, policy: str, seed: int) -> tuple[np.ndarray, float]:
    """Run ``steps`` steps (or to the end of the episode); returns the track ``[T + 1, 3]`` and the return."""
    rng = np.random.default_rng(seed)
    obs = env.reset(seed=seed)
    track, ret = [env.track_point()], 0.0
    for t in range(steps):
        if policy == "expert" and (a := env.expert_action(obs)) is not None:
            action = a
        elif policy == "sine":  # a smooth open-loop gait, more interesting to look at than noise
            action = np.sin(0.3 * t + np.arange(env.act_dim))
        else:
            action = rng.uniform(-1, 1, env.act_dim)
        obs, r, term, trunc, _ = env.step(action)
        track.append(env.track_point())
        ret += r
        if term or trunc:
            break
    return np.asarray(track), ret


def main(argv: list[str] | None = None) -> Path:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="cheetah", help="any varp_jax task (cheetah, soccer, hopper-hop, ...)")
    p.add_argument("--policy", choices=("random", "sine", "expert"), default="sine")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--size", type=int, default=224, help="frame width and height")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="sketch.png")
    p.add_argument("--tiny", action="store_true", help="30 steps at 96 px (for CI)")
    a = p.parse_args(argv)
    if a.tiny:
        a.steps, a.size = 30, 96
    env = varp_jax.make_env(a.task, width=a.size, height=a.size)
    try:
        track, ret = rollout(env, a.steps, a.policy, a.seed)
        frame, camera = env.render(), env.camera()  # the camera of exactly this frame
    finally:
        env.close()
    sketch = varp_jax.sketch_episode(frame, track, camera)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(np.concatenate([frame, sketch], axis=1), cv2.COLOR_RGB2BGR))
    print(f"{a.task}: {len(track) - 1} steps, return {ret:.2f}; frame | sketch -> {out}")
    return out


if __name__ == "__main__":
    main()
