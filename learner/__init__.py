"""Policies, losses and the learner step (PyTorch). Imports `jsonwalker.bodies`, never `jsonwalker.service` (nor ray).

One transition's path, module by module:

    config.py       Config dataclasses from YAML (strict: unknown keys and wrong types are errors)
    envs.py         bodies from a spec ("paper-bipedal:train"), padded sizes, JSONWalker construction
    sampler.py      Sampler: N envs, batched inference, a body per episode -> Fragment
    fragments.py    Fragment: T x N numpy arrays (obs, actions, behaviour log-probs, ...); concat
    observations.py numpy <-> torch; the compact grid form of fragments, densified on the learner
    models.py       Policy base, MLP / FlatMLP (+ LSTM); build_model(cfg.model, spec)
    convnets.py     CNN, ResNet, ConvLSTM over the body grid, read out through motor-space index maps
    normalizer.py   running mean/var as buffers (travel in every state dict and checkpoint)
    ppo.py          GAE, PPO / A2C losses, the update
    learner.py      Learner: update(fragments) -> metrics; weights() -> (version, state dict); checkpoint()
    checkpoint.py   the checkpoint dict on disk; resolve a model URI / run id / file to one
    tracking.py     MLflow runs, metrics, checkpoints as LoggedModels, registry aliases
    mlflow_store.py the store: its URI, SQLite checks (garbage, locked, half-migrated), retried writes
    run_claims.py   one live job per run (flock claims, heartbeat checks); end statuses a store refused
    stored_checkpoints.py  checkpoints read back: what --resume continues, models:/ URIs, state files
    evaluate.py     deterministic episodes on fixed (body, seed) pairs; solved / success rates
    agent.py        a trained policy in one's own loop (jsonwalker.load_policy)
    render.py       an episode of a policy as video frames (optional grid overlay)
    serial.py       the one-process training loop (`jsonwalker train --serial`)

Nothing is imported here, so `import jsonwalker.learner.config` stays light (no torch, no mlflow).
"""
