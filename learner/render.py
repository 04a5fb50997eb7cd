"""Episodes of a trained policy as frames, optionally with the body grid drawn over the robot.

    frames, ret = record_episode(policy, "dog", seed=0, grid_overlay=True, obs_mode=cfg.env.obs_mode)
    bodies.video.save_video(frames, "episode.mp4")

The overlay outlines the W x H body-space grid centred on the Hull (bodies.grid geometry) and tints every
cell by its occupancy (sensor sites in it, both depth groups), recomputed each frame as the body moves.
"""

from __future__ import annotations

import numpy as np
import torch

from bodies import Body, load_body
from learner.config import EnvConfig
from learner.envs import EnvSizes, make_env
from learner.models import Policy
from learner.observations import obs_to_torch


def _overlay(frame: np.ndarray, env, layout) -> np.ndarray:
    from gymnasium.envs.box2d.bipedal_walker import SCALE, VIEWPORT_H

    spec = layout.spec
    w = env.unwrapped
    parts = [w.parts[i] for i in layout.pose_parts]
    grid, _ = layout.encode(layout.read(parts), np.asarray(w._obs, np.float64))
    occupancy = grid[list(spec.occupancy_channels)].sum(0)  # H x W
    hx, hy = w.hull.position
    cell_px = spec.cell * SCALE
    fh, fw = frame.shape[:2]
    sx, sy = fw / (w.viewport_w if hasattr(w, "viewport_w") else 600), fh / VIEWPORT_H
    x0 = (hx - w.scroll - spec.width / 2 * spec.cell) * SCALE * sx
    y_top = (VIEWPORT_H - (hy + spec.height / 2 * spec.cell) * SCALE) * sy
    out = frame.astype(np.float32)
    for r in range(spec.height):
        for c in range(spec.width):
            a0, a1 = int(round(x0 + c * cell_px * sx)), int(round(x0 + (c + 1) * cell_px * sx))
            b0, b1 = int(round(y_top + r * cell_px * sy)), int(round(y_top + (r + 1) * cell_px * sy))
            a0, a1, b0, b1 = max(a0, 0), min(a1, fw), max(b0, 0), min(b1, fh)
            if a0 >= a1 or b0 >= b1:
                continue
            if occupancy[r, c] > 0:
                alpha = min(0.6, 0.2 + 0.1 * occupancy[r, c])
                out[b0:b1, a0:a1] = (1 - alpha) * out[b0:b1, a0:a1] + alpha * np.array([255, 140, 0])
            out[b0, a0:a1] = out[b1 - 1, a0:a1] = out[b0:b1, a0] = out[b0:b1, a1 - 1] = (
                0.6 * out[b0, a0] + 0.4 * np.array([90, 90, 90]))
    return out.astype(np.uint8)


@torch.no_grad()
def record_episode(policy: Policy, body: str | Body, seed: int = 0, max_episode_steps: int = 1600,
                   hardcore: bool = False, obs_mode: str = "flat", grid_overlay: bool = False,
                   deterministic: bool = True) -> tuple[list[np.ndarray], float]:
    """Frames (H x W x 3 uint8, the first before any step) and the return of one episode."""
    body = load_body(body)
    spec = policy.spec
    sizes = EnvSizes(spec.obs_dim, spec.action_dim)
    env = make_env(EnvConfig(hardcore=hardcore, max_episode_steps=max_episode_steps, obs_mode=obs_mode,
                             pad_obs=sizes.obs, pad_action=sizes.action), body, sizes, render_mode="rgb_array")
    layout = None
    if grid_overlay:
        from bodies.grid import BodyGrid

        layout = BodyGrid(body)
    obs, _ = env.reset(seed=seed)
    state = policy.initial_state(1)
    mask = torch.as_tensor(np.arange(sizes.action)[None] < body.action_size)
    starts = torch.ones(1, dtype=torch.bool)

    def frame() -> np.ndarray:
        f = env.render()
        return _overlay(f, env, layout) if layout is not None else f

    frames, ret, done = [frame()], 0.0, False
    while not done:
        o = obs if isinstance(obs, dict) else {"flat": obs}
        obs_t = obs_to_torch({k: np.asarray(v)[None] for k, v in o.items()})
        obs_t["action_mask"] = mask
        step = policy.act(obs_t, state, starts, deterministic=deterministic)
        state, starts = step.state, torch.zeros(1, dtype=torch.bool)
        obs, reward, terminated, truncated, _ = env.step(np.clip(step.actions[0].numpy(), -1, 1))
        ret += float(reward)
        done = terminated or truncated
        frames.append(frame())
    env.close()
    return frames, ret
