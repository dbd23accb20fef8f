"""The README demo through the services (`toolsight demo --via-services`, `bash scripts/demo.sh`).

Synthesises the bundled 5-camera scene, brings up the stack (the `toolsight serve` launcher, or
uses `--gateway URL`), registers the scene's instrument models over HTTP, posts every
synchronized frame set to `/v1/estimate`, prints the poses of the instruments that are there
(the `ok` answers) and counts the others, fetches the gateway's overlay of
every view (`GET /v1/jobs/{id}/views/{cam}/overlay.png`) into `OUT/overlays/`, evaluates poses and
detections against the scene's ground truth and plots them into `OUT/plots/` (as the in-process
`toolsight demo`). The same frame set gives the same poses as the
in-process pipeline with `toolsight demo --masks pipeline`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from services.client import GatewayClient, GatewayError, pose_matrix
from services.launch import DEFAULT_REDIS_URL, LaunchError, Stack, StackConfig, parse_replicas
from toolsight.cli.options import add_demo_scene_options


def print_result(result: dict[str, Any], title: str) -> None:
    """The `ok` answers of one `EstimateResult`, one line per instrument (world frame, mm),
    then one line naming the instruments that are not: absent (not detected) or rejected
    (posed, not verified) — the table of `toolsight.answer_table`, as the in-process demo."""
    from toolsight.answer_table import AnswerRow, answer_table_lines

    print(f"\n{title} (job {result['job_id']}, {result['timings_s'].get('total', 0.0):.2f} s)")
    rows: list[AnswerRow] = []
    not_ok: dict[str, list[str]] = {}
    for a in result["answers"]:
        if a["status"] != "ok":
            not_ok.setdefault(a["status"], []).append(a["name"])
            continue
        inst = result["instances"][a["instance_id"]]
        res = [
            float(r)
            for v in inst["views"]
            for r in [v.get("contour_residual_px")]
            if r is not None and np.isfinite(r)
        ]
        rows.append(
            AnswerRow(
                a["name"],
                pose_matrix(inst["T_world_from_obj"]),
                sum(v["T_cam_from_obj"] is not None for v in inst["views"]),
                float(a["confidence"]),
                float(np.median(res)) if res else None,
                str(inst["path"]) if result.get("tracking") else "",
            )
        )
    print("\n".join(answer_table_lines(rows, not_ok)))
    tr = result.get("tracking")
    if tr:
        lost = ", ".join(f"{x['name']} ({x['message']})" for x in tr["lost"]) or "none"
        print(f"  tracking {tr['track_id']}: {tr['state']}, paths {tr['paths']}, lost: {lost}")


def fetch_overlays(
    client: GatewayClient,
    samples: Sequence[Any],
    results: Sequence[dict[str, Any]],
    out_dir: Path,
    coarse: bool = True,
) -> list[Path]:
    """The gateway's overlays of every view of every job (`GET /v1/jobs/{id}/views/{cam}/
    overlay.png`: masklets, boxes, "name score status", contour points used/dropped, outline +
    axes at the final pose, and with `coarse` the coarse outline), written as `toolsight
    predict --viz` does: `sample_RRR_III.png` (mosaic) + `sample_RRR_III_camC.png` per view."""
    import cv2

    from toolsight.viz import write_sample_overlays

    written: list[Path] = []
    for sample, result in zip(samples, results, strict=True):
        overlays = {}
        for cam_id in sample.cam_ids:
            png = client.overlay_png(result["job_id"], int(cam_id), coarse=coarse)
            bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise GatewayError(f"overlay of job {result['job_id']} cam {cam_id}", 200, "no PNG")
            overlays[int(cam_id)] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        stem = f"sample_{sample.recording:03d}_{sample.index:03d}"
        written += write_sample_overlays(out_dir, stem, overlays)
    return written


def results_to_detections(samples: Sequence[Any], results: Sequence[dict[str, Any]]) -> list[Any]:
    """BOP22 COCO detections (per image: modal mask RLE, its box in BOP convention) of every
    instance, rejected poses included (detection is scored apart): an `ok` pose's rendered
    masks, the proposals' masks otherwise, scored by `toolsight.estimator.
    ranked_detection_score` as `detection_masks` does in process (verified masks first)."""
    from toolsight.estimator import ranked_detection_score
    from toolsight.eval.coco_results import Detection, bbox_from_mask, decode_rle

    dets = []
    for sample, result in zip(samples, results, strict=True):
        for inst in result["instances"]:
            conf = inst.get("confidence")
            conf = float(conf) if conf is not None else float("nan")
            ok = inst.get("status") == "ok"
            for v in inst["views"]:
                if v.get("mask_rle") is None:
                    continue
                scene_id, im_id = sample.images[v["cam_id"]]
                score = v.get("detection_score")
                score = float(inst["detection_score"] if score is None else score)
                score = ranked_detection_score(score, conf, ok)
                dets.append(
                    Detection(
                        scene_id,
                        im_id,
                        int(inst["obj_id"]),
                        score,
                        bbox_from_mask(decode_rle(v["mask_rle"])),
                        v["mask_rle"],
                    )
                )
    return dets


def results_to_estimates(samples: Sequence[Any], results: Sequence[dict[str, Any]]) -> list[Any]:
    """BOP19 rows (pose per image, camera frame) of the `ok` instances, scored by their
    confidence (the pose score without one), as `toolsight.predict.poses_to_estimates`."""
    from toolsight.eval.bop_results import PoseEstimate

    rows = []
    for sample, result in zip(samples, results, strict=True):
        for inst in result["instances"]:
            if inst["status"] != "ok" or inst["T_world_from_obj"] is None:
                continue
            conf = inst.get("confidence")
            score = float(conf if conf is not None else inst["score"] or 0.0)
            by_cam = {v["cam_id"]: v for v in inst["views"]}
            for cam_id, (scene_id, im_id) in sorted(sample.images.items()):
                v = by_cam.get(cam_id)
                if v is None or v["T_cam_from_obj"] is None:
                    continue
                rows.append(
                    PoseEstimate(
                        scene_id,
                        im_id,
                        int(inst["obj_id"]),
                        score,
                        pose_matrix(v["T_cam_from_obj"]),
                        float(result["timings_s"].get("total", -1.0)),
                    )
                )
    return rows


def _drop_namespace(stack: Stack) -> None:
    """Delete the demo's own Redis keys (its unique namespace) so a shared Redis stays clean."""
    import redis

    ns = stack.config.namespace
    if not ns:
        return
    client = redis.Redis.from_url(stack.config.redis_url, socket_connect_timeout=2)
    try:
        keys = list(client.scan_iter(match=f"{ns}:*", count=1000))
        if keys:
            client.delete(*keys)
    except (redis.RedisError, OSError):
        pass  # the launcher-run Redis is already gone with the stack
    finally:
        client.close()


def _posed_instruments(
    result: Mapping[str, Any],
) -> tuple[list[Any], dict[int, dict[str, np.ndarray]]]:
    """The posed instances of an `EstimateResult` JSON as `PosedInstrument`s (the coarse pose
    from `diagnostics.T_world_from_obj_coarse`), and per camera the instances' masks (label ->
    (H, W) bool, decoded from their COCO RLE)."""
    from pycocotools import mask as mask_utils

    from toolsight.rerun_view import PosedInstrument, instance_labels

    insts = list(result.get("instances", []))
    labels = instance_labels([str(i["name"]) for i in insts])
    out: list[Any] = []
    masks: dict[int, dict[str, np.ndarray]] = {}
    for lab, inst in zip(labels, insts, strict=True):
        pose = inst.get("T_world_from_obj")
        coarse = (inst.get("diagnostics") or {}).get("T_world_from_obj_coarse")
        residuals: dict[int, float] = {}
        for v in inst.get("views", []):
            if v.get("contour_residual_px") is not None:
                residuals[int(v["cam_id"])] = float(v["contour_residual_px"])
            rle = v.get("mask_rle")
            if rle is not None:
                m = mask_utils.decode({"size": rle["size"], "counts": rle["counts"].encode()})
                masks.setdefault(int(v["cam_id"]), {})[lab] = np.asarray(m, bool)
        out.append(
            PosedInstrument(
                label=lab,
                obj_id=int(inst["obj_id"]),
                status=str(inst["status"]),
                T_world_from_obj=None if pose is None else np.asarray(pose["matrix"]),
                T_world_from_obj_coarse=None if coarse is None else np.asarray(coarse),
                residual_px=residuals,
                confidence=inst.get("confidence"),
            )
        )
    return out, masks


def write_rerun(
    path: Path, dataset: Any, samples: Sequence[Any], results: Sequence[dict[str, Any]]
) -> int:
    """The 3D view of the demo's answers (`toolsight.rerun_view`): per frame set the cameras
    with their images and the answered masks, the meshes at the final and coarse poses, the
    per-camera contour residuals. Returns the number of frame sets written."""
    from toolsight.predict import load_dataset_instruments
    from toolsight.rerun_view import CameraFrame, RerunRecording, instrument_meshes

    recording = RerunRecording(path, instrument_meshes(load_dataset_instruments(dataset)))
    try:
        for k, (sample, result) in enumerate(zip(samples, results, strict=True)):
            instruments, masks = _posed_instruments(result)
            cameras = []
            for cam_id in sample.cam_ids:
                scene_id, im_id = sample.images[cam_id]
                cam = dataset.camera(scene_id, im_id)
                rgb = dataset.load_rgb(scene_id, im_id)
                cameras.append(
                    CameraFrame(
                        int(cam_id), cam.K, cam.T_cam_from_world, rgb, masks.get(int(cam_id), {})
                    )
                )
            recording.log_frame_set(k, cameras, instruments)
    finally:
        recording.close()
    return recording.frames


def _new_stack(args: argparse.Namespace, out: Path, store: Path) -> Stack:
    """The local stack of `toolsight serve` with its own Redis namespace (not started)."""
    return Stack(
        StackConfig(
            replicas=parse_replicas(args.replicas),
            port_base=None,
            model_store=store,
            data_dir=out / "serve",
            namespace=f"demo-{uuid.uuid4().hex[:8]}",
            redis_url=args.redis_url,
        )
    )


def _start_stack(stack: Stack, out: Path, t0: float) -> None:
    print("[demo] starting the services (toolsight serve) ...", flush=True)
    stack.start()
    print(
        f"[demo] {len(stack.procs)} processes ready in {time.monotonic() - t0:.1f} s, "
        f"gateway {stack.gateway_url}, logs {out / 'serve' / 'logs'}",
        flush=True,
    )


def _answer_samples(
    client: GatewayClient,
    args: argparse.Namespace,
    dataset: Any,
    samples: Sequence[Any],
    names: Mapping[int, str],
) -> list[dict[str, Any]]:
    """Register the scene's instruments, then post every frame set (each answer printed)."""
    t0 = time.monotonic()
    ids = client.register_dataset_instruments(dataset, names)
    print(f"[demo] POST /v1/instruments x {len(ids)}; rendering templates ...", flush=True)
    client.wait_instruments_ready(ids.values(), timeout_s=args.register_timeout)
    print(f"[demo] instruments ready in {time.monotonic() - t0:.1f} s", flush=True)
    results = []
    for sample in samples:
        call = client.estimate_sample(
            dataset,
            sample,
            use_depth=not args.no_depth,
            options={"instrument_ids": list(ids.values())},
            track_id=args.track_id,
        )
        results.append(call.result)
        print_result(
            call.result,
            f"sample {sample.recording}/{sample.index}: POST /v1/estimate "
            f"{call.request_bytes / 1e6:.2f} MB -> {call.response_bytes / 1e3:.1f} kB "
            f"in {call.seconds:.2f} s",
        )
    return results


def _synthesise(args: argparse.Namespace, out: Path) -> tuple[Any, dict[int, str]]:
    """The demo's scene in OUT/dataset (what an earlier run wrote deleted): the dataset and
    its instruments' names by id."""
    from toolsight.data.bop import BopMultiViewDataset
    from toolsight.data.synth import generate_dataset
    from toolsight.demo import demo_synth_config, reset_dirs

    data_dir = out / "dataset"
    reset_dirs(out, [data_dir, out / "overlays", out / "model_store", out / "plots"])
    config = demo_synth_config(args.frames, args.width, args.height, args.seed, args.hard)
    print(f"[demo] synthesising {args.frames} frame(s) x 5 cameras into {data_dir}", flush=True)
    summary = generate_dataset(data_dir, config)
    names = dict(summary.instruments)
    print(f"[demo] {summary.n_images} images, instruments: " + ", ".join(names.values()))
    return BopMultiViewDataset(data_dir, "test"), names


def _write_and_evaluate(
    out: Path,
    dataset: Any,
    samples: Sequence[Any],
    results: Sequence[dict[str, Any]],
    names: Mapping[int, str],
    n_overlays: int,
) -> None:
    """The answers as JSON, BOP19 CSV and COCO detections, evaluated and plotted."""
    from toolsight.demo import evaluate_demo
    from toolsight.eval.bop_results import write_bop_csv
    from toolsight.eval.coco_results import write_coco_json

    (out / "services_results.json").write_text(json.dumps(results, indent=1))
    estimates = results_to_estimates(samples, results)
    write_bop_csv(out / "results.csv", estimates)
    detections = results_to_detections(samples, results)
    write_coco_json(out / "detections.json", detections)
    print()
    evaluation = evaluate_demo(dataset, estimates, detections, "services", names, out / "plots")
    for text in evaluation.report_lines():
        print(text)
    print(
        f"\n[demo] poses: {out / 'services_results.json'}, {out / 'results.csv'}; "
        f"detections: {out / 'detections.json'}; "
        f"overlays: {out / 'overlays'} ({n_overlays} images){evaluation.plots_note}"
    )


def run_demo(args: argparse.Namespace) -> int:
    out = Path(args.out)
    dataset, names = _synthesise(args, out)
    samples = dataset.multiview_samples()
    stack: Stack | None = None
    gateway = args.gateway
    try:
        if gateway is None:
            t0 = time.monotonic()
            stack = _new_stack(args, out, out / "model_store")
            _start_stack(stack, out, t0)
            gateway = stack.gateway_url
        with GatewayClient(gateway) as client:
            results = _answer_samples(client, args, dataset, samples, names)
            # overlays are rendered by the gateway from the job's frames (kept in Redis for
            # TOOLSIGHT_FRAME_TTL_S), so they are fetched while the stack is up
            overlays = fetch_overlays(client, samples, results, out / "overlays")
    except (LaunchError, GatewayError, TimeoutError) as exc:
        print(f"toolsight demo: error: {exc}", file=sys.stderr)
        return 1
    except httpx.HTTPError as exc:
        print(
            f"toolsight demo: error: gateway {gateway}: {type(exc).__name__}: {exc}",
            file=sys.stderr,
        )
        return 1
    finally:
        if stack is not None:
            stack.stop()
            _drop_namespace(stack)
    _write_and_evaluate(out, dataset, samples, results, names, len(overlays))
    if args.rerun:
        try:
            n = write_rerun(Path(args.rerun), dataset, samples, results)
        except ImportError as exc:
            print(f"toolsight demo: error: --rerun: {exc}", file=sys.stderr)
            return 1
        print(f"[demo] 3D view of {n} frame sets: {args.rerun} (open it with `rerun {args.rerun}`)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="toolsight demo --via-services",
        description="The bundled demo through the services (stack started here, or --gateway).",
    )
    add_demo_scene_options(p)
    p.add_argument("--gateway", default=None, help="use a running stack at this URL")
    p.add_argument("--replicas", default="", help="replicas per stage, as for toolsight serve")
    p.add_argument(
        "--redis-url",
        default=os.environ.get("TOOLSIGHT_REDIS_URL", DEFAULT_REDIS_URL),
        help="Redis of the started stack (a redis-server is started there if none answers)",
    )
    p.add_argument("--register-timeout", type=float, default=600.0)
    p.add_argument(
        "--track-id",
        default=None,
        help="tracking mode: post the frame sets with this track id (each reports its path)",
    )
    p.add_argument(
        "--rerun",
        metavar="FILE.rrd",
        default=None,
        help="also write a 3D view of the answers for the rerun viewer (toolsight[rerun])",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run_demo(args)
    except KeyboardInterrupt:
        print("toolsight demo: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
