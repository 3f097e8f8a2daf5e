"""Schur-complement preconditioning of BA for LSMR: points eliminated by a change of variables.

scipy's least_squares has no Schur-complement linear solver; with `tr_solver='lsmr'` it
takes the Jacobian as a LinearOperator. We hand it J P for a constant change of variables
x = x_ref + P y built at x_ref, which does the point elimination of a Schur solver:

    P = [[P_c,              0  ],        c: cameras (rotation, translation) and intrinsics
         [-H_pp^-1 H_pc P_c, Q  ]]       p: points,  Q = H_pp^(-1/2) (3x3 per point)

with H = J^T J at x_ref. A camera step moves every point by its optimal response
-H_pp^-1 H_pc dc, so at x_ref the columns of J P are orthogonal between the two blocks:

    (J P)^T (J P) = [[P_c^T S P_c, 0], [0, I]],   S = H_cc - H_cp H_pp^-1 H_pc

(S is the reduced camera system of Ceres' Schur solvers). With P_c = L^-T, L L^T = S + mu
(dense Cholesky; S is at most a few thousand columns for video), J P has orthonormal
columns at x_ref except along the free scale gauge, and LSMR needs a handful of iterations
per Gauss-Newton step where block-Jacobi preconditioning needs hundreds. Away from x_ref
(the solver moves) the product stays well conditioned; `bundle_adjust` rebuilds P at
every round.

S is accumulated as sum_j A_j^T A_j, A_j = Q_j H_pc_j, in dense chunks of points sorted by
their first camera column (video tracks see a window of frames: each chunk spans few
columns), with BLAS. Where H_pc fits in memory dense (`reduced_camera_system`) the same
matrices come from the Jacobian's per-observation blocks, which avoids the sparse
products' overhead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.sparse import csr_matrix
from scipy.sparse.linalg import LinearOperator

from sfm.geometry import segment_sum

__all__ = ["SchurPreconditioner", "ColumnSplit", "ObservationBlocks", "point_blocks",
           "block_inverse_sqrt", "reduced_camera_system", "pc_scatter_index", "normal_blocks",
           "DampedNormalEquations", "LM_DIAGONAL_RANGE"]


def point_blocks(J_p: csr_matrix, num_points: int, J_pT: csr_matrix | None = None
                 ) -> np.ndarray:
    """The 3x3 diagonal blocks of J_p^T J_p.

    Args:
        J_p: [R, 3P] sparse Jacobian of the point columns (point j in columns 3j..3j+2).
        num_points: P. J_pT: J_p^T as CSR when the caller has it already.
    Returns:
        [P, 3, 3] float64 blocks.
    """
    H = ((J_p.T.tocsr() if J_pT is None else J_pT) @ J_p).tocoo()
    keep = H.row // 3 == H.col // 3
    flat = 9 * (H.row[keep] // 3) + 3 * (H.row[keep] % 3) + H.col[keep] % 3
    # bincount, not np.add.at (several times slower)
    return np.bincount(flat, weights=H.data[keep], minlength=9 * num_points).reshape(
        num_points, 3, 3)


def block_inverse_sqrt(H: np.ndarray, rel_floor: float = 1e-10
                       ) -> tuple[np.ndarray, np.ndarray]:
    """H^(-1/2) and H^-1 of symmetric PSD blocks, eigenvalues floored at rel_floor * max.

    Args:
        H: [B, k, k] symmetric blocks.
    Returns:
        inv_sqrt [B, k, k], inv [B, k, k].
    """
    w, V = np.linalg.eigh(H)
    w = np.maximum(w, rel_floor * np.maximum(w[:, -1:], 1e-300))
    Vt = np.swapaxes(V, 1, 2)
    return (V * w[:, None, :] ** -0.5) @ Vt, (V / w[:, None, :]) @ Vt


class SchurPreconditioner:
    """The change of variables x = x_ref + P y of the module docstring.

    Args:
        J: [R, n] Jacobian at x_ref (CSR).
        camera_cols: [nc] the columns of J that are camera or intrinsic parameters, in the
            order the reduced system uses (per frame together, intrinsics last).
        point_cols: [3P] the point columns, point by point (x, y, z).
        frame_of_col: [nc] frame index of each camera column (-1 for intrinsics), to order
            the points for the chunked accumulation.
        damping: relative Tikhonov term on S's diagonal (the scale gauge is free).
        chunk_entries: target size of the dense chunks of A, entries.
    """

    def __init__(self, J: csr_matrix, camera_cols: np.ndarray, point_cols: np.ndarray,
                 damping: float = 1e-9, chunk_entries: int = 2_000_000,
                 point_floor: float = 1e-10,
                 blocks: tuple[csr_matrix, csr_matrix] | None = None):
        self.n = J.shape[1]
        self.cam_cols = np.asarray(camera_cols, np.int64)
        self.pt_cols = np.asarray(point_cols, np.int64)
        if self.cam_cols.size + self.pt_cols.size != self.n:
            raise ValueError("camera and point columns must partition the parameters")
        nc, P = self.cam_cols.size, self.pt_cols.size // 3
        if blocks is not None:  # J's columns split already (see ColumnSplit)
            J_c, J_p = blocks
        else:
            Jcsc = J.tocsc()
            J_c = Jcsc[:, self.cam_cols].tocsr()
            J_p = Jcsc[:, self.pt_cols].tocsr()
        # each transpose converted once: scipy's CSC @ CSR converts the CSC operand anew
        J_pT = J_p.T.tocsr()
        self.Q_blocks, Hpp_inv = block_inverse_sqrt(point_blocks(J_p, P, J_pT), point_floor)
        Hpp_inv_sp = _block_diag(Hpp_inv)
        self.Q = _block_diag(self.Q_blocks)
        B = (J_pT @ J_c).tocsr()  # [3P, nc] = H_pc
        self.G = (Hpp_inv_sp @ B).tocsr()  # [3P, nc] = H_pp^-1 H_pc
        self.G_T = self.G.T  # CSC: its products with vectors need no conversion
        # S is the one dense nc x nc array here (0.25 GB at 940 frames): built, symmetrised
        # and damped in place, so that at most one more of its size lives at a time
        S = (J_c.T.tocsr() @ J_c).toarray()
        if P:
            _gram_chunked((self.Q @ B).tocsr(), chunk_entries, out=S, sign=-1.0)
        self.L = _factor_reduced_system(S, damping)
        self.nc, self.num_points = nc, P

    @classmethod
    def from_observation_blocks(cls, blocks: ObservationBlocks, camera_cols: np.ndarray,
                                point_cols: np.ndarray, damping: float = 1e-9,
                                point_floor: float = 1e-10) -> SchurPreconditioner:
        """The same change of variables built from BA's per-observation Jacobian blocks
        (`reduced_camera_system`), for problems small enough to hold H_pp^-1 H_pc dense."""
        self = cls.__new__(cls)
        self.cam_cols = np.asarray(camera_cols, np.int64)
        self.pt_cols = np.asarray(point_cols, np.int64)
        self.n = self.cam_cols.size + self.pt_cols.size
        self.Q_blocks, G, S = reduced_camera_system(blocks, point_floor)
        self.Q = _block_diag(self.Q_blocks)
        self.G = G.reshape(-1, S.shape[0])  # dense [3P, nc]
        self.G_T = self.G.T
        self.L = _factor_reduced_system(S, damping)
        self.nc, self.num_points = S.shape[0], blocks.num_points
        return self

    def to_x(self, y: np.ndarray) -> np.ndarray:
        """[n] parameter step P y, in J's column layout."""
        dc = scipy.linalg.solve_triangular(self.L, y[:self.nc], lower=True, trans="T")
        dp = self.Q @ y[self.nc:] - self.G @ dc
        x = np.empty(self.n)
        x[self.cam_cols] = dc
        x[self.pt_cols] = dp
        return x

    def from_x_dual(self, g: np.ndarray) -> np.ndarray:
        """[n] P^T g for a gradient-like g in J's column layout."""
        g_c, g_p = g[self.cam_cols], g[self.pt_cols]
        y_c = scipy.linalg.solve_triangular(self.L, g_c - self.G_T @ g_p, lower=True)
        return np.concatenate([y_c, self.Q @ g_p])

    def operator(self, J: csr_matrix) -> LinearOperator:
        """J P as a LinearOperator [R, n] (J at any x, same sparsity as at x_ref)."""
        JT = J.T  # CSC, multiplied by vectors only

        def matvec(v):
            return J @ self.to_x(np.ravel(v))

        def rmatvec(u):
            return self.from_x_dual(JT @ np.ravel(u))

        def matmat(V):
            return np.column_stack([matvec(V[:, k]) for k in range(V.shape[1])])

        return LinearOperator(J.shape, matvec=matvec, rmatvec=rmatvec, matmat=matmat,
                              dtype=np.float64)


