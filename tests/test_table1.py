"""benchmarks/table1.py's own logic on a real MLflow store (the export of a finished row is exercised on a real
service job in test_service_job.py)."""

import importlib.util
from pathlib import Path

import mlflow
import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("table1", ROOT / "benchmarks" / "table1.py")
table1 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(table1)


def test_a_rows_minutes_count_its_jobs_not_the_hours_between_resumes(mlflow_store):
    """A row trained over several sessions (`--resume`): the minutes in Table 1 are the time its jobs ran,
    from the system-metrics samples, not end - start."""
    client = mlflow.MlflowClient()
    run = client.create_run(client.create_experiment("minutes"))
    t0 = run.info.start_time
    jobs = [(t0, 30), (t0 + 6 * 3600_000, 45)]          # two jobs of 30 and 45 min, six hours apart
    for start, minutes in jobs:
        for k in range(minutes * 6 + 1):                 # a sample every 10 s
            client.log_metric(run.info.run_id, "system/cpu_utilization_percentage", 50.0, timestamp=start + k * 10_000)
    client.set_terminated(run.info.run_id, end_time=jobs[-1][0] + 45 * 60_000)
    run = client.get_run(run.info.run_id)
    assert table1.active_minutes(client, run) == pytest.approx(75.0)
    assert (run.info.end_time - run.info.start_time) / 60000 == pytest.approx(6 * 60 + 45)
