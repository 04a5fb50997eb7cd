"""Episodes of a trained policy as frames, optionally with the body grid drawn over the robot.

    frames, ret = record_episode(policy, "dog", seed=0, grid_overlay=True, obs_mode=cfg.env.obs_mode)
    jsonwalker.bodies.video.save_video(frames, "episode.mp4")

The overlay is JSONWalker's own (`render_grid=True`): the occupied body-grid cells and the motor cells,
recomputed each frame as the body moves.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from jsonwalker.bodies import Body, load_body
from jsonwalker.learner.agent import Agent
from jsonwalker.learner.models import Policy


def caption(frame: np.ndarray, text: str) -> np.ndarray:
    """The frame with `text` in white on a black band across its top (PIL's built-in font)."""
    from PIL import Image, ImageDraw

    im = Image.fromarray(np.ascontiguousarray(frame))
    draw = ImageDraw.Draw(im)
    draw.rectangle([0, 0, im.width, 15], fill=(0, 0, 0))
    draw.text((4, 2), text, fill=(255, 255, 255))
    return np.asarray(im)


def record_episode(policy: Policy, body: str | Body, seed: int = 0, max_episode_steps: int = 1600,
                   hardcore: bool = False, obs_mode: str = "flat", grid_overlay: bool = False,
                   deterministic: bool = True, label: str | None = None,
                   progress: Callable[[int], None] | None = None) -> tuple[list[np.ndarray], float]:
    """Frames (H x W x 3 uint8, the first before any step) and the return of one episode; the env is
    padded, and its grid laid out (lidar channel or not), as the policy was built (`policy.spec`). With
    `label` (e.g. the checkpoint's step name) each frame says `BODY | LABEL | return R` (R so far);
    `progress(1)` after each step (a progress bar's)."""
    body = load_body(body)
    agent = Agent(policy, obs_mode)
    env = agent.make_env(body, hardcore=hardcore, max_episode_steps=max_episode_steps, render_mode="rgb_array",
                         render_grid=grid_overlay)
    obs, _ = env.reset(seed=seed)
    agent.reset(env)

    def shot(ret: float) -> np.ndarray:
        frame = env.render()
        return frame if label is None else caption(frame, f"{body.name} | {label} | return {ret:.1f}")

    frames, ret, done = [shot(0.0)], 0.0, False
    while not done:
        obs, reward, terminated, truncated, _ = env.step(agent.act(obs, deterministic))
        ret += float(reward)
        done = terminated or truncated
        frames.append(shot(ret))
        if progress:
            progress(1)
    env.close()
    return frames, ret
