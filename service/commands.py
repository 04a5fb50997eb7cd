"""What each `jsonwalker` command does (service.cli parses the command line and calls one of these with its
arguments): `bodies list|validate|show|generate|sheet`, `grid show`, `render`, `train`, `evaluate`, `zoo list`.
Each returns the process's exit status; heavy imports (torch, ray, mlflow) happen inside the command that needs
them."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator, Sequence

from jsonwalker.bodies.text import clean, shown

if TYPE_CHECKING:
    from rich.progress import Progress


def bodies_list(args: argparse.Namespace) -> int:
    from jsonwalker.bodies import list_bodies, load_body

    print(f"{'body':<16} {'parts':>5} {'motors':>6} {'obs':>4}")
    for name in list_bodies():
        b = load_body(name)
        print(f"{name:<16} {len(b.parts):>5} {b.action_size:>6} {b.obs_size:>4}")
    _print_datasets()
    return 0


def _print_datasets() -> None:
    from jsonwalker.bodies.datasets import list_datasets, read_manifest

    names = list_datasets()
    if not names:
        return
    print(f"\n{'dataset':<16} {'family':<10} {'seed':>5} {'train':>5} {'valid':>5} {'test':>5}  segment counts")
    for name in names:
        m = read_manifest(name)
        sizes = {s: sum(r["split"] == s for r in m["bodies"]) for s in ("train", "valid", "test")}
        counts = "  ".join(f"{s} {','.join(map(str, m['splits'][s]))}" for s in ("train", "valid", "test"))
        print(f"{name:<16} {m['family']:<10} {m['seed']:>5} {sizes['train']:>5} {sizes['valid']:>5} "
              f"{sizes['test']:>5}  {counts}")


def _segment_counts(option: str, text: str) -> list[int]:
    """'1..12', '1-12', '1,2,4' or a mix ('1..4,7') as a list of integers."""
    counts: list[int] = []
    for item in text.replace(" ", "").split(","):
        if not item:
            continue
        lo, sep, hi = item.partition("..") if ".." in item else item.partition("-")
        try:
            first, last = (int(lo), int(hi)) if sep else (int(item), int(item))
        except ValueError:
            raise ValueError(f"{option} {text!r}: expected segment counts such as 1..12, 1-12 or 1,2,4") from None
        if last < first:
            raise ValueError(f"{option} {text!r}: the range {item} is empty")
        counts += range(first, last + 1)
    return counts


def bodies_generate(args: argparse.Namespace) -> int:
    from jsonwalker.bodies.datasets import default_splits, generate_dataset

    segments = _segment_counts("--segments", args.segments)
    splits = default_splits(segments)   # a split not given: the paper's, within --segments; one given: as given
    splits.update({name: _segment_counts(f"--{name}", getattr(args, name)) for name in ("train", "valid", "test")
                   if getattr(args, name) is not None})

    def progress(jobs, total):
        from rich.progress import track

        return track(jobs, total=total, description="generating bodies", transient=True,
                     disable=not sys.stderr.isatty())

    out = generate_dataset(args.out, args.seed, family=args.family, segments=segments, per_count=args.per_count,
                           tolerance=args.tolerance, splits=splits, force=args.force, progress=progress)
    from jsonwalker.bodies.datasets import read_manifest

    m = read_manifest(out)
    sizes = ", ".join(f"{s} {m['sizes'][s]}" for s in ("train", "valid", "test"))
    print(f"wrote {args.out}: {len(m['bodies'])} {m['family']} bodies ({sizes}), seed {m['seed']}")
    return 0


def bodies_sheet(args: argparse.Namespace) -> int:
    from jsonwalker.bodies.sheet import save_sheet

    out = save_sheet(args.dataset, args.out, split=args.split)
    print(f"wrote {out}")
    return 0


def bodies_validate(args: argparse.Namespace) -> int:
    from jsonwalker.bodies import BodyError, load_body

    bad = 0
    for path in args.paths:
        try:
            b = load_body(path)
        except BodyError as exc:
            bad += 1
            print(f"error {exc}")
        else:
            print(f"ok    {clean(path)}: {len(b.parts)} parts, {b.action_size} motors, obs {b.obs_size}")
    return 1 if bad else 0


def bodies_show(args: argparse.Namespace) -> int:
    from jsonwalker.bodies import load_body
    from jsonwalker.bodies.drawing import save_body_picture

    out = save_body_picture(load_body(args.body), args.out)
    print(f"wrote {out}")
    return 0


def render(args: argparse.Namespace) -> int:
    if args.model:
        return _render_model(args)
    import gymnasium as gym
    import numpy as np

    from jsonwalker import bodies  # noqa: F401  (registers jsonwalker/JSONWalker-v0)
    from jsonwalker.learner.envs import resolve_bodies

    check_output(args.out, (".gif", ".mp4"))
    body = _one_body(args.body or "bipedal", resolve_bodies(args.body or "bipedal"))
    env = gym.make("jsonwalker/JSONWalker-v0", body=body, hardcore=args.hardcore, render_mode="rgb_array",
                   max_episode_steps=args.steps, render_grid=args.grid_overlay)
    obs, _ = env.reset(seed=args.seed)
    if args.policy == "heuristic":
        from jsonwalker.bodies.heuristic import HeuristicPolicy

        policy: Callable = HeuristicPolicy(env.unwrapped.obs_names)
    elif args.policy == "zero":
        policy = lambda obs: np.zeros(env.action_space.shape, np.float32)  # noqa: E731
    else:
        env.action_space.seed(args.seed)
        policy = lambda obs: env.action_space.sample()  # noqa: E731
    frames, ret, done = [env.render()], 0.0, False
    with _rendering(body.name, args) as advance:
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            ret += float(reward)
            done = terminated or truncated
            frames.append(env.render())
            advance(1)
    env.close()
    _save_video(frames, args.out)
    print(f"wrote {args.out}: {len(frames) - 1} steps, return {ret:.1f}")
    return 0


@contextlib.contextmanager
def _rendering(body: str, args: argparse.Namespace) -> Iterator[Callable[[int], None]]:
    """A start line on stdout, then a progress bar over the episode's steps on stderr (on a terminal); yields
    the bar's advance(k)."""
    print(f"rendering {body}: an episode of up to {args.steps} steps (seed {args.seed}) to {args.out}", flush=True)
    with _step_bar() as bar:
        task = bar.add_task("episode", total=args.steps)
        yield lambda k: bar.advance(task, k)


