"""GAE and the PPO / A2C update, all in one place.

    adv, ret = gae(rewards, values, next_value, bootstrap_values, terminated, truncated, gamma, lam)
    metrics = ppo_update(policy, optimizer, batch, cfg.algo)

The update, step by step (`ppo_update`):
1. Re-evaluate the values of the whole fragment (and of the observation after it) with the current
   weights, from the fragment's stored recurrent start state; GAE over them. A batch sampled with these
   very weights (lag 0: `--serial`, the alternating service) with `algo.reuse_values` carries those numbers
   from the sampler (`Batch.values`, `next_value`, `chunk_states`): the pass is skipped (the same numbers
   within float rounding; it was a fifth of a ConvLSTM update on 2 cores). A step cut by the time limit
   bootstraps from the behaviour value of its final observation (`bootstrap_values`, already in the scaled
   units the value learns); a terminated one does not bootstrap. Rewards are first scaled (`reward_scale`)
   and clipped (`reward_clip`) if configured.
   With `normalize_advantages` and `per_body_advantages` the advantages are then standardised per body
   over the whole batch (each body's own mean and std, `per_body_standardized`), so that bodies whose
   returns swing widely do not drown the others' gradient; the minibatches then keep them as they are.
2. The value head learns normalised returns (`policy.value_norm`, updated with this batch's returns).
3. Cut the batch into sequences: single steps for feed-forward models; for recurrent ones whole fragments
   per env (`bptt_length: 0`) or chunks of `bptt_length` steps starting from the recurrent state recomputed
   in step 1 (by the same pass as the values, `Policy.evaluate_along`). Shuffle the sequences into
   `minibatches` (sizes differing by at most one, every sequence in one of them), for `epochs` epochs.
4. Per minibatch: ratio = exp(logp - behaviour logp). PPO: policy loss -min(ratio A, clip(ratio) A);
   A2C: -ratio A (no clipping; ratio = 1 on-policy, so its gradient is the policy gradient, and data of an
   older weights version is importance-weighted). Value loss: mean squared error of the normalised value
   (optionally clipped around the epoch-start value). Loss = policy - ent_coef * entropy + vf_coef * value.
   Adam step after clipping the gradient norm to `max_grad_norm`. Stops the epochs early when the approximate
   KL exceeds `target_kl` (if set).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from jsonwalker.learner.config import AlgoConfig
from jsonwalker.learner.models import Policy, State


def gae(rewards: torch.Tensor, values: torch.Tensor, next_value: torch.Tensor, bootstrap_values: torch.Tensor,
        terminated: torch.Tensor, truncated: torch.Tensor, gamma: float, lam: float
        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimates and returns (T x N), episodes ending inside the fragment.

    delta_t = r_t + gamma * V_next_t - V_t, where V_next_t is V_{t+1} (or `next_value` at t = T-1),
    `bootstrap_values[t]` if the step was truncated and 0 if it terminated; A_t = delta_t +
    gamma * lam * (1 - done_t) * A_{t+1}; returns = A + V.
    """
    t_len = rewards.shape[0]
    term, trunc = terminated.to(values.dtype), truncated.to(values.dtype)
    done = torch.clamp(term + trunc, max=1.0)
    adv = torch.zeros_like(values)
    last = torch.zeros_like(next_value)
    for t in reversed(range(t_len)):
        nxt = next_value if t == t_len - 1 else values[t + 1]
        nxt = torch.where(trunc[t] > 0, bootstrap_values[t], nxt) * (1.0 - term[t])
        delta = rewards[t] + gamma * nxt - values[t]
        last = delta + gamma * lam * (1.0 - done[t]) * last
        adv[t] = last
    return adv, adv + values


