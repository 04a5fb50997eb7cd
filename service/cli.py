"""The `jsonwalker` command line.

    jsonwalker bodies list                      bundled bodies (and their sizes)
    jsonwalker bodies validate PATH...          one line per file: ok, or the error; exit 1 if any is invalid
    jsonwalker bodies show BODY --out body.png  a picture of the body at rest, parts labelled
    jsonwalker render --body BODY --out episode.gif [--policy random|zero|heuristic] [--seed N]

Heavy imports (torch, ray) happen inside the commands that need them, so body tools start fast.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable, Sequence


def _bodies_list(args: argparse.Namespace) -> int:
    from bodies import list_bodies, load_body

    print(f"{'body':<16} {'parts':>5} {'motors':>6} {'obs':>4}")
    for name in list_bodies():
        b = load_body(name)
        print(f"{name:<16} {len(b.parts):>5} {b.action_size:>6} {b.obs_size:>4}")
    return 0


def _bodies_validate(args: argparse.Namespace) -> int:
    from bodies import BodyError, load_body

    bad = 0
    for path in args.paths:
        try:
            b = load_body(path)
        except BodyError as exc:
            bad += 1
            print(f"error {exc}")
        else:
            print(f"ok    {path}: {len(b.parts)} parts, {b.action_size} motors, obs {b.obs_size}")
    return 1 if bad else 0


def _bodies_show(args: argparse.Namespace) -> int:
    from bodies import load_body
    from bodies.drawing import save_body_picture

    out = save_body_picture(load_body(args.body), args.out)
    print(f"wrote {out}")
    return 0


def _render(args: argparse.Namespace) -> int:
    import gymnasium as gym
    import numpy as np

    import bodies  # noqa: F401  (registers JSONWalker-v0)
    from bodies.video import save_video

    if Path(args.out).suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"--out {args.out}: use a .gif or .mp4 file name")
    env = gym.make("bodies:JSONWalker-v0", body=args.body, hardcore=args.hardcore, render_mode="rgb_array",
                   max_episode_steps=args.steps)
    obs, _ = env.reset(seed=args.seed)
    if args.policy == "heuristic":
        from bodies.heuristic import HeuristicPolicy

        policy: Callable = HeuristicPolicy(env.unwrapped.obs_names)
    elif args.policy == "zero":
        policy = lambda obs: np.zeros(env.action_space.shape, np.float32)  # noqa: E731
    else:
        env.action_space.seed(args.seed)
        policy = lambda obs: env.action_space.sample()  # noqa: E731
    frames, ret, done = [env.render()], 0.0, False
    while not done:
        obs, reward, terminated, truncated, _ = env.step(policy(obs))
        ret += float(reward)
        done = terminated or truncated
        frames.append(env.render())
    env.close()
    save_video(frames, args.out)
    print(f"wrote {args.out}: {len(frames) - 1} steps, return {ret:.1f}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jsonwalker", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    bodies_p = sub.add_parser("bodies", help="list, validate and draw body files")
    bsub = bodies_p.add_subparsers(dest="bodies_command", required=True)
    p = bsub.add_parser("list", help="bundled bodies")
    p.set_defaults(run=_bodies_list)
    p = bsub.add_parser("validate", help="check body files; exit 1 if any is invalid")
    p.add_argument("paths", nargs="+", metavar="PATH")
    p.set_defaults(run=_bodies_validate)
    p = bsub.add_parser("show", help="draw a body at rest")
    p.add_argument("body", metavar="BODY", help="bundled name or JSON file")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.set_defaults(run=_bodies_show)

    p = sub.add_parser("render", help="render one episode to a .gif or .mp4")
    p.add_argument("--body", default="bipedal", help="bundled name or JSON file (default: bipedal)")
    p.add_argument("--out", required=True, help="video file to write (.gif or .mp4)")
    p.add_argument("--policy", choices=["random", "zero", "heuristic"], default="random",
                   help="who acts; 'heuristic' is Gymnasium's BipedalWalker controller (bipedal body only)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=1600, help="episode step limit (default 1600)")
    p.add_argument("--hardcore", action="store_true")
    p.set_defaults(run=_render)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from bodies import BodyError

    try:
        return args.run(args)
    except (BodyError, ValueError, OSError) as exc:
        print(f"jsonwalker: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