def _save_video(frames: list, out: str) -> None:
    """save_video, with a spinner on a terminal (a long episode's GIF takes a while to encode)."""
    from rich.console import Console

    from jsonwalker.bodies.video import save_video

    console = Console(stderr=True)
    if not console.is_terminal:
        save_video(frames, out)
        return
    with console.status(f"writing {len(frames)} frames to {out}"):
        save_video(frames, out)


def _one_body(spec: str, found: list) -> "object":
    """The body an episode is rendered with: the first of `found`, named on stdout when `spec` gave several."""
    if len(found) > 1:
        print(f"body {found[0].name} (the first of {len(found)} in {spec})")
    return found[0]


def _render_model(args: argparse.Namespace) -> int:
    from jsonwalker.learner.checkpoint import policy_from_checkpoint, resolve_checkpoint

    check_output(args.out, (".gif", ".mp4"))
    ckpt = resolve_checkpoint(args.model)
    from jsonwalker.learner.checkpoint import bodies_for
    from jsonwalker.learner.render import record_episode

    policy, cfg = policy_from_checkpoint(ckpt, what=args.model)
    body = _one_body(args.body or "the model's training bodies", bodies_for(args.body, ckpt))
    with _rendering(body.name, args) as advance:
        frames, ret = record_episode(policy, body, seed=args.seed, max_episode_steps=args.steps,
                                     hardcore=args.hardcore, obs_mode=cfg.env.obs_mode,
                                     grid_overlay=args.grid_overlay, progress=advance)
    _save_video(frames, args.out)
    print(f"wrote {args.out}: {len(frames) - 1} steps, return {ret:.1f}")
    return 0