def per_body_standardized(adv: torch.Tensor, body_ids: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """`adv` with each body's entries (`body_ids`, the same shape) at mean 0 and std 1 over that body's entries
    (a body with one entry: 0)."""
    flat, ids = adv.reshape(-1), body_ids.reshape(-1).long()
    k = int(ids.max()) + 1
    count = torch.bincount(ids, minlength=k).to(adv.dtype)
    mean = torch.zeros(k, dtype=adv.dtype, device=adv.device).index_add_(0, ids, flat) / count.clamp(min=1)
    dev = flat - mean[ids]
    var = torch.zeros(k, dtype=adv.dtype, device=adv.device).index_add_(0, ids, dev * dev) / (count - 1).clamp(min=1)
    return (dev / (var.sqrt()[ids] + eps)).reshape(adv.shape)


def policy_loss(ratio: torch.Tensor, adv: torch.Tensor, clip: float | None) -> torch.Tensor:
    """PPO's clipped surrogate, mean of max(-A ratio, -A clip(ratio, 1-clip, 1+clip)); clip None: -mean(A ratio)."""
    if clip is None:
        return -(ratio * adv).mean()
    return torch.max(-adv * ratio, -adv * ratio.clamp(1 - clip, 1 + clip)).mean()


def value_loss(value: torch.Tensor, target: torch.Tensor, old: torch.Tensor, clip: float = 0.0) -> torch.Tensor:
    """Mean squared error (normalised values); with clip > 0 also of old + clip(value - old), the larger one."""
    loss = (value - target).pow(2)
    if clip > 0:
        clipped = old + (value - old).clamp(-clip, clip)
        loss = torch.max(loss, (clipped - target).pow(2))
    return loss.mean()


@dataclass
class Batch:
    """A fragment as torch tensors on the learner's device (see learner.fragments for the fields)."""

    obs: dict[str, torch.Tensor]        # T x N x ...
    next_obs: dict[str, torch.Tensor]   # N x ...
    actions: torch.Tensor
    action_mask: torch.Tensor
    logp: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    bootstrap_values: torch.Tensor
    starts: torch.Tensor
    state: State
    values: torch.Tensor | None = None        # T x N, with next_value (N) and chunk_states: the sampler's
    next_value: torch.Tensor | None = None    # numbers for these weights (set only at lag 0: the update then
    chunk_states: State | None = None         # skips its value pass); chunk_states[k]: C x N x ... ({}: none)
    body_ids: torch.Tensor | None = None      # T x N: the body of each step (per_body_advantages)


def _with_next(batch: Batch) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Observations and starts extended by the step after the fragment (T+1 x N)."""
    obs = {k: torch.cat([v, batch.next_obs[k].unsqueeze(0)]) for k, v in batch.obs.items()}
    done = batch.terminated[-1] | batch.truncated[-1]
    return obs, torch.cat([batch.starts, done.unsqueeze(0)])


def chunked(policy: Policy, bptt: int, t_len: int) -> bool:
    """Whether the update cuts T-step sequences into BPTT chunks of `bptt` steps (recurrent models)."""
    return policy.recurrent and 0 < bptt < t_len


def _sequences(policy: Policy, batch: Batch, bptt: int, along: list[State] | dict[int, State] | None
               ) -> tuple[torch.Tensor, torch.Tensor, State]:
    """Time and env indices (L x M) of M sequences of L steps, and their start states (M x ...), taken from
    `along` (the state before each step, from the value pass) when `_chunked`."""
    t_len, n = batch.rewards.shape
    dev = batch.rewards.device
    if not policy.recurrent:
        tt = torch.arange(t_len, device=dev).repeat_interleave(n).unsqueeze(0)
        ee = torch.arange(n, device=dev).repeat(t_len).unsqueeze(0)
        return tt, ee, {}
    if not chunked(policy, bptt, t_len):
        tt = torch.arange(t_len, device=dev).unsqueeze(1).expand(t_len, n)
        ee = torch.arange(n, device=dev).unsqueeze(0).expand(t_len, n)
        return tt, ee, batch.state
    if t_len % bptt:
        raise ValueError(f"algo.bptt_length {bptt} must divide algo.fragment_length {t_len}")
    t0 = torch.arange(0, t_len, bptt, device=dev)                    # chunk starts
    tt = (t0.unsqueeze(1) + torch.arange(bptt, device=dev)).T        # L x C
    tt = tt.repeat_interleave(n, dim=1)                              # L x (C*N), chunk-major
    ee = torch.arange(n, device=dev).repeat(len(t0)).unsqueeze(0).expand(bptt, -1)
    state = {k: torch.cat([along[int(s)][k] for s in t0]) for k in batch.state}
    return tt, ee, state


def minibatch_indices(m: int, minibatches: int, generator: torch.Generator | None = None,
                      device: torch.device | str = "cpu") -> list[torch.Tensor]:
    """A shuffled split of sequences 0..m-1 into min(m, minibatches) parts whose sizes differ by at most one."""
    if minibatches <= 1:
        return [torch.arange(m, device=device)]
    perm = torch.randperm(m, generator=generator).to(device)
    return list(perm.tensor_split(min(m, minibatches)))


def ppo_update(policy: Policy, optimizer: torch.optim.Optimizer, batch: Batch, cfg: AlgoConfig,
               generator: torch.Generator | None = None) -> dict[str, float]:
    """One PPO (or A2C) update on `batch`; returns the metrics of the update (means over minibatches)."""
    a2c = cfg.name == "a2c"
    epochs, minibatches = (1, 1) if a2c else (cfg.epochs, cfg.minibatches)
    t_len, n = batch.rewards.shape

    # 1. values with the current weights, GAE
    with torch.no_grad():
        along: list[State] | dict[int, State] | None = None
        if batch.values is not None:   # sampled with these weights: the sampler's values and states
            values, next_value = batch.values, batch.next_value
            if chunked(policy, cfg.bptt_length, t_len):
                along = {0: batch.state}
                for j in range(t_len // cfg.bptt_length - 1):
                    along[(j + 1) * cfg.bptt_length] = {k: v[j] for k, v in batch.chunk_states.items()}
        else:
            obs_ext, starts_ext = _with_next(batch)
            dummy = torch.zeros((t_len + 1, n, batch.actions.shape[-1]), device=batch.actions.device)
            if chunked(policy, cfg.bptt_length, t_len):  # the chunks' start states from the same pass
                ev, along = policy.evaluate_along(obs_ext, batch.state, starts_ext, dummy)
            else:
                ev = policy.evaluate(obs_ext, batch.state, starts_ext, dummy)
            values, next_value = ev.value[:-1], ev.value[-1]
        rewards = batch.rewards * cfg.reward_scale
        if cfg.reward_clip > 0:
            rewards = rewards.clamp(-cfg.reward_clip, cfg.reward_clip)
        adv, returns = gae(rewards, values, next_value, batch.bootstrap_values,
                           batch.terminated, batch.truncated, cfg.gamma, cfg.gae_lambda)
        per_body = cfg.normalize_advantages and cfg.per_body_advantages
        if per_body:
            if batch.body_ids is None:
                raise ValueError("algo.per_body_advantages needs the batch's body_ids")
            adv_used = per_body_standardized(adv, batch.body_ids)
        else:
            adv_used = adv
        # 2. normalised value targets
        policy.value_norm.update(returns)
        target = policy.value_norm(returns)
        old_head = policy.value_norm(values)

    # 3. sequences and minibatches
    tt, ee, seq_state = _sequences(policy, batch, cfg.bptt_length, along)
    m = tt.shape[1]

    def take(x: torch.Tensor) -> torch.Tensor:
        return x[tt, ee]

    obs = {k: take(v) for k, v in batch.obs.items()}
    seq = dict(actions=take(batch.actions), mask=take(batch.action_mask), logp=take(batch.logp),
               starts=take(batch.starts), adv=take(adv_used), target=take(target), old=take(old_head))
    stats: dict[str, list[float]] = {k: [] for k in
                                     ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction",
                                      "grad_norm")}
    stop = False
    epochs_done = 0
    for _ in range(epochs):
        for idx in minibatch_indices(m, minibatches, generator, tt.device):
            mb_obs = {k: v[:, idx] for k, v in obs.items()}
            mb_state = {k: v[idx] for k, v in seq_state.items()}
            out = policy.evaluate(mb_obs, mb_state, seq["starts"][:, idx], seq["actions"][:, idx],
                                  seq["mask"][:, idx])
            a = seq["adv"][:, idx]
            if cfg.normalize_advantages and not per_body and a.numel() > 1:
                a = (a - a.mean()) / (a.std() + 1e-8)
            log_ratio = out.logp - seq["logp"][:, idx]
            ratio = log_ratio.exp()
            pg_loss = policy_loss(ratio, a, None if a2c else cfg.clip)
            v_loss = value_loss(out.value_head, seq["target"][:, idx], seq["old"][:, idx], cfg.clip_value)
            entropy = out.entropy.mean()
            loss = pg_loss - cfg.ent_coef * entropy + cfg.vf_coef * v_loss

            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(),
                                                       cfg.max_grad_norm if cfg.max_grad_norm > 0 else float("inf"))
            optimizer.step()
            with torch.no_grad():
                kl = ((ratio - 1) - log_ratio).mean().item()
                stats["policy_loss"].append(pg_loss.item())
                stats["value_loss"].append(v_loss.item())
                stats["entropy"].append(entropy.item())
                stats["approx_kl"].append(kl)
                stats["clip_fraction"].append(((ratio - 1).abs() > cfg.clip).float().mean().item())
                stats["grad_norm"].append(float(grad_norm))
            if cfg.target_kl > 0 and kl > cfg.target_kl:
                stop = True
                break
        epochs_done += 1
        if stop:
            break

    metrics = {k: float(np.mean(v)) if v else float("nan") for k, v in stats.items()}
    var_ret = returns.var()
    metrics["explained_variance"] = float(1 - (returns - values).var() / var_ret) if var_ret > 0 else float("nan")
    metrics["epochs"] = float(epochs_done)
    metrics["value_mean"] = float(values.mean())
    metrics["advantage_mean"] = float(adv.mean())
    return metrics
