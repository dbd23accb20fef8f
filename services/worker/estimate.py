"""Pipeline worker: `python -m services.worker` consumes estimate jobs from the Redis stream
(consumer group `pipeline`) and runs them through the stage services.

Order of calls = the in-process path (`Detector.detect` then `PosePipeline.estimate`):
`detect_view` per view (proposals, in parallel), `associate_views` (association),
`select_instances`, then per selected instance `coarse_instance` (coarse_pose) followed by
`refine_instance` (refinement), instances in parallel, then one `verify_answers` of all the
final poses (refinement `/v1/verify`, as `toolsight.estimator.Estimator.estimate`): the
verified status and confidence of each pose, the rendered masks of the `ok` ones, and one
answer per requested instrument (`toolsight.pose.acceptance.answers`). The result is stored,
then the stream entry is acked (at-least-once; a redelivered job whose result is stored is
only acked).
"""

from __future__ import annotations

import contextvars
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

import httpx
import numpy as np
import redis

from services.common.app import redis_client
from services.common.auth import check_internal_auth, internal_headers
from services.common.backends import pipeline_config
from services.common.codec import (
    InstancePayload,
    coarse_from_payload,
    decode_array,
    decode_mask,
    encode_array,
    instance_from_payload,
    pose_from_payload,
    pose_to_payload,
)
from services.common.http import StageClient, StageError
from services.common.logs import configure_logging, job_id_var
from services.common.metrics import ServiceMetrics
from services.common.provenance import provenance
from services.common.queue import Delivery, JobQueue, consumer_name, run_until_signalled
from services.common.settings import Settings
from services.common.stage_api import (
    AssociateRequest,
    AssociateResponse,
    CoarseRequest,
    CoarseResponse,
    GateRequest,
    GateResponse,
    PoseOptions,
    ProposeRequest,
    ProposeResponse,
    RefineRequest,
    RefineResponse,
    TrackRequest,
    TrackResponse,
    VerifyRequest,
    VerifyResponse,
    ViewMasklets,
)
from services.common.tracks import (
    CamMask,
    TrackStart,
    TrackStateRecord,
    TrackStore,
    TrackUpdatePayload,
    state_matches,
)
from services.gateway import ESTIMATE_GROUP, ESTIMATE_STREAM
from services.gateway.schemas import (
    RLE,
    EstimateResult,
    InstanceResult,
    InstanceView,
    InstrumentAnswer,
    LeftOutInstrument,
    LostInstrument,
    TrackingInfo,
    pose_model,
)
from services.rig_worker import rig_update
from toolsight.detection.types import Instance3D, Masklet
from toolsight.pose.acceptance import answers as acceptance_answers
from toolsight.pose.pipeline import select_instances
from toolsight.pose.types import PoseResult

T = TypeVar("T")


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(float(x)) else None


def _matrix(T: Any) -> list[list[float]] | None:
    """A (4, 4) transform as nested lists; None when absent or not finite."""
    p = pose_model(T) if T is not None else None
    return p.matrix if p is not None else None


