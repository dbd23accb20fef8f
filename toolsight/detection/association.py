"""Multi-view association of scored masklets into 3D instances (docs/architecture.md step 4).

Paper algorithm (the default, `AssociationConfig()`): for every pair of masklets from different
views, the rays through their bbox centres are triangulated (midpoint of the shortest segment,
`closest_points_of_rays`); the pair's per-class score is S_p = S_c(m_i, o) * S_c(m_j, o) and its
class the argmax. Pairs are clustered greedily by descending S_p: a pair joins the closest
cluster that (1) has the same class, (2) has its centre within the instrument's diameter of the
pair's midpoint and (3) still has at most one masklet per view with the pair added; otherwise it
starts a new cluster. A masklet belongs to at most one cluster: a pair with one masklet already
clustered can only extend that cluster; a pair whose masklets are both in one cluster refines
its centre. Among the clusters that satisfy (1)-(3) the closest is joined (taking the closest
overall and then testing (1)-(3) would split instances next to another instrument). A cluster's
centre is the mean of its accepted pair midpoints, its score the best pair score.

Beyond the paper (all off by default, see `AssociationConfig`): geometric pair gates (ray miss
distance, midpoint in front of both cameras, consistent with the masklets' measured depth), a
monocular fallback for masklets confidently seen in one view only, re-scoring of instances by
multi-view support, and pooling of the members' class evidence into each member's detection
score (`member_blend`, `member_promote`). None of these changes a
masklet's class: a pair only forms in a class both masklets were scored for, and re-scoring
changes scores only. (Options measured useless were removed: cross-class consensus, a
metric-size pair gate, support relative to the visible views, a working volume and a minimum
pair score.)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from toolsight.config_checks import check_at_least, check_choice, check_fraction, check_positive
from toolsight.data.frameset import View
from toolsight.detection.descriptors.base import Descriptor, median_masked_depth
from toolsight.detection.scoring import ScoringConfig, TemplateBank, class_scores, describe_masklets
from toolsight.detection.types import Instance3D, Masklet
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import transform_points
from toolsight.geometry.triangulation import closest_points_of_rays


@dataclass(frozen=True)
class AssociationConfig:
    """Association settings; the defaults are the paper's algorithm (`toolsight.presets.PAPER`;
    the detection stage's default is `toolsight.presets.ROBUST`).

    Attributes:
        max_miss_fraction: reject a pair whose ray miss distance exceeds this fraction of the
            class's diameter (None: no gate).
        min_depth_mm: reject a pair whose midpoint lies less than this in front of either camera
            (None: no gate; the triangulation clamps points behind a camera to its centre).
        depth_tolerance_fraction: with depth images, reject a pair when the midpoint's depth in
            a view differs from that masklet's median measured depth by more than this fraction
            of the diameter (None: no gate; masklets without valid depth pass).
        monocular: add an instance for each masklet left unclustered whose best S_c is at least
            `monocular_min_score`; its centre comes from the masklet's median depth, else from
            its apparent length (`lengths_mm`, default the diameter).
        monocular_min_score: see `monocular`.
        rescore: "none" (paper: best S_p) or "support": score = (mean S_c of the members)^2 *
            support(k views), support = 1 for k >= support_views, else
            monocular_factor ** ((support_views - k) / (support_views - 1)) — more consistent
            views rank higher, single-view instances are demoted by `monocular_factor`.
            Each member masklet's detection score (`Instance3D.masklet_scores`) is then its own
            S_c for the instance's class times support(k): multi-view support re-ranks the
            masklets without replacing a good mask's score by a poor co-member's.
        support_views: views from which an instance gets full score under "support".
        member_factor: the factor of support(k) in the members' detection scores
            (`Instance3D.masklet_scores`; None: monocular_factor). Support mostly has to break
            near-ties between a supported and an unsupported masklet, so a mild factor (0.95)
            re-ranks without pushing a confident single-view detection (an instrument occluded
            in the other views) below a weak supported one; instance scores keep
            monocular_factor.
        own_class_only: True: a masklet pairs only in its own best class (S_p of the other
            classes is 0), so association never changes a masklet's class: a cross-view vote
            through a chance ray crossing cannot flip it, multi-view support only re-ranks.
        monocular_factor: score factor of single-view instances (also under rescore "none",
            where a monocular instance scores S_c^2 * monocular_factor).
        member_blend: under "support", a member's detection score is its own S_c times
            (E / e)^w (w = member_blend) times support(k), e the member's own class evidence
            for the instance's class and E the members' mean of it (`Masklet.class_evidence`:
            the descriptor's top-k mean cosine, without the proposal-quality factor that S_c
            also carries): w > 0 pools the views' evidence for the instance's class into each
            of its masks' scores (0 = own S_c only), while each mask keeps its own proposal
            quality. A masklet without class evidence (e.g. IoU-oracle scores, where S_c is
            already the mask's exact quality) keeps its own S_c, with no support factor
            either: the re-scoring weighs descriptor confidence by multi-view agreement, and an
            exact score has nothing to weigh (re-ranking exact IoUs can only move them away
            from their own order); only members with evidence enter E. Only instances of at
            least `member_blend_views` views are blended: the mean of two views is one other
            opinion, not pooled evidence.
        member_blend_views: see `member_blend`.
        member_promote: promote-only pooling for instances of 2 to `member_blend_views` - 1
            views: a member scores own S_c * max(1, (E / e)^p) * support(k), p =
            member_promote, so the other view's evidence can lift a less confident mask of a
            consistent pair but never lower a mask below its own S_c (0 = off).
        member_rescore_min_views: members' detection scores are re-scored (support factor
            `member_factor`, pooling `member_blend` / `member_promote`) only when the
            association gets at least this many cameras; with fewer, each member's detection
            score is its own S_c, as in single-view detection (2 = always, the default). With
            two cameras one view is the only check on the other: on tuning seeds 7-13 (7
            sets x RGB-D/RGB) every 2-camera re-scoring tried lowered mask or bbox AP on some
            set while raising it on most (support alone and support + promote 0.5: bbox
            -0.001 on 1 of 14; promote-only pooling without support: -0.001 on 4; promote
            1.0: up to -0.017); with 3 the 2-camera detections equal the single-view ones,
            and the instances (for the pose stage) keep their multi-view scores.
    """

    max_miss_fraction: float | None = None
    min_depth_mm: float | None = None
    depth_tolerance_fraction: float | None = None
    monocular: bool = False
    monocular_min_score: float = 0.0
    rescore: str = "none"
    support_views: int = 3
    monocular_factor: float = 0.5
    own_class_only: bool = False
    member_factor: float | None = None
    member_blend: float = 0.0
    member_blend_views: int = 3
    member_promote: float = 0.0
    member_rescore_min_views: int = 2

    def __post_init__(self) -> None:
        check_choice(self, "rescore", ("none", "support"))
        check_at_least(self, 2, "support_views")
        check_fraction(self, "member_factor", allow_none=True)
        check_fraction(self, "member_blend", "member_promote")
        check_at_least(self, 2, "member_rescore_min_views", "member_blend_views")
        check_fraction(self, "monocular_factor")
        check_positive(
            self, "max_miss_fraction", "min_depth_mm", "depth_tolerance_fraction", allow_none=True
        )


@dataclass
class _Pair:
    i: int
    j: int
    obj_id: int
    score: float
    midpoint: np.ndarray
    miss: float


@dataclass
class _Cluster:
    obj_id: int
    members: dict[int, int]  # cam_id -> masklet index
    misses: list[float] = field(default_factory=list)
    best: float = 0.0
    total: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def center(self) -> np.ndarray:
        """Mean of the accepted pair midpoints, (3,) mm."""
        return self.total / max(len(self.misses), 1)

    def add_pair(self, midpoint: np.ndarray, miss: float) -> None:
        self.total = self.total + midpoint
        self.misses.append(miss)


def _pair_table(
    ms: Sequence[Masklet],
    cameras: Mapping[int, Camera],
    diameters: Mapping[int, float],
    cfg: AssociationConfig,
    depth_of: Sequence[float | None],
) -> list[_Pair]:
    """All admissible cross-view pairs with their class, score, midpoint and miss distance,
    best score first (vectorised over pairs)."""
    n = len(ms)
    if n < 2:
        return []
    obj_ids = sorted({o for m in ms for o in m.class_scores})
    missing = [o for o in obj_ids if o not in diameters]
    if missing:
        raise ValueError(f"diameters has no entry for obj_id {missing[0]}")
    col = {o: c for c, o in enumerate(obj_ids)}
    S = np.zeros((n, len(obj_ids)))
    for k, m in enumerate(ms):
        for o, v in m.class_scores.items():
            S[k, col[o]] = v
    if cfg.own_class_only:  # a masklet pairs in its own best class only (argmax, first on ties)
        S = np.where(np.arange(S.shape[1])[None, :] == np.argmax(S, axis=1)[:, None], S, 0.0)
    cam_of = np.array([m.cam_id for m in ms])
    centers = np.array([m.bbox_center for m in ms])
    origins = np.zeros((n, 3))
    dirs = np.zeros((n, 3))
    for cam_id in np.unique(cam_of):
        sel = cam_of == cam_id
        origins[sel], dirs[sel] = cameras[int(cam_id)].rays_world(centers[sel])
    I, J = np.nonzero(np.triu(cam_of[:, None] != cam_of[None, :], k=1))
    # per-class pair score S_p = S_c(m_i, o) * S_c(m_j, o); argmax takes the first (smallest
    # obj_id) on ties; classes a masklet has no score for contribute 0
    Sp = S[I] * S[J]
    best = np.argmax(Sp, axis=1)
    score = Sp[np.arange(len(I)), best]
    keep = score > 0.0
    I, J, best, score = I[keep], J[keep], best[keep], score[keep]
    if len(I) == 0:
        return []
    mid, miss = closest_points_of_rays(origins[I], dirs[I], origins[J], dirs[J])
    diam = np.array([float(diameters[o]) for o in obj_ids])[best]
    ok = np.ones(len(I), bool)
    if cfg.max_miss_fraction is not None:
        ok &= miss <= cfg.max_miss_fraction * diam
    if cfg.min_depth_mm is not None or cfg.depth_tolerance_fraction is not None:
        depth = np.array([np.nan if d is None else d for d in depth_of], dtype=np.float64)
        for side in (I, J):
            z = np.zeros(len(I))
            for cam_id in np.unique(cam_of[side]):
                sel = cam_of[side] == cam_id
                T = cameras[int(cam_id)].T_cam_from_world
                z[sel] = mid[sel] @ T[2, :3] + T[2, 3]
            if cfg.min_depth_mm is not None:
                ok &= z >= cfg.min_depth_mm
            if cfg.depth_tolerance_fraction is not None:
                d = depth[side]
                ok &= np.isnan(d) | (np.abs(z - d) <= cfg.depth_tolerance_fraction * diam)
    idx = np.flatnonzero(ok)
    order = idx[np.lexsort((J[idx], I[idx], -score[idx]))]
    return [
        _Pair(int(I[p]), int(J[p]), int(obj_ids[best[p]]), float(score[p]), mid[p], float(miss[p]))
        for p in order
    ]


def _cluster(
    pairs: Sequence[_Pair], ms: Sequence[Masklet], diameters: Mapping[int, float]
) -> list[_Cluster]:
    clusters: list[_Cluster] = []
    by_class: dict[int, list[int]] = {}
    owner: dict[int, int] = {}  # masklet index -> cluster index
    for p in pairs:
        ci, cj = owner.get(p.i), owner.get(p.j)
        diam = float(diameters[p.obj_id])
        cam_i, cam_j = ms[p.i].cam_id, ms[p.j].cam_id
        if ci is not None and cj is not None:
            c = clusters[ci]
            if ci == cj and c.obj_id == p.obj_id and np.linalg.norm(p.midpoint - c.center) <= diam:
                c.add_pair(p.midpoint, p.miss)
            continue
        if ci is not None or cj is not None:
            if ci is not None:
                k, new, new_cam = ci, p.j, cam_j
            else:
                k, new, new_cam = int(cj or 0), p.i, cam_i
            c = clusters[k]
            if (
                c.obj_id == p.obj_id
                and new_cam not in c.members
                and np.linalg.norm(p.midpoint - c.center) <= diam
            ):
                c.members[new_cam] = new
                c.add_pair(p.midpoint, p.miss)
                owner[new] = k
            continue
        # (1) same class, (2) within the diameter, (3) one masklet per view: closest such
        best_k, best_d = -1, np.inf
        for k in by_class.get(p.obj_id, []):
            c = clusters[k]
            if cam_i in c.members or cam_j in c.members:
                continue
            d = float(np.linalg.norm(p.midpoint - c.center))
            if d <= diam and d < best_d:
                best_k, best_d = k, d
        if best_k < 0:
            clusters.append(_Cluster(p.obj_id, {}, best=p.score))
            best_k = len(clusters) - 1
            by_class.setdefault(p.obj_id, []).append(best_k)
        c = clusters[best_k]
        c.members[cam_i] = p.i
        c.members[cam_j] = p.j
        c.add_pair(p.midpoint, p.miss)
        owner[p.i] = owner[p.j] = best_k
    return clusters


def _monocular_center(
    m: Masklet,
    camera: Camera,
    depth_mm: float | None,
    length_mm: float,
) -> np.ndarray | None:
    """World centre of a single-view instance along the bbox-centre ray: at the masklet's median
    depth, else at the distance where its apparent length (major bbox side) matches `length_mm`."""
    uv = m.bbox_center[None]
    if depth_mm is None:
        _, _, w, h = m.bbox_xywh
        f = float(np.sqrt(camera.K[0, 0] * camera.K[1, 1]))
        x, y = m.bbox_xywh[:2]  # the covariance below does not depend on the window origin
        ys, xs = np.nonzero(m.mask[y : y + h, x : x + w])
        if xs.size < 3:
            return None
        pts = np.stack([xs, ys], axis=1).astype(np.float64)
        ev = np.linalg.eigvalsh(np.cov(pts.T))
        # extent along the principal axis of a uniform bar ~ sqrt(12 * variance)
        length_px = max(float(np.sqrt(12.0 * max(ev[-1], 0.0))), float(max(w, h)) * 0.5, 1.0)
        depth_mm = f * length_mm / length_px
    X_cam = camera.backproject(uv, np.array([depth_mm]))
    return transform_points(camera.T_world_from_cam, X_cam)[0]


def associate(
    masklets: Sequence[Masklet],
    cameras: Mapping[int, Camera],
    diameters: Mapping[int, float],
    config: AssociationConfig | None = None,
    depths: Mapping[int, np.ndarray | None] | None = None,
    lengths_mm: Mapping[int, float] | None = None,
) -> list[Instance3D]:
    """Cluster scored masklets of several views into 3D instances.

    Args:
        masklets: scored masklets of all views (`class_scores` filled; empty ones are ignored).
        cameras: cam_id -> Camera (world extrinsics, mm) for every masklet's view.
        diameters: obj_id -> instrument diameter, mm.
        config: see `AssociationConfig` (default: the paper's algorithm).
        depths: cam_id -> (H, W) depth mm (0 = missing) or None; used by the depth gate and the
            monocular fallback.
        lengths_mm: obj_id -> typical apparent length (e.g. `TemplateSet.median_length_mm`) for
            the monocular fallback without depth; default the diameter.
    Returns:
        Instances, best score first; each has one masklet per supporting view and the miss
        distances of its accepted pairs (mm).
    """
    cfg = config or AssociationConfig()
    ms = [m for m in masklets if m.class_scores]
    for m in ms:
        if m.cam_id not in cameras:
            raise ValueError(f"cameras has no entry for cam_id {m.cam_id}")
    need_depth = cfg.depth_tolerance_fraction is not None or cfg.monocular
    depth_of: list[float | None] = [None] * len(ms)
    if depths is not None and need_depth:
        for k, m in enumerate(ms):
            d = depths.get(m.cam_id)
            if d is not None:
                x, y, w, h = m.bbox_xywh  # the mask lies inside its bbox
                depth_of[k] = median_masked_depth(
                    d[y : y + h, x : x + w], m.mask[y : y + h, x : x + w]
                )
    pairs = _pair_table(ms, cameras, diameters, cfg, depth_of)
    groups = _cluster(pairs, ms, diameters)
    if cfg.monocular:
        used = {k for c in groups for k in c.members.values()}
        for k, m in enumerate(ms):
            if k in used:
                continue
            best = m.best_class
            if best is None or best[1] < cfg.monocular_min_score:
                continue
            obj, sc = best
            length = float((lengths_mm or {}).get(obj, diameters[obj]))
            center = _monocular_center(m, cameras[m.cam_id], depth_of[k], length)
            if center is None:
                continue
            groups.append(_Cluster(obj, {m.cam_id: k}, best=sc * sc, total=center))
    instances = [_instance(c, ms, cameras, cfg) for c in groups]
    instances.sort(key=lambda inst: -inst.score)
    return instances


def _instance(
    c: _Cluster, ms: Sequence[Masklet], cameras: Mapping[int, Camera], cfg: AssociationConfig
) -> Instance3D:
    """The instance of a cluster (or of one monocular masklet), scored under `cfg.rescore`."""
    members = {cam: ms[k] for cam, k in sorted(c.members.items())}
    member_scores: dict[int, float] = {}
    if cfg.rescore == "support":
        mean_sc = float(np.mean([m.class_scores.get(c.obj_id, 0.0) for m in members.values()]))
        score = mean_sc**2 * _support(len(members), cfg)
        sup = _support(len(members), cfg, cfg.member_factor)
        promote = 2 <= len(members) < cfg.member_blend_views
        w = cfg.member_promote if promote else cfg.member_blend
        if len(cameras) < cfg.member_rescore_min_views:
            sup, w = 1.0, 0.0
        evidence = {cam: _evidence(m, c.obj_id) for cam, m in members.items()}
        known = [e for e in evidence.values() if e is not None]
        mean_ev = float(np.mean(known)) if known else 0.0
        member_scores = {}
        for cam, m in members.items():
            own = m.class_scores.get(c.obj_id, 0.0)
            e = evidence[cam]
            if e is None:  # not a descriptor score: nothing to re-weigh
                member_scores[cam] = own
                continue
            pool = (mean_ev / e) ** w if e > 0 and w > 0 else 1.0
            member_scores[cam] = own * (max(1.0, pool) if promote else pool) * sup
    elif len(members) == 1:  # monocular: S_c^2 * monocular_factor
        score = c.best * cfg.monocular_factor
    else:
        score = c.best
    return Instance3D(c.obj_id, c.center, float(score), members, list(c.misses), member_scores)


def _evidence(m: Masklet, obj_id: int) -> float | None:
    """m's class evidence for obj_id (`Masklet.class_evidence`), None when it has none."""
    if m.class_evidence is None or obj_id not in m.class_evidence:
        return None
    return float(m.class_evidence[obj_id])


def instance_score(
    obj_id: int,
    members: Mapping[int, Masklet],
    config: AssociationConfig,
) -> float:
    """Score of an instance from its members' S_c under `config` (as `associate` scores them,
    with the best pair taken as the two best members): "none": product of the two best S_c
    (one member: S_c^2 * monocular_factor); "support": mean S_c squared times support(k)."""
    scs = sorted((float(m.class_scores.get(obj_id, 0.0)) for m in members.values()), reverse=True)
    if not scs:
        return 0.0
    if config.rescore == "support":
        return float(np.mean(scs)) ** 2 * _support(len(scs), config)
    if len(scs) == 1:
        return scs[0] ** 2 * config.monocular_factor
    return scs[0] * scs[1]


def metric_rescore(
    instances: Sequence[Instance3D],
    views: Mapping[int, View],
    descriptor: Descriptor,
    bank: TemplateBank,
    config: AssociationConfig | None = None,
    scoring: ScoringConfig | None = None,
    only_without_depth: bool = True,
) -> list[Instance3D]:
    """Re-score multi-view instances with the metric size implied by their triangulated centre.

    Without depth a masklet's physical size is unknown when it is scored; once an instance is
    triangulated, the centre's depth in each view gives it (`crop_masklet(distance_mm=...)`).
    Each member's S_c for the instance's class is recomputed with that scale (in place) and the
    instance re-scored (`instance_score`). Classes never change: a chance ray crossing gives a
    wrong distance, hence a size mismatch and a lower score, never another class.

    Args:
        instances: output of `associate`; single-view instances are left as they are.
        views: cam_id -> View (rgb, camera; depth).
        descriptor, bank: the scoring backend and its templates.
        only_without_depth: skip views that have depth (their masklets already had a scale).
    Returns:
        The instances, re-scored, best first.
    """
    cfg = config or AssociationConfig()
    scfg = scoring or ScoringConfig()
    bank.check_descriptor(descriptor)
    out = []
    for inst in instances:
        if len(inst.masklets) < 2 or inst.obj_id not in bank.obj_ids:
            out.append(inst)
            continue
        col = bank.obj_ids.index(inst.obj_id)
        changed = False
        for cam_id, m in inst.masklets.items():
            view = views.get(cam_id)
            if view is None or (only_without_depth and view.depth is not None):
                continue
            z = float(transform_points(view.camera.T_cam_from_world, inst.center_world[None])[0, 2])
            if z <= 0:
                continue
            q = describe_masklets([m], view, descriptor, bank, scfg, distances_mm=[z])
            m.class_scores[inst.obj_id] = float(class_scores(q, bank, scfg.top_k)[0, col])
            if m.class_evidence is not None:
                m.class_evidence[inst.obj_id] = m.class_scores[inst.obj_id]
            changed = True
        if changed:
            member_scores = {}
            if cfg.rescore == "support":
                sup = 1.0
                if len(views) >= cfg.member_rescore_min_views:
                    sup = _support(len(inst.masklets), cfg, cfg.member_factor)
                member_scores = {
                    cam: float(m.class_scores.get(inst.obj_id, 0.0))
                    * (1.0 if m.class_evidence is None else sup)
                    for cam, m in inst.masklets.items()
                }
            inst = Instance3D(
                inst.obj_id,
                inst.center_world,
                instance_score(inst.obj_id, inst.masklets, cfg),
                inst.masklets,
                inst.miss_distances,
                member_scores,
            )
        out.append(inst)
    out.sort(key=lambda i: -i.score)
    return out


def _support(k: int, cfg: AssociationConfig, factor: float | None = None) -> float:
    """factor ** ((n - k) / (n - 1)) for k < n views, 1 from n views on; n = support_views;
    factor: monocular_factor by default."""
    f = cfg.monocular_factor if factor is None else factor
    n = cfg.support_views
    if k >= n:
        return 1.0
    return float(f ** ((n - k) / (n - 1)))


def calibration_sanity(instances: Sequence[Instance3D]) -> float:
    """Median ray miss distance (mm) over the accepted pairs of all instances; NaN if none.
    Large values (vs. the instruments' size) point at wrong extrinsics or time offsets."""
    d = [x for inst in instances for x in inst.miss_distances]
    return float(np.median(d)) if d else float("nan")
