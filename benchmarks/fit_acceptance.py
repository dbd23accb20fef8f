"""Fit the verified-acceptance logistic models on tuning features; report instrument-level
precision / recall / F1 of `ok` answers on any feature files.

    python benchmarks/fit_acceptance.py --fit f_t21.jsonl,f_t23.jsonl,... \
        [--report f_ho.jsonl,...] [--threshold 0.5]

Feature files come from `benchmarks/verify_features.py`. Prints the weights in the order of
`toolsight.pose.acceptance.FEATURES_DEPTH` / `FEATURES_RGB` (w0 first), ready to paste into
`VerifiedAcceptance`. Fit only on tuning seeds (< 100).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from toolsight.pose.acceptance import VerifiedAcceptance, feature_names

L2 = 0.001  # ridge on the weights (not the intercept): keeps the fit stable on small sets


def load(paths: list[str]) -> tuple[list[dict], dict[tuple[str, int, int], list[int]]]:
    rows, present = [], {}
    for p in paths:
        for line in Path(p).read_text().splitlines():
            r = json.loads(line)
            key = (p, *r["sample"])
            if "present_objs" in r:
                present[key] = r["present_objs"]
            else:
                r["_key"] = key
                rows.append(r)
    return rows, present


def x_of(r: dict, names: tuple[str, ...]) -> np.ndarray:
    vals = dict(r)
    vals["seeing_fraction"] = r["n_seeing"] / r.get("n_frameset_views", 5)
    x = np.array([vals[n] if vals[n] is not None else np.nan for n in names], float)
    return np.where(np.isfinite(x), x, 0.0)


def uses_depth(r: dict, acc: VerifiedAcceptance) -> bool:
    v = r["depth_valid"]
    return v is not None and np.isfinite(v) and v >= acc.min_depth_valid


def fit(X: np.ndarray, y: np.ndarray) -> np.ndarray:
    A = np.hstack([np.ones((len(X), 1)), X])

    def loss(w: np.ndarray) -> tuple[float, np.ndarray]:
        z = A @ w
        p = 1.0 / (1.0 + np.exp(-z))
        eps = 1e-9
        nll = -np.mean(y * np.log(p + eps) + (1 - y) * np.log(1 - p + eps))
        grad = A.T @ (p - y) / len(y)
        reg = L2 * np.sum(w[1:] ** 2)
        g = grad.copy()
        g[1:] += 2 * L2 * w[1:]
        return float(nll + reg), g

    res = minimize(loss, np.zeros(A.shape[1]), jac=True, method="L-BFGS-B")
    return np.asarray(res.x)


def report(rows: list[dict], present: dict, acc: VerifiedAcceptance | None, label: str) -> None:
    """Instrument-level figures of the `ok` answers; acc None: the pipeline's own status."""
    tp = fp = 0
    n_present = sum(len(v) for v in present.values())
    ok_keys = []
    for r in rows:
        if r["status"] == "rejected" and r["n_seeing"] == 0:
            continue
        if acc is None:
            ok = r["status"] == "ok"
        else:
            d = uses_depth(r, acc)
            app = r.get("appearance") is not None and np.isfinite(r["appearance"])
            w = np.asarray(acc.weights(d, app))
            z = w[0] + w[1:] @ x_of(r, feature_names(d, app))
            c = 1.0 / (1.0 + np.exp(-z))
            ok = r["n_seeing"] >= acc.min_seeing and c >= acc.min_confidence
        if ok:
            ok_keys.append(r["_key"])
            if r["right"]:
                tp += 1
            else:
                fp += 1
    prec = tp / (tp + fp) if tp + fp else float("nan")
    rec = tp / n_present if n_present else float("nan")
    f1 = 2 * prec * rec / (prec + rec) if tp else 0.0
    print(
        f"{label:<28} sets {len(present):3d} present {n_present:3d} ok {tp + fp:3d} right {tp:3d}"
        f"  precision {prec:.2f} recall {rec:.2f} F1 {f1:.2f}"
        f" false ok/set {fp / max(len(present), 1):.2f}"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", required=True)
    ap.add_argument("--report", default="")
    ap.add_argument("--threshold", type=float, default=0.5)
    args = ap.parse_args()
    rows, present = load(args.fit.split(","))
    rows = [r for r in rows if r["n_seeing"] > 0]
    acc0 = VerifiedAcceptance()
    weights = {}
    for name, feats, sel in (
        ("depth", feature_names(True, True), lambda r: uses_depth(r, acc0)),
        ("rgb", feature_names(False, True), lambda r: True),
        ("depth_plain", feature_names(True, False), lambda r: uses_depth(r, acc0)),
        ("rgb_plain", feature_names(False, False), lambda r: True),
    ):
        sub = [r for r in rows if sel(r)]
        X = np.stack([x_of(r, feats) for r in sub])
        y = np.array([float(r["right"]) for r in sub])
        w = fit(X, y)
        weights[name] = tuple(round(float(v), 3) for v in w)
        print(f"{name}: {len(sub)} poses, {int(y.sum())} right; weights (w0, {', '.join(feats)}) =")
        print(f"    {weights[name]}")
    acc = VerifiedAcceptance(
        depth_weights=weights["depth"],
        rgb_weights=weights["rgb"],
        depth_plain_weights=weights["depth_plain"],
        rgb_plain_weights=weights["rgb_plain"],
        min_confidence=args.threshold,
    )
    for p in args.fit.split(",") + [x for x in args.report.split(",") if x]:
        r1, pr1 = load([p])
        report(r1, pr1, None, Path(p).stem + " (pipeline status)")
        report(r1, pr1, acc, Path(p).stem + " (verified)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
