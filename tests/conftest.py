"""Shared fixtures. `ray_session`: ONE small local Ray instance for every service test (real Ray, started
once per test session: `ray.init(num_cpus=2)`, listening on 127.0.0.1 only and with the environment of a
job's embedded Ray, service.cluster's ENV_DEFAULTS and EMBEDDED_ENV; Ray's local_mode no longer exists)."""

import os
import shutil
import sqlite3
from pathlib import Path
from typing import Callable

import pytest

# Ray's single-machine mode (service.cluster.loopback_ray_init): the session's Ray listens on loopback only,
# and the subprocess drivers that join it by RAY_ADDRESS=127.0.0.1:PORT keep that address (else Ray turns it
# into the machine's outward address, where nothing listens). Set before ray is imported (the next import).
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
from jsonwalker.service.cluster import EMBEDDED_ENV, ENV_DEFAULTS  # noqa: E402

for _key, _value in {**ENV_DEFAULTS, **EMBEDDED_ENV}.items():   # the session's Ray as a job's embedded Ray
    os.environ.setdefault(_key, _value)


@pytest.fixture(scope="session")
def ray_session():
    """The session's Ray instance; yields its GCS address (subprocess drivers join it via RAY_ADDRESS)."""
    import ray

    from jsonwalker.service.cluster import loopback_ray_init

    if not ray.is_initialized():  # address="local": a new instance even where RAY_ADDRESS is set
        loopback_ray_init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.fixture(scope="session")
def new_store(tmp_path_factory) -> Callable[[Path], str]:
    """`new_store(directory)`: an empty MLflow SQLite store at directory/mlflow.db; returns its URI. A new store's
    schema migrations take seconds, so they run once, into a template each store is a copy of (its Default
    experiment's artifact location moved to directory, as MLflow would have made it there)."""
    import mlflow

    template = tmp_path_factory.mktemp("store-template") / "mlflow.db"
    mlflow.MlflowClient(tracking_uri=f"sqlite:///{template}").search_experiments()

    def make(directory: Path) -> str:
        path = Path(directory) / "mlflow.db"
        shutil.copyfile(template, path)
        with sqlite3.connect(path) as db:
            db.execute("UPDATE experiments SET artifact_location = ? WHERE experiment_id = 0",
                       (str(Path(directory).resolve() / "mlruns" / "0"),))
        db.close()
        return f"sqlite:///{path}"

    return make


@pytest.fixture
def mlflow_store(tmp_path, monkeypatch, new_store):
    """A fresh MLflow SQLite store in tmp_path (MLFLOW_TRACKING_URI), working directory tmp_path."""
    uri = new_store(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.chdir(tmp_path)
    import mlflow

    mlflow.set_tracking_uri(uri)
    return uri


@pytest.fixture
def tiny_job() -> list[str]:
    """configs/smoke.yaml made smaller still, for tests: 2 train, 2 validation, 1 test body; 6 updates of
    2 workers x 4 envs x 32 steps; checkpoints every 2 updates; 2 episodes per evaluated body; videos of
    30 steps per body."""
    from jsonwalker.bodies.datasets import dataset_path

    d = dataset_path("paper-bipedal")
    return [f"env.bodies=[{d / 'train/bipedal-s01-k0.json'}, {d / 'train/bipedal-s04-k3.json'}]",
            f"service.valid_bodies=[{d / 'valid/bipedal-s03-k0.json'}, {d / 'valid/bipedal-s07-k1.json'}]",
            f"service.test_bodies=[{d / 'test/bipedal-s05-k0.json'}]",
            "env.num_envs=4", "algo.fragment_length=32", "env.max_episode_steps=100",
            "train.total_steps=1536", "train.checkpoint_every=2",
            "service.valid_episodes=2", "service.final_episodes=2", "tracking.video_steps=30"]
