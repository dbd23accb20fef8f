"""Whether an ONNX-backed backend (sam2, dinov2, foundationpose) has its files on this
deployment, checked at submit: a request naming one that is missing gets a 422 naming the
backend instead of a 502 from a stage after the job started. Only the presence of the files is
checked (the adapters' own file lookup, no loading); the answer never shows the directory."""

from __future__ import annotations

from pathlib import Path

#: the option field each weighted backend is chosen by.
WEIGHTED = {"sam2": "proposer", "dinov2": "descriptor", "foundationpose": "coarse"}


def _present(backend: str, models_dir: Path) -> bool:
    from toolsight.models.onnx_session import ModelError

    try:
        if backend == "sam2":
            from toolsight.models.onnx_session import find_model_file
            from toolsight.models.sam2 import DECODER_PATTERNS, ENCODER_PATTERNS

            for what, patterns in (("encoder", ENCODER_PATTERNS), ("decoder", DECODER_PATTERNS)):
                find_model_file(models_dir, patterns, what=what, expected="", subdir="sam2")
        elif backend == "dinov2":
            from toolsight.models.dinov2 import PATTERNS
            from toolsight.models.onnx_session import find_model_file

            find_model_file(models_dir, PATTERNS, what="dinov2", expected="", subdir="dinov2")
        elif backend == "foundationpose":
            from toolsight.models.foundationpose import find_foundationpose_file

            for kind in ("refiner", "scorer"):
                find_foundationpose_file(models_dir, kind)
    except (ModelError, ValueError, OSError):
        return False
    return True


def missing_backends(chosen: dict[str, str], models_dir: Path) -> list[tuple[str, str]]:
    """(option field, backend) of each chosen weighted backend whose files are not installed."""
    return [
        (WEIGHTED[name], name)
        for name in dict.fromkeys(chosen.values())
        if name in WEIGHTED and not _present(name, models_dir)
    ]
