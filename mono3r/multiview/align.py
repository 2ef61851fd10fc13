"""Global alignment: bring every pair's pointmaps into one world frame (DUSt3R §3.4).

Unknowns per image ``v``: depth map ``d_v (H, W)``, camera-to-world pose ``(R_v, t_v)``,
focal ``f_v`` (square pixels, principal point fixed, by default the image centre; bounded to
``[0.1, 20] * max(H, W)`` pixels, i.e. a field of view of about 3 to 157 degrees); per pair
``e``: a Sim(3) ``T_e`` from the world to the pair's frame. Objective::

    sum_e sum_{v in e} sum_p  w_e,v(p) * || X_v(p) - T_e^-1(P_e,v(p)) ||,     w = log(conf)

with ``X_v(p) = R_v (d_v(p) K_v^-1 [p; 1]) + t_v`` (OpenCV axes, pixel centres at +0.5), and
the scale gauge fixed by the pair scales' geometric mean = 1, as in DUSt3R. Each step fits in
the pair's frame with per-pair weights ``1 / s_e^2`` held from the previous fit: in that form
no step can lower the cost by shrinking the scene (which a world-frame squared fit with
free scales would), so renormalising the gauge never undoes progress.

Solver. Instead of hundreds of Adam steps over all unknowns, each block has a closed form:
1. every ``T_e``: a weighted Umeyama fit of the world points to the pair's points (batched
   over pairs; on a 2x2-subsampled pixel grid except in the last ``full_res_iters`` iterations,
   which use every pixel);
2. every image's target ``Y_v``: the weighted mean of ``T_e^-1(P_e,v)``, the exact minimiser
   over a free ``X_v``;
3. every camera: a weighted rigid Procrustes fit of ``d * ray`` to ``Y_v`` gives ``(R_v, t_v)``;
   in the camera frame, each pixel's depth and the image's focal are alternating
   least-squares solutions;
4. the world is rescaled so the pair scales have geometric mean 1 (a pure gauge choice).
With ``robust`` (default), the non-squared distance of DUSt3R's objective is handled by
iteratively re-weighted least squares (weights ``w / max(r, eps)``).
Initialisation: from the most confident pair (score: product of mean confidences), views are
attached in maximum-spanning-tree (Prim) order; each new view is placed by *every* pair that
links it to views already placed, and the medoid of those placements is kept, so a single
inconsistent pair cannot derail the start. Focal comes from the pointmaps.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from ..geometry.pointmaps import rotate
from ..geometry.sim3 import umeyama


@dataclass
class PairPredictions:
    """Network outputs for ``E`` pairs of images of one size ``(H, W)``.

    edges ``(E, 2)`` long (view 1, view 2); pts1/pts2 ``(E, H, W, 3)`` both in view 1's frame;
    conf1/conf2 ``(E, H, W)`` (>= 1).
    """

    edges: torch.Tensor
    pts1: torch.Tensor
    pts2: torch.Tensor
    conf1: torch.Tensor
    conf2: torch.Tensor

    @property
    def num_views(self) -> int:
        return int(self.edges.max()) + 1


@dataclass
class AlignResult:
    """World geometry. cam2world ``(V, 4, 4)`` OpenCV axes; K ``(V, 3, 3)`` pixels (centres at
    +0.5); depth ``(V, H, W)``; pts3d ``(V, H, W, 3)`` world; conf ``(V, H, W)`` (max over pairs)."""

    cam2world: torch.Tensor
    K: torch.Tensor
    depth: torch.Tensor
    pts3d: torch.Tensor
    conf: torch.Tensor
    edge_scale: torch.Tensor
    history: list[dict] = field(default_factory=list)

    @property
    def focals(self) -> torch.Tensor:
        return self.K[:, 0, 0]


def _pixel_offsets(h, w, pp, dtype, device):
    """``(V, H, W)`` pixel-centre offsets ``a = u + 0.5 - cx``, ``b = v + 0.5 - cy``."""
    u = torch.arange(w, dtype=dtype, device=device) + 0.5
    v = torch.arange(h, dtype=dtype, device=device) + 0.5
    a = u[None, None, :] - pp[:, 0, None, None]
    b = v[None, :, None] - pp[:, 1, None, None]
    return a.expand(-1, h, -1), b.expand(-1, -1, w)


def estimate_focal(pts_cam: torch.Tensor, weights: torch.Tensor, pp: torch.Tensor) -> torch.Tensor:
    """Least-squares focal ``(V,)`` from camera-frame pointmaps ``(V, H, W, 3)`` (z > 0 used)."""
    v, h, w, _ = pts_cam.shape
    a, b = _pixel_offsets(h, w, pp, pts_cam.dtype, pts_cam.device)
    z = pts_cam[..., 2]
    ok = (z > 1e-8) & (weights > 0)
    x, y = pts_cam[..., 0] / z.clamp_min(1e-8), pts_cam[..., 1] / z.clamp_min(1e-8)
    wt = weights * ok
    num = (wt * (x * a + y * b)).sum((1, 2))
    den = (wt * (x * x + y * y)).sum((1, 2)).clamp_min(1e-12)
    return (num / den).clamp_min(1e-3)


def _max_spanning_tree(n: int, score: dict[tuple[int, int], float]) -> list[tuple[int, int]]:
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    tree = []
    for (i, j), _ in sorted(score.items(), key=lambda kv: -kv[1]):
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[ri] = rj
            tree.append((i, j))
    return tree


def _rigid(src: torch.Tensor, dst: torch.Tensor, w: torch.Tensor):
    s, R, t = umeyama(src, dst, w, with_scale=False)
    return R, t


class _Problem:
    """Flattened, batched view of the pair predictions (memory: the pairs once, plus targets)."""

    def __init__(self, pairs: PairPredictions, n_views: int, min_conf: float):
        e = pairs.edges.shape[0]
        self.h, self.w = pairs.pts1.shape[1:3]
        n = self.h * self.w
        self.edges = pairs.edges.long()
        self.n_views = n_views
        self.pts = torch.cat([pairs.pts1.reshape(e, n, 3), pairs.pts2.reshape(e, n, 3)], dim=1).float()
        conf = torch.cat([pairs.conf1.reshape(e, n), pairs.conf2.reshape(e, n)], dim=1).float()
        self.weight = torch.where(conf >= min_conf, conf.clamp_min(1).log(), torch.zeros_like(conf))
        self.conf_max = torch.ones(n_views, n)
        for e, (a, b) in enumerate(self.edges.tolist()):
            self.conf_max[a] = torch.maximum(self.conf_max[a], conf[e, :n])
            self.conf_max[b] = torch.maximum(self.conf_max[b], conf[e, n:])

    def gather_world(self, X: torch.Tensor, index: torch.Tensor | None = None, edges: slice = slice(None)):
        """``X (V, N, 3)`` -> world points of the chosen edges ``(e, 2N, 3)`` (or at ``index`` of ``2N``)."""
        ed = self.edges[edges]
        if index is None:
            return torch.cat([X[ed[:, 0]], X[ed[:, 1]]], dim=1)
        n = self.h * self.w
        first = index[index < n]
        second = index[index >= n] - n
        return torch.cat([X[ed[:, 0]][:, first], X[ed[:, 1]][:, second]], dim=1)

    def subsample_index(self, step: int = 2) -> torch.Tensor:
        """Indices into ``2N`` of a ``step x step`` sub-grid of both views' pixels."""
        grid = torch.arange(self.h * self.w).reshape(self.h, self.w)[::step, ::step].flatten()
        return torch.cat([grid, grid + self.h * self.w])

    def accumulate(
        self, acc: torch.Tensor, wacc: torch.Tensor, values: torch.Tensor, weights: torch.Tensor, edges: slice
    ) -> None:
        """Add the weighted per-edge values ``(e, 2N, 3)`` into per-view sums ``(V, N, 3)`` / ``(V, N)``."""
        n = self.h * self.w
        ed = self.edges[edges]
        for k in range(2):
            sl = slice(k * n, (k + 1) * n)
            acc.index_add_(0, ed[:, k], weights[:, sl, None] * values[:, sl])
            wacc.index_add_(0, ed[:, k], weights[:, sl])


