"""What a newcomer sees of the `jsonwalker` command line: help for every option with its default, the presets
`train` takes, progress while `render` and `evaluate` run, and no file a command was not asked to write."""

import argparse
import os
import pty
import subprocess
import sys
import threading

from jsonwalker.service import cli


def jsonwalker(*args: str, cwd=None, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "jsonwalker.service.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=120, **kw)


def parsers(parser: argparse.ArgumentParser, prog: str = "jsonwalker"):
    """(prog, parser) for the parser and every subcommand's, depth first."""
    yield prog, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield from parsers(child, f"{prog} {name}")


def test_every_option_of_every_subcommand_has_a_help_text():
    found = list(parsers(cli.build_parser()))
    assert {"jsonwalker render", "jsonwalker bodies validate", "jsonwalker grid show", "jsonwalker train",
            "jsonwalker evaluate", "jsonwalker zoo list"} <= {prog for prog, _ in found}
    missing = [f"{prog} {action.option_strings or action.dest}" for prog, parser in found
               for action in parser._actions
               if not isinstance(action, argparse._HelpAction) and not (action.help or "").strip()]
    assert missing == []
    for prog, parser in found:   # each subcommand's --help opens with what it does
        assert parser.description, prog


def test_help_shows_the_usage_summary_and_the_defaults():
    top = jsonwalker("--help")
    assert top.returncode == 0, top.stderr
    summary = cli.__doc__.split("\nHeavy imports")[0]
    for line in summary.splitlines()[2:]:
        assert line.rstrip() in top.stdout   # the docstring's layout kept, line for line
    assert "exit status" in top.stdout
    render = jsonwalker("render", "--help").stdout
    assert "(default: 1600)" in render and "(default: random)" in render and "(default: 0)" in render
    assert "jsonwalker render --model MODEL --body BODY" in render
    assert "(default: None)" not in render and "(default: False)" not in render
    validate = jsonwalker("bodies", "validate", "--help").stdout
    assert "PATH" in validate and "one line, ok or the error" in validate


def test_train_help_lists_the_presets_wherever_it_runs(tmp_path):
    for cwd in (tmp_path, cli.preset_folders()[0].parent):   # a folder without configs/, and the checkout
        out = jsonwalker("train", "--help", cwd=cwd)
        assert out.returncode == 0, out.stderr
        text = " ".join(out.stdout.split())
        assert "smoke.yaml" in text and "table1/mlp.yaml" in text and "table1/convlstm.yaml" in text
        assert "working directory" in text and "checkout" in text


def test_render_without_a_terminal_prints_a_start_line_and_the_result(tmp_path):
    out = tmp_path / "ep.gif"
    res = jsonwalker("render", "--body", "bipedal", "--policy", "zero", "--steps", "5", "--out", str(out))
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert lines[0].startswith("rendering bipedal: an episode of up to 5 steps") and str(out) in lines[0]
    assert lines[-1].startswith(f"wrote {out}: 5 steps")
    assert res.stderr == ""   # no progress bar drawn into a pipe


def test_render_on_a_terminal_shows_a_progress_bar_over_the_steps(tmp_path):
    """stderr a pseudo-terminal: the bar (steps done of the episode's limit) is drawn there."""
    master, slave = pty.openpty()
    chunks: list[bytes] = []

    def drain() -> None:
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:
                return
            if not data:
                return
            chunks.append(data)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        res = subprocess.run([sys.executable, "-m", "jsonwalker.service.cli", "render", "--body", "bipedal",
                              "--policy", "zero", "--steps", "30", "--out", str(tmp_path / "ep.gif")],
                             stdout=subprocess.PIPE, stderr=slave, text=True, timeout=120,
                             env={**os.environ, "TERM": "xterm", "COLUMNS": "120"})
    finally:
        os.close(slave)
    reader.join(timeout=10)
    os.close(master)
    shown = b"".join(chunks).decode(errors="replace")
    assert res.returncode == 0
    assert "episode" in shown and "/30" in shown and "steps" in shown


def test_evaluate_without_out_prints_its_table_and_writes_nothing(tmp_path):
    res = jsonwalker("evaluate", "--model", "zoo:table1-mlp", "--bodies", "bipedal", "--episodes", "1",
                     "--steps", "20", "--envs", "1", cwd=tmp_path, env={**os.environ, "COLUMNS": "120"})
    assert res.returncode == 0, res.stderr
    assert "bipedal" in res.stdout and "mean return" in res.stdout and "wrote" not in res.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    csv = tmp_path / "e.csv"
    res = jsonwalker("evaluate", "--model", "zoo:table1-mlp", "--bodies", "bipedal", "--episodes", "1",
                     "--steps", "20", "--envs", "1", "--out", str(csv), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert f"wrote {csv}" in " ".join(res.stdout.split()) and csv.read_text().startswith("body")