class JobAborted(RuntimeError):
    """The job was cancelled or passed its deadline; `reason` is `cancelled` or `expired`."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class EstimateRunner:
    """Runs one estimate job request (as built by the gateway) through the stages."""

    def __init__(
        self,
        settings: Settings,
        client: httpx.Client,
        max_parallel: int = 16,
        track_store: TrackStore | None = None,
    ) -> None:
        """`track_store`: where tracking state lives (default: the settings' Redis, on first
        use)."""
        self.settings = settings
        kw: dict[str, Any] = {
            "headers": internal_headers(settings),
            "retry_s": settings.stage_retry_s,
        }
        self.proposals = StageClient("proposals", settings.urls("proposals"), client, **kw)
        self.association = StageClient("association", settings.urls("association"), client, **kw)
        self.coarse = StageClient("coarse_pose", settings.urls("coarse_pose"), client, **kw)
        self.refinement = StageClient("refinement", settings.urls("refinement"), client, **kw)
        self.pool = ThreadPoolExecutor(max_workers=max_parallel, thread_name_prefix="stage-call")
        self.track_store = track_store

    def _submit(self, fn: Callable[..., T], *args: Any) -> Future[T]:
        """Run on the call pool with the caller's context (the job id in the logs)."""
        return self.pool.submit(contextvars.copy_context().run, fn, *args)

    def run(
        self,
        job_id: str,
        req: dict[str, Any],
        live: Callable[[], str | None] | None = None,
    ) -> EstimateResult:
        """The job's result. `live()` (None = go on, else why not) is asked before every
        stage; every stage call is capped by the job's deadline.

        With a `track_id` (tracking mode): the stored tracks (when they belong to the same
        instruments and cameras) are updated by `/v1/track`; the full path (detection of all
        instruments, then coarse + refinement) runs only for the instruments the tracker lost
        or does not track; their accepted poses (re)start tracks; the new state is stored.

        Raises:
            JobAborted: cancelled or expired. StageError: a stage failed (its status).
        """
        t_start = time.perf_counter()
        deadline = float(req.get("deadline") or 0.0)

        def left() -> float | None:
            """Seconds to the deadline (None: none); JobAborted when cancelled or past it."""
            reason = live() if live is not None else None
            if reason is None and deadline and time.time() >= deadline:
                reason = "expired"
            if reason is not None:
                raise JobAborted(reason)
            return deadline - time.time() if deadline else None

        queue_wait_s = max(0.0, time.time() - float(req.get("submitted_at", time.time())))
        fs = str(req["frameset_key"])
        ids = [str(i) for i in req["instrument_ids"]]
        opts = req["options"]
        cam_ids = [int(c) for c in req["cam_ids"]]
        timings: dict[str, float] = {}
        pose_opts = PoseOptions(
            refine=opts["refine"],
            use_depth=opts["use_depth"],
            coarse_backend=opts["coarse_backend"],
            max_instances_per_class=opts["max_instances_per_class"],
            min_instance_score=opts["min_instance_score"],
        )
        by_obj = {int(o): (i, n) for i, o, n in zip(ids, req["obj_ids"], req["names"], strict=True)}
        track_id = req.get("track_id")

        # tracking mode: update the stored tracks first
        state: TrackStateRecord | None = None
        state_kind, state_msg = "started", ""
        tracked: list[TrackUpdatePayload] = []
        lost_updates: dict[int, TrackUpdatePayload] = {}
        track_resp: TrackResponse | None = None
        full_objs: set[int] | None = None  # None: every instrument
        if track_id is not None:
            t0 = time.perf_counter()
            state = self._tracks().get(str(track_id))
            timings["track_state"] = time.perf_counter() - t0
            sizes = req.get("cam_sizes") or []
            why = None if state is None else state_matches(state, ids, cam_ids, sizes)
            if state is not None and why is not None:
                state_kind, state_msg, state = "restarted", why, None
            full_objs = set(by_obj)
            if state is not None and state.tracks:
                state_kind = "continued"
                t0 = time.perf_counter()
                track_resp = self._post_track(
                    TrackRequest(
                        job_id=job_id,
                        frameset_key=fs,
                        instrument_ids=ids,
                        tracks=state.tracks,
                        update=True,
                        use_depth=pose_opts.use_depth,
                    ),
                    left,
                )
                timings["track"] = time.perf_counter() - t0
                timings["track_compute"] = track_resp.seconds
                tracked = [u for u in track_resp.updates if u.path == "tracked"]
                lost_updates = {u.obj_id: u for u in track_resp.updates if u.path != "tracked"}
                full_objs -= {u.obj_id for u in tracked}
            elif state is not None:
                state_kind = "continued"

        proposed: list[ProposeResponse] = []
        assoc: AssociateResponse | None = None
        instances: list[Instance3D] = []
        payload_of: dict[int, InstancePayload] = {}
        selected: list[Instance3D] = []
        posed: list[tuple[CoarseResponse, RefineResponse]] = []
        verified: VerifyResponse | None = None
        if full_objs is None or full_objs:
            t_full = time.perf_counter()
            # detection looks for every instrument even when only some are lost: with fewer
            # classes a tracked instrument's masklets could be taken for a lost one
            proposed, assoc = self._detect(job_id, fs, ids, opts, cam_ids, left, timings)
            instances = [instance_from_payload(p) for p in assoc.instances]
            payload_of = {id(i): p for i, p in zip(instances, assoc.instances, strict=True)}
            selected = select_instances(instances, pipeline_config(pose_opts))
            if full_objs is not None:
                selected = [i for i in selected if i.obj_id in full_objs]
            posed = self._pose(
                job_id, fs, ids, cam_ids, pose_opts, selected, payload_of, left, timings
            )
            if selected:
                verified = self._verify(
                    job_id, fs, ids, pose_opts, selected, payload_of, posed, left, timings
                )
            if track_id is not None:
                timings["full_path"] = time.perf_counter() - t_full

        results: list[InstanceResult] = []
        for k, (inst, (c, r)) in enumerate(zip(selected, posed, strict=True)):
            assert verified is not None
            res = _full_result(k, inst, payload_of[id(inst)], c, r, verified, by_obj, cam_ids)
            if inst.obj_id in lost_updates:  # why the tracker let go of it
                res.diagnostics["tracker_lost"] = lost_updates[inst.obj_id].message
            results.append(res)
        tracked_results: dict[int, InstanceResult] = {}
        tracking: TrackingInfo | None = None
        if track_id is not None:
            assert track_resp is not None or not tracked
            replica = track_resp.replica if track_resp is not None else ""
            for u in tracked:
                results.append(_tracked_result(len(results), u, by_obj, cam_ids, replica))
                tracked_results[u.obj_id] = results[-1]
            tracking = self._finish_tracking(
                str(track_id),
                job_id,
                fs,
                ids,
                cam_ids,
                req,
                pose_opts,
                state,
                state_kind,
                state_msg,
                track_resp,
                lost_updates,
                selected,
                payload_of,
                results,
                by_obj,
                left,
                timings,
            )
        obj_of = {i: int(o) for i, o in zip(ids, req["obj_ids"], strict=True)}
        answers = _answers(
            [obj_of[i] for i in req.get("requested_ids") or ids],
            [pose_from_payload(p) for p in verified.poses] if verified is not None else [],
            by_obj,
            tracked_results,
        )
        calibration = None
        if req.get("rig_id"):  # the rig's corrections learn from this frame set
            calibration = rig_update(
                self.refinement,
                self.settings.model_store,
                job_id,
                fs,
                ids,
                pose_opts,
                req,
                selected,
                payload_of,
                verified,
                left,
                timings,
            )
        timings["total"] = time.perf_counter() - t_start
        return EstimateResult(
            job_id=job_id,
            instances=results,
            answers=answers,
            left_out=[LeftOutInstrument.model_validate(x) for x in req.get("left_out") or []],
            timings_s=timings,
            diagnostics={
                "cam_ids": cam_ids,
                "masklets_per_view": {str(p.cam_id): len(p.masklets) for p in proposed},
                "instances_found": len(instances),
                "instances_posed": len(selected),
                "proposals_served_by": {str(p.cam_id): p.replica for p in proposed},
                "association_served_by": assoc.replica if assoc is not None else None,
                "queue_wait_s": queue_wait_s,
            },
            provenance=provenance(self.settings, req, pose_opts),
            tracking=tracking,
            calibration=calibration,
        )

    def _post_track(self, req: TrackRequest, left: Callable[[], float | None]) -> TrackResponse:
        """`POST /v1/track` on the refinement stage within the job's deadline."""
        return self.refinement.post("/v1/track", req, TrackResponse, req.job_id, left())

    def _tracks(self) -> TrackStore:
        if self.track_store is None:
            s = self.settings
            self.track_store = TrackStore(redis_client(s), s.namespace, s.track_ttl_s)
        return self.track_store

    def _detect(
        self,
        job_id: str,
        fs: str,
        ids: list[str],
        opts: dict[str, Any],
        cam_ids: list[int],
        left: Callable[[], float | None],
        timings: dict[str, float],
    ) -> tuple[list[ProposeResponse], AssociateResponse]:
        """Proposals per view (in parallel), then association."""
        t0 = time.perf_counter()
        budget = left()
        futs = [
            self._submit(
                self.proposals.post,
                "/v1/propose",
                ProposeRequest(
                    job_id=job_id,
                    frameset_key=fs,
                    instrument_ids=ids,
                    cam_id=c,
                    proposer=opts["proposer"],
                    descriptor=opts["descriptor"],
                    use_depth=opts["use_depth"],
                ),
                ProposeResponse,
                job_id,
                budget,
            )
            for c in cam_ids
        ]
        proposed = [f.result() for f in futs]
        timings["proposals"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        budget = left()
        assoc = self.association.post(
            "/v1/associate",
            AssociateRequest(
                job_id=job_id,
                frameset_key=fs,
                instrument_ids=ids,
                descriptor=opts["descriptor"],
                use_depth=opts["use_depth"],
                views=[ViewMasklets(cam_id=p.cam_id, masklets=p.masklets) for p in proposed],
            ),
            AssociateResponse,
            job_id,
            budget,
        )
        timings["association"] = time.perf_counter() - t0
        timings["proposals_compute"] = sum(p.seconds for p in proposed)
        timings["association_compute"] = assoc.seconds
        return proposed, assoc

    def _pose(
        self,
        job_id: str,
        fs: str,
        ids: list[str],
        cam_ids: list[int],
        pose_opts: PoseOptions,
        selected: list[Instance3D],
        payload_of: dict[int, InstancePayload],
        left: Callable[[], float | None],
        timings: dict[str, float],
    ) -> list[tuple[CoarseResponse, RefineResponse]]:
        """Coarse pose per selected instance (in parallel), the coarse gate (`/v1/gate`, as
        `Estimator.estimate`), then refinement of the instances that pass (in parallel); a
        gated instance gets `toolsight.estimator.gated_pose` (rejected, not refined)."""
        from toolsight.estimator import gated_pose

        def coarse_one(p: InstancePayload) -> CoarseResponse:
            return self.coarse.post(
                "/v1/coarse",
                CoarseRequest(
                    job_id=job_id,
                    frameset_key=fs,
                    instrument_ids=ids,
                    instance=p,
                    options=pose_opts,
                ),
                CoarseResponse,
                job_id,
                left(),
            )

        def refine_one(p: InstancePayload, c: CoarseResponse) -> RefineResponse:
            return self.refinement.post(
                "/v1/refine",
                RefineRequest(
                    job_id=job_id,
                    frameset_key=fs,
                    instrument_ids=ids,
                    instance=p,
                    coarse=c.coarse,
                    options=pose_opts,
                ),
                RefineResponse,
                job_id,
                left(),
            )

        t0 = time.perf_counter()
        left()
        payloads = [payload_of[id(i)] for i in selected]
        coarse = [f.result() for f in [self._submit(coarse_one, p) for p in payloads]]
        confidences, threshold = [1.0] * len(coarse), 0.0
        if coarse:
            t1 = time.perf_counter()
            gate = self.refinement.post(
                "/v1/gate",
                GateRequest(
                    job_id=job_id,
                    frameset_key=fs,
                    instrument_ids=ids,
                    instances=payloads,
                    coarse=[c.coarse for c in coarse],
                    options=pose_opts,
                ),
                GateResponse,
                job_id,
                left(),
            )
            if len(gate.confidences) != len(coarse):
                raise StageError(
                    "refinement",
                    502,
                    f"/v1/gate answered {len(gate.confidences)} confidences for "
                    f"{len(coarse)} instances",
                )
            confidences, threshold = gate.confidences, gate.gate
            timings["gate"] = time.perf_counter() - t1
            timings["gate_compute"] = gate.seconds
        futs = {
            k: self._submit(refine_one, payloads[k], coarse[k])
            for k in range(len(coarse))
            if confidences[k] >= threshold
        }
        posed = []
        for k, c in enumerate(coarse):
            if k in futs:
                posed.append((c, futs[k].result()))
                continue
            pose = gated_pose(cam_ids, coarse_from_payload(c.coarse), confidences[k], threshold)
            posed.append((c, RefineResponse(pose=pose_to_payload(pose), seconds=0.0, replica="")))
        timings["pose"] = time.perf_counter() - t0
        timings["coarse_pose_compute"] = sum(c.seconds for c, _ in posed)
        timings["refinement_compute"] = sum(r.seconds for _, r in posed)
        return posed

    def _verify(
        self,
        job_id: str,
        fs: str,
        ids: list[str],
        pose_opts: PoseOptions,
        selected: list[Instance3D],
        payload_of: dict[int, InstancePayload],
        posed: list[tuple[CoarseResponse, RefineResponse]],
        left: Callable[[], float | None],
        timings: dict[str, float],
    ) -> VerifyResponse:
        """One `/v1/verify` of every posed instance of the full path (each is an occluder of
        the others, as in `Estimator.estimate`)."""
        t0 = time.perf_counter()
        resp = self.refinement.post(
            "/v1/verify",
            VerifyRequest(
                job_id=job_id,
                frameset_key=fs,
                instrument_ids=ids,
                instances=[payload_of[id(i)] for i in selected],
                poses=[r.pose for _, r in posed],
                options=pose_opts,
            ),
            VerifyResponse,
            job_id,
            left(),
        )
        if len(resp.poses) != len(selected) or len(resp.masks) != len(selected):
            raise StageError(
                "refinement",
                502,
                f"/v1/verify answered {len(resp.poses)} poses and {len(resp.masks)} mask sets "
                f"for {len(selected)} instances",
            )
        timings["verification"] = time.perf_counter() - t0
        timings["verification_compute"] = resp.seconds
        return resp

    def _finish_tracking(
        self,
        track_id: str,
        job_id: str,
        fs: str,
        ids: list[str],
        cam_ids: list[int],
        req: dict[str, Any],
        pose_opts: PoseOptions,
        state: TrackStateRecord | None,
        state_kind: str,
        state_msg: str,
        track_resp: TrackResponse | None,
        lost_updates: dict[int, TrackUpdatePayload],
        selected: list[Instance3D],
        payload_of: dict[int, InstancePayload],
        results: list[InstanceResult],
        by_obj: dict[int, tuple[str, str]],
        left: Callable[[], float | None],
        timings: dict[str, float],
    ) -> TrackingInfo:
        """(Re)start tracks from the accepted full-path poses, store the state, summarise."""
        tracks = track_resp.tracks if track_resp is not None else []
        if state is not None and track_resp is None:
            tracks = state.tracks
        starts: list[TrackStart] = []
        for inst, res in zip(selected, results, strict=False):
            if res.status == "rejected" or res.T_world_from_obj is None:
                continue
            p = payload_of[id(inst)]
            starts.append(
                TrackStart(
                    obj_id=inst.obj_id,
                    T_world_from_obj=encode_array(np.asarray(res.T_world_from_obj.matrix)),
                    masks=[CamMask(cam_id=m.cam_id, mask=m.mask) for m in p.masklets],
                )
            )
        if starts:
            t0 = time.perf_counter()
            started = self._post_track(
                TrackRequest(
                    job_id=job_id,
                    frameset_key=fs,
                    instrument_ids=ids,
                    tracks=tracks,
                    update=False,
                    start=starts,
                    use_depth=pose_opts.use_depth,
                ),
                left,
            )
            timings["track_start"] = time.perf_counter() - t0
            timings["track_start_compute"] = started.seconds
            tracks = started.tracks
        t0 = time.perf_counter()
        frames = (state.frames if state is not None else 0) + 1
        self._tracks().put(
            track_id,
            TrackStateRecord(
                instrument_ids=ids,
                cam_ids=cam_ids,
                cam_sizes=[[int(v) for v in s] for s in req.get("cam_sizes") or []],
                tracks=tracks,
                frames=frames,
            ),
        )
        timings["track_state"] = timings.get("track_state", 0.0) + time.perf_counter() - t0
        posed = {r.obj_id for r in results if r.status != "rejected" and r.T_world_from_obj}
        lost = []
        for obj_id in sorted(set(by_obj) - posed):
            iid, name = by_obj[obj_id]
            u = lost_updates.get(obj_id)
            why = [f"tracker: {u.message}"] if u is not None else []
            found = next((r for r in results if r.obj_id == obj_id), None)
            why.append(
                "full path: not found"
                if found is None
                else f"full path: {found.status}" + (f" ({found.message})" if found.message else "")
            )
            lost.append(
                LostInstrument(instrument_id=iid, obj_id=obj_id, name=name, message="; ".join(why))
            )
        return TrackingInfo(
            track_id=track_id,
            state=state_kind,
            message=state_msg,
            paths={
                "tracked": sum(r.path == "tracked" for r in results),
                "full": sum(r.path == "full" for r in results),
                "lost": len(lost),
            },
            lost=lost,
            tracks=len(tracks),
            frames=frames,
        )


def _full_result(
    k: int,
    inst: Instance3D,
    p: InstancePayload,
    c: CoarseResponse,
    r: RefineResponse,
    verified: VerifyResponse,
    by_obj: dict[int, tuple[str, str]],
    cam_ids: list[int],
) -> InstanceResult:
    """The public result of the full path's instance `k`: the refined pose with its verified
    status and confidence (`verified.poses[k]`); the detection of an `ok` pose in each view is
    its rendered visible mask (`verified.masks[k]`), else the proposals' masklet."""
    pose = pose_from_payload(verified.poses[k])
    rendered = {m.cam_id: m.mask for m in verified.masks[k]}
    iid, name = by_obj[inst.obj_id]
    views = []
    for cam in cam_ids:
        T = pose.T_cam_from_obj.get(cam)
        res = pose.contour_residual_px.get(cam)
        bbox: list[int] | None = None
        rle: RLE | None = None
        if rendered:  # an ok pose: the detection from the pose
            rm = rendered.get(cam)
            if rm is not None:
                bbox = list(Masklet.from_mask(cam, decode_mask(rm)).bbox_xywh)
                rle = RLE(size=rm.size, counts=rm.counts)
        else:
            m = inst.masklets.get(cam)
            mp = next((x for x in p.masklets if x.cam_id == cam), None)
            if m is not None and mp is not None:
                bbox = [int(v) for v in m.bbox_xywh]
                rle = RLE(size=mp.mask.size, counts=mp.mask.counts)
        views.append(
            InstanceView(
                cam_id=cam,
                T_cam_from_obj=pose_model(T) if T is not None else None,
                bbox_xywh=bbox,
                mask_rle=rle,
                detection_score=float(inst.detection_score(cam)) if rle is not None else None,
                contour_residual_px=_num(res) if res is not None else None,
            )
        )
    return InstanceResult(
        instance_id=k,
        instrument_id=iid,
        obj_id=inst.obj_id,
        name=name,
        detection_score=float(inst.score),
        score=_num(pose.final_score),
        status=pose.status.value,
        message=pose.message,
        T_world_from_obj=pose_model(pose.T_world_from_obj),
        views=views,
        diagnostics={
            "coarse_score": _num(pose.coarse_score),
            "score_margin": _num(pose.score_margin),
            "n_views": pose.n_views,
            "center_world_mm": [float(v) for v in inst.center_world],
            "miss_distances_mm": [float(d) for d in inst.miss_distances],
            "coarse_n_views": c.coarse.n_views,
            # the coarse stage's best pose (overlays draw it; mm, 4x4 or None)
            "T_world_from_obj_coarse": _matrix(
                decode_array(c.coarse.T_world_from_obj, "T_world_from_obj")
            ),
            "coarse_candidates": int(
                len(decode_array(c.coarse.candidate_scores, "candidate_scores"))
            ),
            # the image evidence behind `confidence` (toolsight.pose.verify.PoseEvidence)
            "verification": {k2: _num(v) for k2, v in pose.verification.items()},
            "served_by": {
                "coarse_pose": c.replica,
                "refinement": r.replica,
                "verification": verified.replica,
            },
        },
        timings_s={k2: float(v) for k2, v in pose.timings_s.items()},
        path="full",
        confidence=_num(pose.confidence),
    )


def _answers(
    obj_ids: list[int],
    poses: list[PoseResult],
    by_obj: dict[int, tuple[str, str]],
    tracked: dict[int, InstanceResult],
) -> list[InstrumentAnswer]:
    """One answer per requested instrument, in `obj_ids` order: `toolsight.pose.acceptance.
    answers` of the verified full-path poses (pose k is `instances[k]`); an instrument the
    tracker kept (tracking mode) is `ok` with the tracker's confidence and its tracked result."""
    out = []
    for a in acceptance_answers(obj_ids, poses):
        iid, name = by_obj[a.obj_id]
        t = tracked.get(a.obj_id)
        if t is not None:
            conf = t.confidence if t.confidence is not None else float("nan")
            out.append(
                InstrumentAnswer(
                    instrument_id=iid,
                    obj_id=a.obj_id,
                    name=name,
                    status="ok",
                    instance_id=t.instance_id,
                    confidence=conf,
                )
            )
            continue
        out.append(
            InstrumentAnswer(
                instrument_id=iid,
                obj_id=a.obj_id,
                name=name,
                status=a.status.value,
                instance_id=a.pose,
                confidence=float(a.confidence),
                reason=a.reason,
            )
        )
    return out


def _tracked_result(
    k: int,
    u: TrackUpdatePayload,
    by_obj: dict[int, tuple[str, str]],
    cam_ids: list[int],
    replica: str,
) -> InstanceResult:
    """The public result of one tracked instrument (no detection: no masks, boxes)."""
    iid, name = by_obj[u.obj_id]
    T = decode_array(u.T_world_from_obj, "T_world_from_obj")
    per_cam = {c.cam_id: decode_array(c.T, "T_cam_from_obj") for c in u.T_cam_from_obj}
    views = []
    for cam in cam_ids:
        T_co = per_cam.get(cam)
        views.append(
            InstanceView(cam_id=cam, T_cam_from_obj=pose_model(T_co) if T_co is not None else None)
        )
    return InstanceResult(
        instance_id=k,
        instrument_id=iid,
        obj_id=u.obj_id,
        name=name,
        detection_score=float(u.confidence),
        score=_num(u.confidence),
        status=u.status,
        message=u.message,
        T_world_from_obj=pose_model(T),
        views=views,
        diagnostics={
            "coverage": _num(u.coverage),
            "matched_fraction": _num(u.matched_fraction),
            "residual_px": _num(u.residual_px),
            "n_views": u.n_views,
            "track_id": u.track_id,
            "served_by": {"refinement": replica},
        },
        timings_s={k2: float(v) for k2, v in u.timings_s.items()},
        path="tracked",
        confidence=float(u.confidence),
    )


def handle(
    q: JobQueue,
    runner: EstimateRunner,
    d: Delivery,
    me: str,
    settings: Settings,
    metrics: ServiceMetrics,
) -> str:
    """Process one delivery; returns the outcome ("done", "failed", "skipped")."""
    rec = q.start(d, me)
    if rec is None:
        return "skipped"
    if q.already_done(rec):  # redelivered after its result was stored: ack only
        q.ack(d)
        return "skipped"
    if rec["attempts"] > settings.max_attempts:
        q.fail(d, me, f"gave up after {rec['attempts'] - 1} attempts", 500)
        return "failed"
    t0 = time.perf_counter()
    with q.heartbeat(d, me, max(settings.claim_idle_ms / 3000, 0.05)):
        try:
            result = runner.run(d.job_id, rec["request"], lambda: q.live_error(d.job_id))
        except JobAborted as e:  # cancelled / past its deadline: stop, free the worker
            if e.reason == "expired":
                q.terminate(d.job_id, "expired", "the job's deadline passed", 504)
            q.ack(d)
            return e.reason
        except StageError as e:
            if e.status == 504 and q.live_error(d.job_id) == "expired":
                q.terminate(d.job_id, "expired", f"the job's deadline passed ({e})", 504)
                q.ack(d)
                return "expired"
            q.fail(d, me, str(e), e.status if 400 <= e.status < 500 or e.status == 503 else 502)
            return "failed"
        except Exception as e:  # noqa: BLE001 - any failure is reported on the job
            q.fail(d, me, f"{type(e).__name__}: {e}", 500)
            return "failed"
    q.complete(d, me, result.model_dump(mode="json"))
    metrics.work_seconds.labels("worker").observe(time.perf_counter() - t0)
    return "done"


def run(settings: Settings, stop: threading.Event) -> None:
    log = configure_logging("worker", settings.log_level)
    check_internal_auth(settings, "pipeline worker")  # fails fast: the stages would refuse it
    metrics = ServiceMetrics("worker")
    if settings.worker_metrics_port:
        from prometheus_client import start_http_server

        start_http_server(
            settings.worker_metrics_port, addr=settings.host, registry=metrics.registry
        )
    r = redis_client(settings)
    q = JobQueue(
        r,
        settings.namespace,
        ESTIMATE_STREAM,
        ESTIMATE_GROUP,
        job_ttl_s=settings.job_ttl_s,
        claim_idle_ms=settings.claim_idle_ms,
    )
    if not q.ensure_group_retrying(stop):
        return
    me = consumer_name()
    client = httpx.Client(
        timeout=httpx.Timeout(settings.stage_timeout_s, connect=settings.stage_connect_timeout_s)
    )
    runner = EstimateRunner(settings, client)
    log.info("pipeline worker started", extra={"fields": {"consumer": me}})
    while not stop.is_set():
        for d in q.read_or_wait(me, stop):
            token = job_id_var.set(d.job_id)
            try:
                outcome = handle(q, runner, d, me, settings, metrics)
                metrics.work.labels("worker", outcome).inc()
                log.info("job finished", extra={"fields": {"outcome": outcome, "consumer": me}})
            except redis.RedisError:  # the entry stays pending and is reclaimed later
                log.exception("redis failed during a job")
            finally:
                job_id_var.reset(token)
    runner.pool.shutdown(wait=False)
    client.close()
    r.close()


def main() -> None:
    run_until_signalled(run)


if __name__ == "__main__":
    main()
