"""Error messages without the deployment's directory layout: absolute paths of the model store
and the models directory are replaced by `<model_store>` / `<models_dir>` before a message
reaches a client (a job's error, a 4xx/5xx body)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from services.common.settings import Settings


def _forms(path: Path) -> list[str]:
    """The spellings of `path` a message may hold: as configured, absolute, resolved."""
    out = {str(path), os.path.abspath(path)}
    try:
        out.add(str(path.resolve()))
    except OSError:
        pass
    return sorted((p for p in out if p not in ("", ".", "/")), key=len, reverse=True)


def redact_paths(message: str, settings: Settings) -> str:
    """`message` with the model store and models directory paths replaced by their names."""
    for root, name in (
        (settings.model_store, "<model_store>"),
        (settings.models_dir, "<models_dir>"),
    ):
        for form in _forms(Path(root)):
            message = message.replace(form, name)
    return message
