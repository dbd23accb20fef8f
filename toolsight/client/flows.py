"""Each client method written once, for both transports (sans-I/O): a flow is a generator that
yields the `Call`s to send (and gets back each one's final answer, after the bounded retries)
and the `Pause`s to sleep, and returns the method's value. `Client` runs a flow blocking,
`AsyncClient` awaits it (`blocking`, `awaitable` make their methods of it); the requests
themselves and the reading of their answers are `toolsight.client.calls`."""

from __future__ import annotations

import functools
import inspect
import time
from collections.abc import Callable, Coroutine, Generator, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Concatenate, Generic, ParamSpec, Protocol, TypeVar

import httpx
import numpy as np

from toolsight.client.calls import (
    Call,
    FrameSetOptions,
    JobWait,
    ReadyWait,
    RegisterOptions,
    accepted_job,
    cancel_job_call,
    check,
    delete_instrument_call,
    estimate_call,
    estimate_request,
    instrument_call,
    instruments_call,
    job_call,
    new_idempotency_key,
    next_page_call,
    overlay_call,
    png_content,
    raw_answer,
    register_call,
    registered_id,
)
from toolsight.client.encoding import FilePart
from toolsight.client.results import EstimateResult, Instrument, Job, RawAnswer
from toolsight.client.retry import Attempts, RetryPolicy

if TYPE_CHECKING:  # typing.Unpack is Python >= 3.11; only the type checker needs it
    from typing_extensions import Unpack

T = TypeVar("T")
P = ParamSpec("P")


@dataclass(frozen=True)
class Pause:
    """A wait of the flow (polling, or before a retry), s."""

    seconds: float


#: A client method's steps: a yielded `Call` is answered with its `httpx.Response`, a `Pause`
#: with None; the generator's return value is the method's.
Flow = Generator[Call | Pause, Any, T]


# -- the methods ----------------------------------------------------------------------------


def send(call: Call) -> Flow[httpx.Response]:
    """One call with the bounded retries; the last answer (any status)."""
    resp: httpx.Response = yield call
    return resp


def _json(call: Call) -> Flow[Any]:
    """The JSON of `call`'s success answer; `ApiError` for an error status."""
    return check((yield call), call.what)


def register(
    mesh_path: str | Path, name: str, units: str, **options: Unpack[RegisterOptions]
) -> Flow[Instrument]:
    """Register a mesh (OBJ/PLY/STL/GLB/GLTF or a zip) in `units` (mm, cm, m); its
    templates render in the background (`wait_ready`). `options` (`RegisterOptions`):
    `obj_id`, `center` (move the origin to the bounding-box centre; false keeps the CAD
    frame, so poses refer to its origin), `symmetries_discrete` ((4, 4) transforms, mm),
    `symmetries_continuous` (`{axis, offset}`), `mesh_file`, `check_extents`."""
    accepted = yield from _json(register_call(mesh_path, name, units, **options))
    return (yield from instrument(registered_id(accepted)))


def instrument(instrument_id: str) -> Flow[Instrument]:
    """`GET /v1/instruments/{instrument_id}`."""
    return Instrument.from_json((yield from _json(instrument_call(instrument_id))))


def instruments(page_size: int = 100) -> Flow[list[Instrument]]:
    """Every registered instrument (all pages of `GET /v1/instruments`), by obj_id."""
    out: list[Instrument] = []
    call: Call | None = instruments_call(page_size)
    while call is not None:
        resp = yield call
        out += [Instrument.from_json(d) for d in check(resp, call.what)]
        call = next_page_call(resp)
    return out


def delete_instrument(instrument_id: str) -> Flow[None]:
    """`DELETE /v1/instruments/{instrument_id}`."""
    yield from _json(delete_instrument_call(instrument_id))