class ColumnSplit:
    """J[:, cols_a] and J[:, cols_b] of CSR matrices that share one sparsity pattern, by a
    data permutation computed once (BA's Jacobian keeps its pattern while its values
    change: slicing columns anew at every step costs a CSC conversion each time)."""

    def __init__(self, J: csr_matrix, cols_a: np.ndarray, cols_b: np.ndarray):
        probe = csr_matrix((np.arange(1, J.nnz + 1, dtype=np.float64), J.indices, J.indptr),
                           shape=J.shape)
        self._shape, self._indices, self._indptr = J.shape, J.indices, J.indptr
        self._parts = []
        for cols in (cols_a, cols_b):
            part = probe[:, np.asarray(cols, np.int64)].tocsr()
            part.sort_indices()
            self._parts.append((part.data.astype(np.int64) - 1, part.indices.copy(),
                                part.indptr.copy(), part.shape))

    def __call__(self, J: csr_matrix) -> tuple[csr_matrix, csr_matrix]:
        """The two column blocks of J (same pattern as at construction)."""
        same = (J.shape == self._shape
                and (J.indptr is self._indptr or np.array_equal(J.indptr, self._indptr))
                and (J.indices is self._indices or np.array_equal(J.indices, self._indices)))
        if not same:
            raise ValueError("ColumnSplit: J's sparsity pattern changed")
        return tuple(csr_matrix((J.data[perm], idx, ptr), shape=shape)
                     for perm, idx, ptr, shape in self._parts)


