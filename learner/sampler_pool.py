"""The serial mode's sampler on several cores: W worker processes, each a `Sampler` over its share of the envs.

    pool = SamplerPool(cfg, seed=0, workers=2)   # cfg.env.num_envs envs, split 16 + 16 for 32
    pool.set_weights(state_dict, version)        # to every worker
    frag = pool.sample()                          # the workers step at once; one Fragment, their envs side by side
    pool.start(); ...; frag = pool.collect()      # the same, the caller working meanwhile (sample_while_learning)
    pool.close()

Why: a `Sampler` steps its envs one after the other in one process, so on a 2-core machine the serial loop
leaves a core idle while it samples (Box2D and the env's Python hold the GIL). With W workers the env steps
of one fragment run W at a time; the learner's update, in the parent, still has every core to itself (the
workers wait on their pipes meanwhile), unless `train.sample_while_learning` has them sample the next fragment
during it (`start`, then `collect`). Worker k samples bodies, terrains and actions with seed
`seed + 104729 * k` (its Sampler's stream and torch's), so the same seed gives the same fragments. The
workers are spawned (not forked: the parent holds torch threads), so a script that makes a pool needs the
`if __name__ == "__main__":` guard (the `jsonwalker` command has it); they run torch on one thread each. A
worker's error is raised in the parent with the worker's traceback; `close` stops them all.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import signal
import traceback
from typing import TYPE_CHECKING, Any

from jsonwalker.learner.config import Config
from jsonwalker.learner.fragments import Fragment, concat

if TYPE_CHECKING:
    from jsonwalker.learner.sampler import Sampler

SEED_STRIDE = 104729


def shares(n: int, workers: int) -> list[int]:
    """n envs over `workers` processes, sizes differing by at most one (the first ones larger)."""
    return [n // workers + (k < n % workers) for k in range(workers)]


def _worker(conn: Any, cfg: Config, seed: int) -> None:
    import torch

    from jsonwalker.learner.sampler import Sampler

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    sampler = None
    try:
        sampler = Sampler(cfg, seed=seed)
        conn.send(("ready", None))
        while True:
            cmd, arg = conn.recv()
            if cmd == "weights":
                arrays, version = arg
                sampler.set_weights({k: torch.from_numpy(v) for k, v in arrays.items()}, version)
                conn.send(("ok", None))
            elif cmd == "sample":
                conn.send(("ok", sampler.sample()))
            else:
                break
    except (EOFError, KeyboardInterrupt):
        pass
    except BaseException:
        conn.send(("error", traceback.format_exc()))
    finally:
        if sampler is not None:
            sampler.close()
        conn.close()


def make_sampler(cfg: Config, seed: int) -> "Sampler | SamplerPool":
    """The serial loop's sampler: a `Sampler` in this process, or a pool of `cfg.train.sampler_workers`."""
    from jsonwalker.learner.sampler import Sampler

    workers = cfg.train.sampler_workers
    return Sampler(cfg, seed=seed) if workers == 1 else SamplerPool(cfg, seed, workers)


class SamplerPool:
    def __init__(self, cfg: Config, seed: int, workers: int):
        n = cfg.env.num_envs
        if not 1 <= workers <= n:
            raise ValueError(f"train.sampler_workers must be between 1 and env.num_envs ({n}), not {workers}")
        ctx = mp.get_context("spawn")
        self.conns, self.procs, self.sampling = [], [], False
        try:
            for k, share in enumerate(shares(n, workers)):
                part = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, num_envs=share))
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_worker, args=(child, part, seed + SEED_STRIDE * k), daemon=True,
                                   name=f"jsonwalker-sampler-{k}")
                proc.start()
                child.close()
                self.conns.append(parent)
                self.procs.append(proc)
            self._gather()
        except BaseException:
            self.close()
            raise

    def _gather(self) -> list[Any]:
        out = []
        for k, conn in enumerate(self.conns):
            try:
                status, value = conn.recv()
            except (EOFError, ConnectionResetError):
                raise RuntimeError(self._death(k)) from None
            if status == "error":
                raise RuntimeError(f"sampler worker {k} failed:\n{value}")
            out.append(value)
        return out

    def _send_all(self, message: tuple[str, Any]) -> None:
        for k, conn in enumerate(self.conns):
            try:
                conn.send(message)
            except (BrokenPipeError, ConnectionResetError):
                raise RuntimeError(self._death(k)) from None

    def _death(self, k: int) -> str:
        """Why worker k's pipe closed: its exit code once it has exited (a signal by name), and where to look."""
        proc = self.procs[k]
        proc.join(timeout=5)
        code = proc.exitcode
        how = (f"killed by signal {signal.Signals(-code).name}" if code is not None and code < 0 and
               -code in signal.valid_signals() else f"exit code {code}" if code is not None
               else "its pipe closed, the process still running after 5 s")
        return (f"sampler worker {k} (pid {proc.pid}) died ({how}); its own error, if it had one, is on stderr "
                f"above (a script that trains with train.sampler_workers > 1 needs the "
                f"`if __name__ == \"__main__\":` guard: the workers import its main module)")

    def set_weights(self, state_dict: dict[str, Any], version: int) -> None:
        arrays = {k: v.detach().cpu().numpy() for k, v in state_dict.items()}  # pickled as bytes, not shared
        self._send_all(("weights", (arrays, version)))
        self._gather()

    def sample(self) -> Fragment:
        self.start()
        return self.collect()

    def start(self) -> None:
        """The workers begin a fragment with the weights they have; `collect` waits for it."""
        self._send_all(("sample", None))
        self.sampling = True

    def collect(self) -> Fragment:
        frag = concat(self._gather())
        self.sampling = False
        return frag

    def close(self) -> None:
        for conn in self.conns:
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self.procs:   # a worker still sending a fragment nobody collects would never read "close"
            proc.join(timeout=0 if self.sampling else 10)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5)
        for conn in self.conns:
            conn.close()
        self.conns, self.procs = [], []