def train(args: argparse.Namespace) -> int:
    from jsonwalker.learner.config import load_config

    if args.part and (args.serial or not (args.max_minutes or args.stop_at)):
        raise ValueError("--part: " + ("--serial runs no final evaluation, so it has nothing to skip; leave --part out"
                                       if args.serial else "needs --max-minutes or --stop-at, where the part stops"))
    if args.stop_at and args.serial:
        raise ValueError("--stop-at: the service's option (a study on a row's schedule); with --serial set "
                         "train.total_steps or --max-minutes")
    if args.config is not None:
        cfg = load_config(args.config, args.set)
    elif args.resume:  # the run's own config, from its newest checkpoint, with the --set overrides on top
        from jsonwalker.learner.stored_checkpoints import is_state_file, open_state_file, resume_checkpoint

        if is_state_file(args.resume):
            cfg = load_config(None, args.set, base=open_state_file(args.resume)[0]["config"],
                              base_source=f"{args.resume}'s config")
        else:
            cfg = load_config(None, args.set, base=resume_checkpoint(args.resume)[0]["config"],
                              base_source=f"run {args.resume}'s config")
    else:
        raise ValueError("train needs --config PRESET (or --resume RUN_ID: a run goes on with its own config)")
    if cfg.train.device != "auto" and (args.serial or not os.environ.get("RAY_ADDRESS")):
        from jsonwalker.learner.learner import pick_device

        pick_device(cfg.train.device)  # the learner runs on this machine: a missing GPU is an error now, not later
    if not args.serial:
        return _train_service(args, cfg)
    from jsonwalker.learner.serial import train_serial

    result = train_serial(cfg, resume=args.resume, max_seconds=args.max_minutes * 60, state_file=args.state_file)
    print(f"{'done' if result.status == 'FINISHED' else result.status.lower()}: {result.env_steps} env steps, "
          f"{result.iterations} iterations, {result.seconds:.0f} s, return (last 100 episodes) "
          f"{result.return_mean:.1f}; MLflow run {result.run_id}, model models:/{result.final_model_id}")
    return 0 if result.status == "FINISHED" else 130


def _train_service(args: argparse.Namespace, cfg) -> int:
    """The distributed job (service.driver): joins RAY_ADDRESS's cluster (`ray job submit`) or starts an
    embedded Ray sized to the machine; live progress; Ctrl-C stops with a final checkpoint."""
    from jsonwalker.service.driver import train

    result = train(cfg, resume=args.resume, max_seconds=args.max_minutes * 60, state_file=args.state_file,
                   part=args.part, stop_at=args.stop_at)
    champion = result.champion
    print(f"{result.status.lower()}: {result.env_steps} env steps, {result.iterations} iterations, "
          f"{result.seconds:.0f} s; MLflow run {result.run_id}"
          + (f"; best checkpoint step-{champion['step']:09d} models:/{champion['model_id']} (validation return "
             f"{champion['score']:.1f}" + (f", took {champion['alias']}"
                                           if champion.get("alias") else "") + ")" if champion else ""))
    if result.url:
        print(f"MLflow UI: {result.url}")
    return 0 if result.status == "FINISHED" else 130


