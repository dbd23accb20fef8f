"""Strict loading of user-provided ONNX files with ONNX Runtime.

Every adapter in `toolsight.models` states the tensors it needs (names, dtypes, shape patterns,
see docs/models.md) and loads its file through `load_session`, which resolves the file,
creates the session and compares `session.get_inputs()/get_outputs()` with that contract. A
missing file raises `ModelFileError`, a file with other tensors `ModelContractError`; both name
the file, the models directory and the expected tensors, so a user can fix the setup from the
message alone. `onnxruntime` is imported lazily (`pip install 'toolsight[onnx]'`).
"""

from __future__ import annotations

import hashlib
import importlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, TypedDict

import numpy as np

#: One expected dimension: an int must match a fixed model dimension (a symbolic model
#: dimension matches anything); a str or None accepts any size (the str documents the name).
Dim = int | str | None

_ORT_TYPES: dict[str, str] = {
    "tensor(float)": "float32",
    "tensor(float16)": "float16",
    "tensor(double)": "float64",
    "tensor(int8)": "int8",
    "tensor(uint8)": "uint8",
    "tensor(int32)": "int32",
    "tensor(int64)": "int64",
    "tensor(bool)": "bool",
}

CPU = "CPUExecutionProvider"
CUDA = "CUDAExecutionProvider"


class ModelError(RuntimeError):
    """Base class: an ONNX model cannot be used."""


class OnnxRuntimeUnavailableError(ModelError, ImportError):
    """`onnxruntime` is not installed."""


class ModelFileError(ModelError, FileNotFoundError):
    """A model file is missing (or several candidates match and none was chosen)."""


class ModelContractError(ModelError, ValueError):
    """A model file loads but its inputs/outputs differ from the expected contract."""


@dataclass(frozen=True)
class TensorSpec:
    """An expected input or output tensor.

    Attributes:
        dtype: numpy dtype name ("float32", "int32", "int64", "bool", ...).
        shape: one `Dim` per axis (rank must match).
    """

    dtype: str
    shape: tuple[Dim, ...]

    def describe(self, name: str) -> str:
        dims = ", ".join("?" if d is None else str(d) for d in self.shape)
        return f"{name}: {self.dtype} [{dims}]"


@dataclass(frozen=True)
class TensorInfo:
    """A tensor as found in a model file (`shape` entries: int, symbolic name or None)."""

    name: str
    dtype: str
    shape: tuple[int | str | None, ...]

    def describe(self) -> str:
        dims = ", ".join("?" if d is None else str(d) for d in self.shape)
        return f"{self.name}: {self.dtype} [{dims}]"

    def fixed(self, axis: int) -> int | None:
        """The fixed size of `axis`, or None when it is symbolic."""
        d = self.shape[axis]
        return d if isinstance(d, int) and d > 0 else None


Contract = tuple[Mapping[str, TensorSpec], Mapping[str, TensorSpec]]


class RuntimeOptions(TypedDict, total=False):
    """ONNX Runtime options that the model wrappers pass on unchanged to their adapter (and
    it to `load_session_any`): `providers` (see `resolve_providers`; default CPU) and
    `threads` (intra-op threads; default ONNX Runtime's)."""

    providers: str | Sequence[str] | None
    threads: int | None


def describe_contract(inputs: Mapping[str, TensorSpec], outputs: Mapping[str, TensorSpec]) -> str:
    """One line: 'inputs a: float32 [1, 3], ...; outputs b: ...'."""
    ins = ", ".join(s.describe(n) for n, s in inputs.items())
    outs = ", ".join(s.describe(n) for n, s in outputs.items())
    return f"inputs {ins}; outputs {outs}"


def describe_contracts(contracts: Mapping[str, Contract]) -> str:
    """Named alternative contracts in one line: '[name] inputs ...; outputs ... | or | ...'."""
    return " | or | ".join(f"[{k}] {describe_contract(*c)}" for k, c in contracts.items())


def describe_found(inputs: Sequence[TensorInfo], outputs: Sequence[TensorInfo]) -> str:
    ins = ", ".join(t.describe() for t in inputs) or "none"
    outs = ", ".join(t.describe() for t in outputs) or "none"
    return f"inputs {ins}; outputs {outs}"


