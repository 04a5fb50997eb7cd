"""The job's pictures and videos, made by validation actors behind their queue (`ValidationPool.side`), so
they never take the driver's, learner's or rollout actors' time.

    media = JobMedia(pool, tracker, cfg.tracking, valid_spec, seed, log)
    media.sheet("paper-bipedal", "train")        # the training split's body sheet, at the start
    media.champion_video(checkpoint)             # the run's new best (at most every tracking.video_every_minutes):
                                                 # videos/best-step-N.mp4, captioned; model tag `video`
    media.collect()                              # finished ones logged as run artifacts; media.logged lists them
"""

from __future__ import annotations

import tempfile
import time
from typing import Any, Callable

import ray

from jsonwalker.learner.config import TrackingConfig
from jsonwalker.learner.tracking import Tracker
from jsonwalker.service.validation import ValidationPool


class JobMedia:
    """Media tasks in flight on the validation pool and the artifacts they became."""

    def __init__(self, pool: ValidationPool, tracker: Tracker, tracking: TrackingConfig, valid_spec: Any,
                 seed: int, log: Callable[[str], None]):
        self.pool, self.tracker, self.tracking, self.valid_spec, self.seed, self.log = \
            pool, tracker, tracking, valid_spec, seed, log
        self.tasks: list[tuple[Any, str, dict[str, Any]]] = []   # (ref, kind, info)
        self.logged: list[dict[str, Any]] = []                   # path, kind, seconds, frames
        self.video_at = -float("inf")
        self.video_step: int | None = None

    def sheet(self, dataset: str, split: str) -> None:
        self.tasks.append((self.pool.side("sheet", dataset, split), "sheet", {"path": f"bodies/{split}-sheet.png"}))

    def champion_video(self, checkpoint: dict[str, Any], final: bool = False) -> None:
        """A video of the champion on the first validation bodies: when it changes, at most every
        `tracking.video_every_minutes`, and at the end (`final`) if the last one shows an older champion."""
        t = self.tracking
        weights = checkpoint.get("weights")
        if t.video_every_minutes <= 0 or weights is None or any(kind == "video" for _, kind, _ in self.tasks):
            return
        if final and self.video_step == checkpoint["step"]:
            return
        if not final and time.monotonic() - self.video_at < 60 * t.video_every_minutes:
            return
        self.video_at, self.video_step = time.monotonic(), checkpoint["step"]
        name = f"step-{checkpoint['step']:09d}"
        ref = self.pool.side("video", checkpoint["model_id"], weights, self.valid_spec, t.video_bodies,
                             self.seed, t.video_steps, True, f"{name} ({checkpoint['step']:,} env steps)")
        self.tasks.append((ref, "video", {"path": f"videos/best-{name}.mp4", "step": checkpoint["step"],
                                          "model_id": checkpoint.get("model_id")}))

    def collect(self, timeout: float = 0.0) -> None:
        if not self.tasks:
            return
        ready, _ = ray.wait([r for r, _, _ in self.tasks], num_returns=len(self.tasks), timeout=timeout)
        for ref in ready:
            i = next(i for i, (r, _, _) in enumerate(self.tasks) if r == ref)
            _, kind, info = self.tasks.pop(i)
            try:
                out = ray.get(ref)
            except ray.exceptions.RayError as exc:  # a dead validation actor: the pool replaces it, no picture
                self.log(f"{info['path']} not made: {type(exc).__name__}")
                continue
            folder, name = info["path"].rsplit("/", 1)
            with tempfile.TemporaryDirectory() as tmp:
                with open(f"{tmp}/{name}", "wb") as f:
                    f.write(out["mp4" if kind == "video" else "png"])
                self.tracker.log_artifact(f"{tmp}/{name}", folder)
            self.logged.append({"path": info["path"], "seconds": out["seconds"], "kind": kind,
                                "frames": out.get("frames", 0)})
            if kind == "video":
                if info.get("model_id"):  # the checkpoint's model page names its video
                    self._tag_model(info["model_id"], info["path"])
                shown = ", ".join(f"{r['body']}{' (grid)' if r['overlay'] else ''} {r['return']:.0f}"
                                  for r in out["returns"])
                self.log(f"video of the run's best checkpoint (step {info['step']}): {info['path']} ({shown}; "
                         f"{out['seconds']:.0f} s)")

    def _tag_model(self, model_id: str, path: str) -> None:
        import mlflow

        from jsonwalker.learner.mlflow_store import retry

        try:
            retry(lambda: mlflow.MlflowClient().set_logged_model_tags(model_id, {"video": f"run artifact {path}"}),
                  f"tagging model {model_id} with its video", log=self.log)
        except Exception as exc:  # the video is logged; only the model's pointer to it is missing
            self.log(f"MLflow: model {model_id} not tagged with {path}: {exc}")