def wait_ready(
    ids: str | Instrument | Iterable[str | Instrument],
    timeout_s: float = 600.0,
    poll_s: float = 0.5,
) -> Flow[list[Instrument]]:
    """Poll until every instrument is `ready` (in the order given);
    `InstrumentFailedError` when one failed, TimeoutError naming those still pending."""
    wait = ReadyWait(ids, timeout_s)
    while True:
        for iid in wait.pending():
            wait.record(iid, (yield from instrument(iid)))
        if (ready := wait.finished()) is not None:
            return ready
        yield Pause(poll_s)


def estimate(
    images: Mapping[int, np.ndarray],
    *,
    timeout_s: float | None = None,
    idempotency_key: str | None = None,
    **frame_set: Unpack[FrameSetOptions],
) -> Flow[EstimateResult]:
    """Poses of one synchronized frame set (`POST /v1/estimate`).

    `images`: cam_id -> (H, W, 3) uint8 RGB; `frame_set` (`FrameSetOptions`): `depths`
    (cam_id -> (H, W) uint16 in units of the camera's `depth_scale`, or float mm), the
    cameras as `cameras` (cam_id -> `Camera`) or a `rig` file (`toolsight rig import`),
    `instrument_ids`, `options` (the request's `EstimateOptions`: `refine`, `use_depth`,
    `backends`, ...), `timestamps_us`, `track_id` (tracking mode). A 504 (deadline
    passed) raises `ApiError` whose `detail['job_id']` can be given to `wait_job`.
    """
    request, parts = estimate_request(images, timeout_s=timeout_s, **frame_set)
    raw = yield from send_estimate(request, parts, idempotency_key=idempotency_key)
    return EstimateResult.from_json(raw.json)


def send_estimate(
    request: Mapping[str, Any], parts: Sequence[FilePart], *, idempotency_key: str | None = None
) -> Flow[RawAnswer]:
    """`POST /v1/estimate` of an `EstimateRequest` JSON and its encoded image parts."""
    call = estimate_call(request, parts, idempotency_key or new_idempotency_key(), sync=True)
    t0 = time.perf_counter()
    resp = yield call
    return raw_answer(resp, call.what, time.perf_counter() - t0)


def submit(
    images: Mapping[int, np.ndarray],
    *,
    deadline_s: float | None = None,
    idempotency_key: str | None = None,
    **frame_set: Unpack[FrameSetOptions],
) -> Flow[Job]:
    """Queue the same request as `estimate` (`POST /v1/jobs/estimate` -> 202); then
    `wait_job(job.job_id)`."""
    request, parts = estimate_request(images, deadline_s=deadline_s, **frame_set)
    return (yield from submit_parts(request, parts, idempotency_key=idempotency_key))


def submit_parts(
    request: Mapping[str, Any], parts: Sequence[FilePart], *, idempotency_key: str | None = None
) -> Flow[Job]:
    """`POST /v1/jobs/estimate` of an `EstimateRequest` JSON and its image parts."""
    call = estimate_call(request, parts, idempotency_key or new_idempotency_key(), sync=False)
    return accepted_job((yield from _json(call)))


def job(job_id: str) -> Flow[dict[str, Any]]:
    """`GET /v1/jobs/{job_id}` -> the `JobStatus` JSON."""
    out: dict[str, Any] = yield from _json(job_call(job_id))
    return out


def wait_job(job_id: str, timeout_s: float = 300.0, poll_s: float = 0.5) -> Flow[EstimateResult]:
    """Poll a job until `done` -> its result; `ApiError` (the job's `error_code`) when it
    ends failed / cancelled / expired, TimeoutError after `timeout_s`."""
    wait = JobWait(job_id, timeout_s)
    while (result := wait.outcome((yield from job(job_id)))) is None:
        yield Pause(poll_s)
    return result


def cancel_job(job_id: str) -> Flow[dict[str, Any]]:
    """`DELETE /v1/jobs/{job_id}` -> the cancelled job's `JobStatus` JSON."""
    out: dict[str, Any] = yield from _json(cancel_job_call(job_id))
    return out