def evaluate(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from jsonwalker.learner.checkpoint import bodies_for, policy_from_checkpoint, resolve_checkpoint
    from jsonwalker.learner.envs import resolve_bodies

    if args.out is not None:
        check_output(args.out, (".csv", ".json"))   # before the episodes: they may take hours
    ckpt = bodies = None
    if args.bodies is not None:
        try:
            bodies = resolve_bodies(args.bodies)
        except ValueError as bad:  # unless the model loads and carries them, the bodies are the fault named
            try:
                ckpt = resolve_checkpoint(args.model)
            except ValueError:
                raise bad from None
    ckpt = ckpt or resolve_checkpoint(args.model)
    bodies = bodies or bodies_for(args.bodies, ckpt)
    from jsonwalker.learner.evaluate import evaluate, evaluation_pairs

    policy, cfg = policy_from_checkpoint(ckpt, what=args.model)
    pairs = evaluation_pairs(bodies, args.episodes, args.seed)
    with _step_bar() as bar:  # env steps, not episodes: the envs finish their episodes together
        task = bar.add_task(f"{len(bodies)} bodies x {args.episodes} episodes", total=len(pairs) * args.steps)
        result = evaluate(policy, bodies, pairs, args.steps, args.hardcore, num_envs=args.envs,
                          obs_mode=cfg.env.obs_mode, progress=lambda k: bar.advance(task, k))
    table = Table(title=f"{args.model} on {args.bodies or 'its training bodies'} ({args.episodes} episodes per body)")
    for col in ("body", "mean", "std", "min", "max", "solved (>200)", "success (>=300)"):
        table.add_column(col, justify="left" if col == "body" else "right")
    for name, r in result.per_body.items():
        table.add_row(escape(clean(name)), f"{r['mean']:.1f}", f"{r['std']:.1f}", f"{r['min']:.1f}", f"{r['max']:.1f}",
                      "yes" if r["solved"] else "no", f"{r['success_rate']:.2f}")
    console = Console()
    console.print(table)
    console.print(f"mean return {result.mean:.1f}; solved {result.solved_fraction:.1%} of {len(bodies)} bodies")
    if args.out is not None:
        console.print(f"wrote {result.write(args.out)}")
    return 0


def _step_bar() -> Progress:
    """A progress bar on stderr (steps done, time taken, time left), shown only where stderr is a terminal."""
    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)

    console = Console(stderr=True)
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("steps"),
                    TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(), console=console,
                    transient=True, disable=not console.is_terminal)


def check_output(path: str, suffixes: Sequence[str], option: str = "--out") -> Path:
    """Refuse (ValueError) an output file that cannot be written, before the work that fills it: an extension
    it does not write, a folder that is missing or not a folder, one where no file can be created (read-only,
    no permission: tried with a temporary file, so it holds for root and read-only mounts too)."""
    out = Path(path)
    if out.suffix.lower() not in suffixes:
        raise ValueError(f"{option} {shown(path)}: use a {' or '.join(suffixes)} file name")
    folder = out.parent
    if not folder.exists():
        raise ValueError(f"{option} {shown(path)}: no folder {shown(str(folder))} (create it first)")
    if not folder.is_dir():
        raise ValueError(f"{option} {shown(path)}: {shown(str(folder))} is not a folder")
    if out.is_dir():
        raise ValueError(f"{option} {shown(path)}: a folder, not a file name")
    import tempfile

    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".jsonwalker-write-test-"):
            pass
    except OSError as exc:
        raise ValueError(f"{option} {shown(path)}: cannot write in {shown(str(folder))}: "
                         f"{exc.strerror or exc}") from None
    return out


def zoo_list(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from jsonwalker.learner import zoo

    items = zoo.entries()
    if not items:
        print("the zoo is empty")
        return 0
    table = Table(title="jsonwalker zoo: champions shipped with the package (use as --model zoo:NAME)")
    for col in ("name", "multitask", "zero-shot", "env steps", "minutes", "commit"):
        table.add_column(col, justify="left" if col in ("name", "commit") else "right", no_wrap=col == "name")

    def pct(key: str, r: dict) -> str:
        if key not in r:
            return "-"
        lo, hi = r.get(f"{key}_low"), r.get(f"{key}_high")
        return f"{100 * r[key]:.1f}%" + (f" [{100 * lo:.0f}, {100 * hi:.0f}]" if lo is not None else "")

    for e in items:
        table.add_row(e.name, pct("multitask", e.results), pct("zero_shot", e.results),
                      f"{e.env_steps:,}", f"{e.minutes:.0f}", e.commit[:7])
    console = Console() if sys.stdout.isatty() else Console(width=120)  # a pipe or file: no squeezed columns
    console.print(table)
    for e in items:  # one line per command (soft wrap), so it pastes whole; no markup read inside it
        console.print(f"[bold]{e.name}[/bold]: {escape(e.command)}", soft_wrap=True)
    return 0


def grid_show(args: argparse.Namespace) -> int:
    from jsonwalker.bodies import load_body
    from jsonwalker.bodies.grid_drawing import save_grid_picture

    out = save_grid_picture(load_body(args.body), args.out, steps=args.steps, seed=args.seed)
    print(f"wrote {out}")
    return 0
