"""The `jsonwalker` command line.

    jsonwalker bodies list                      bundled bodies (and their sizes)
    jsonwalker bodies validate PATH...          one line per file: ok, or the error; exit 1 if any is invalid
    jsonwalker bodies show BODY --out body.png  a picture of the body at rest, parts labelled
    jsonwalker bodies generate --out DIR --seed N [--family bipedal] [--segments 1..12] [--per-count 10]
                               [--tolerance 0.25] [--train 1,2,4,6,10,12 --valid 3,7,8 --test 5,9,11] [--force]
                                                a dataset of randomized bodies, split by segment count
    jsonwalker bodies sheet DATASET --out sheet.png [--split train]
                                                every body of a split in one picture
    jsonwalker grid show BODY --out grid.png [--steps N] [--seed N]
                                                the body-space grid over the body, its channels, the motor cells
    jsonwalker render --body BODY --out episode.gif [--policy random|zero|heuristic] [--seed N]
    jsonwalker render --model MODEL --body BODY --out episode.mp4 [--grid-overlay]
                                                an episode of a trained policy (MODEL: see evaluate)
    jsonwalker train --config configs/X.yaml [--serial] [--resume RUN_ID] [--set KEY=VALUE ...]
    jsonwalker train --resume RUN_ID [--serial] [--set KEY=VALUE ...]   # the run's own config
    jsonwalker train --config X --state-file S.pt; later, in any store: jsonwalker train --resume S.pt
                                                PPO/A2C training, logged to MLflow: on Ray (rollout actors,
                                                central learner, validation pool), or --serial in one process
    jsonwalker evaluate --model MODEL --bodies DATASET:SPLIT [--episodes 100] [--out results.csv]
                                                deterministic episodes on fixed (body, seed) pairs; MODEL is
                                                zoo:NAME (shipped champions), an MLflow model URI
                                                (models:/NAME@ALIAS), a run id or a .pt file
    jsonwalker zoo list                         the shipped champions, their Table 1 numbers and commands

This module is the command line itself (the parser, its help, the exit statuses); what each command does is
service.commands. Heavy imports (torch, ray, mlflow) happen inside the commands that need them, so body
tools start fast and bad arguments, configs and models are reported before that cost.

Any failure ends in one line on stderr, `jsonwalker: error: ...`, and the exit status says whose it is:
2 for a fault in what was given (arguments, config, body, model: a ValueError or OSError, and argparse's
usage errors), 1 for anything unexpected (the exception's type leads the message; `bodies validate` also
exits 1 when a file is invalid). 130: training was stopped early. `jsonwalker --debug CMD` or
`JSONWALKER_DEBUG=1` shows the full traceback instead.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import textwrap
from pathlib import Path
from typing import Callable, NoReturn, Sequence

from jsonwalker.bodies.datasets import MAX_PER_COUNT
from jsonwalker.bodies.text import clean, shown
from jsonwalker.learner.config import MAX_ENVS, MAX_EPISODES, MAX_STEPS, EvalConfig
from jsonwalker.service import commands


class _HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Descriptions as laid out in the source; every option's default shown, except a flag's False and an
    option's None (nothing to show)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if any(action.default is nothing for nothing in (None, False, argparse.SUPPRESS)) or action.default == [] \
                or "%(default)" in text:
            return text
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """argparse whose usage errors are one line, like every other jsonwalker error, and whose help shows the
    defaults (every subcommand's parser is one of these)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"jsonwalker: error: {_one_line(message)} (see {self.prog} --help)\n")


def _count(minimum: int, maximum: int) -> Callable[[str], int]:
    """An argparse type: an integer from `minimum` to `maximum` (a sane bound: 10^8 episodes is a typo that
    would run for years, not a request)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum} and at most {maximum:,}, got "
                                             f"{shown(text)}") from None
        if not minimum <= value <= maximum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum} and at most {maximum:,}, got {value:,}")
        return value

    return parse


def _env_steps(text: str) -> int:
    """An argparse type: a count of env steps > 0 (1500000, 1.5e6 or 1_500_000)."""
    try:
        value = float(text.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of env steps, got {text!r}") from None
    if not value > 0 or math.isinf(value) or value != int(value):
        raise argparse.ArgumentTypeError(f"must be a whole number of env steps > 0, got {text}")
    return int(value)


def _minutes(text: str) -> float:
    """An argparse type: a number of minutes >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of minutes >= 0, got {text!r}") from None
    if math.isnan(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0 (0: no limit), got {text}")
    return value


_WIDTH = 100  # what the help's own paragraphs are wrapped to
_CHECKOUT = Path(__file__).resolve().parents[1]  # the repository, for an editable install


def _usage_lines(command: str) -> str:
    """The module docstring's summary lines for `command` (e.g. "jsonwalker render"), with their continuations."""
    out: list[str] = []
    keep = False
    for line in __doc__.split("\nHeavy imports")[0].splitlines():
        if line.startswith("    jsonwalker "):
            keep = line.strip().startswith(command + " ")
        elif not line.startswith("     "):
            keep = False
        if keep:
            out.append(line)
    return "\n".join(out)


def preset_folders() -> list[Path]:
    """Where `train --help` looks for presets: configs/ in the working directory, then configs/ of the checkout
    this jsonwalker runs from (an editable install; a wheel carries no presets); those that exist, once each."""
    found: list[Path] = []
    for folder in (Path.cwd() / "configs", _CHECKOUT / "configs"):
        if folder.is_dir() and all(folder.resolve() != f.resolve() for f in found):
            found.append(folder)
    return found


def _presets_help() -> str:
    """`train --help`'s list of presets, by folder."""
    lines = [_fill(f"Presets (--config): the YAML files under configs/ of the working directory ({Path.cwd()}) "
                   f"and of the jsonwalker checkout ({_CHECKOUT}), subfolders included.")]
    folders = preset_folders()
    if not folders:
        lines.append("  none found: neither has a configs/ folder (clone the repository for its presets)")
    for folder in folders:
        names = sorted((str(p.relative_to(folder)) for p in folder.rglob("*.yaml")),
                       key=lambda n: (n.count("/"), n))
        try:
            shown_folder = str(folder.relative_to(Path.cwd()))
        except ValueError:
            shown_folder = str(folder)
        lines.append(_fill(f"{shown_folder}/: " + (", ".join(names) if names else "no .yaml files"),
                           initial_indent="  ", subsequent_indent="      "))
    lines.append(_fill("e.g. jsonwalker train --config configs/smoke.yaml (the main job in miniature), "
                       "--config configs/table1/mlp.yaml (a Table 1 row)"))
    return "\n".join(lines)


def _fill(text: str, **kw) -> str:
    return textwrap.fill(text, width=_WIDTH, break_on_hyphens=False, break_long_words=False, **kw)


def _command(sub: "argparse._SubParsersAction", name: str, help: str, description: str | None = None,
             **kw) -> argparse.ArgumentParser:
    """A subcommand's parser, whose `--help` opens with `help` (or `description`) as a sentence; its paragraphs
    wrapped, indented ones (usage lines) kept as they are."""
    text = description or f"{help[0].upper()}{help[1:]}."
    text = "\n\n".join(part if part.startswith(" ") else _fill(part)
                       for part in text.split("\n\n"))
    return sub.add_parser(name, help=help, description=text, **kw)


def build_parser() -> argparse.ArgumentParser:
    summary, _, notes = __doc__.partition("\nHeavy imports")
    parser = _Parser(prog="jsonwalker", description=summary.rstrip(), epilog="Heavy imports" + notes.rstrip())
    parser.add_argument("--debug", action="store_true",
                        help="on an error, show the full traceback (also: JSONWALKER_DEBUG=1)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                help="one of these; `jsonwalker COMMAND --help` for its options")

    bodies_p = _command(sub, "bodies", "list, validate and draw body files")
    bsub = bodies_p.add_subparsers(dest="bodies_command", required=True, metavar="SUBCOMMAND",
                                   help="what to do with bodies")
    p = _command(bsub, "list", "bundled bodies and datasets")
    p.set_defaults(run=commands.bodies_list)
    p = _command(bsub, "validate", "check body files; exit 1 if any is invalid")
    p.add_argument("paths", nargs="+", metavar="PATH", help="body JSON files; each gets one line, ok or the error")
    p.set_defaults(run=commands.bodies_validate)
    p = _command(bsub, "show", "draw a body at rest")
    p.add_argument("body", metavar="BODY", help="a body: bundled name (dog), bundled dataset's body (bipedal-s11-k1) "
                                               "or JSON file")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.set_defaults(run=commands.bodies_show)
    p = _command(bsub, "generate", "write a dataset of randomized bodies, split by segment count",
                 description="Write DIR/{train,valid,test}/*.json and DIR/manifest.json. The same seed and "
                                    "options give byte-identical files.")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to create (must be empty, unless --force)")
    p.add_argument("--seed", required=True, type=int, help="non-negative integer; the only source of randomness")
    p.add_argument("--family", default="bipedal", help="body family: bipedal or centipede")
    p.add_argument("--segments", default="1..12", metavar="COUNTS", help="segment counts: 1..12, 1-12, 1,2,4")
    p.add_argument("--per-count", type=_count(1, MAX_PER_COUNT), default=10, metavar="K",
                   help="bodies per segment count")
    p.add_argument("--tolerance", type=float, default=0.25,
                   help="each dimension drawn within canonical * (1 +- tolerance); in [0, 1)")
    p.add_argument("--train", metavar="COUNTS",
                   help="segment counts for training (default: those of 1,2,4,6,10,12 in --segments)")
    p.add_argument("--valid", metavar="COUNTS",
                   help="segment counts for validation (default: those of 3,7,8 in --segments)")
    p.add_argument("--test", metavar="COUNTS",
                   help="segment counts for testing (default: those of 5,9,11 in --segments)")
    p.add_argument("--force", action="store_true", help="replace DIR if it exists and is not empty")
    p.set_defaults(run=commands.bodies_generate)
    p = _command(bsub, "sheet", "draw every body of a dataset split in one picture")
    p.add_argument("dataset", metavar="DIR_OR_DATASET", help="bundled dataset name (e.g. paper-bipedal) or folder")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--split", default="train", choices=["train", "valid", "test"], help="which split to draw")
    p.set_defaults(run=commands.bodies_sheet)

    grid_p = _command(sub, "grid", "the body-space and motor-space grids")
    gsub = grid_p.add_subparsers(dest="grid_command", required=True, metavar="SUBCOMMAND",
                                 help="what to do with the grids")
    p = _command(gsub, "show", "draw a body with its grid, the grid's channels and the motor cells")
    p.add_argument("body", metavar="BODY", help="a body: bundled name (dog), bundled dataset's body (bipedal-s11-k1) "
                                               "or JSON file")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--steps", type=_count(0, MAX_STEPS), default=0,
                   help="random steps before the picture (0: at rest)")
    p.add_argument("--seed", type=int, default=0, help="terrain and action seed when --steps > 0")
    p.set_defaults(run=commands.grid_show)

    p = _command(sub, "render", "render one episode to a .gif or .mp4",
                 description="Render one episode to a .gif or .mp4, with a progress bar over its steps on a "
                             "terminal (else a start line).\n\n" + _usage_lines("jsonwalker render"))
    p.add_argument("--body", help="a body (dog, bipedal-s11-k1, a JSON file) or DATASET:SPLIT, whose first body is "
                                   "taken (default: bipedal; with --model, the first body it was trained on)")
    p.add_argument("--out", required=True, help="video file to write (.gif or .mp4)")
    p.add_argument("--policy", choices=["random", "zero", "heuristic"], default="random",
                   help="who acts; 'heuristic' is Gymnasium's BipedalWalker controller (bipedal body only)")
    p.add_argument("--seed", type=int, default=0, help="terrain seed of the episode (and of --policy random)")
    p.add_argument("--steps", type=_count(1, MAX_STEPS), default=1600, help="episode step limit")
    p.add_argument("--hardcore", action="store_true", help="BipedalWalkerHardcore's terrain (stumps, pits, stairs)")
    p.add_argument("--model",
                   help="a trained policy (zoo:NAME, MLflow model URI, run id or .pt file) instead of --policy")
    p.add_argument("--grid-overlay", action="store_true",
                   help="draw the body-space grid over the robot (occupied cells blue for depth group 0, orange "
                        "for 1; motor cells outlined red), with a legend; the view shifts so the whole grid shows")
    p.set_defaults(run=commands.render)

    p = _command(sub, "train", "train a policy (PPO/A2C) from a config preset, logged to MLflow",
                 description="Train a policy (PPO/A2C) from a config preset, logged to MLflow.\n\n"
                             + _usage_lines("jsonwalker train"), epilog=_presets_help())
    p.add_argument("--config", help="YAML preset (those found are listed below), e.g. configs/canonical-mlp.yaml "
                                    "(with --resume: the run's own config when left out)")
    p.add_argument("--serial", action="store_true", help="sample and learn in one process (no Ray)")
    p.add_argument("--resume", metavar="RUN_ID|FILE",
                   help="continue this MLflow run from its last checkpoint; or a --state-file's state, in a new run "
                        "(of this store) that names its predecessor")
    p.add_argument("--state-file", metavar="FILE",
                   help="also write every checkpoint and resume point's full training state to this one file "
                        "(atomically; the newest replaces the last): what a run needs to go on elsewhere")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides, e.g. algo.lr=1e-4")
    p.add_argument("--max-minutes", type=_minutes, default=0.0,
                   help="stop training after this wall-clock time (0: no limit); without --serial the final "
                        "evaluation of the champion follows (service.final_episodes; a stop during it keeps the "
                        "episodes done and --resume finishes it)")
    p.add_argument("--part", action="store_true",
                   help="one part of a longer run (with --max-minutes or --stop-at, and --state-file): a stop "
                        "before train.total_steps skips the final evaluation, which the part that reaches it runs")
    p.add_argument("--stop-at", type=_env_steps, default=0, metavar="ENV_STEPS",
                   help="stop training at this many env steps, the schedule still train.total_steps's (a study "
                        "of a row's first steps; with --part no final evaluation)")
    p.set_defaults(run=commands.train)

    zoo_p = _command(sub, "zoo", "trained champions shipped with the package")
    zsub = zoo_p.add_subparsers(dest="zoo_command", required=True, metavar="SUBCOMMAND",
                                help="what to do with the zoo")
    p = _command(zsub, "list", "each zoo model with its Table 1 numbers and the command that made it")
    p.set_defaults(run=commands.zoo_list)

    p = _command(sub, "evaluate", "deterministic evaluation on fixed (body, seed) pairs",
                 description="Deterministic evaluation on fixed (body, seed) pairs: a table of returns per body "
                             "on stdout, a progress bar over env steps on a terminal; a file only with --out.\n\n"
                             + _usage_lines("jsonwalker evaluate"))
    p.add_argument("--model", required=True,
                   help="zoo:NAME, MLflow model URI (models:/NAME@ALIAS), run id, or .pt file")
    p.add_argument("--bodies", help="DATASET:SPLIT (e.g. paper-bipedal:test), body names or files (default: the "
                                    "bodies the model was trained on, carried in its checkpoint)")
    p.add_argument("--episodes", type=_count(1, MAX_EPISODES), default=100, help="episodes per body")
    p.add_argument("--seed", type=int, default=EvalConfig().final_seed,
                   help="terrain seed of each body's first episode; the default is eval.final_seed, where the "
                        "final evaluations' seeds start")
    p.add_argument("--steps", type=_count(1, MAX_STEPS), default=1600, help="episode step limit")
    p.add_argument("--hardcore", action="store_true", help="BipedalWalkerHardcore's terrain (stumps, pits, stairs)")
    p.add_argument("--envs", type=_count(1, MAX_ENVS), default=64,
                   help="envs stepped together (keep it fixed to compare results bit for bit)")
    p.add_argument("--out", help="also write the results to this file, .csv (per body) or .json (per episode); "
                                 "without it nothing is written")
    p.set_defaults(run=commands.evaluate)
    return parser


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
MAX_MESSAGE = 1000


def _one_line(text: str) -> str:
    """`text` on one line: colour codes dropped, and the frames of any traceback it embeds (Ray's errors
    carry the remote one), keeping its header and final exception lines."""
    text = _ANSI.sub("", text)
    if "Traceback (most recent call last)" in text or '\n  File "' in text:
        text = "\n".join(line for line in text.splitlines()
                         if not line.startswith((" ", "\t", "Traceback (most recent call last)")))
    text = clean(" ".join(text.split()), limit=len(text) * 4)   # any other control character escaped
    return text if len(text) <= MAX_MESSAGE else text[:MAX_MESSAGE - 4] + " ..."


def error_line(exc: BaseException) -> tuple[str, int]:
    """The one stderr line for an exception, and the exit status: 2 for a user's fault (ValueError, OSError),
    1 for an unexpected one (its type named)."""
    user = isinstance(exc, (ValueError, OSError))
    message = _one_line(str(exc))
    if not user or not message:
        message = f"{type(exc).__name__}: {message}" if message else type(exc).__name__
    return f"jsonwalker: error: {message}", 2 if user else 1


def _quiet_libraries() -> None:
    """Silence the INFO lines MLflow writes to stderr when it creates a tracking database."""
    import logging

    logging.getLogger("mlflow.store.db.utils").setLevel(logging.WARNING)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; see the module docstring for the exit statuses."""
    args = build_parser().parse_args(argv)
    debug = args.debug or os.environ.get("JSONWALKER_DEBUG", "").strip().lower() not in ("", "0", "false", "no")
    _quiet_libraries()
    try:
        return args.run(args)
    except KeyboardInterrupt:
        if debug:
            raise
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if debug:
            raise
        line, status = error_line(exc)
        print(line, file=sys.stderr)
        return status


if __name__ == "__main__":
    sys.exit(main())
