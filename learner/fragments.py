"""The batch format between samplers and the learner: a `Fragment` of T steps of N envs.

A fragment is a handful of contiguous numpy arrays, time-major (T x N x ...), cheap to pickle and to put
in Ray's object store. It carries everything the loss needs, so the learner can train on data sampled
by an older weights version: the behaviour log-probs and the version that produced them. With
`algo.reuse_values` the sampler also records what the update's value pass would recompute from the same
weights (`next_value`, `chunk_states`), so an update on data of its own weights version skips that pass.

    frag.obs["flat"]      T x N x D float32   raw (unnormalised) observations; grid models add the compact
                                              grid arrays of learner.grids (densified on the learner)
    frag.next_obs[k]      N x ...             the observation after the last step (for bootstrapping)
    frag.actions          T x N x A float32   the sampled (unclipped) actions
    frag.action_mask      T x N x A bool      which action entries the step's body has (padding is False)
    frag.logp             T x N float32       behaviour log-prob of the actions (masked entries excluded)
    frag.values           T x N float32       behaviour value estimates
    frag.rewards          T x N float32
    frag.terminated       T x N bool          episode ended (fall, finish): no bootstrap
    frag.truncated        T x N bool          time limit: bootstrap from `bootstrap_values`
    frag.bootstrap_values T x N float32       V(final observation) where truncated, else 0
    frag.starts           T x N bool          the step begins an episode (recurrent state reset before it)
    frag.body_ids         T x N int32         index into `body_names`
    frag.state[k]         N x ...             recurrent state before step 0 ({} for feed-forward models)
    frag.versions         N int64             weights version that sampled each env's column
    frag.next_value       N float32           V(next_obs) with the state after the last step (None: not recorded)
    frag.chunk_states[k]  T/L-1 x N x ...     recurrent state before steps L, 2L, ..., T-L (BPTT chunks of
                                              L = algo.bptt_length steps; {} unless recorded)
    frag.episodes         {"body_id", "return", "length"}: K episodes that finished inside the fragment
    frag.body_names       tuple of the body names behind body_ids

`concat([...])` joins fragments of equal T along the env axis (several workers into one learner batch).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

_STEP_FIELDS = ("actions", "action_mask", "logp", "values", "rewards", "terminated", "truncated",
                "bootstrap_values", "starts", "body_ids")


@dataclass
class Fragment:
    obs: dict[str, np.ndarray]
    next_obs: dict[str, np.ndarray]
    actions: np.ndarray
    action_mask: np.ndarray
    logp: np.ndarray
    values: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    bootstrap_values: np.ndarray
    starts: np.ndarray
    body_ids: np.ndarray
    state: dict[str, np.ndarray]
    versions: np.ndarray
    episodes: dict[str, np.ndarray] = field(default_factory=dict)
    body_names: tuple[str, ...] = ()
    next_value: np.ndarray | None = None
    chunk_states: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        """(T, N)."""
        return self.rewards.shape  # type: ignore[return-value]

    @property
    def env_steps(self) -> int:
        return int(self.rewards.size)

    @property
    def dones(self) -> np.ndarray:
        return self.terminated | self.truncated

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array, by a dotted name ("obs.flat", "state.h", "episodes.return", "rewards", ...)."""
        out: dict[str, np.ndarray] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, dict):
                out.update({f"{f.name}.{k}": a for k, a in v.items()})
            elif isinstance(v, np.ndarray):
                out[f.name] = v
        return out

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.arrays().values())

    def validate(self) -> None:
        """Shapes agree (T x N everywhere); raises ValueError naming the first field that does not."""
        t, n = self.shape
        for name in _STEP_FIELDS:
            a = getattr(self, name)
            if a.shape[:2] != (t, n):
                raise ValueError(f"fragment field '{name}' has shape {a.shape}, expected ({t}, {n}, ...)")
        for k, a in self.obs.items():
            if a.shape[:2] != (t, n):
                raise ValueError(f"fragment obs '{k}' has shape {a.shape}, expected ({t}, {n}, ...)")
        for group in ("next_obs", "state"):
            for k, a in getattr(self, group).items():
                if a.shape[0] != n:
                    raise ValueError(f"fragment {group} '{k}' has shape {a.shape}, expected ({n}, ...)")
        if self.versions.shape != (n,):
            raise ValueError(f"fragment versions has shape {self.versions.shape}, expected ({n},)")
        if self.next_value is not None and self.next_value.shape != (n,):
            raise ValueError(f"fragment next_value has shape {self.next_value.shape}, expected ({n},)")
        for k, a in self.chunk_states.items():
            if a.ndim < 2 or a.shape[1] != n:
                raise ValueError(f"fragment chunk_states '{k}' has shape {a.shape}, expected (chunks, {n}, ...)")


def concat(fragments: list[Fragment]) -> Fragment:
    """One fragment with the envs of all `fragments` side by side (equal T, same body list)."""
    if not fragments:
        raise ValueError("concat needs at least one fragment")
    if len(fragments) == 1:
        return fragments[0]
    first = fragments[0]
    for f in fragments[1:]:
        if f.shape[0] != first.shape[0]:
            raise ValueError(f"cannot concat fragments of lengths {first.shape[0]} and {f.shape[0]}")
        if f.body_names != first.body_names:
            raise ValueError("cannot concat fragments sampled from different body lists")

    def join(get, axis: int) -> np.ndarray:
        return np.concatenate([get(f) for f in fragments], axis=axis)

    kw = {name: join(lambda f, n=name: getattr(f, n), 1) for name in _STEP_FIELDS}
    recorded = all(f.next_value is not None for f in fragments)   # the recorded values: all or none
    chunked = recorded and all(f.chunk_states for f in fragments)
    return Fragment(
        obs={k: join(lambda f, k=k: f.obs[k], 1) for k in first.obs},
        next_obs={k: join(lambda f, k=k: f.next_obs[k], 0) for k in first.next_obs},
        state={k: join(lambda f, k=k: f.state[k], 0) for k in first.state},
        versions=join(lambda f: f.versions, 0),
        episodes={k: join(lambda f, k=k: f.episodes[k], 0) for k in first.episodes},
        body_names=first.body_names,
        next_value=join(lambda f: f.next_value, 0) if recorded else None,
        chunk_states={k: join(lambda f, k=k: f.chunk_states[k], 1) for k in first.chunk_states} if chunked else {},
        **kw,
    )
