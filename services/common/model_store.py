"""The model store: a directory (volume) that is the source of truth for instruments.

    <root>/instruments/<instrument_id>/meta.json   name, units, obj_id, symmetries, status,
                                                    progress, error, models_info, mesh_hash ...
    <root>/instruments/<instrument_id>/mesh/...     the uploaded mesh (a zip is extracted here)
    <root>/templates/                               `toolsight` TemplateCache (shared by content)

Instrument ids are generated here (`ins_` + 16 hex digits) and checked on every lookup, so no
id can name a path outside the store. Writes of meta.json are atomic (temp file + rename) and
read-modify-writes hold an exclusive `flock` on `<root>/.lock` (several processes share it).
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import os
import re
import shutil
import tempfile
import time
import uuid
import warnings
import zipfile
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path, PurePosixPath
from threading import Lock
from typing import Any

from toolsight.detection.templates import atomic_write_bytes
from toolsight.instruments import SUPPORTED_EXTENSIONS, Instrument, load_instrument

INSTRUMENT_ID = re.compile(r"^ins_[0-9a-f]{16}$")
META_VERSION = 1
STATUSES = ("pending", "rendering", "ready", "failed")
UPLOAD_EXTENSIONS = (*SUPPORTED_EXTENSIONS, ".zip")


class ModelStoreError(ValueError):
    """Bad registration input; `field` names the offending field, `status` the HTTP status
    (413 too large, 409 obj_id taken, 422 otherwise)."""

    def __init__(self, field: str, message: str, status: int = 422) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.status = status


class UnknownInstrumentError(LookupError):
    """No instrument with that id."""


#: largest obj_id: BOP names model files `obj_<obj_id:06d>`.
MAX_OBJ_ID = 999_999


def check_store_id(
    value: str, pattern: re.Pattern[str], error: type[LookupError], what: str
) -> str:
    """`value` if it is a string matching `pattern`, else `error` ("<what> id ... is
    malformed", the value cut to 40 characters)."""
    if not isinstance(value, str) or not pattern.match(value):
        text = str(value)
        shown = text[:40] + "..." if len(text) > 40 else text
        raise error(f"{what} id {shown!r} is malformed")
    return value


def check_instrument_id(instrument_id: str) -> str:
    return check_store_id(instrument_id, INSTRUMENT_ID, UnknownInstrumentError, "instrument")


def atomic_write_json(path: Path, data: dict[str, Any]) -> None:
    """Write `data` to `path` as JSON atomically (a temporary file, fsync, rename)."""
    atomic_write_bytes(path, json.dumps(data, indent=1, sort_keys=True).encode())


def read_json_records(
    directory: Path, names: re.Pattern[str], filename: str
) -> list[dict[str, Any]]:
    """The JSON file `filename` of every subdirectory of `directory` whose name matches `names`,
    by directory name; unreadable or partial files are skipped."""
    out = []
    for d in sorted(directory.iterdir()):
        if not names.match(d.name) or not (d / filename).is_file():
            continue
        with contextlib.suppress(OSError, json.JSONDecodeError):
            out.append(json.loads((d / filename).read_text()))
    return out


def _safe_member(name: str) -> PurePosixPath | None:
    p = PurePosixPath(name.replace("\\", "/"))
    if p.is_absolute() or any(part in ("..", "") for part in p.parts) or ":" in name:
        return None
    return p


def _checked_upload(filename: str, data: bytes, max_bytes: int) -> tuple[str, str]:
    """(the upload's base name, its lower-case extension), or `ModelStoreError`: an unsupported
    extension, an empty or an oversized (413) upload."""
    base = PurePosixPath(filename.replace("\\", "/")).name if filename else ""
    ext = Path(base).suffix.lower()
    if ext not in UPLOAD_EXTENSIONS:
        raise ModelStoreError(
            "mesh", f"unsupported file {base!r}; supported: {', '.join(UPLOAD_EXTENSIONS)}"
        )
    if not data:
        raise ModelStoreError("mesh", "the uploaded file is empty")
    if len(data) > max_bytes:
        raise ModelStoreError("mesh", f"file is over {max_bytes} bytes (the limit)", status=413)
    return base, ext


def _free_obj_id(taken: set[int], obj_id: int | None) -> int:
    """`obj_id` if it is free and in range, else `ModelStoreError`; None: the next one after the
    highest taken (the lowest free one past MAX_OBJ_ID)."""
    if obj_id is None:
        obj_id = max(taken, default=0) + 1
        if obj_id > MAX_OBJ_ID:  # BOP file names hold 6 digits
            obj_id = next((k for k in range(1, MAX_OBJ_ID + 1) if k not in taken), None)
            if obj_id is None:
                raise ModelStoreError("obj_id", f"no free obj_id <= {MAX_OBJ_ID}")
    elif obj_id in taken:
        raise ModelStoreError("obj_id", f"obj_id {obj_id} is already registered")
    elif not 1 <= obj_id <= MAX_OBJ_ID:
        raise ModelStoreError("obj_id", f"obj_id must be 1..{MAX_OBJ_ID}")
    return obj_id


class ModelStore:
    """Instruments and templates under `root`."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self.instruments_dir = self.root / "instruments"
        self.templates_dir = self.root / "templates"
        self.instruments_dir.mkdir(parents=True, exist_ok=True)
        self.templates_dir.mkdir(parents=True, exist_ok=True)
        self._loaded: dict[str, tuple[str, Instrument]] = {}
        self._mem_lock = Lock()

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        """Exclusive inter-process lock of the store's metadata."""
        with open(self.root / ".lock", "a+") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def instrument_dir(self, instrument_id: str) -> Path:
        return self.instruments_dir / check_instrument_id(instrument_id)

    # --- metadata --------------------------------------------------------------------------

    def list_all(self) -> list[dict[str, Any]]:
        """Every instrument's metadata, by obj_id."""
        metas = read_json_records(self.instruments_dir, INSTRUMENT_ID, "meta.json")
        return sorted(metas, key=lambda m: int(m["obj_id"]))

    def get(self, instrument_id: str) -> dict[str, Any]:
        path = self.instrument_dir(instrument_id) / "meta.json"
        try:
            return dict(json.loads(path.read_text()))
        except FileNotFoundError:
            raise UnknownInstrumentError(f"no instrument {instrument_id}") from None

    def update(self, instrument_id: str, **fields: Any) -> dict[str, Any]:
        """Set fields of an instrument's metadata (atomically, under the store lock)."""
        with self.locked():
            meta = self.get(instrument_id)
            meta.update(fields)
            meta["updated_at"] = time.time()
            atomic_write_json(self.instrument_dir(instrument_id) / "meta.json", meta)
            return meta

    def ready(self) -> list[dict[str, Any]]:
        return [m for m in self.list_all() if m.get("status") == "ready"]

    # --- registration ----------------------------------------------------------------------

    def create(
        self,
        *,
        filename: str,
        data: bytes,
        name: str,
        units: str,
        obj_id: int | None = None,
        center: bool = True,
        symmetries_discrete: list[list[float]] | None = None,
        symmetries_continuous: list[dict[str, list[float]]] | None = None,
        mesh_file: str | None = None,
        max_bytes: int = 200 * 1024 * 1024,
        max_zip_ratio: float = 200.0,
        validate: Callable[[Path], None] | None = None,
    ) -> dict[str, Any]:
        """Store an uploaded mesh (or zip) + metadata as a new `pending` instrument.

        validate: called with the stored mesh file before the instrument becomes visible
            (raise `ModelStoreError` to refuse it; nothing is left behind).

        Raises:
            ModelStoreError: bad file name/extension, empty or oversized upload (413), unsafe,
                bomb-like or mesh-less zip, refused by `validate`, obj_id taken (409).
        """
        base, ext = _checked_upload(filename, data, max_bytes)
        instrument_id = "ins_" + uuid.uuid4().hex[:16]
        final = self.instruments_dir / instrument_id
        tmp = Path(tempfile.mkdtemp(dir=self.instruments_dir, prefix=".new-"))
        try:
            mesh_dir = tmp / "mesh"
            mesh_dir.mkdir()
            if ext == ".zip":
                rel = self._extract_zip(data, mesh_dir, mesh_file, max_bytes, max_zip_ratio)
            else:
                safe = re.sub(r"[^A-Za-z0-9_.\-]", "_", base).lstrip(".") or f"mesh{ext}"
                (mesh_dir / safe).write_bytes(data)
                rel = safe
            if validate is not None:
                validate(mesh_dir / rel)
            with self.locked():
                obj_id = _free_obj_id({int(m["obj_id"]) for m in self.list_all()}, obj_id)
                now = time.time()
                meta = {
                    "version": META_VERSION,
                    "id": instrument_id,
                    "name": name,
                    "units": units,
                    "obj_id": int(obj_id),
                    "center": bool(center),
                    "symmetries_discrete": symmetries_discrete or [],
                    "symmetries_continuous": symmetries_continuous or [],
                    "mesh_file": rel,
                    "status": "pending",
                    "progress": 0.0,
                    "error": None,
                    "warnings": [],
                    "models_info": None,
                    "mesh_hash": None,
                    "source_offset_mm": None,
                    "created_at": now,
                    "updated_at": now,
                }
                atomic_write_json(tmp / "meta.json", meta)
                os.replace(tmp, final)
            return meta
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    @staticmethod
    def _extract_zip(
        data: bytes, out: Path, mesh_file: str | None, max_bytes: int, max_ratio: float
    ) -> str:
        """Check every member (safe relative path, no link, no bomb-like compression ratio,
        total size) before writing anything, then extract with the sizes enforced."""
        try:
            zf = zipfile.ZipFile(io.BytesIO(data))
        except zipfile.BadZipFile:
            raise ModelStoreError("mesh", "the .zip file is not a valid zip archive") from None
        with zf:
            infos = [i for i in zf.infolist() if not i.is_dir()]
            if sum(i.file_size for i in infos) > max_bytes:
                raise ModelStoreError("mesh", f"the zip unpacks to more than {max_bytes} bytes")
            members = []
            for info in infos:
                p = _safe_member(info.filename)
                if p is None or (info.external_attr >> 16) & 0o170000 == 0o120000:
                    raise ModelStoreError("mesh", f"unsafe path in zip: {info.filename!r}")
                ratio = info.file_size / max(info.compress_size, 1)
                if info.file_size > 1 << 20 and ratio > max_ratio:
                    raise ModelStoreError(
                        "mesh",
                        f"zip member {info.filename!r} expands {ratio:.0f}x (limit "
                        f"{max_ratio:g}x): refused as a zip bomb",
                    )
                members.append((info, p))
            meshes = []
            total = 0
            for info, p in members:
                dest = out.joinpath(*p.parts)
                dest.parent.mkdir(parents=True, exist_ok=True)
                written = 0
                try:
                    with zf.open(info) as src, open(dest, "wb") as dst:
                        while chunk := src.read(1 << 20):
                            written += len(chunk)
                            total += len(chunk)
                            if written > info.file_size or total > max_bytes:  # lying header
                                raise ModelStoreError(
                                    "mesh", f"zip member {info.filename!r} is larger than declared"
                                )
                            dst.write(chunk)
                except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError) as e:
                    raise ModelStoreError(
                        "mesh", f"zip member {info.filename!r} is corrupt: {e}"
                    ) from None
                if p.suffix.lower() in SUPPORTED_EXTENSIONS and "__MACOSX" not in p.parts:
                    meshes.append(str(p))
        if mesh_file is not None:
            if mesh_file not in meshes:
                raise ModelStoreError(
                    "mesh_file", f"{mesh_file!r} is not a mesh in the zip; it has {meshes}"
                )
            return mesh_file
        if len(meshes) != 1:
            raise ModelStoreError(
                "mesh",
                f"the zip must hold exactly one mesh ({', '.join(SUPPORTED_EXTENSIONS)}) or "
                f"name one with metadata.mesh_file; it has {meshes or 'none'}",
            )
        return meshes[0]

    def delete(self, instrument_id: str) -> None:
        """Remove an instrument (its template cache entries are shared by content and kept)."""
        d = self.instrument_dir(instrument_id)
        with self.locked():
            if not (d / "meta.json").is_file():
                raise UnknownInstrumentError(f"no instrument {instrument_id}")
            trash = self.instruments_dir / f".del-{instrument_id}-{uuid.uuid4().hex[:6]}"
            os.replace(d, trash)
        shutil.rmtree(trash, ignore_errors=True)
        with self._mem_lock:
            self._loaded.pop(instrument_id, None)

    # --- loading ---------------------------------------------------------------------------

    def load(self, meta: dict[str, Any]) -> tuple[Instrument, list[str]]:
        """Load the instrument of `meta` from its mesh file (no caching), with the warnings
        the loader raised (e.g. implausible size for the given units)."""
        d = self.instrument_dir(str(meta["id"]))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ins = load_instrument(
                d / "mesh" / str(meta["mesh_file"]),
                units=str(meta["units"]),
                obj_id=int(meta["obj_id"]),
                name=str(meta["name"]),
                symmetries_discrete=meta.get("symmetries_discrete") or (),
                symmetries_continuous=meta.get("symmetries_continuous") or (),
                center=bool(meta.get("center", True)),
            )
        return ins, [str(w.message) for w in caught]

    def instrument(self, meta: dict[str, Any]) -> Instrument:
        """The instrument of `meta`, loaded once per process (keyed by id + creation time)."""
        iid = str(meta["id"])
        stamp = f"{meta['created_at']}"
        with self._mem_lock:
            hit = self._loaded.get(iid)
            if hit is not None and hit[0] == stamp:
                return hit[1]
        ins, _ = self.load(meta)
        with self._mem_lock:
            self._loaded[iid] = (stamp, ins)
        return ins
