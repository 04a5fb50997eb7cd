"""What a training job is checked against before any MLflow run is created or reopened.

    job = check_job(cfg, resume)     # cfg and/or a run id or state file to resume; raises ValueError
    job.cfg, job.checkpoint, job.bodies, job.valid_protocol, job.notes

Everything here can fail on the user's input: the checkpoint to resume (the newest intact one, not a run a live
job writes; or a state file) and the config against it, the registry names MLflow would refuse hours in, and
the train, validation, test and multitask bodies against the policy's sizes. The driver (service.driver) runs
it first, so a refused job leaves no run behind and never touches the one it was asked to resume.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from jsonwalker.bodies.body import unique_names
from jsonwalker.learner import stored_checkpoints, tracking
from jsonwalker.learner.config import Config, body_splits, config_from_dict, flatten
from jsonwalker.learner.envs import resolve_bodies
from jsonwalker.learner.evaluate import check_fits
from jsonwalker.learner.learner import build_policy, restored_learner
from jsonwalker.service.selection import validation_protocol


def resolved_config(cfg: Config) -> Config:
    """`cfg` with its "auto" body specs replaced by what they resolve to (split_specs; multitask: env.bodies), so
    the run's params, config.yaml and description name the bodies a job used, never `auto`."""
    train, valid, test = split_specs(cfg)
    multitask = cfg.service.multitask_bodies
    return dataclasses.replace(cfg, service=dataclasses.replace(
        cfg.service, valid_bodies=valid, test_bodies=test, multitask_bodies=train if multitask == "auto" else multitask))


def split_specs(cfg: Config) -> tuple[Any, Any, Any]:
    """(train, valid, test) body specs, "auto" resolved (learner.config.body_splits)."""
    return body_splits(cfg)


@dataclass
class JobInput:
    """A job's checked input: the resolved config, what it resumes from, its bodies and validation protocol."""

    cfg: Config
    checkpoint: dict[str, Any] | None     # the learner state to resume (None: a fresh run)
    notes: list[str]                      # said in the job's log (e.g. a config that differs from the run's)
    predecessor: dict[str, Any] | None    # a state file's run before this one (learner.stored_checkpoints)
    train_spec: Any
    valid_spec: Any
    test_spec: Any
    bodies: list
    body_names: tuple[str, ...]
    policy: Any                           # the driver's copy of the network, for logging LoggedModels
    valid_protocol: dict[str, Any]


def check_job(cfg: Config | None, resume: str | None = None) -> JobInput:
    """`cfg` (None: the resumed run's own) and `resume` (a run id or a state file) checked, as a JobInput.

    Raises ValueError naming the config key, body spec or run at fault."""
    ckpt, notes, predecessor = None, [], None
    if resume:
        if stored_checkpoints.is_state_file(resume):
            ckpt, notes, predecessor = stored_checkpoints.open_state_file(resume)
        else:
            ckpt, notes = stored_checkpoints.open_for_resume(resume)
        saved = config_from_dict(ckpt["config"], f"run {resume}")
        if cfg is None:
            cfg = saved
        else:
            before = flatten(resolved_config(saved))
            changed = sorted(k for k, v in flatten(resolved_config(cfg)).items() if before.get(k) != v)
            if changed:
                notes.append(f"resuming with a config that differs from the run's in: {', '.join(changed)}")
    cfg = resolved_config(cfg)
    tracking.check_registry_names(cfg)   # else MLflow refuses them at the first champion, hours in
    train_spec, valid_spec, test_spec = split_specs(cfg)
    bodies = resolve_bodies(train_spec)
    if ckpt is not None:  # the learner actor restores the same way: a mismatch is an error now, not a FAILED run
        restored_learner(cfg, ckpt, resume, device="cpu", bodies=bodies)
    policy = build_policy(cfg, bodies)
    e = cfg.env
    protocol = validation_protocol(valid_spec, resolve_bodies(valid_spec), cfg.service.valid_episodes, cfg.eval.seed,
                                   e.max_episode_steps, e.hardcore)
    multitask = cfg.service.multitask_bodies
    for key, spec in (("service.valid_bodies", valid_spec), ("service.test_bodies", test_spec),
                      ("service.multitask_bodies", "" if multitask == "auto" else multitask)):
        if spec:
            try:
                check_fits(policy.spec, resolve_bodies(spec), f"{key} {spec!r}")
            except ValueError as exc:
                raise ValueError(exc if str(exc).startswith(key) else f"{key} {spec!r}: {exc}") from None
    return JobInput(cfg, ckpt, notes, predecessor, train_spec, valid_spec, test_spec, bodies,
                    tuple(unique_names(bodies)), policy, protocol)
