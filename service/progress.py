"""The live progress display of a training job (rich), or plain log lines when not on a terminal.

    with Progress(total_steps, enabled=True) as progress:
        progress.update(env_steps=..., steps_per_s=..., return_mean=..., lag_mean=..., valid="...", ...)
        progress.log("checkpoint step-000012288 logged")

On a terminal it redraws a small panel a few times a second: a bar of env steps trained, sampling and
training throughput, the recent return, the policy lag, fragments trained / dropped, actor restarts, and
the validation results (last checkpoint, champion, pending). Elsewhere (a `ray job submit` log, CI) it prints
one line every `every` seconds and passes `log` messages through.
"""

from __future__ import annotations

import sys
import time
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.progress import BarColumn, MofNCompleteColumn, Progress as Bar, TextColumn, TimeElapsedColumn
from rich.table import Table


def _fmt(v: Any, spec: str = ".1f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


class Progress:
    def __init__(self, total_steps: int, enabled: bool = True, every: float = 10.0, console: Console | None = None):
        self.console = console or Console(file=sys.stdout)
        self.live_mode = enabled and self.console.is_terminal
        self.enabled, self.every = enabled, every
        self.stats: dict[str, Any] = {}
        self._last_line = 0.0
        self._bar = Bar(TextColumn("env steps"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                        console=self.console)
        self._task = self._bar.add_task("train", total=total_steps)
        self._live: Live | None = None

    def __enter__(self) -> "Progress":
        if self.live_mode:
            self._live = Live(self._render(), console=self.console, refresh_per_second=4, transient=False)
            self._live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self._live is not None:
            self._live.update(self._render())
            self._live.__exit__(*exc)
            self._live = None

    def log(self, message: str) -> None:
        if self.enabled:
            self.console.print(message, highlight=False, markup=False, soft_wrap=True)

    def update(self, **stats: Any) -> None:
        self.stats.update(stats)
        if "env_steps" in stats:
            self._bar.update(self._task, completed=int(stats["env_steps"]))
        if self._live is not None:
            self._live.update(self._render())
        elif self.enabled and time.monotonic() - self._last_line >= self.every:
            self._last_line = time.monotonic()
            self.console.print(self.line(), highlight=False, markup=False, soft_wrap=True)

    def line(self) -> str:
        s = self.stats
        return (f"steps {s.get('env_steps', 0):>9} | sps {_fmt(s.get('steps_per_s'), '.0f')} "
                f"(sampled {_fmt(s.get('sampled_per_s'), '.0f')}) | learner {_fmt(s.get('learner_sps'), '.0f')}/s | "
                f"return {_fmt(s.get('return_mean'))} | lag {_fmt(s.get('lag_mean'), '.2f')} "
                f"(max {_fmt(s.get('lag_max'), '.0f')}) | it {s.get('iteration', 0)} | "
                f"valid {s.get('valid', '-')} | champion {s.get('champion', '-')}")

    def _render(self) -> Group:
        s = self.stats
        t = Table.grid(padding=(0, 2))
        t.add_column(style="bold")
        t.add_column()
        t.add_column(style="bold")
        t.add_column()
        t.add_row("env steps/s", f"{_fmt(s.get('steps_per_s'), '.0f')} trained, {_fmt(s.get('sampled_per_s'), '.0f')} sampled",
                  "learner", f"{_fmt(s.get('learner_sps'), '.0f')} samples/s, iteration {s.get('iteration', 0)}")
        t.add_row("return (last 100)", _fmt(s.get("return_mean")),
                  "policy lag", f"mean {_fmt(s.get('lag_mean'), '.2f')}, max {_fmt(s.get('lag_max'), '.0f')}")
        t.add_row("fragments", f"{s.get('fragments', 0)} trained, {s.get('stale', 0)} stale",
                  "actors", f"{s.get('workers', 0)} rollout, {s.get('validators', 0)} validation, "
                            f"{s.get('restarts', 0)} replaced")
        t.add_row("validation", str(s.get("valid", "-")), "champion", str(s.get("champion", "-")))
        return Group(self._bar.get_renderable(), t)