def import_onnxruntime() -> ModuleType:
    """`onnxruntime`, or `OnnxRuntimeUnavailableError` with the install command."""
    try:
        return importlib.import_module("onnxruntime")
    except ImportError as err:
        raise OnnxRuntimeUnavailableError(
            "toolsight's SAM2 / DINOv2 / FoundationPose backends run ONNX files with ONNX "
            "Runtime, which is not installed: pip install 'toolsight[onnx]' (CPU) or "
            f"pip install onnxruntime-gpu (CUDA). ({err})"
        ) from err


def resolve_providers(providers: str | Sequence[str] | None = None) -> list[str]:
    """Execution providers for a session.

    Args:
        providers: None or "cpu" -> CPU only; "cuda" -> CUDA then CPU (error when this
            onnxruntime build has no CUDA provider); "auto" -> CUDA when available, else CPU;
            or an explicit list of provider names (each must be available).
    Raises:
        ModelError: an unavailable provider was requested; ValueError: an unknown string.
    """
    ort = import_onnxruntime()
    available = list(ort.get_available_providers())
    if providers is None or providers == "cpu":
        return [CPU]
    if providers == "auto":
        return [CUDA, CPU] if CUDA in available else [CPU]
    if providers == "cuda":
        if CUDA not in available:
            raise ModelError(
                f"CUDA was requested but this onnxruntime has no {CUDA} (available: "
                f"{available}); install onnxruntime-gpu matching your CUDA, or use 'cpu'/'auto'"
            )
        return [CUDA, CPU]
    if isinstance(providers, str):
        raise ValueError(
            f"providers must be None, 'cpu', 'cuda', 'auto' or a list of provider names, "
            f"got {providers!r}"
        )
    out = [str(p) for p in providers]
    missing = [p for p in out if p not in available]
    if missing or not out:
        raise ModelError(f"execution providers {missing or out} not available (have {available})")
    return out


def _tensor_infos(args: Sequence[Any]) -> list[TensorInfo]:
    infos = []
    for a in args:
        dtype = _ORT_TYPES.get(str(a.type), str(a.type))
        shape = tuple(d if isinstance(d, int | str) else None for d in (a.shape or ()))
        infos.append(TensorInfo(str(a.name), dtype, shape))
    return infos


def contract_mismatches(
    found_inputs: Sequence[TensorInfo],
    found_outputs: Sequence[TensorInfo],
    inputs: Mapping[str, TensorSpec],
    outputs: Mapping[str, TensorSpec],
) -> list[str]:
    """Human-readable differences between found tensors and a contract (empty = compatible).

    Every expected input and output must exist with the same dtype and rank, and fixed model
    dimensions must equal expected ints. Inputs the contract does not name are a mismatch
    (they could not be fed); extra outputs are allowed.
    """
    problems: list[str] = []
    fin = {t.name: t for t in found_inputs}
    fout = {t.name: t for t in found_outputs}
    for kind, found, expected in (("input", fin, inputs), ("output", fout, outputs)):
        for name, spec in expected.items():
            t = found.get(name)
            if t is None:
                problems.append(f"missing {kind} {name!r}")
                continue
            if t.dtype != spec.dtype:
                problems.append(f"{kind} {name!r} has dtype {t.dtype}, expected {spec.dtype}")
            if len(t.shape) != len(spec.shape):
                problems.append(
                    f"{kind} {name!r} has rank {len(t.shape)} {list(t.shape)}, expected rank "
                    f"{len(spec.shape)}"
                )
                continue
            for axis, (d, e) in enumerate(zip(t.shape, spec.shape, strict=True)):
                if isinstance(e, int) and isinstance(d, int) and d > 0 and d != e:
                    problems.append(f"{kind} {name!r} axis {axis} is {d}, expected {e}")
    extra = [n for n in fin if n not in inputs]
    if extra:
        problems.append(f"unexpected inputs {extra}")
    return problems


