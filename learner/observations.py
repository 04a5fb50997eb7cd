"""Observations between numpy (fragments, envs) and torch (models).

Flat observations are one array, "flat". Grid observations travel in the compact form of `learner.grids`
(cell indices and values instead of the dense C x H x W grid) and are densified here, on the learner's
device, together with the motor-space index maps; `obs_to_torch` is the one place that does it.
"""

from __future__ import annotations

import numpy as np
import torch


def obs_to_torch(obs: dict[str, np.ndarray], device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """Tensors for a model: numpy arrays as tensors; compact grids densified (keys of learner.grids)."""
    out = {k: torch.as_tensor(v, device=device) for k, v in obs.items()}
    if any(k.startswith("grid_") for k in out):
        from learner import grids

        out = grids.densify_obs(out)
    return out


def grid_model_spec(cfg, sizes):
    from learner import grids

    return grids.model_spec(cfg, sizes)
