"""`toolsight serve`: the local service stack (`python -m services.launch`)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from toolsight.cli import child


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    sub.add_parser(
        "serve",
        add_help=False,  # every option (and --help) goes to `python -m services.launch`
        help="start Redis + every service + both workers on loopback (toolsight serve --help)",
    )


def run(args: argparse.Namespace, launch_args: Sequence[str]) -> int:
    """Run the local service stack (`python -m services.launch`) as a child process, forwarding
    SIGINT/SIGTERM; the core never imports the services layer."""
    return child.run_services_module("toolsight serve", "services.launch", launch_args)