@dataclass
class OnnxModel:
    """A loaded, contract-checked ONNX Runtime session.

    Attributes:
        path: the model file.
        session: the `onnxruntime.InferenceSession`.
        inputs, outputs: name -> `TensorInfo` as found in the file (in file order).
        providers: providers the session actually uses.
        contract: name of the matched contract (see `load_session_any`), or "".
    """

    path: Path
    session: Any
    inputs: dict[str, TensorInfo]
    outputs: dict[str, TensorInfo]
    providers: list[str]
    contract: str = ""

    def run(
        self, feeds: Mapping[str, np.ndarray], output_names: Sequence[str] | None = None
    ) -> dict[str, np.ndarray]:
        """Run the session; returns output name -> array (all outputs when names are None)."""
        names = list(self.outputs) if output_names is None else list(output_names)
        result = self.session.run(names, dict(feeds))
        return {n: np.asarray(r) for n, r in zip(names, result, strict=True)}

    def fingerprint(self) -> str:
        """Content fingerprint of the model file (for cache keys / descriptor versions)."""
        return file_fingerprint(self.path)


def file_sha256(path: Path, chunk: int = 1 << 22) -> str:
    """sha256 hex digest of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def file_fingerprint(path: Path, full_limit: int = 1 << 28, part: int = 1 << 23) -> str:
    """sha256 hex digest of the whole file when it is at most `full_limit` bytes, else of its
    size, first and last `part` bytes (multi-GB exports would take seconds to hash)."""
    size = Path(path).stat().st_size
    if size <= full_limit:
        return file_sha256(Path(path))
    h = hashlib.sha256(str(size).encode())
    with open(path, "rb") as f:
        h.update(f.read(part))
        f.seek(size - part)
        h.update(f.read(part))
    return h.hexdigest()


def _location(path: Path, models_dir: Path | None) -> str:
    where = f"models directory {models_dir}" if models_dir is not None else "no models directory"
    return f"{path} ({where})"


def _create_session(path: Path, providers: str | Sequence[str] | None, threads: int | None) -> Any:
    ort = import_onnxruntime()
    prov = resolve_providers(providers)
    opts = ort.SessionOptions()
    if threads is not None:
        if int(threads) < 1:
            raise ValueError(f"threads must be >= 1 or None, got {threads}")
        opts.intra_op_num_threads = int(threads)
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts, providers=prov)


def load_session_any(
    path: str | Path,
    contracts: Mapping[str, Contract],
    *,
    what: str = "ONNX model",
    models_dir: str | Path | None = None,
    providers: str | Sequence[str] | None = None,
    threads: int | None = None,
) -> OnnxModel:
    """Load `path` and match it against named alternative contracts (first match wins).

    Args:
        path: the .onnx file.
        contracts: contract name -> (expected inputs, expected outputs).
        what: what the file is, for messages (e.g. "SAM2 image encoder").
        models_dir: the directory the file was looked up in, for messages.
        providers: see `resolve_providers`.
        threads: intra-op threads (None: ONNX Runtime's default).
    Returns:
        `OnnxModel` with `contract` set to the matched contract's name.
    Raises:
        ModelFileError: the file does not exist. ModelContractError: the file cannot be parsed
        or matches no contract (the message lists found and expected tensors).
    """
    p = Path(path)
    mdir = Path(models_dir) if models_dir is not None else None
    expected = describe_contracts(contracts)
    if not p.is_file():
        raise ModelFileError(
            f"{what}: file not found: {_location(p, mdir)}. Put the ONNX export there (see "
            f"docs/models.md); expected tensors: "
            f"{expected}"
        )
    try:
        session = _create_session(p, providers, threads)
    except ModelError:
        raise
    except Exception as err:  # onnxruntime raises its own exception types for bad files
        raise ModelContractError(
            f"{what}: {p} is not a loadable ONNX model ({type(err).__name__}: {err}); expected "
            f"tensors: {expected}"
        ) from err
    fin = _tensor_infos(session.get_inputs())
    fout = _tensor_infos(session.get_outputs())
    report: list[str] = []
    for name, (cin, cout) in contracts.items():
        problems = contract_mismatches(fin, fout, cin, cout)
        if not problems:
            return OnnxModel(
                path=p,
                session=session,
                inputs={t.name: t for t in fin},
                outputs={t.name: t for t in fout},
                providers=list(session.get_providers()),
                contract=name,
            )
        report.append(f"[{name}] " + "; ".join(problems))
    raise ModelContractError(
        f"{what}: {_location(p, mdir)} does not have the expected tensors.\n"
        f"  found:    {describe_found(fin, fout)}\n"
        f"  expected: {expected}\n"
        f"  differences: {' | '.join(report)}"
    )


def load_session(
    path: str | Path,
    expected_inputs: Mapping[str, TensorSpec | tuple[str, tuple[Dim, ...]]],
    expected_outputs: Mapping[str, TensorSpec | tuple[str, tuple[Dim, ...]]],
    providers: str | Sequence[str] | None = None,
    *,
    what: str = "ONNX model",
    models_dir: str | Path | None = None,
    threads: int | None = None,
) -> OnnxModel:
    """Load one ONNX file and check it against one contract.

    `expected_inputs` / `expected_outputs` map a tensor name to a `TensorSpec` or a
    `(dtype, shape_pattern)` tuple, e.g. `{"image": ("float32", (1, 3, 1024, 1024))}`.
    See `load_session_any` for the errors raised.
    """
    cin = {k: _spec(v) for k, v in expected_inputs.items()}
    cout = {k: _spec(v) for k, v in expected_outputs.items()}
    return load_session_any(
        path,
        {"contract": (cin, cout)},
        what=what,
        models_dir=models_dir,
        providers=providers,
        threads=threads,
    )


def _spec(v: TensorSpec | tuple[str, tuple[Dim, ...]]) -> TensorSpec:
    if isinstance(v, TensorSpec):
        return v
    dtype, shape = v
    return TensorSpec(str(dtype), tuple(shape))


def find_model_file(
    models_dir: str | Path | None,
    candidates: Sequence[str],
    *,
    what: str,
    expected: str,
    subdir: str | None = None,
    explicit: str | Path | None = None,
) -> Path:
    """Locate a model file.

    Args:
        models_dir: directory to search (ignored when `explicit` is given).
        candidates: file names or glob patterns, in order of preference; the first pattern
            with matches wins and must match exactly one file.
        what: what the file is, for messages.
        expected: description of the expected tensors, for messages.
        subdir: also search `models_dir/subdir` (after `models_dir` itself).
        explicit: an explicit path; returned when it exists.
    Raises:
        ModelFileError: nothing found, or a pattern matches several files.
    """
    if explicit is not None:
        p = Path(explicit)
        if not p.is_file():
            raise ModelFileError(f"{what}: file not found: {p}. Expected tensors: {expected}")
        return p
    if models_dir is None:
        raise ModelFileError(
            f"{what}: no models directory and no explicit path given; put one of "
            f"{list(candidates)} in a models directory and pass models_dir=. Expected tensors: "
            f"{expected}"
        )
    root = Path(models_dir)
    dirs = [root] + ([root / subdir] if subdir else [])
    for pattern in candidates:
        for d in dirs:
            hits = sorted(p for p in d.glob(pattern) if p.is_file()) if d.is_dir() else []
            if len(hits) == 1:
                return hits[0]
            if len(hits) > 1:
                raise ModelFileError(
                    f"{what}: several files in {d} match {pattern!r}: "
                    f"{[h.name for h in hits]}; pass the path explicitly"
                )
    searched = ", ".join(str(d) for d in dirs)
    state = "" if root.is_dir() else " (the directory does not exist)"
    raise ModelFileError(
        f"{what}: no file named {' or '.join(repr(c) for c in candidates)} in models directory "
        f"{searched}{state}. Expected tensors: {expected}"
    )


__all__ = [
    "CPU",
    "CUDA",
    "Contract",
    "Dim",
    "ModelContractError",
    "ModelError",
    "ModelFileError",
    "OnnxModel",
    "OnnxRuntimeUnavailableError",
    "RuntimeOptions",
    "TensorInfo",
    "TensorSpec",
    "contract_mismatches",
    "describe_contract",
    "describe_contracts",
    "describe_found",
    "file_fingerprint",
    "file_sha256",
    "find_model_file",
    "import_onnxruntime",
    "load_session",
    "load_session_any",
    "resolve_providers",
]