@dataclass
class ObservationBlocks:
    """BA's Jacobian as per-observation blocks (two rows per observation).

    - cam: [M, 2, c] derivatives by the observing frame's c parameters (ignored where the
      frame is held); frame: [M] that frame's index among the F free frames (-1: held).
    - intr: [M, 2, k] derivatives by the k shared intrinsics.
    - pt: [M, 2, 3] derivatives by the observed point; point: [M] its index (< num_points).
    - prior_diag: [c F + k] squared weights of rows with one non-zero in a camera column
      (priors), added to S's diagonal.
    Each (point, frame) pair occurs at most once (one observation per track and frame).
    """

    cam: np.ndarray
    frame: np.ndarray
    intr: np.ndarray
    pt: np.ndarray
    point: np.ndarray
    num_frames: int
    num_points: int
    prior_diag: np.ndarray
    #: `pc_scatter_index` of frame and point, when the caller keeps it between builds (BA's
    #: observations stay the same over its steps); None: computed here
    pc_index: np.ndarray | None = None


def reduced_camera_system(b: ObservationBlocks, point_floor: float = 1e-10
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Q = H_pp^(-1/2) [P, 3, 3], G = H_pp^-1 H_pc [P, 3, nc] and the reduced camera system
    S = H_cc - H_cp H_pp^-1 H_pc [nc, nc] (not symmetrised), from per-observation blocks.

    The generic build multiplies assembled sparse matrices; here every product is over one
    observation's 2 rows, H_pc is held dense ([P, 3, nc]: 4 MB at 600 points x 48 frames)
    and the point term of S is one dense product (a few over frame windows on long clips,
    `_subtract_point_term`), which is what BLAS is fast at.
    """
    Hpp, B, S = normal_blocks(b)
    Q, Hpp_inv = block_inverse_sqrt(Hpp, point_floor)
    W = Q @ B  # [P, 3, nc]; S's point term is W^T W
    _subtract_point_term(S, W, b, b.cam.shape[2])
    return Q, Hpp_inv @ B, S


def normal_blocks(b: ObservationBlocks) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """J^T J of per-observation blocks as H_pp [P, 3, 3], H_pc [P, 3, nc] (dense) and H_cc
    [nc, nc] (the priors' squared weights on its diagonal)."""
    M, _, c = b.cam.shape
    k = b.intr.shape[2]
    F, P = b.num_frames, b.num_points
    nc = c * F + k
    # pt^T [pt | cam | intr] of every observation [M, 3, 3 + c + k], in one pass
    products = _row_products(b.pt, np.concatenate([b.pt, b.cam, b.intr], axis=2))
    Hpp = segment_sum(products[:, :, :3], b.point, P)  # [P, 3, 3]
    # H_pc dense, with c spare columns at the end that take the held frame's products
    # (scattering every observation is cheaper than selecting the free ones first)
    B = np.zeros((P, 3, nc + c))
    index = b.pc_index if b.pc_index is not None else pc_scatter_index(b.frame, b.point, c, nc)
    B.reshape(-1)[index] = products[:, :, 3:3 + c].reshape(-1)
    if k:
        B[:, :, c * F:nc] = segment_sum(products[:, :, 3 + c:], b.point, P)
    B = B[:, :, :nc]
    S = np.zeros((nc, nc))
    gram = _gram_by_frame(np.concatenate([b.cam, b.intr], axis=2), b.frame, F)
    blocks = np.arange(F)[:, None] * c + np.arange(c)  # [F, c] columns of each frame
    S[blocks[:, :, None], blocks[:, None, :]] = gram[1:, :c, :c]
    if k:
        S[blocks.reshape(-1), c * F:] = gram[1:, :c, c:].reshape(F * c, k)
        S[c * F:, blocks.reshape(-1)] = gram[1:, :c, c:].reshape(F * c, k).T
        S[c * F:, c * F:] = gram[:, c:, c:].sum(axis=0)
    S.reshape(-1)[::nc + 1] += b.prior_diag
    return Hpp, B, S


#: Marquardt's diagonal D = diag(J^T J) clamped to this range, as Ceres does: a parameter
#: no residual moves still gets some damping, a huge one no more than this
LM_DIAGONAL_RANGE = (1e-6, 1e32)


class DampedNormalEquations:
    """Levenberg-Marquardt steps of BA from per-observation blocks: for a damping mu,
    (J^T J + mu D) [dc; dp] = -[g_c; g_p] with D = diag(J^T J) (`LM_DIAGONAL_RANGE`),
    solved by eliminating the points (the Schur complement, dense and factored by Cholesky).

    Marquardt's D damps each parameter relative to its own curvature: along a poorly
    determined direction (a focal and the depths it trades against) the step shrinks while
    well-determined points still take nearly their Gauss-Newton step. The whitened trust
    region of `SchurPreconditioner` shrinks every direction alike instead, and on DAVIS
    blackswan's main BA crept (cost 2,570 -> 2,253 in 50 steps where this takes one step to
    1,699 and five to 1,564). Built once per Jacobian; each mu costs the point term and a
    Cholesky factorisation of the nc x nc system.
    """

    def __init__(self, b: ObservationBlocks, g_c: np.ndarray, g_p: np.ndarray,
                 point_floor: float = 1e-10) -> None:
        self.b, self.point_floor = b, point_floor
        self.Hpp, self.B, self.Hcc = normal_blocks(b)
        lo, hi = LM_DIAGONAL_RANGE
        self.D_p = np.clip(np.diagonal(self.Hpp, axis1=1, axis2=2), lo, hi)  # [P, 3]
        self.D_c = np.clip(np.diag(self.Hcc), lo, hi)  # [nc]
        self.g_c = np.asarray(g_c, np.float64)
        self.g_p = np.asarray(g_p, np.float64).reshape(-1, 3)

    def step(self, mu: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(dc [nc], dp [3P]) at damping mu; None when the reduced system is not positive
        definite (the caller damps more)."""
        P = self.Hpp.shape[0]
        Hpp = self.Hpp.copy()
        Hpp[:, np.arange(3), np.arange(3)] += mu * self.D_p
        Q, Hpp_inv = block_inverse_sqrt(Hpp, self.point_floor)
        S = self.Hcc.copy()
        S.reshape(-1)[::S.shape[0] + 1] += mu * self.D_c
        _subtract_point_term(S, Q @ self.B, self.b, self.b.cam.shape[2])
        S += S.T
        S *= 0.5
        v = (Hpp_inv @ self.g_p[:, :, None])[:, :, 0]  # H_pp^-1 g_p [P, 3]
        rhs = -(self.g_c - np.einsum("pin,pi->n", self.B, v))
        try:
            L = scipy.linalg.cholesky(S, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            return None
        dc = scipy.linalg.cho_solve((L, True), rhs, check_finite=False)
        dp = -(v + (Hpp_inv @ (self.B @ dc)[:, :, None])[:, :, 0])
        return dc, dp.reshape(3 * P)


def pc_scatter_index(frame: np.ndarray, point: np.ndarray, c: int, nc: int) -> np.ndarray:
    """[M 3 c] flat indices into H_pc laid out [P, 3, nc + c] of the observations' point-
    camera products [M, 3, c] (frame [M], -1 held: into the c spare columns at the end;
    point [M]). One flat scatter is several times faster than indexing three axes."""
    cols = np.where(frame >= 0, c * frame, nc)[:, None] + np.arange(c)  # [M, c]
    rows = point[:, None] * 3 + np.arange(3)  # [M, 3]
    return (rows[:, :, None] * (nc + c) + cols[:, None, :]).reshape(-1)


#: points per dense product of `_subtract_point_term`: their frame window is the
#: product's width, so small groups cost few multiply-adds, and 32 costs little overhead
POINT_GROUP = 32
#: below this many multiply-adds (3 P nc^2, ~25 ms on one core) the point term is one
#: product over all columns without looking for windows
FULL_PRODUCT_MAX_FLOPS = 250_000_000


def _subtract_point_term(S: np.ndarray, W: np.ndarray, b: ObservationBlocks, c: int) -> None:
    """S -= W^T W in place, W [P, 3, nc]: point j's rows are zero outside the columns of
    the frames that see it and the intrinsics (the last nc - c F).

    A video track sees a window of frames, so on a long clip the product is taken over
    groups of points sorted by first frame, each over its frames' columns only; where the
    windows are most of the clip (48 frames) one product over all columns is faster, as
    BLAS does one large product better than many small ones.
    """
    P, _, nc = W.shape
    full_flops = 3 * P * nc * nc
    windows = None if full_flops <= FULL_PRODUCT_MAX_FLOPS else _point_windows(b, c)
    tail = c * b.num_frames  # the intrinsics' columns, shared by every point
    if windows is not None:
        groups, c0, c1 = windows
        width = np.maximum(c1 - c0, 0) + (nc - tail)
        if 2 * 3 * float(np.sum([g.size for g in groups] * width ** 2)) > full_flops:
            windows = None  # saves under half the work: not worth the small products
    if windows is None:
        W2 = W.reshape(3 * P, nc)
        S -= W2.T @ W2
        return
    shared = nc > tail
    for group, lo, hi in zip(*windows, strict=True):
        if shared:
            T = W[group, :, tail:].reshape(-1, nc - tail)
            S[tail:, tail:] -= T.T @ T
        if hi <= lo:  # seen by the held frame only
            continue
        A = W[group, :, lo:hi].reshape(-1, hi - lo)
        S[lo:hi, lo:hi] -= A.T @ A
        if shared:
            X = A.T @ T
            S[lo:hi, tail:] -= X
            S[tail:, lo:hi] -= X.T


def _point_windows(b: ObservationBlocks, c: int
                   ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Groups of POINT_GROUP points sorted by first free frame, and each group's camera
    columns [c0, c1) (c0 >= c1: the group is seen by the held frame only)."""
    P, F = b.num_points, b.num_frames
    free = b.frame >= 0
    point, frame = b.point[free], b.frame[free]
    order = np.lexsort((frame, point))
    first, last = _run_ends(point[order], frame[order], P, F)
    by_first = np.argsort(first, kind="stable")
    groups = [by_first[g:g + POINT_GROUP] for g in range(0, P, POINT_GROUP)]
    c0 = np.array([c * first[g[0]] for g in groups], np.int64)
    c1 = np.array([c * (last[g].max() + 1) for g in groups], np.int64)
    return groups, c0, c1


def _run_ends(key: np.ndarray, value: np.ndarray, n: int, empty: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """First and last value [n] of each key's run in key [M] sorted, value [M] ascending
    within a key; (empty, -1) for a key in [0, n) with no entry. (np.minimum.at, the
    obvious way, was half of BA's time on DAVIS paragliding-launch.)"""
    lo = np.full(n, empty, np.int64)
    hi = np.full(n, -1, np.int64)
    if key.size:
        change = key[1:] != key[:-1]
        first, last = np.r_[True, change], np.r_[change, True]
        lo[key[first]], hi[key[last]] = value[first], value[last]
    return lo, hi


def _row_products(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[M, i, j] a_m^T b_m of two-row blocks a [M, 2, i], b [M, 2, j] (broadcast products:
    numpy's batched matmul and einsum are several times slower on blocks this small)."""
    return a[:, 0, :, None] * b[:, 0, None, :] + a[:, 1, :, None] * b[:, 1, None, :]


def _gram_by_frame(A: np.ndarray, frame: np.ndarray, F: int) -> np.ndarray:
    """[F + 1, n, n] A_f^T A_f of the observations' rows A [M, 2, n] grouped by frame [M]
    (index 0: frame -1, the held one), one BLAS product per frame."""
    order = np.argsort(frame, kind="stable")
    rows = A[order].reshape(-1, A.shape[2])
    cuts = 2 * np.searchsorted(frame[order], np.arange(-1, F + 1))
    out = np.empty((F + 1, A.shape[2], A.shape[2]))
    for f in range(F + 1):
        block = rows[cuts[f]:cuts[f + 1]]
        out[f] = block.T @ block
    return out


def _factor_reduced_system(S: np.ndarray, damping: float) -> np.ndarray:
    """Lower Cholesky factor of S (symmetrised and damped in place: S is overwritten),
    the damping raised 100x until the factorisation succeeds (the scale gauge is free)."""
    nc = S.shape[0]
    S += S.T
    S *= 0.5
    d = np.maximum(np.diag(S), 0.0)
    scale = max(float(d.max(initial=0.0)), 1e-300)
    mu, added = damping, np.zeros_like(d)
    diagonal = S.reshape(-1)[::nc + 1]  # a view: S's diagonal, writable
    for _ in range(8):
        extra = mu * d + 1e-12 * mu * scale
        diagonal += extra - added
        added = extra
        try:
            return scipy.linalg.cholesky(S, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            mu *= 100.0
    raise np.linalg.LinAlgError("reduced camera system is not positive definite")


def _block_diag(blocks: np.ndarray) -> csr_matrix:
    """[Bk, Bk] CSR matrix of [B, k, k] blocks on the diagonal."""
    B, k, _ = blocks.shape
    base = k * np.arange(B)[:, None, None]
    rows = np.broadcast_to(base + np.arange(k)[None, :, None], blocks.shape).ravel()
    cols = np.broadcast_to(base + np.arange(k)[None, None, :], blocks.shape).ravel()
    return csr_matrix((blocks.ravel(), (rows, cols)), shape=(B * k, B * k))


def _gram_chunked(A: csr_matrix, chunk_entries: int, out: np.ndarray | None = None,
                  sign: float = 1.0) -> np.ndarray:
    """A^T A as a dense array (or out + sign A^T A, in place), from dense chunks of rows
    of A over their column span.

    Rows are sorted by their first non-zero column, so a chunk of video tracks spans a
    window of frames; the columns present in most rows (the intrinsics) are added to every
    chunk.
    """
    n = A.shape[1]
    out = np.zeros((n, n)) if out is None else out
    A = A.tocsr()
    A.sort_indices()
    col_count = np.bincount(A.indices, minlength=n)
    tail = np.flatnonzero(col_count > 0.5 * A.shape[0])
    body = np.ones(n, bool)
    body[tail] = False
    row_of = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
    keep = body[A.indices]
    # first and last body column of each row (the indices are sorted within a row)
    lo, hi = _run_ends(row_of[keep], A.indices[keep], A.shape[0], n)
    rows = np.flatnonzero(np.diff(A.indptr) > 0)
    order = rows[np.argsort(lo[rows], kind="stable")]
    A, lo, hi = A[order].tocsr(), lo[order], hi[order]
    R, start = A.shape[0], 0
    while start < R:
        window = min(R - start, max(1, chunk_entries // (tail.size + 1)))
        span = np.maximum.accumulate(hi[start:start + window]) - lo[start] + 1
        cost = np.arange(1, window + 1) * (np.maximum(span, 0) + tail.size)
        stop = start + max(1, int(np.searchsorted(cost, chunk_entries, side="right")))
        c0, c1 = int(lo[start]), int(hi[start:stop].max()) + 1
        cols = np.r_[np.arange(c0, max(c1, c0)), tail] if c1 > 0 else tail
        D = A[start:stop][:, cols].toarray()
        block = D.T @ D
        if sign != 1.0:
            block *= sign
        out[np.ix_(cols, cols)] += block
        start = stop
    return out
