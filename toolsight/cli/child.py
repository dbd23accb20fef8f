"""Child processes of `toolsight serve` and `toolsight demo --via-services`: the services run
as `python -m services.*`, so that the core never imports the services layer."""

from __future__ import annotations

import importlib.machinery
import importlib.util
import os
import sys
from collections.abc import Sequence

from toolsight.cli.common import CliError

SERVICES_NOT_INSTALLED = (
    "{command} needs the services package, which the toolsight wheel does not ship: run the "
    "services from a source checkout (git clone the repository, then bash scripts/setup.sh) "
    "or from the Docker images (docker compose up --build, docker-compose.yml)"
)


def run_child(cmd: list[str]) -> int:
    """Run `cmd`, forwarding SIGINT/SIGTERM to it; its exit code."""
    import signal
    import subprocess

    try:
        proc = subprocess.Popen(cmd)
    except OSError as exc:
        raise CliError(f"cannot start {' '.join(cmd)}: {exc}") from None

    def forward(signum: int, frame: object) -> None:
        proc.send_signal(signum)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return proc.wait()
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def services_importable() -> bool:
    """Whether `python -m services.*` started from here finds the `services` package: it is
    importable in this process, or it is in the current directory (the child's first path
    entry; a console script's own first entry is its bin/ folder, so a source checkout's
    `.venv/bin/toolsight serve` finds it only there)."""
    if importlib.util.find_spec("services") is not None:
        return True
    return importlib.machinery.PathFinder.find_spec("services", [os.getcwd()]) is not None


def run_services_module(command: str, module: str, argv: Sequence[str]) -> int:
    """`python -m <module> <argv>` (a module of the `services` package) as a child process;
    CliError (exit code 2) naming `command` when it would not find `services` (a wheel
    install)."""
    if not services_importable():
        raise CliError(SERVICES_NOT_INSTALLED.format(command=command))
    return run_child([sys.executable, "-m", module, *argv])
