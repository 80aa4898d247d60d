"""Roll out episodes and write their sketched observations (final frame + drawn track-point path).

MetaWorld tasks follow the scripted expert with Gaussian action noise (so the gripper's path
means something); DMC tasks follow random actions or an open-loop sine policy. For every episode
``k`` the script writes ``OUT/<task>_ep<k>.png``: the plain final frame and the sketched frame side
by side, and prints what it wrote (``:`` and ``/`` of a task name become ``_`` in the file name).
gymnasium tasks (``gym:<env_id>``) act as DMC tasks do; an episode that terminates early (Hopper
falls) is sketched up to its end.

    python -m experiments.sketch --task soccer --episodes 2 --out runs/sketch
    python -m experiments.sketch --task gym:Hopper-v5 --episodes 1 --out runs/sketch
"""

from __future__ import annotations

import varp_jax.envs  # noqa: F401  # isort: skip  (chooses MUJOCO_GL before mujoco is imported)
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import tyro

from varp_jax.envs import CameraSpec, Env, family, make_env
from varp_jax.sketch import SketchStyle, sketch_episode


@dataclass
class SketchConfig:
    """Which task, how many episodes, how to act, where to write."""

    task: str = "soccer"
    """Task name (drawer-open, soccer, sweep-into, walker, cheetah, gym:<env_id>, or any registry name)."""
    episodes: int = 2
    """Number of episodes to roll out and sketch."""
    out: Path = Path("runs/sketch")
    """Output directory; one PNG per episode is written there."""
    seed: int = 0
    """Episode k is reset with seed + k; the action noise uses the same seeds."""
    size: int = 224
    """Width and height of each panel (the render size)."""
    camera: str = ""
    """A model camera name (e.g. corner, topview, side) instead of the task's default camera."""
    steps: int = 0
    """Steps per episode; 0: the task's full episode (500 MetaWorld, 1000 DMC)."""
    noise: float = 0.3
    """MetaWorld: standard deviation of the Gaussian noise added to the expert's actions."""
    dmc_policy: Literal["random", "sine"] = "sine"
    """DMC: uniform random actions, or an open-loop sine per actuator with random phases."""
    sine_period: int = 40
    """DMC sine policy: period in control steps."""
    sine_amplitude: float = 0.8
    """DMC sine policy: amplitude (actions are in [-1, 1])."""
    circles: bool = True
    """Draw circles at the path's start and end."""
    max_points: int = 100
    """Subsample paths to at most this many points before drawing (0: never)."""
    gap: int = 4
    """White pixels between the plain and the sketched panel."""


def rollout(env: Env, cfg: SketchConfig, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """One episode. Returns ``track [T + 1, 3]`` and the final frame ``[H, W, 3]``."""
    rng = np.random.default_rng(seed)
    obs = env.reset(seed=seed)
    steps = cfg.steps or env.max_episode_steps
    is_mw = family(cfg.task) == "metaworld"
    phase = rng.uniform(0, 2 * np.pi, env.act_dim)
    track = [env.track_point()]
    for t in range(steps):
        expert = env.expert_action(obs) if is_mw else None
        if expert is not None:
            act = expert + cfg.noise * rng.standard_normal(env.act_dim)
        elif cfg.dmc_policy == "sine":
            act = cfg.sine_amplitude * np.sin(2 * np.pi * t / cfg.sine_period + phase)
        else:
            act = rng.uniform(-1, 1, env.act_dim)
        obs, _, term, trunc, _ = env.step(np.clip(act, -1, 1))
        track.append(env.track_point())
        if term or trunc:
            break
    return np.asarray(track), env.render()


def main(cfg: SketchConfig) -> list[Path]:
    """Roll out ``cfg.episodes`` episodes and write their side-by-side PNGs; returns the paths."""
    cfg.out.mkdir(parents=True, exist_ok=True)
    spec = CameraSpec(kind="fixed", name=cfg.camera) if cfg.camera else None
    env = make_env(cfg.task, width=cfg.size, height=cfg.size, camera=spec)
    style = SketchStyle(circles=cfg.circles, max_points=cfg.max_points)
    written = []
    try:
        for k in range(cfg.episodes):
            track, frame = rollout(env, cfg, cfg.seed + k)
            sketched = sketch_episode(frame, track, env.camera(), style)  # the frame's own camera
            gap = np.full((cfg.size, cfg.gap, 3), 255, np.uint8)
            panel = np.concatenate([frame, gap, sketched], axis=1)
            path = cfg.out / f"{cfg.task.replace(':', '_').replace('/', '_')}_ep{k}.png"
            cv2.imwrite(str(path), cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
            moved = float(np.linalg.norm(track[-1] - track[0]))
            print(f"wrote {path}  ({len(track) - 1} steps, track point moved {moved:.2f} m)")
            written.append(path)
    finally:
        env.close()
    return written


if __name__ == "__main__":
    main(tyro.cli(SketchConfig, description=__doc__))
