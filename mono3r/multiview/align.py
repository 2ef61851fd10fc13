"""Global alignment: bring every pair's pointmaps into one world frame (DUSt3R §3.4).

Unknowns per image ``v``: depth map ``d_v (H, W)``, camera-to-world pose ``(R_v, t_v)``,
focal ``f_v`` (square pixels, principal point fixed, by default the image centre; bounded to
``[0.1, 20] * max(H, W)`` pixels, i.e. a field of view of about 3 to 157 degrees); per pair
``e``: a Sim(3) ``T_e`` from the world to the pair's frame. Objective::

    sum_e sum_{v in e} sum_p  w_e,v(p) * || X_v(p) - T_e^-1(P_e,v(p)) ||,     w = log(conf)

with ``X_v(p) = R_v (d_v(p) K_v^-1 [p; 1]) + t_v`` (OpenCV axes, pixel centres at +0.5), and
the scale gauge fixed by the pair scales' geometric mean = 1, as in DUSt3R.

Solver. Instead of hundreds of Adam steps over all unknowns, each block has a closed form:
1. every ``T_e``: a weighted Umeyama fit of the world points to the pair's points, all pairs
   at once. Fitting in the pair's frame weighs pair ``e`` by ``s_e^2`` relative to world
   units, a constant per pair, which leaves each pair's optimum unchanged;
2. every image's target ``Y_v``: the weighted mean of ``T_e^-1(P_e,v)``, the exact minimiser
   over a free ``X_v``;
3. every camera: pose and focal by Levenberg-Marquardt on ``sum_p W |R (d_p ray_p) + t - Y_v|^2``
   with each pixel's depth eliminated in closed form (:func:`_fit_cameras`; warm-started, one
   step per iteration). Alternating Procrustes pose / depth / focal updates instead crawl
   along the focal-versus-distance valley: 30 rounds per iteration left the focal at 0.016 %
   and the camera centres at 0.049 % on ``ga_case_10v_224``, in 3.6 s, against 0.0075 % and
   0.029 % in 2.8 s here;
4. the world is rescaled so the pair scales have geometric mean 1 (a pure gauge choice).
Between 1 and 2, a pose-graph step (:func:`_pose_graph_step`) moves every view and pair by a
small Sim(3) at once, solved from the moments of step 1: blocks 1-3 alone straighten a bent
chain of views by about one pair per iteration, so long sequences would need hundreds.
Iterations stop when the loss stops changing (``tol``).
With ``robust`` (default), the non-squared distance of DUSt3R's objective is handled by
iteratively re-weighted least squares (weights ``w / max(r, eps)``).

Layout. The pair points are regrouped per view, coordinates first (``(S, 3, N)``: x, y, z
for the ``S`` pair slots a view appears in, float32; weights and IRLS weights float16: 16 bytes
per slot and pixel, as many as the predictions), so the per-pixel work is contiguous passes and
the sums over pixels (Umeyama's moments, the weighted means of step 2) are matrix products.
``stride`` k runs the iterations on every k-th pixel and then fits every pixel once.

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
from ..geometry.rotation import rotvec_to_matrix, skew
from ..geometry.sim3 import Moments, sim3_from_moments, umeyama
from ..models.memory import activations_in_heap


@dataclass
class PairPredictions:
    """Network outputs for ``E`` pairs of images of one size ``(H, W)``.

    edges ``(E, 2)`` long (view 1, view 2); pts1/pts2 ``(E, H, W, 3)`` both in view 1's frame;
    conf1/conf2 ``(E, H, W)`` (>= 1). float32, or float16 to halve their memory (alignment
    computes in float32 either way).
    """

    edges: torch.Tensor
    pts1: torch.Tensor
    pts2: torch.Tensor
    conf1: torch.Tensor
    conf2: torch.Tensor

    @property
    def num_views(self) -> int:
        return int(self.edges.max()) + 1

    def select(self, index) -> PairPredictions:
        """The pairs at ``index`` (a list or tensor of pair indices, in that order), e.g. a
        sub-graph of the pairs already computed."""
        return PairPredictions(*(t[index] for t in (self.edges, self.pts1, self.pts2, self.conf1, self.conf2)))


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


def _pixel_offsets(h, w, pp, dtype, device, stride: int = 1):
    """``(V, H, W)`` pixel-centre offsets ``a = u + 0.5 - cx``, ``b = v + 0.5 - cy`` of a grid of
    every ``stride``-th pixel (``u = stride * column``), in full-resolution pixels."""
    u = torch.arange(w, dtype=dtype, device=device) * stride + 0.5
    v = torch.arange(h, dtype=dtype, device=device) * stride + 0.5
    a = u[None, None, :] - pp[:, 0, None, None]
    b = v[None, :, None] - pp[:, 1, None, None]
    return a.expand(-1, h, -1), b.expand(-1, -1, w)


def estimate_focal(pts_cam: torch.Tensor, weights: torch.Tensor, pp: torch.Tensor, stride: int = 1) -> torch.Tensor:
    """Least-squares focal ``(V,)`` from camera-frame pointmaps ``(V, H, W, 3)`` (z > 0 used) on
    a grid of every ``stride``-th pixel (focal and ``pp`` in full-resolution pixels)."""
    v, h, w, _ = pts_cam.shape
    a, b = _pixel_offsets(h, w, pp, pts_cam.dtype, pts_cam.device, stride)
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


@dataclass
class _ViewSlots:
    """One view's share of the pair predictions: the ``S`` slots (edge, half) it appears in.

    ``edge (S,)``, ``half (S,)`` (0: the view is the edge's view 1); ``pts (S, 3, N)`` float32
    rows x, y, z (pair frame, minus the edge's centre);
    ``weight (S, N)`` float16 log-confidence (0 below ``min_conf``); ``irls (S, N)`` float16, the
    IRLS weight times the last pass's eps, ``weight * eps / max(r, eps)``, which lies in
    ``[0, weight]`` and so fits float16 whatever eps is. 16 bytes per slot and pixel in all, as
    many as the pair predictions themselves. Coordinates-first rows make every per-pixel step a
    contiguous pass and every sum over pixels a matrix product.
    """

    edge: torch.Tensor
    half: torch.Tensor
    pts: torch.Tensor
    weight: torch.Tensor
    irls: torch.Tensor


def _confidence_weight(conf: torch.Tensor, min_conf: float) -> torch.Tensor:
    conf = conf.float()
    return torch.where(conf >= min_conf, conf.clamp_min(1).log(), torch.zeros_like(conf))


def _view_slots(pairs: PairPredictions, n_views: int, min_conf: float, centre: torch.Tensor) -> list[_ViewSlots]:
    n = pairs.pts1.shape[1] * pairs.pts1.shape[2]
    slots = []
    for v in range(n_views):
        first = (pairs.edges[:, 0] == v).nonzero().flatten().tolist()
        second = (pairs.edges[:, 1] == v).nonzero().flatten().tolist()
        halves = [(e, 0) for e in first] + [(e, 1) for e in second]
        edge = torch.tensor([e for e, _ in halves], dtype=torch.long)
        pts = torch.empty(len(halves), 3, n)
        weight = torch.empty(len(halves), n, dtype=torch.float16)
        # Slot by slot: no temporary of all of a view's slots at once is ever made.
        for k, (e, half) in enumerate(halves):
            src = (pairs.pts1 if half == 0 else pairs.pts2)[e].reshape(n, 3)
            torch.sub(src.T.float(), centre[e][:, None], out=pts[k])
            conf = (pairs.conf1 if half == 0 else pairs.conf2)[e].reshape(n)
            weight[k] = _confidence_weight(conf, min_conf)
        half = torch.tensor([h for _, h in halves], dtype=torch.long)
        slots.append(_ViewSlots(edge, half, pts, weight, weight.clone()))
    return slots


def _slot_residuals(
    edge: torch.Tensor, pts: torch.Tensor, G: torch.Tensor, xa: torch.Tensor, scales: torch.Tensor
) -> torch.Tensor:
    """``(S, N)`` distances ``|p - (s R x + t)| / s`` (world units) of one view's slots ``edge (S,)``
    with pair points ``pts (S, 3, N)``, from the pair Sim(3)s ``G (E, 3, 4) = [s R | t]`` and the
    view's centred world points ``xa (>=4, N)`` (rows x, y, z, 1)."""
    k, n = len(edge), pts.shape[-1]
    q = (G[edge].view(3 * k, 4) @ xa[:4]).view(k, 3, n)
    torch.sub(pts, q, out=q)
    # The norm over the (strided) coordinate rows as three contiguous passes: ~50x faster than
    # vector_norm(dim=1) here.
    r = q[:, 0].square()
    r.addcmul_(q[:, 1], q[:, 1]).addcmul_(q[:, 2], q[:, 2]).sqrt_()
    return r.div_(scales[edge][:, None])


def _edge_sims(moments: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-edge Sim(3) ``(s (E,), R (E, 3, 3), t (E, 3))`` from raw weighted sums ``(E, 4, 5)``:
    ``[sum w p x^T, sum w p, .]`` over ``[sum w x^T, sum w, sum w |x|^2]`` (``p`` pair points,
    ``x`` world points). Centred in float64: the sums are float32 matrix products."""
    m = moments.double()
    wsum = m[:, 3, 3].clamp_min(1e-300)
    mx, my = m[:, 3, :3] / wsum[:, None], m[:, :3, 3] / wsum[:, None]
    cov = m[:, :3, :3] / wsum[:, None, None] - my[:, :, None] * mx[:, None, :]
    var_x = m[:, 3, 4] / wsum - mx.square().sum(1)
    sim = sim3_from_moments(Moments(m[:, 3, 3], mx, my, cov, var_x))
    return sim.s.float(), sim.R.float(), sim.t.float()


# The pose-graph step linearises every motion about the current cameras, so it is trusted only
# near them: the views' joint step is shortened to at most this rotation (rad), log-scale and
# shift (in RMS radii of the world points), each pair's step likewise. Poor pairs can make the
# plain Gauss-Newton step enormous (measured on a held-out sequence: rotation 11.0 rad,
# log-scale 24.7, after which the alignment diverged and a pair lost all its weight); the
# largest first steps of four ordinary sequences were 0.11, 0.44 and 0.55, so these limits
# leave such sequences exactly as they were.
POSE_STEP_MAX_ROTATION = 1.0
POSE_STEP_MAX_LOG_SCALE = 1.0
POSE_STEP_MAX_SHIFT = 1.0


def _trusted_step_factor(xi: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """``(...)`` factor in (0, 1] that shortens steps ``xi (..., 7)`` (``omega, tau, sigma``) to
    the trust limits above; ``radius`` the world's RMS radius (the unit of the shift)."""
    rot = xi[..., :3].norm(dim=-1) / POSE_STEP_MAX_ROTATION
    shift = xi[..., 3:6].norm(dim=-1) / (POSE_STEP_MAX_SHIFT * radius)
    scale = xi[..., 6].abs() / POSE_STEP_MAX_LOG_SCALE
    return 1 / torch.stack([rot, shift, scale], -1).amax(-1).clamp_min(1)


def _pose_graph_step(
    slot_moments: torch.Tensor, slot_yy: torch.Tensor, edges: torch.Tensor, sims, n_views: int, fixed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """One Gauss-Newton step over rigid-plus-scale motions of every view and every pair at once.

    The block iterations move each view toward the mean of its pairs, so a bend along a long
    chain of views straightens by about one pair per iteration. Here every view ``v`` and every
    pair ``e`` get a small Sim(3) ``xi = (omega, tau, sigma)`` acting on centred world points
    as ``y -> y + omega x y + tau + sigma y``; each slot (pair ``e``, view ``v``) costs
    ``sum_p w |y_p - q_p + A(y_p) (xi_v - xi_e)|^2`` with ``q_p`` the pair's point in the world
    and ``A(y) = [-[y]x, I, y]``. That cost is a 7x7 quadratic whose coefficients are moments the
    pair fit already has; the pairs are eliminated in closed form and the ``7V`` system solved
    with view ``fixed`` held (the gauge).

    ``slot_moments (E, 2, 4, 5)``: per pair and half, ``[sum w p y^T, sum w p, sum w p |y|^2]``
    over ``[sum w y^T, sum w, sum w |y|^2]`` (``p`` the pair's centred points, ``y`` the centred
    world points); ``slot_yy (E, 2, 3, 3)``: ``sum w y y^T``; ``sims``: the pairs' ``(s, R, t)``
    with ``p ~ s R y + t``. Returns ``xi`` of the views ``(V, 7)`` and of the pairs ``(E, 7)``,
    shortened to the trust limits ``POSE_STEP_MAX_*``.
    """
    m = slot_moments.double()
    yy = slot_yy.double()
    s, R, t = (x.double()[:, None] for x in sims)  # (E, 1, ...): broadcast over the halves
    wsum = m[..., 3, 3]
    my = m[..., 3, :3]  # sum w y
    P = m[..., :3, :3]  # sum w p y^T
    pw = m[..., :3, 3]  # sum w p
    ss = m[..., 3, 4]  # sum w |y|^2
    # q = R^T (p - t) / s: sum w q and N = sum w y q^T
    Rt = R.transpose(-1, -2)
    q_sum = (Rt @ (pw - t * wsum[..., None])[..., None])[..., 0] / s[..., None]
    N = (P.transpose(-1, -2) - my[..., :, None] * t[..., None, :]) @ R / s[..., None, None]
    cross = torch.stack([N[..., 1, 2] - N[..., 2, 1], N[..., 2, 0] - N[..., 0, 2], N[..., 0, 1] - N[..., 1, 0]], -1)
    eye = torch.eye(3, dtype=m.dtype)
    H = torch.zeros(*m.shape[:2], 7, 7, dtype=m.dtype)
    H[..., :3, :3] = ss[..., None, None] * eye - yy
    H[..., :3, 3:6] = skew(my)
    H[..., 3:6, :3] = -skew(my)
    H[..., 3:6, 3:6] = wsum[..., None, None] * eye
    H[..., 3:6, 6] = my
    H[..., 6, 3:6] = my
    H[..., 6, 6] = ss
    g = torch.cat([-cross, my - q_sum, (ss - N.diagonal(dim1=-2, dim2=-1).sum(-1))[..., None]], -1)
    # Eliminate each pair's xi_e: He xi_e = H1 xi_i + H2 xi_j + g1 + g2.
    He = H.sum(1)
    # relative damping, plus an absolute floor for a pair whose points all lost their weight
    damp = 1e-9 * He.diagonal(dim1=-2, dim2=-1).mean(-1) + 1e-30
    He = He + damp[:, None, None] * torch.eye(7, dtype=m.dtype)
    He_inv = torch.linalg.inv(He)
    gsum = g.sum(1)
    Hg = torch.zeros(7 * n_views, 7 * n_views, dtype=m.dtype)
    gg = torch.zeros(7 * n_views, dtype=m.dtype)
    idx = edges.long()
    for a in range(2):
        rows = (7 * idx[:, a, None] + torch.arange(7)).reshape(-1)
        # g_red_a = g_a - H_a He^-1 (g1 + g2)
        gg.index_add_(0, rows, (g[:, a] - (H[:, a] @ He_inv @ gsum[..., None])[..., 0]).reshape(-1))
        for b in range(2):
            blk = -H[:, a] @ He_inv @ H[:, b]
            if a == b:
                blk = blk + H[:, a]
            r = 7 * idx[:, a, None, None] + torch.arange(7)[None, :, None]
            cidx = 7 * idx[:, b, None, None] + torch.arange(7)[None, None, :]
            Hg.index_put_(
                (r.expand(-1, 7, 7).reshape(-1), cidx.expand(-1, 7, 7).reshape(-1)), blk.reshape(-1), accumulate=True
            )
    keep = torch.ones(7 * n_views, dtype=torch.bool)
    keep[7 * fixed : 7 * fixed + 7] = False
    Hk = Hg[keep][:, keep]
    Hk = Hk + (1e-9 * Hk.diagonal().mean() + 1e-30) * torch.eye(len(Hk), dtype=m.dtype)
    xi = torch.zeros(7 * n_views, dtype=m.dtype)
    xi[keep] = torch.linalg.solve(Hk, -gg[keep])
    radius = (ss.sum() / wsum.sum().clamp_min(1e-300)).sqrt().clamp_min(1e-300)
    xi_v = xi.view(n_views, 7) * _trusted_step_factor(xi.view(n_views, 7), radius).min()
    # each pair's best step given the (shortened) view steps, shortened in turn
    xi_e = (He_inv @ (H[:, 0] @ xi_v[idx[:, 0], :, None] + H[:, 1] @ xi_v[idx[:, 1], :, None] + gsum[..., None]))[
        ..., 0
    ]
    xi_e = xi_e * _trusted_step_factor(xi_e, radius)[:, None]
    return xi_v.float(), xi_e.float()


def _fit_cameras(
    Y: torch.Tensor,
    W: torch.Tensor,
    a: torch.Tensor,
    b: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    focal: torch.Tensor,
    steps: int,
    fit_pose: bool,
    fit_focal: bool,
    focal_range: tuple[float, float],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cameras from per-view targets ``Y (V, 3, N)`` with weights ``W (V, N)``: minimise
    ``sum_p W_p |R (d_p ray_p) + t - Y_p|^2`` over pose, focal and every pixel's depth, where
    ``ray_p = (a_p / f, b_p / f, 1)`` (``a, b (V, N)``: pixel offsets from the principal point).

    Depth has a closed form for any camera (the camera-frame target ``Z_p`` projected on the
    pixel's ray), so it is eliminated; the 7 remaining unknowns per view (rotation as a right
    perturbation, centre, inverse focal ``g``) take ``steps`` Levenberg-Marquardt steps on the
    residuals ``r_p = P_p Z_p``, ``P_p = I - ray ray^T / |ray|^2``, from ``(R, t, focal)``. A
    view keeps its camera when a step does not lower its cost. Returns ``(R, t, focal, depth)``.
    """
    nv, _, n = Y.shape
    dt, dev = Y.dtype, Y.device
    rho2 = a * a + b * b
    Yh = torch.cat([Y, torch.ones_like(W)[:, None]], 1)
    Wr = W.repeat(1, 3)[:, None]  # weights over the (coordinate, pixel) axis of the Jacobian
    cols = ([0, 1, 2, 3, 4, 5] if fit_pose else []) + ([6] if fit_focal else [])
    g = 1.0 / focal
    lam = torch.full((nv,), 1e-4, dtype=dt, device=dev)

    def evaluate(R, t, g):
        Rt = R.transpose(1, 2)
        Z = torch.bmm(torch.cat([Rt, -rotate(t[:, None], Rt).transpose(1, 2)], 2), Yh)  # camera frame
        q = torch.addcmul(a * Z[:, 0], b, Z[:, 1])
        nrm = torch.addcmul(torch.ones_like(rho2), (g * g)[:, None], rho2)  # |ray|^2
        s = torch.addcmul(Z[:, 2], g[:, None], q)  # ray . Z
        depth = s / nrm
        ray = torch.stack([g[:, None] * a, g[:, None] * b, torch.ones_like(a)], 1)
        r = Z - depth[:, None] * ray
        return Z, q, s, nrm, depth, ray, r, (r.square().sum(1) * W).sum(1)

    def jacobian(Z, q, s, nrm, ray, g) -> torch.Tensor:
        """``(V, len(cols), 3N)``: d r / d (rotation, centre, g)."""
        unit = ray / nrm.sqrt()[:, None]

        def project(x):
            return x - unit * (unit * x).sum(1, keepdim=True)

        z0, z1, z2 = Z.unbind(1)
        zero = torch.zeros_like(z0)
        jac = {}
        if fit_pose:
            jac[0] = project(torch.stack([zero, z2, -z1], 1))  # r' = P (Z x e_k) for rotation k
            jac[1] = project(torch.stack([-z2, zero, z0], 1))
            jac[2] = project(torch.stack([z1, -z0, zero], 1))
            for k in range(3):  # Z' = -e_k for a centre move along camera axis k: r' = -P e_k
                jac[3 + k] = unit * unit[:, k : k + 1] - (torch.arange(3, device=dev) == k).to(dt)[None, :, None]
        if fit_focal:
            e = torch.stack([a, b, zero], 1)  # d ray / d g
            jac[6] = (
                ray * (2 * s * g[:, None] * rho2 / (nrm * nrm))[:, None]
                - (q[:, None] * ray + s[:, None] * e) / nrm[:, None]
            )
        return torch.stack([jac[c] for c in cols], 1).reshape(nv, len(cols), 3 * n)

    Z, q, s, nrm, depth, ray, r, cost = evaluate(R, t, g)
    for _ in range(steps if cols else 0):
        J = jacobian(Z, q, s, nrm, ray, g)
        WJ = J * Wr
        H = torch.bmm(WJ, J.transpose(1, 2))
        grad = torch.bmm(WJ, r.reshape(nv, 3 * n, 1))[..., 0]
        diag = torch.diag_embed(torch.diagonal(H, dim1=1, dim2=2).clamp_min(1e-12))
        for _ in range(8):  # raise the damping of the views whose step did not pay off
            step = torch.zeros(nv, 7, dtype=dt, device=dev)
            sol, info = torch.linalg.solve_ex(H + lam[:, None, None] * diag, grad)
            # a singular system (a view without weight) takes no step
            step[:, cols] = -torch.where((info == 0)[:, None] & sol.isfinite(), sol, torch.zeros_like(sol))
            R_new = R @ rotvec_to_matrix(step[:, :3])
            t_new = t + rotate(step[:, None, 3:6], R)[:, 0]
            g_new = (g + step[:, 6]).clamp(1 / focal_range[1], 1 / focal_range[0])
            trial = evaluate(R_new, t_new, g_new)
            better = trial[-1] <= cost
            if bool(better.all()):
                break
            lam = torch.where(better, lam, lam * 10)
        R = torch.where(better[:, None, None], R_new, R)
        t = torch.where(better[:, None], t_new, t)
        g = torch.where(better, g_new, g)
        lam = torch.where(better, lam / 10, lam).clamp(1e-8, 1e8)
        # every view accepted (the usual case): the trial already is the new state
        Z, q, s, nrm, depth, ray, r, cost = trial if bool(better.all()) else evaluate(R, t, g)
    return R, t, 1.0 / g, depth


# ``stride="auto"``: every pixel up to this many pixels over all views (about 40 views of
# 224 x 224, 10 of 512 x 384), every other pixel of every other row above. At 100 views
# (bench/large.py) stride 2 takes half the time and a third of the memory of stride 1, both well
# inside the accuracy the pairs allow.
AUTO_STRIDE_PIXELS = 1 << 21


def auto_stride(n_views: int, h: int, w: int) -> int:
    """The stride ``global_align(stride="auto")`` uses for ``n_views`` images of ``h x w``."""
    return 1 if n_views * h * w <= AUTO_STRIDE_PIXELS else 2


# The initial placements fit each pair on every INIT_SUBSAMPLE-th pixel.
INIT_SUBSAMPLE = 4

# Pixels (views x pixels per view) whose cameras are fitted together: about 160 MB of temporaries.
CAMERA_FIT_PIXELS = 200_000


def _fit_views_in_chunks(
    targets, a, b, R, t, focal, depth, steps: int, fit_pose: bool, fit_focal: bool, focal_range
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Targets and camera fits (:func:`_fit_cameras`) a few views at a time, so that neither the
    targets of all views (16 bytes per view and pixel) nor the LM temporaries of more than
    :data:`CAMERA_FIT_PIXELS` pixels are alive at once; views are independent here.

    ``targets(chunk) -> (Y (k, 3, N), W (k, N))`` for the views of ``chunk`` (a slice); it may
    read ``R, t, focal`` and the rows of ``depth`` of its own chunk, which are still the input
    values then. ``depth (V, N)`` is updated in place where ``W > 0`` (elsewhere it keeps its
    value). Returns the new ``(R, t, focal)``."""
    n_views, n = depth.shape
    per_chunk = max(1, CAMERA_FIT_PIXELS // n)
    R_new, t_new, f_new = torch.empty_like(R), torch.empty_like(t), torch.empty_like(focal)
    for v in range(0, n_views, per_chunk):
        chunk = slice(v, min(v + per_chunk, n_views))
        Y, W = targets(chunk)
        R_new[chunk], t_new[chunk], f_new[chunk], d_new = _fit_cameras(
            Y, W, a[chunk], b[chunk], R[chunk], t[chunk], focal[chunk], steps, fit_pose, fit_focal, focal_range
        )
        depth[chunk] = torch.where(W > 0, d_new, depth[chunk])
        del Y, W, d_new
    return R_new, t_new, (f_new if fit_focal else focal)


@activations_in_heap()  # its per-iteration temporaries are 100+ MB: reuse their pages
def global_align(
    pairs: PairPredictions,
    n_views: int | None = None,
    iters: int = 14,
    min_conf: float = 1.0,
    known_focals: torch.Tensor | None = None,
    known_cam2world: torch.Tensor | None = None,
    principal_points: torch.Tensor | None = None,
    robust: bool = True,
    camera_steps: int = 1,
    progress: bool = False,
    stride: int | str = "auto",
    pose_graph: bool = True,
    tol: float = 1e-5,
) -> AlignResult:
    """Align ``pairs`` into one world. ``known_focals (V,)`` px and ``known_cam2world (V, 4, 4)``
    are kept fixed; ``principal_points (V, 2)`` px (default: the image centre).

    ``stride`` k > 1 runs the iterations on every k-th pixel of every k-th row (about k^2 less
    memory and time); then every pixel gets its target and depth at full resolution, and the
    cameras take :data:`FULL_RESOLUTION_STEPS` more steps on all pixels
    (:func:`_full_resolution`). Exact pairs give the exact answer at any stride. ``"auto"``:
    :func:`auto_stride` (1 for up to :data:`AUTO_STRIDE_PIXELS` pixels in all, else 2).

    ``iters`` is the most iterations; they stop once one changes the loss by less than ``tol``
    of it. ``pose_graph`` (on unless the poses are known) adds, per iteration, one Gauss-Newton
    step over a rigid-plus-scale motion of every view and pair at once
    (:func:`_pose_graph_step`): without it, long chains of views converge slowly (100 views:
    0.047 deg mean relative rotation error after 14 iterations, against 0.011 with it)."""
    t_start = time.perf_counter()
    pose_graph = pose_graph and known_cam2world is None
    n_views = n_views or pairs.num_views
    edges = pairs.edges.long()
    if stride == "auto":
        stride = auto_stride(n_views, *pairs.pts1.shape[1:3])
    if not (isinstance(stride, int) and stride >= 1):
        raise ValueError(f"stride={stride!r}: expected an integer >= 1 or 'auto'")
    full = pairs
    full_h, full_w = pairs.pts1.shape[1:3]
    if stride > 1:
        # Strided views of the predictions: the per-view slots below copy only these pixels.
        pairs = PairPredictions(
            pairs.edges, *(t[:, ::stride, ::stride] for t in (pairs.pts1, pairs.pts2, pairs.conf1, pairs.conf2))
        )
    h, w = pairs.pts1.shape[1:3]
    n = h * w
    dev, dt = pairs.pts1.device, torch.float32
    missing = set(range(n_views)) - set(edges.flatten().tolist())
    if missing:
        raise ValueError(f"views {sorted(missing)} appear in no pair: the pair graph must connect all images")
    pp = (
        principal_points.to(dt)
        if principal_points is not None
        else torch.tensor([[full_w / 2, full_h / 2]], dtype=dt).expand(n_views, 2)
    )
    a, b = (t.reshape(n_views, n) for t in _pixel_offsets(h, w, pp, dt, dev, stride))

    def points(e: int, half: int) -> torch.Tensor:
        return (pairs.pts1 if half == 0 else pairs.pts2)[e].reshape(n, 3).float()

    def weight(e: int, half: int) -> torch.Tensor:
        return _confidence_weight((pairs.conf1 if half == 0 else pairs.conf2)[e].reshape(n), min_conf)

    # ---- initialisation: maximum spanning tree -----------------------------------------
    f32 = torch.float32  # predictions may be held in float16: reductions accumulate in float32
    mean_conf = torch.stack([pairs.conf1.flatten(1).mean(1, dtype=f32), pairs.conf2.flatten(1).mean(1, dtype=f32)], 1)
    mean_conf = mean_conf.prod(1)
    best: dict[tuple[int, int], tuple[float, int]] = {}
    edge_list = edges.tolist()
    for e, (i, j) in enumerate(edge_list):
        key = (min(i, j), max(i, j))
        if key not in best or mean_conf[e] > best[key][0]:
            best[key] = (float(mean_conf[e]), e)
    tree = _max_spanning_tree(n_views, {k: v[0] for k, v in best.items()})
    if len(tree) != n_views - 1:
        raise ValueError("the pair graph is not connected: global alignment needs every image linked")
    X = torch.zeros(n_views, n, 3, dtype=dt, device=dev)
    root_e = max(best.values(), key=lambda v: v[0])[1]
    i0, j0 = edge_list[root_e]
    X[i0], X[j0] = points(root_e, 0), points(root_e, 1)
    known = {i0, j0}
    while len(known) < n_views:
        # Prim: the unplaced view with the most confident pair to a placed one.
        links = [(float(mean_conf[e]), e) for e, (i, j) in enumerate(edge_list) if (i in known) != (j in known)]
        _, e_best = max(links)
        new = edge_list[e_best][1] if edge_list[e_best][0] in known else edge_list[e_best][0]
        candidates, cand_w = [], []
        for e, (i, j) in enumerate(edge_list):
            if new not in (i, j) or ((i if j == new else j) not in known):
                continue
            old_half, old = (0, i) if j == new else (1, j)
            # every INIT_SUBSAMPLE-th pixel is plenty for a starting placement
            sub = slice(None, None, INIT_SUBSAMPLE)
            sim = umeyama(points(e, old_half)[sub], X[old][sub], weight(e, old_half)[sub])
            candidates.append(sim.apply(points(e, 1 - old_half)))
            cand_w.append(weight(e, 1 - old_half))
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
    for e, (i, _) in enumerate(edge_list):
        if mean_conf[e] > best_score[i]:
            best_score[i] = mean_conf[e]
            pts_cam[i], wcam[i] = points(e, 0), weight(e, 0)
    # Focal lengths outside ~3..157 degrees of field of view are not cameras; bound them.
    focal_range = (0.1 * max(full_h, full_w), 20.0 * max(full_h, full_w))
    if known_focals is not None:
        focal = known_focals.to(dt).clone()
    else:
        focal = estimate_focal(pts_cam.reshape(n_views, h, w, 3), wcam.reshape(n_views, h, w), pp, stride)
        no_cam = best_score < 0
        focal[no_cam] = float(max(full_h, full_w))
        focal = focal.clamp(*focal_range)
    # Pose and depth from the Sim(3) between the camera-frame points and the world points.
    sim = umeyama(pts_cam, X, wcam)
    R, t = sim.R, sim.t
    if known_cam2world is not None:
        # Bring the tree's world into the known one through the camera centres.
        to_known = umeyama(t, known_cam2world[:, :3, 3].to(dt))
        X = to_known.apply(X[None].expand(1, -1, -1, -1).reshape(1, -1, 3)).reshape(X.shape)
        R, t = known_cam2world[:, :3, :3].to(dt), known_cam2world[:, :3, 3].to(dt)
    depth = rotate(X - t[:, None], R.transpose(1, 2))[..., 2].contiguous()
    del X, pts_cam, wcam

    # ---- block-coordinate iterations, coordinates-first (V, 3, N) from here on ------------
    ones = torch.ones(1, n, dtype=dt, device=dev)

    def world(depth, focal, R, t):
        return _world_points(depth, focal, R, t, a, b)

    def augmented(v: int) -> torch.Tensor:
        """``(5, N)`` rows x, y, z, 1, |x|^2 of view ``v``'s world points centred on ``c``: made
        per view when needed (kept for all views, they would be 20 bytes per view and pixel)."""
        xc = X[v] - c[:, None]
        return torch.cat([xc, ones, xc.square().sum(0, keepdim=True)])

    centre = (pairs.pts1.mean((1, 2), dtype=f32) + pairs.pts2.mean((1, 2), dtype=f32)) / 2
    slots = _view_slots(pairs, n_views, min_conf, centre)
    total_weight = sum(float(sl.weight.float().sum()) for sl in slots)
    n_edges = edges.shape[0]
    # Kept per slot across iterations: the points, the weights and the IRLS weights (1x the
    # pair predictions in all). The float32 weights, residuals and weighted points are made and
    # dropped one view at a time.
    irls_eps = None  # the eps of the IRLS weights in sl.irls; None: they are the plain weights
    prev_loss = None  # the last pass's loss (robust: sets the IRLS floor eps)
    history = []

    def slot_weights(sl: _ViewSlots) -> torch.Tensor:
        """``(S, N)`` float32: the current pass's weights of a view's slots."""
        if irls_eps is None:
            return sl.weight.float()
        return sl.irls.float().div_(irls_eps)

    X = world(depth, focal, R, t)
    bar = tqdm(total=iters, desc="global alignment", disable=not progress, unit="it")
    for it in range(iters + 1):
        # 1. pair Sim(3)s, world -> pair frame (closed form, every pair at once): weighted sums
        # as matrix products over pixels, world shifted by its centroid for float32 accuracy.
        c = X.mean((0, 2))
        slot_moments = torch.zeros(n_edges, 2, 4, 5, dtype=dt, device=dev)
        slot_yy = torch.zeros(n_edges, 2, 3, 3, dtype=dt, device=dev)
        for v, sl in enumerate(slots):
            k = len(sl.edge)
            wv = slot_weights(sl)
            weighted = sl.pts * wv[:, None]
            xa = augmented(v)
            mom = torch.empty(k, 4, 5, dtype=dt, device=dev)
            mom[:, :3] = (weighted.view(3 * k, n) @ xa.T).view(k, 3, 5)
            mom[:, 3] = wv @ xa.T
            slot_moments[sl.edge, sl.half] = mom
            if pose_graph:
                yw = (wv[:, None] * xa[None, :3]).view(3 * k, n) @ xa[:3].T  # sum w y y^T per slot
                slot_yy[sl.edge, sl.half] = yw.view(k, 3, 3)
            del weighted, wv
        scales, Re, te = _edge_sims(slot_moments.sum(1))
        # Residuals in world units: |p - (s R x + t)| / s, and from them the IRLS weights.
        G = torch.cat([scales[:, None, None] * Re, te[:, :, None]], 2)
        # With ``robust``, IRLS weights w / max(r, eps) turn the squared fit into DUSt3R's
        # distance. eps follows the loss; the previous pass's loss is used, so each view's
        # weights are made as soon as its residuals are (no residuals are kept). They are stored
        # times eps (in [0, w]) so they fit float16. The first pass takes its own loss: one more
        # sweep over the residuals, once.
        if robust and prev_loss is None:
            prev_loss = 0.0
            for v, sl in enumerate(slots):
                r = _slot_residuals(sl.edge, sl.pts, G, augmented(v), scales)
                prev_loss += float(torch.dot(sl.weight.float().flatten(), r.flatten()))
                del r
            prev_loss /= max(total_weight, 1e-12)
        eps = 1e-2 * prev_loss + 1e-12 if robust else None
        loss_sum = 0.0
        for v, sl in enumerate(slots):
            r = _slot_residuals(sl.edge, sl.pts, G, augmented(v), scales)
            wf = sl.weight.float()
            loss_sum += float(torch.dot(wf.flatten(), r.flatten()))
            if robust and it < iters:
                r.clamp_min_(eps).reciprocal_().mul_(wf).mul_(eps)
                sl.irls.copy_(r)
            del r, wf
        irls_eps = eps
        loss = loss_sum / max(total_weight, 1e-12)
        prev_loss = loss
        history.append({"iter": it, "loss": loss, "time": time.perf_counter() - t_start})
        if it == iters or (it > 0 and abs(history[-2]["loss"] - loss) <= tol * abs(loss)):
            break
        if pose_graph:
            # Straighten what the block steps bend slowly: every view and pair moved at once.
            xi_v, xi_e = _pose_graph_step(slot_moments, slot_yy, edges, (scales, Re, te), n_views, i0)
            rot_v, rot_e = rotvec_to_matrix(xi_v[:, :3]), rotvec_to_matrix(xi_e[:, :3])
            a_v, a_e = xi_v[:, 6].exp(), xi_e[:, 6].exp()
            R = rot_v @ R
            t = c + a_v[:, None] * rotate((t - c)[:, None], rot_v)[:, 0] + xi_v[:, 3:6]
            depth = depth * a_v[:, None]
            scales = scales / a_e
            Re = Re @ rot_e.transpose(1, 2)
            te = te - scales[:, None] * rotate(xi_e[:, None, 3:6], Re)[:, 0]
        # Steps 2 and 3 need no world points (they are remade from the new cameras below): free
        # them before the targets are made.
        del X
        # 2 and 3, a few views at a time (:func:`_fit_views_in_chunks`).
        # 2. per-view targets: weighted means of the pair predictions in world units,
        # Y_v = sum_slots w T_e^-1(p) / sum_slots w, matrix products per view.
        # 3. cameras: pose, focal and depth per view, depth eliminated in closed form (cost V*N,
        # not E*N); warm-started, so one Levenberg-Marquardt step per iteration after the first.
        Rinv = Re.transpose(1, 2) / scales[:, None, None]  # (E, 3, 3)
        Ct = -rotate(te[:, None], Rinv)[:, 0]  # (E, 3)

        def chunk_targets(chunk: slice, Rinv=Rinv, Ct=Ct, c=c) -> tuple[torch.Tensor, torch.Tensor]:
            Y = torch.empty(chunk.stop - chunk.start, 3, n, dtype=dt, device=dev)
            W = torch.empty(chunk.stop - chunk.start, n, dtype=dt, device=dev)
            for k_view, sl in enumerate(slots[chunk]):
                k = len(sl.edge)
                wv = slot_weights(sl)
                weighted = sl.pts * wv[:, None]
                acc = Rinv[sl.edge].permute(1, 0, 2).reshape(3, 3 * k) @ weighted.view(3 * k, n)
                acc.addmm_(Ct[sl.edge].T, wv)
                del weighted
                W[k_view] = wv.sum(0)
                del wv
                Y[k_view] = acc / W[k_view].clamp_min(1e-12) + c[:, None]
            return Y, W

        R, t, focal = _fit_views_in_chunks(
            chunk_targets,
            a,
            b,
            R,
            t,
            focal,
            depth,
            5 * camera_steps if it == 0 else camera_steps,
            fit_pose=known_cam2world is None,
            fit_focal=known_focals is None,
            focal_range=focal_range,
        )
        # 4. scale gauge (the objective does not depend on it)
        if known_cam2world is None:
            s = torch.exp(scales.log().mean())
            depth, t = depth * s, t * s
        X = world(depth, focal, R, t)
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.5f}")
    bar.close()
    if stride > 1:
        del slots
        R, t, focal, depth, X = _full_resolution(
            full,
            n_views,
            centre,
            c,
            (scales, Re, te),
            1e-2 * prev_loss + 1e-12 if robust else None,
            (R, t, focal),
            depth.reshape(n_views, h, w),
            stride,
            pp,
            min_conf,
            fit_pose=known_cam2world is None,
            fit_focal=known_focals is None,
            focal_range=focal_range,
        )
        h, w = full_h, full_w
        history.append({"iter": "full resolution", "loss": float("nan"), "time": time.perf_counter() - t_start})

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
        pts3d=X.transpose(1, 2).reshape(n_views, h, w, 3),
        conf=_max_confidence(full, n_views).reshape(n_views, h, w),
        edge_scale=scales,
        history=history,
    )


# Camera steps on all pixels after strided iterations (global_align's ``stride``).
FULL_RESOLUTION_STEPS = 3


def _world_points(depth, focal, R, t, a, b, views_at_once: int = 8) -> torch.Tensor:
    """``(V, 3, N)`` world points ``R (d K^-1 [p; 1]) + t`` of ``depth (V, N)``, with ``a, b (V, N)``
    the pixels' offsets from the principal point; made ``views_at_once`` views at a time, so the
    only temporary is a few views' camera-frame points."""
    out = torch.empty(depth.shape[0], 3, depth.shape[1], dtype=depth.dtype, device=depth.device)
    for v in range(0, depth.shape[0], views_at_once):
        sl = slice(v, v + views_at_once)
        d_over_f = depth[sl] / focal[sl, None]
        cam = torch.stack([a[sl] * d_over_f, b[sl] * d_over_f, depth[sl]], 1)
        torch.baddbmm(t[sl, :, None], R[sl], cam, out=out[sl])
    return out


def _full_resolution(
    pairs: PairPredictions,
    n_views: int,
    centre: torch.Tensor,
    c: torch.Tensor,
    sims: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    eps: float | None,
    cameras: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    grid_depth: torch.Tensor,
    stride: int,
    pp: torch.Tensor,
    min_conf: float,
    fit_pose: bool,
    fit_focal: bool,
    focal_range: tuple[float, float],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """After iterations on a strided grid: every pixel's target from the last pair Sim(3)s
    (``sims``: world centred on ``c`` -> pair frame centred on ``centre``), read straight from
    the predictions one slot at a time (no per-view copy), then depth for every pixel and
    :data:`FULL_RESOLUTION_STEPS` camera steps on all of them. With ``eps`` (robust), the targets
    take IRLS weights from the residuals of the grid's cameras and depth, each grid pixel's
    depth standing for its ``stride x stride`` block. Returns ``(R, t, focal, depth (V, N),
    world points (V, 3, N))``."""
    R, t, focal = cameras
    h, w = pairs.pts1.shape[1:3]
    n, dt = h * w, torch.float32
    scales, Re, te = sims
    Rinv = Re.transpose(1, 2) / scales[:, None, None]
    Ct = -rotate(te[:, None], Rinv)[:, 0]
    G = torch.cat([scales[:, None, None] * Re, te[:, :, None]], 2)
    halves: list[list[tuple[int, int]]] = [[] for _ in range(n_views)]
    for e, (i, j) in enumerate(pairs.edges.tolist()):
        halves[i].append((e, 0))
        halves[j].append((e, 1))
    a, b = (x.reshape(n_views, n) for x in _pixel_offsets(h, w, pp, dt, R.device))

    # Pixels no pair weighs keep the grid's depth, repeated over each stride x stride block.
    depth = grid_depth.repeat_interleave(stride, 1).repeat_interleave(stride, 2)[:, :h, :w].reshape(n_views, n)
    ones = torch.ones(1, n, dtype=dt)

    def targets(chunk: slice) -> tuple[torch.Tensor, torch.Tensor]:
        # Robust: the IRLS weights come from the residuals of the grid's cameras and depth
        # (repeated over each block), one pass over the predictions. Exact pairs stay exact:
        # every slot of a pixel then agrees, whatever its weight.
        X = None
        if eps is not None:
            X = _world_points(depth[chunk], focal[chunk], R[chunk], t[chunk], a[chunk], b[chunk])
        Y = torch.empty(chunk.stop - chunk.start, 3, n, dtype=dt)
        Wt = torch.empty(chunk.stop - chunk.start, n, dtype=dt)
        for k_view, v in enumerate(range(chunk.start, chunk.stop)):
            acc = torch.zeros(3, n, dtype=dt)
            wsum = torch.zeros(n, dtype=dt)
            xa = None if X is None else torch.cat([X[k_view] - c[:, None], ones])
            for e, half in halves[v]:
                pts = (pairs.pts1 if half == 0 else pairs.pts2)[e].reshape(n, 3).T.float() - centre[e][:, None]
                wv = _confidence_weight((pairs.conf1 if half == 0 else pairs.conf2)[e].reshape(n), min_conf)
                if xa is not None:
                    r = _slot_residuals(torch.tensor([e]), pts[None], G, xa, scales)[0]
                    wv = wv / r.clamp_min(eps)
                acc.addmm_(Rinv[e], pts * wv).addcmul_(Ct[e][:, None], wv[None])
                wsum += wv
            Wt[k_view] = wsum
            Y[k_view] = acc / wsum.clamp_min(1e-12) + c[:, None]
        return Y, Wt

    R, t, focal = _fit_views_in_chunks(
        targets, a, b, R, t, focal, depth, FULL_RESOLUTION_STEPS, fit_pose, fit_focal, focal_range
    )
    return R, t, focal, depth, _world_points(depth, focal, R, t, a, b)


def _max_confidence(pairs: PairPredictions, n_views: int) -> torch.Tensor:
    """``(V, N)`` per pixel, the highest confidence any pair gave it (>= 1)."""
    out = torch.ones(n_views, pairs.conf1[0].numel())
    for e, (i, j) in enumerate(pairs.edges.tolist()):
        out[i] = torch.maximum(out[i], pairs.conf1[e].flatten().float())
        out[j] = torch.maximum(out[j], pairs.conf2[e].flatten().float())
    return out