def overlay_png(job_id: str, cam_id: int, coarse: bool = False) -> Flow[bytes]:
    """PNG bytes of one camera's overlay of a done job (`coarse`: with the coarse pose)."""
    call = overlay_call(job_id, cam_id, coarse)
    return png_content((yield call), call.what)


# -- running a flow -------------------------------------------------------------------------


def _retried(call: Call, policy: RetryPolicy) -> Flow[httpx.Response]:
    """`call` sent once per yield (a lost connection is thrown back in), repeated after a
    `Pause` while `policy` allows it; the last answer (any status)."""
    attempts = Attempts(policy, call.idempotent)
    while True:
        try:
            resp = yield call
        except httpx.TransportError as e:
            if (wait := attempts.after_error(e)) is None:
                raise
        else:
            if (wait := attempts.after_answer(resp)) is None:
                return resp
        yield Pause(wait)


def _with_retries(flow: Flow[T], policy: RetryPolicy) -> Flow[T]:
    """`flow` with each of its calls `_retried`: what a transport sends once per step."""
    answer: Any = None
    while True:
        try:
            step = flow.send(answer)
        except StopIteration as stop:
            value: T = stop.value
            return value
        answer = (yield step) if isinstance(step, Pause) else (yield from _retried(step, policy))


class Steps(Generic[T]):
    """A transport's view of a flow run with retries: `next()` is the next call to send
    once or pause to sleep, None when the flow ended (its value in `value`); each call's
    outcome is reported first, `answered` or `failed`."""

    def __init__(self, flow: Flow[T], policy: RetryPolicy) -> None:
        self._steps = _with_retries(flow, policy)
        self._answer: httpx.Response | None = None
        self._error: httpx.TransportError | None = None
        self.value: T

    def answered(self, resp: httpx.Response) -> None:
        self._answer = resp

    def failed(self, error: httpx.TransportError) -> None:
        self._error = error

    def next(self) -> Call | Pause | None:
        """The next step (errors of the flow, `ApiError` and the like, raise here)."""
        answer, error = self._answer, self._error
        self._answer = self._error = None
        try:
            return self._steps.send(answer) if error is None else self._steps.throw(error)
        except StopIteration as stop:
            self.value = stop.value
            return None


# -- the methods of the two clients ---------------------------------------------------------


class RunsFlows(Protocol):
    def _run(self, flow: Flow[T]) -> T: ...


class AwaitsFlows(Protocol):
    async def _run(self, flow: Flow[T]) -> T: ...


def blocking(flow: Callable[P, Flow[T]]) -> Callable[Concatenate[RunsFlows, P], T]:
    """The `Client` method of `flow`: runs it to its value."""

    def method(self: RunsFlows, /, *args: P.args, **kwargs: P.kwargs) -> T:
        return self._run(flow(*args, **kwargs))

    return _named_as(method, flow)


def awaitable(
    flow: Callable[P, Flow[T]],
) -> Callable[Concatenate[AwaitsFlows, P], Coroutine[Any, Any, T]]:
    """The `AsyncClient` method of `flow`: a coroutine of its value."""

    async def method(self: AwaitsFlows, /, *args: P.args, **kwargs: P.kwargs) -> T:
        return await self._run(flow(*args, **kwargs))

    return _named_as(method, flow)


M = TypeVar("M", bound=Callable[..., Any])


def _named_as(method: M, flow: Callable[..., Any]) -> M:
    """`method` with `flow`'s name, docstring and arguments after `self` (for `help`)."""
    functools.update_wrapper(method, flow)
    sig = inspect.signature(flow)
    me = inspect.Parameter("self", inspect.Parameter.POSITIONAL_ONLY)
    method.__signature__ = sig.replace(  # type: ignore[attr-defined]
        parameters=[me, *sig.parameters.values()], return_annotation=inspect.Signature.empty
    )
    return method
