"""`toolsight` command line: synth, track, predict, calibrate, eval, demo, rig, models check,
serve. One module per command, each with `add_parser(subparsers, common)` and `run(args)`;
`options` holds the option blocks several commands share. Building the parser imports no
heavy dependency: each command imports what it needs when it runs."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from toolsight.cli import (
    calibrate,
    demo,
    evaluate,
    models,
    predict,
    rig,
    serve,
    synth,
    track,
)
from toolsight.cli.common import CliError
from toolsight.cli.options import quiet_parent

__all__ = ["COMMANDS", "CliError", "build_parser", "main"]

#: the command modules, in the order `toolsight --help` lists them
COMMANDS = (synth, track, predict, calibrate, evaluate, demo, rig, models, serve)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="toolsight",
        description="Training-free multi-view detection and 6D pose of surgical instruments.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    common = quiet_parent()
    for command in COMMANDS:
        command.add_parser(sub, common)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if args.command != "serve" and extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        if args.command == "serve":
            return serve.run(args, extra)
        return int(args.func(args))
    except CliError as exc:
        print(f"toolsight: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("toolsight: interrupted", file=sys.stderr)
        return 130
