"""The champion's final evaluation, kept as it goes: an interrupted job loses at most a minute of it.

    final = FinalEvaluation(pool, tracker, run_id, champion["model_id"], episodes, seed, log)
    results = final.run({"multitask": train_spec, "zero-shot": test_spec}, weights_ref)  # {split: EvalResult}

On 2 cores the final evaluation of a grid model takes hours (100 episodes on each of 90 bodies). While it
runs, the episodes finished so far are written to the run's `evaluation/final-partial.json` (every
`save_every` seconds, and on Ctrl-C / SIGTERM, which then raise on); `jsonwalker train --resume` reads them
back and queues only the others. They are kept only for the same champion, episodes per body, seed and
bodies: anything else starts the evaluation over, and says why. A line of progress goes to the log at
every save.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from jsonwalker.learner.evaluate import EvalResult
from jsonwalker.service.validation import Finished, ValidationPool

PARTIAL = "evaluation/final-partial.json"


class FinalEvaluation:
    def __init__(self, pool: ValidationPool, tracker: Any, run_id: str, champion: str, episodes: int, seed: int,
                 log: Callable[[str], None], save_every: float = 60.0,
                 on_progress: Callable[[int, int], None] | None = None):
        self.pool, self.tracker, self.run_id, self.champion = pool, tracker, run_id, champion
        self.episodes, self.seed, self.log, self.save_every = episodes, seed, log, save_every
        self.on_progress = on_progress
        self.splits: dict[str, list[str]] = {}
        self.results: dict[str, EvalResult] = {}
        self.others: list[Finished] = []     # validations that finished meanwhile, for the driver to record

    def run(self, specs: dict[str, str | Sequence[str]], weights: Any) -> dict[str, EvalResult]:
        """Evaluate the champion (`weights`: an ObjectRef) on each split's bodies; {split: result}."""
        self.splits = {split: self.pool.body_names(spec) for split, spec in specs.items()}
        kept = self._load()
        for split, spec in specs.items():
            self.pool.submit(f"final/{split}", weights, spec, self.episodes, self.seed, version=self.champion,
                             done=kept.get(split))
        total = sum(len(names) for names in self.splits.values()) * self.episodes
        started, saved_at, saved = time.monotonic(), time.monotonic(), self._done()
        first = saved
        try:
            while self.pool.pending:
                self._collect(self.pool.poll(timeout=1.0))
                done = self._done()
                if self.on_progress is not None:
                    self.on_progress(done, total)
                if done != saved and time.monotonic() - saved_at >= self.save_every:
                    self._save()
                    saved, saved_at = done, time.monotonic()
                    minutes = (time.monotonic() - started) / 60
                    left = minutes * (total - done) / max(1, done - first)
                    self.log(f"final evaluation: {done:,} of {total:,} episodes ({done / total:.0%}) in "
                             f"{minutes:.0f} min, about {left:.0f} min left; kept in {PARTIAL}")
        except KeyboardInterrupt:
            self._save()
            self.log(f"final evaluation interrupted: {self._done():,} of {total:,} episodes kept in {PARTIAL}; "
                     f"--resume evaluates the other {total - self._done():,}")
            raise
        return self.results

    def _collect(self, finished: list[Finished]) -> None:
        """Final jobs' results; validations finishing meanwhile, and a final job dropped (its task kept killing
        actors), go to `others` for the driver to record."""
        for done in finished:
            if done.key.startswith("final/"):
                if done.error is None:
                    self.results[done.key[len("final/"):]] = done.result
                    continue
            self.others.append(done)

    def _pairs_done(self, split: str) -> dict[int, tuple[float, int]]:
        if split in self.results:
            r = self.results[split]
            return {j: (float(x), int(n)) for j, (x, n) in enumerate(zip(r.returns, r.lengths))}
        return self.pool.completed(f"final/{split}")

    def _done(self) -> int:
        return sum(len(self._pairs_done(split)) for split in self.splits)

    def _save(self) -> None:
        state = {"champion": self.champion, "episodes": self.episodes, "seed": self.seed,
                 "splits": {split: {"bodies": names,
                                    "done": [[j, r, n] for j, (r, n) in sorted(self._pairs_done(split).items())]}
                            for split, names in self.splits.items()}}
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / Path(PARTIAL).name
            path.write_text(json.dumps(state))
            self.tracker.log_artifact(path, str(Path(PARTIAL).parent))

    def _load(self) -> dict[str, dict[int, tuple[float, int]]]:
        """The episodes an interrupted job of this run kept, if they are of this evaluation."""
        import mlflow
        from mlflow.exceptions import MlflowException

        with tempfile.TemporaryDirectory() as tmp:
            try:
                local = mlflow.artifacts.download_artifacts(run_id=self.run_id, artifact_path=PARTIAL, dst_path=tmp)
            except (MlflowException, OSError):
                return {}
            try:
                state = json.loads(Path(local).read_text())
                same = {k: state[k] for k in ("champion", "episodes", "seed")}
                splits = {split: (s["bodies"], {int(j): (float(r), int(n)) for j, r, n in s["done"]})
                          for split, s in state["splits"].items()}
            except (ValueError, KeyError, TypeError) as exc:
                self.log(f"{PARTIAL} of run {self.run_id} is unreadable ({type(exc).__name__}: {exc}): the final "
                         f"evaluation starts over")
                return {}
        want = {"champion": self.champion, "episodes": self.episodes, "seed": self.seed}
        if same != want:
            diff = ", ".join(f"{k} {same[k]!r} (now {want[k]!r})" for k in want if same[k] != want[k])
            self.log(f"the final evaluation an earlier job kept is of another setup ({diff}): it starts over")
            return {}
        kept = {}
        for split, names in self.splits.items():
            if split in splits and splits[split][0] == names:
                kept[split] = splits[split][1]
            elif split in splits:
                self.log(f"the final evaluation an earlier job kept has other {split} bodies: {split} starts over")
        n = sum(len(d) for d in kept.values())
        if n:
            self.log(f"final evaluation: {n:,} episodes kept by an earlier job of this run are not run again")
        return kept
