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

Modules: `runner` (the consume / run / store / ack loop, `handle`), `estimate`
(`EstimateRunner`: one job), `full_path` (detection and poses), `tracking` (tracking mode),
`stages` (the HTTP calls to the stages), `results` (the public result), `context` (a running
job: its deadline and timings).
"""

from services.worker.context import JobAborted
from services.worker.estimate import EstimateRunner
from services.worker.runner import handle, main, run

__all__ = ["EstimateRunner", "JobAborted", "handle", "main", "run"]
