"""Robust rotation averaging (Chatterjee & Govindu 2013, "Efficient and robust large-scale
rotation averaging"): a maximum spanning tree initialisation, then iteratively reweighted
least squares in the Lie algebra, first with L1 weights, then with Geman-McClure weights.

Convention: relative rotations are cam2_from_cam1 for edges (frame1, frame2), absolute
rotations are cam_from_world, so R_rel ~= R[frame2] @ R[frame1].T. With the update
R_i <- R_i exp(w_i) the linearised residual of an edge is w_2 - w_1 = log(R_2^T R_rel R_1).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix, identity
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.sparse.linalg import splu

from sfm.geometry import so3_exp, so3_log

__all__ = ["RotationAveragingOptions", "average_rotations", "spanning_tree_rotations",
           "chordal_rotations", "relative_rotation_residuals_deg", "INIT_METHODS"]

INIT_METHODS = ("chordal", "spanning_tree")

logger = logging.getLogger(__name__)


@dataclass
class RotationAveragingOptions:
    """IRLS rotation averaging."""

    #: relinearisations with L1 weights 1 / |r| (robust start)
    num_l1_iterations: int = 10
    #: then at most this many with Geman-McClure weights
    max_irls_iterations: int = 30
    #: Geman-McClure scale, degrees
    robust_scale_deg: float = 2.0
    #: stop when the largest update is below this, degrees
    convergence_deg: float = 1e-7
    #: initialisation, one of INIT_METHODS
    init_method: str = "chordal"


def _check_edges(num_frames: int, edges: np.ndarray, R_rel: np.ndarray) -> None:
    if edges.ndim != 2 or edges.shape[1] != 2:
        raise ValueError(f"edges: expected [P, 2], got {list(edges.shape)}")
    if R_rel.shape != (len(edges), 3, 3):
        raise ValueError(f"R_rel: expected [{len(edges)}, 3, 3], got {list(R_rel.shape)}")
    if len(edges) and (edges.min() < 0 or edges.max() >= num_frames):
        raise ValueError("edges: frame index out of range")


def relative_rotation_residuals_deg(
    R: np.ndarray, edges: np.ndarray, R_rel: np.ndarray
) -> np.ndarray:
    """[P] angle in degrees between each R_rel and R[frame2] @ R[frame1].T (NaN if unknown)."""
    r = so3_log(np.nan_to_num(np.swapaxes(R[edges[:, 1]], 1, 2) @ R_rel @ R[edges[:, 0]]))
    out = np.degrees(np.linalg.norm(r, axis=1))
    finite = np.isfinite(R).all(axis=(1, 2))
    known = finite[edges[:, 0]] & finite[edges[:, 1]]
    return np.where(known, out, np.nan)


def spanning_tree_rotations(
    num_frames: int, edges: np.ndarray, R_rel: np.ndarray, weights: np.ndarray, root: int
) -> np.ndarray:
    """Chain relative rotations along the maximum-weight spanning tree from root.

    Args:
        num_frames: T. edges: [P, 2] (frame1, frame2). R_rel: [P, 3, 3] cam2_from_cam1.
        weights: [P] positive edge weights (e.g. inlier counts). root: frame with R = I.
    Returns:
        [T, 3, 3] cam_from_world rotations; NaN for frames not connected to root.
    """
    _check_edges(num_frames, edges, R_rel)
    w = np.asarray(weights, dtype=np.float64)
    # minimum spanning tree of (max + 1 - w) is a maximum spanning tree of w (all costs > 0)
    cost = coo_matrix((w.max() + 1.0 - w, (edges[:, 0], edges[:, 1])),
                      shape=(num_frames, num_frames)).tocsr()
    cost = cost.maximum(cost.T)
    tree = minimum_spanning_tree(cost)
    tree = tree + tree.T
    order, pred = breadth_first_order(tree, root, directed=False, return_predecessors=True)
    index = {(int(a), int(b)): k for k, (a, b) in enumerate(edges)}
    R = np.full((num_frames, 3, 3), np.nan)
    R[root] = np.eye(3)
    for node in order[1:]:
        parent = int(pred[node])
        if (parent, int(node)) in index:
            R[node] = R_rel[index[(parent, int(node))]] @ R[parent]
        else:
            R[node] = R_rel[index[(int(node), parent)]].T @ R[parent]
    return R


def chordal_rotations(
    num_frames: int, edges: np.ndarray, R_rel: np.ndarray, weights: np.ndarray, root: int
) -> np.ndarray:
    """Linear chordal initialisation: min sum w |R_2 - R_rel R_1|_F^2 with R_root = I,
    then each 3x3 block projected onto SO(3).

    Args:
        num_frames: T. edges: [P, 2] (frame1, frame2), all in one connected component
            that contains root. R_rel: [P, 3, 3] cam2_from_cam1. weights: [P] > 0.
    Returns:
        [T, 3, 3] cam_from_world rotations; NaN for frames in no edge.
    """
    _check_edges(num_frames, edges, R_rel)
    used = np.zeros(num_frames, bool)
    used[edges.ravel()] = True
    used[root] = True
    col = -np.ones(num_frames, np.int64)
    others = np.flatnonzero(used & (np.arange(num_frames) != root))
    col[others] = np.arange(others.size)
    P = len(edges)
    sw = np.sqrt(np.asarray(weights, dtype=np.float64))
    # rows 3e + a: R_2[a, :] - sum_b R_rel[a, b] R_1[b, :]  (same system for each column)
    rows, cols, vals = [], [], []
    e = np.arange(P)
    for a in range(3):
        r = 3 * e + a
        c2 = col[edges[:, 1]]
        ok = c2 >= 0
        rows.append(r[ok])
        cols.append(3 * c2[ok] + a)
        vals.append(sw[ok])
        c1 = col[edges[:, 0]]
        ok = c1 >= 0
        for b in range(3):
            rows.append(r[ok])
            cols.append(3 * c1[ok] + b)
            vals.append(-sw[ok] * R_rel[ok, a, b])
    A = csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                   shape=(3 * P, 3 * others.size))
    # right-hand side from the root's fixed R = I
    rhs = np.zeros((3 * P, 3))
    is1 = edges[:, 0] == root
    is2 = edges[:, 1] == root
    for a in range(3):
        rhs[3 * e[is1] + a] += sw[is1, None] * R_rel[is1, a, :]
        rhs[3 * e[is2] + a, a] -= sw[is2]
    AtA = (A.T @ A).tocsc()
    AtA = AtA + 1e-12 * AtA.diagonal().max() * identity(AtA.shape[0], format="csc")
    X = splu(AtA).solve(A.T @ rhs).reshape(others.size, 3, 3)
    U, _, Vt = np.linalg.svd(X)
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    R = np.full((num_frames, 3, 3), np.nan)
    R[root] = np.eye(3)
    R[others] = U @ Vt
    return R


def average_rotations(
    num_frames: int,
    edges: np.ndarray,
    R_rel: np.ndarray,
    weights: np.ndarray | None = None,
    options: RotationAveragingOptions | None = None,
    init: np.ndarray | None = None,
) -> np.ndarray:
    """Absolute rotations from relative ones, robust to outlier edges.

    The gauge is fixed by the lowest-index frame of the largest connected component,
    which gets R = I (unless `init` is given, whose rotation for that frame is kept).

    Args:
        num_frames: T.
        edges: [P, 2] int (frame1, frame2).
        R_rel: [P, 3, 3] cam2_from_cam1 rotations.
        weights: [P] positive confidence per edge (inlier counts), default ones; used for
            the spanning tree and as a factor on the IRLS weights (normalised to mean 1).
        options: iteration counts and robust scale.
        init: optional [T, 3, 3] initial cam_from_world rotations (else spanning tree).
    Returns:
        [T, 3, 3] float64 cam_from_world rotations; NaN for frames outside the largest
        connected component.
    """
    opts = options or RotationAveragingOptions()
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    R_rel = np.asarray(R_rel, dtype=np.float64)
    _check_edges(num_frames, edges, R_rel)
    R = np.full((num_frames, 3, 3), np.nan)
    if len(edges) == 0:
        return R
    base = np.ones(len(edges)) if weights is None else np.asarray(weights, dtype=np.float64)
    base = base / base.mean()

    adj = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])),
                     shape=(num_frames, num_frames))
    _, labels = connected_components(adj, directed=False)
    sizes = np.bincount(labels)
    comp = labels == np.argmax(sizes)
    frames = np.flatnonzero(comp)
    root = int(frames[0])
    keep = comp[edges[:, 0]] & comp[edges[:, 1]]
    edges, R_rel, base = edges[keep], R_rel[keep], base[keep]

    if init is not None and np.isfinite(init[frames]).all():
        R[frames] = init[frames]
    elif opts.init_method == "chordal":
        R = chordal_rotations(num_frames, edges, R_rel, base, root)
    elif opts.init_method == "spanning_tree":
        R = spanning_tree_rotations(num_frames, edges, R_rel, base, root)
    else:
        raise ValueError(f"init_method must be one of {INIT_METHODS}, got {opts.init_method!r}")

    # unknowns: the frames of the component except the root
    col = -np.ones(num_frames, np.int64)
    others = frames[frames != root]
    col[others] = np.arange(others.size)
    if others.size == 0:
        return R
    P = len(edges)
    rows = np.repeat(np.arange(P), 2)
    cols = col[edges].ravel()
    vals = np.tile([-1.0, 1.0], P)
    ok = cols >= 0
    A = csr_matrix((vals[ok], (rows[ok], cols[ok])), shape=(P, others.size))
    sigma = np.radians(opts.robust_scale_deg)
    eps = np.radians(0.01)
    total = opts.num_l1_iterations + opts.max_irls_iterations
    for it in range(total):
        r = so3_log(np.swapaxes(R[edges[:, 1]], 1, 2) @ R_rel @ R[edges[:, 0]])  # [P, 3]
        norm = np.linalg.norm(r, axis=1)
        if it < opts.num_l1_iterations:
            w = base / np.maximum(norm, eps)
        else:
            w = base * sigma**2 / (sigma**2 + norm**2) ** 2
        w = np.maximum(w, 1e-12 * w.max())
        AtW = A.T.multiply(w[None, :]).tocsc()
        L = (AtW @ A).tocsc()
        L = L + 1e-12 * L.diagonal().max() * identity(others.size, format="csc")
        x = splu(L).solve(AtW @ r)  # [F, 3]
        R[others] = R[others] @ so3_exp(x)
        step = np.degrees(np.linalg.norm(x, axis=1).max())
        if it >= opts.num_l1_iterations and step < opts.convergence_deg:
            break
    logger.debug("rotation averaging: %d iterations, last step %.2e deg", it + 1, step)
    return R

