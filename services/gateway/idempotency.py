"""The fingerprint that binds an idempotency key (`job_id` / `Idempotency-Key`) to its request:
a retry with the same key and the same request gets the same job; the same key with another
request is refused (409) instead of answering with the first job's result."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping

from services.gateway.schemas import EstimateRequest


def request_fingerprint(req: EstimateRequest, files: Mapping[str, bytes]) -> str:
    """sha256 over the request (its `job_id` and synchronous `timeout_s` left out: they do not
    change the job) and every image part (name and content), hex."""
    h = hashlib.sha256()
    h.update(req.model_dump_json(exclude={"job_id", "timeout_s"}).encode())
    for name in sorted(files):
        h.update(b"\0part\0" + name.encode("utf-8", "surrogatepass") + b"\0")
        h.update(hashlib.sha256(files[name]).digest())
    return h.hexdigest()
