"""The gateway's per-process state (`ctx.backend` of the gateway app): the model and rig
stores, the frame store and the estimate and registration queues, shared by its routers."""

from __future__ import annotations

from fastapi import Request

from services.common.app import ServiceContext, context
from services.common.frames import FrameStore
from services.common.model_store import ModelStore
from services.common.queue import JobQueue
from services.common.rig_store import RigStore
from services.gateway import ESTIMATE_GROUP, ESTIMATE_STREAM
from services.gateway.readiness import StackReadiness
from services.gateway.rigs import FlaggedCameras
from services.supervision import SupervisorCollector
from services.templates import REGISTRATION_GROUP, REGISTRATION_STREAM


class GatewayState:
    """Built once per process on the compute thread at startup (`create_service_app`'s init)."""

    def __init__(self, ctx: ServiceContext) -> None:
        s = ctx.settings
        self.settings = s
        self.store = ModelStore(s.model_store)
        probe = self.store.root / ".write-probe"
        probe.write_text("ok")  # readiness needs a writable store
        probe.unlink()
        if s.readiness_probes_stages:  # /readyz names a stage or supervised child that is down
            ctx.readiness_checks.append(StackReadiness(s, ctx.redis).reason)
        # restarts and states of `toolsight serve`'s children in /metrics
        ctx.metrics.registry.register(SupervisorCollector(ctx.redis, s.namespace))
        self.rigs = RigStore(s.model_store)
        ctx.metrics.registry.register(FlaggedCameras(self.rigs))  # the calibration check
        self.frames = FrameStore(ctx.redis, s.namespace, s.frame_ttl_s)
        self.jobs = JobQueue(
            ctx.redis, s.namespace, ESTIMATE_STREAM, ESTIMATE_GROUP, job_ttl_s=s.job_ttl_s
        )
        self.registrations = JobQueue(
            ctx.redis, s.namespace, REGISTRATION_STREAM, REGISTRATION_GROUP, job_ttl_s=s.job_ttl_s
        )
        # no Redis call here: the gateway becomes ready whenever Redis answers (readyz), and
        # the workers create the consumer groups (reading the streams from their start)


def gateway_state(request: Request) -> GatewayState:
    """The gateway state of the app serving `request` (503 while it is loading)."""
    gw: GatewayState = context(request).backend
    return gw
