"""API key entries: `<scopes>:<key>` parsed into SHA-256 digests with scopes (the format is
described in `services.common.auth`). No settings or FastAPI here: `services.common.settings`
validates the configured keys with it at startup and `services.common.auth` checks requests
against them."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

SCOPES = ("estimate", "admin")
MIN_KEY_CHARS = 16


@dataclass(frozen=True)
class ApiKey:
    """A configured key: its SHA-256 digest (the key itself is not kept) and scopes."""

    digest: bytes
    scopes: frozenset[str]
    label: str  # "key #2 of TOOLSIGHT_API_KEYS_FILE", for logs


def key_digest(key: str) -> bytes:
    return hashlib.sha256(key.encode("utf-8")).digest()


def parse_api_keys(text: str, source: str) -> list[ApiKey]:
    """Entries `<scopes>:<key>` separated by commas or newlines (`#` starts a comment line).

    Raises:
        ValueError: an entry without scopes, with an unknown scope or with a short key (the
            message names the entry's number and source, never the key).
    """
    out = []
    entries = [
        e.strip()
        for line in text.splitlines()
        if not line.strip().startswith("#")
        for e in line.split(",")
    ]
    for n, entry in enumerate((e for e in entries if e), start=1):
        scopes_s, sep, key = entry.partition(":")
        scopes = frozenset(s.strip() for s in scopes_s.split("+") if s.strip())
        where = f"{source}: entry #{n}"
        if not sep or not scopes:
            raise ValueError(f"{where} must be <scopes>:<key>, scopes {'/'.join(SCOPES)}")
        unknown = sorted(scopes - set(SCOPES))
        if unknown:
            raise ValueError(f"{where} has unknown scopes {unknown}; known: {list(SCOPES)}")
        key = key.strip()
        if len(key) < MIN_KEY_CHARS:
            raise ValueError(f"{where}: the key must have at least {MIN_KEY_CHARS} characters")
        out.append(ApiKey(key_digest(key), scopes, f"key #{n} of {source}"))
    return out


def read_api_keys(keys: str, keys_file: Path | None) -> list[ApiKey]:
    """Every key of `keys` (`TOOLSIGHT_API_KEYS`) and of the file `keys_file`
    (`TOOLSIGHT_API_KEYS_FILE`, None = none).

    Raises:
        ValueError: a malformed entry (`parse_api_keys`), or the file cannot be read.
    """
    out = parse_api_keys(keys, "TOOLSIGHT_API_KEYS")
    if keys_file is not None:
        try:
            text = keys_file.read_text()
        except OSError as e:
            raise ValueError(f"TOOLSIGHT_API_KEYS_FILE: cannot read it: {e.strerror}") from None
        out += parse_api_keys(text, "TOOLSIGHT_API_KEYS_FILE")
    return out
