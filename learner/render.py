"""Episodes of a trained policy as frames, optionally with the body grid drawn over the robot.

    frames, ret = record_episode(policy, "dog", seed=0, grid_overlay=True, obs_mode=cfg.env.obs_mode)
    bodies.video.save_video(frames, "episode.mp4")

The overlay is JSONWalker's own (`render_grid=True`): the occupied body-grid cells and the motor cells,
recomputed each frame as the body moves.
"""

from __future__ import annotations

import numpy as np
import torch

from bodies import Body, load_body
from bodies.tokens import TokenObservations, tokens_bound
from learner.envs import make_env, policy_env_config
from learner.evaluate import policy_sizes
from learner.models import Policy
from learner.observations import obs_to_torch, with_flat_size


@torch.no_grad()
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
                   deterministic: bool = True, label: str | None = None) -> tuple[list[np.ndarray], float]:
    """Frames (H x W x 3 uint8, the first before any step) and the return of one episode; the env is
    padded, and its grid laid out (lidar channel or not), as the policy was built (`policy.spec`). With
    `label` (e.g. the checkpoint's step name) each frame says `BODY | LABEL | return R` (R so far)."""
    body = load_body(body)
    spec = policy.spec
    sizes = policy_sizes(spec, [body])
    env_cfg = policy_env_config(spec, hardcore=hardcore, max_episode_steps=max_episode_steps, obs_mode=obs_mode)
    env = make_env(env_cfg, body, sizes, render_mode="rgb_array", render_grid=grid_overlay)
    obs, _ = env.reset(seed=seed)
    tokens = TokenObservations([env.unwrapped], tokens_bound([body])) if obs_mode == "tokens" else None
    state = policy.initial_state(1)
    mask = torch.as_tensor(np.arange(sizes.action)[None] < body.action_size)
    starts = torch.ones(1, dtype=torch.bool)

    def shot(ret: float) -> np.ndarray:
        frame = env.render()
        return frame if label is None else caption(frame, f"{body.name} | {label} | return {ret:.1f}")

    frames, ret, done = [shot(0.0)], 0.0, False
    while not done:
        if tokens is not None:
            obs_t = obs_to_torch(tokens.observe(np.asarray(obs)[None]))
        else:
            o = obs if isinstance(obs, dict) else {"flat": obs}
            obs_t = obs_to_torch(with_flat_size({k: np.asarray(v)[None] for k, v in o.items()}, body.obs_size))
        step = policy.act(obs_t, state, starts, mask, deterministic=deterministic)
        state, starts = step.state, torch.zeros(1, dtype=torch.bool)
        obs, reward, terminated, truncated, _ = env.step(np.clip(step.actions[0].numpy(), -1, 1))
        ret += float(reward)
        done = terminated or truncated
        frames.append(shot(ret))
    env.close()
    return frames, ret