def global_align(
    pairs: PairPredictions,
    n_views: int | None = None,
    iters: int = 14,
    min_conf: float = 1.0,
    known_focals: torch.Tensor | None = None,
    known_cam2world: torch.Tensor | None = None,
    principal_points: torch.Tensor | None = None,
    robust: bool = True,
    camera_rounds: int = 30,
    full_res_iters: int = 10,
    edge_chunk: int = 16,
    progress: bool = False,
) -> AlignResult:
    """Align ``pairs`` into one world. ``known_focals (V,)`` px and ``known_cam2world (V, 4, 4)``
    are kept fixed; ``principal_points (V, 2)`` px (default: the image centre)."""
    t_start = time.perf_counter()
    n_views = n_views or pairs.num_views
    prob = _Problem(pairs, n_views, min_conf)
    h, w, n = prob.h, prob.w, prob.h * prob.w
    dev, dt = prob.pts.device, prob.pts.dtype
    pp = (
        principal_points.to(dt)
        if principal_points is not None
        else torch.tensor([[w / 2, h / 2]], dtype=dt).expand(n_views, 2)
    )
    a, b = (t.reshape(n_views, n) for t in _pixel_offsets(h, w, pp, dt, dev))
    missing = set(range(n_views)) - set(prob.edges.flatten().tolist())
    if missing:
        raise ValueError(f"views {sorted(missing)} appear in no pair: the pair graph must connect all images")

    # ---- initialisation: maximum spanning tree -----------------------------------------
    mean_conf = torch.stack([pairs.conf1.flatten(1).mean(1), pairs.conf2.flatten(1).mean(1)], 1).prod(1)
    best: dict[tuple[int, int], tuple[float, int]] = {}
    for e, (i, j) in enumerate(prob.edges.tolist()):
        key = (min(i, j), max(i, j))
        if key not in best or mean_conf[e] > best[key][0]:
            best[key] = (float(mean_conf[e]), e)
    tree = _max_spanning_tree(n_views, {k: v[0] for k, v in best.items()})
    if len(tree) != n_views - 1:
        raise ValueError("the pair graph is not connected: global alignment needs every image linked")
    X = torch.zeros(n_views, n, 3, dtype=dt, device=dev)
    root_e = max(best.values(), key=lambda v: v[0])[1]
    i0, j0 = prob.edges[root_e].tolist()
    X[i0], X[j0] = prob.pts[root_e, :n], prob.pts[root_e, n:]
    known = {i0, j0}
    edge_list = prob.edges.tolist()
    while len(known) < n_views:
        # Prim: the unplaced view with the most confident pair to a placed one.
        links = [(float(mean_conf[e]), e) for e, (i, j) in enumerate(edge_list) if (i in known) != (j in known)]
        _, e_best = max(links)
        new = edge_list[e_best][1] if edge_list[e_best][0] in known else edge_list[e_best][0]
        candidates, cand_w = [], []
        for e, (i, j) in enumerate(edge_list):
            if new not in (i, j) or ((i if j == new else j) not in known):
                continue
            old_slot, new_slot = (slice(0, n), slice(n, 2 * n)) if j == new else (slice(n, 2 * n), slice(0, n))
            old = i if j == new else j
            sim = umeyama(prob.pts[e, old_slot], X[old], prob.weight[e, old_slot])
            candidates.append(sim.apply(prob.pts[e, new_slot]))
            cand_w.append(prob.weight[e, new_slot])
        if len(candidates) > 2:
            cands = torch.stack(candidates)
            wsum = torch.stack(cand_w).mean(0)
            dist = torch.stack([((cands - c).norm(dim=-1) * wsum).sum(1) for c in cands]).sum(1)
            X[new] = cands[int(dist.argmin())]
        else:
            X[new] = candidates[0]
        known.add(new)

    # Camera-frame pointmap per view: its best pair in which it is view 1.
    pts_cam = torch.zeros(n_views, n, 3, dtype=dt, device=dev)
    wcam = torch.zeros(n_views, n, dtype=dt, device=dev)
    best_score = torch.full((n_views,), -1.0)
    for e, (i, _) in enumerate(prob.edges.tolist()):
        if mean_conf[e] > best_score[i]:
            best_score[i] = mean_conf[e]
            pts_cam[i], wcam[i] = prob.pts[e, :n], prob.weight[e, :n]
    # Focal lengths outside ~3..157 degrees of field of view are not cameras; bound them.
    focal_range = (0.1 * max(h, w), 20.0 * max(h, w))
    if known_focals is not None:
        focal = known_focals.to(dt).clone()
    else:
        focal = estimate_focal(pts_cam.reshape(n_views, h, w, 3), wcam.reshape(n_views, h, w), pp)
        no_cam = best_score < 0
        focal[no_cam] = float(max(h, w))
        focal = focal.clamp(*focal_range)
    # Pose and depth from the Sim(3) between the camera-frame points and the world points.
    sim = umeyama(pts_cam, X, wcam)
    R, t = sim.R, sim.t
    if known_cam2world is not None:
        # Bring the tree's world into the known one through the camera centres.
        to_known = umeyama(t, known_cam2world[:, :3, 3].to(dt))
        X = to_known.apply(X[None].expand(1, -1, -1, -1).reshape(1, -1, 3)).reshape(X.shape)
        R, t = known_cam2world[:, :3, :3].to(dt), known_cam2world[:, :3, 3].to(dt)
    depth = rotate(X - t[:, None], R.transpose(1, 2))[..., 2]

    def world(depth, focal, R, t):
        cam = torch.stack([depth * a / focal[:, None], depth * b / focal[:, None], depth], dim=-1)
        return rotate(cam, R) + t[:, None]

    history = []
    irls = torch.ones_like(prob.weight)
    resid = torch.empty_like(prob.weight)
    sub = prob.subsample_index()
    X = world(depth, focal, R, t)
    n_edges = prob.edges.shape[0]
    edge_w = torch.ones(n_edges, 1, dtype=dt, device=dev)
    # Pairs are processed in chunks so temporaries scale with the chunk, not with the graph.
    chunks = [slice(k, min(k + edge_chunk, n_edges)) for k in range(0, n_edges, edge_chunk)]
    bar = tqdm(total=iters, desc="global alignment", disable=not progress, unit="it")
    for it in range(iters + 1):
        # 1. pair Sim(3)s, world -> pair frame (closed form, batched). The 1/s_e^2 weights (from
        # the previous fit, held fixed) turn pair-frame residuals into world units. The last fits
        # use every pixel (the exact block optimum), earlier ones a 2x2 sub-grid.
        full = it >= iters - full_res_iters
        sims = []
        for sl in chunks:
            wgt = prob.weight[sl] * irls[sl] * edge_w[sl]
            if full:
                sim = umeyama(prob.gather_world(X, edges=sl), prob.pts[sl], wgt)
            else:
                sim = umeyama(prob.gather_world(X, sub, edges=sl), prob.pts[sl][:, sub], wgt[:, sub])
            sims.append(sim)
            resid[sl] = (sim.inverse_apply(prob.pts[sl]) - prob.gather_world(X, edges=sl)).norm(dim=-1)
        scales = torch.cat([sim.s for sim in sims])
        edge_w = scales[:, None].square().reciprocal()
        loss = float((prob.weight * resid).sum() / prob.weight.sum().clamp_min(1e-12))
        history.append({"iter": it, "loss": loss, "time": time.perf_counter() - t_start})
        if it == iters:
            break
        if robust:
            eps = 1e-2 * loss + 1e-12
            irls = 1.0 / resid.clamp_min(eps)
            irls = irls * (prob.weight.sum() / (prob.weight * irls).sum().clamp_min(1e-12))
        # 2. per-view targets: weighted means of the pair predictions in world units
        acc = X.new_zeros(n_views, n, 3)
        W = X.new_zeros(n_views, n)
        for sl, sim in zip(chunks, sims):
            prob.accumulate(acc, W, sim.inverse_apply(prob.pts[sl]), prob.weight[sl] * irls[sl], sl)
        Y = acc / W.clamp_min(1e-12)[..., None]
        # 3. cameras: pose by Procrustes, then depth & focal in the camera frame (a few rounds:
        # these blocks are coupled and cost V*N, not E*N)
        for _ in range(camera_rounds):
            if known_cam2world is None:
                cam = torch.stack([depth * a / focal[:, None], depth * b / focal[:, None], depth], dim=-1)
                R, t = _rigid(cam, Y, W)
            Z = rotate(Y - t[:, None], R.transpose(1, 2))
            g = (1.0 / focal)[:, None]
            new_depth = (g * (a * Z[..., 0] + b * Z[..., 1]) + Z[..., 2]) / (g * g * (a * a + b * b) + 1)
            depth = torch.where(W > 0, new_depth, depth)
            if known_focals is None:
                num = (W * depth * depth * (a * a + b * b)).sum(1)
                den = (W * depth * (a * Z[..., 0] + b * Z[..., 1])).sum(1)
                focal = torch.where(den > 0, num / den.clamp_min(1e-12), focal).clamp(*focal_range)
        # 4. scale gauge (the objective does not depend on it)
        if known_cam2world is None:
            c = torch.exp(scales.log().mean())
            depth, t = depth * c, t * c
        X = world(depth, focal, R, t)
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.5f}")
    bar.close()

    K = torch.zeros(n_views, 3, 3, dtype=dt)
    K[:, 0, 0] = K[:, 1, 1] = focal
    K[:, :2, 2] = pp
    K[:, 2, 2] = 1
    c2w = torch.eye(4, dtype=dt).repeat(n_views, 1, 1)
    c2w[:, :3, :3], c2w[:, :3, 3] = R, t
    return AlignResult(
        cam2world=c2w,
        K=K,
        depth=depth.reshape(n_views, h, w),
        pts3d=X.reshape(n_views, h, w, 3),
        conf=prob.conf_max.reshape(n_views, h, w),
        edge_scale=scales,
        history=history,
    )
