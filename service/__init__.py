"""The distributed service (Ray rollout workers, learner driver, validation pool) and the `jsonwalker` CLI."""
