"""The QP's decision vector and the sparsity of its rows that never change.

The decision vector z holds, per agent, the scaled states X (T+1, nx), the split controls W+ and W- (T, nu) and
the terminal slacks S+ and S- (nx), followed by one slack per collision or obstacle row. The rows that never
change (dynamics, boundary states, bounds) have a sparsity pattern that depends only on the problem's shape, so
it and its CSC layout are built once per shape and cached; a scenario fills in its own values (`core_data`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from planner.scenario import Scenario

PATTERN_CACHE = 64  # problem shapes whose core pattern is kept: a service meets a few families at a time


@dataclass
class Layout:
    """Indices of the decision vector z = [per agent: X (T+1, nx), W+ (T, nu), W- (T, nu), S+ (nx), S- (nx)]
    followed by one slack per collision/obstacle row."""

    n: int
    t: int
    nx: int
    nu: int
    block: int = field(init=False)

    def __post_init__(self) -> None:
        self.block = (self.t + 1) * self.nx + 2 * self.t * self.nu + 2 * self.nx

    def x(self, i, t, k):
        return i * self.block + t * self.nx + k

    def wp(self, i, t, k):
        return i * self.block + (self.t + 1) * self.nx + t * self.nu + k

    def wm(self, i, t, k):
        return self.wp(i, t, k) + self.t * self.nu

    def sp(self, i, k):
        return i * self.block + (self.t + 1) * self.nx + 2 * self.t * self.nu + k

    def sm(self, i, k):
        return self.sp(i, k) + self.nx

    @property
    def n_core(self) -> int:
        return self.n * self.block


@dataclass(frozen=True)
class CorePattern:
    """Sparsity of the rows that never change, for one problem shape: entries (rows, cols), the index of each
    entry's value in [1, -1, -A_s (row-major), -B_s, B_s] (`source`), the row count, and the columns of the
    controls w+- and of the terminal slacks."""

    rows: np.ndarray
    cols: np.ndarray
    source: np.ndarray
    n_rows: int
    w_cols: np.ndarray
    slack_cols: np.ndarray


@lru_cache(maxsize=PATTERN_CACHE)
def core_pattern(n: int, t: int, nx: int, nu: int, a_nonzero: bytes, b_nonzero: bytes) -> CorePattern:
    """The `CorePattern` of n agents over t steps; a_nonzero, b_nonzero: the nonzero masks of A (nx, nx) and
    B (nx, nu) as bytes (scaling never changes them)."""
    lay = Layout(n, t, nx, nu)
    a_nz = np.frombuffer(a_nonzero, dtype=bool).reshape(nx, nx)
    b_nz = np.frombuffer(b_nonzero, dtype=bool).reshape(nx, nu)
    rows, cols, src = [], [], []
    ii, tt, kk = np.meshgrid(np.arange(n), np.arange(t), np.arange(nx), indexing="ij")
    k_flat = kk.ravel()
    dyn_rows = (ii * t * nx + tt * nx + kk).ravel()
    # x(t+1) - A x(t) - B (w+ - w-) = 0
    rows.append(dyn_rows)
    cols.append(lay.x(ii, tt + 1, kk).ravel())
    src.append(np.zeros(dyn_rows.size, dtype=int))
    for j in range(nx):
        mask = a_nz[k_flat, j]
        rows.append(dyn_rows[mask])
        cols.append(lay.x(ii, tt, j).ravel()[mask])
        src.append(2 + k_flat[mask] * nx + j)
    for m in range(nu):
        mask = b_nz[k_flat, m]
        for offset, fn in ((2 + nx * nx, lay.wp), (2 + nx * nx + nx * nu, lay.wm)):
            rows.append(dyn_rows[mask])
            cols.append(fn(ii, tt, m).ravel()[mask])
            src.append(offset + k_flat[mask] * nu + m)
    r = n * t * nx
    # boundary: x(0) = start, x(T) - s+ + s- = goal
    i2, k2 = np.meshgrid(np.arange(n), np.arange(nx), indexing="ij")
    b0 = r + (i2 * nx + k2).ravel()
    rows.append(b0)
    cols.append(lay.x(i2, 0, k2).ravel())
    src.append(np.zeros(b0.size, dtype=int))
    r += n * nx
    bt = r + (i2 * nx + k2).ravel()
    for c, v in ((lay.x(i2, t, k2), 0), (lay.sp(i2, k2), 1), (lay.sm(i2, k2), 0)):
        rows.append(bt)
        cols.append(c.ravel())
        src.append(np.full(bt.size, v))
    r += n * nx
    # bounds: 0 <= w+- <= w_max, s+- >= 0
    i3, t3, m3 = np.meshgrid(np.arange(n), np.arange(t), np.arange(nu), indexing="ij")
    w_cols = np.concatenate([lay.wp(i3, t3, m3).ravel(), lay.wm(i3, t3, m3).ravel()])
    slack_cols = np.concatenate([lay.sp(i2, k2).ravel(), lay.sm(i2, k2).ravel()])
    bound_cols = np.concatenate([w_cols, slack_cols])
    rows.append(r + np.arange(bound_cols.size))
    cols.append(bound_cols)
    src.append(np.zeros(bound_cols.size, dtype=int))
    r += bound_cols.size
    out = CorePattern(np.concatenate(rows), np.concatenate(cols), np.concatenate(src), r, w_cols, slack_cols)
    for a in (out.rows, out.cols, out.source, out.w_cols, out.slack_cols):
        a.setflags(write=False)
    return out


def csc_layout(rows: np.ndarray, cols: np.ndarray, n_rows: int, n_cols: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSC (indptr, indices, order) of the entries (rows, cols): the data of entry values v is v[order]."""
    # Unique ids as data, so that the CSC order of every entry is known (explicit zeros survive).
    ids = np.arange(rows.size, dtype=float) + 1.0
    a = sp.csc_matrix((ids, (rows, cols)), shape=(n_rows, n_cols))
    return a.indptr, a.indices, a.data.astype(np.int64) - 1


@lru_cache(maxsize=PATTERN_CACHE)
def core_csc(n: int, t: int, nx: int, nu: int, a_nonzero: bytes, b_nonzero: bytes
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`csc_layout` of the `core_pattern` of this shape, read-only."""
    pattern = core_pattern(n, t, nx, nu, a_nonzero, b_nonzero)
    n_var = Layout(n, t, nx, nu).n_core
    out = csc_layout(pattern.rows, pattern.cols, pattern.n_rows, n_var)
    for a in out:
        a.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class CoreData:
    """One scenario's rows that never change: the pattern's key (`shape`, for `core_pattern`/`core_csc`), the
    entries (rows, cols, vals), the row count and bounds (lo, hi), the linear cost q (fuel, and the penalty on
    the terminal slacks), and the columns of the controls w+- and of the terminal slacks."""

    shape: tuple
    rows: np.ndarray
    cols: np.ndarray
    vals: np.ndarray
    n_rows: int
    lo: np.ndarray
    hi: np.ndarray
    q: np.ndarray
    w_cols: np.ndarray
    slack_cols: np.ndarray


def core_data(scenario: Scenario, lay: Layout, a_s: np.ndarray, b_s: np.ndarray, state_scale: np.ndarray,
              w_max: float, penalty: float) -> CoreData:
    """The `CoreData` of a scenario with scaled dynamics a_s (nx, nx), b_s (nx, nu), its state scale (nx,),
    the scaled control bound w_max and the slack penalty."""
    s = scenario
    n, t, nx, nu = lay.n, lay.t, lay.nx, lay.nu
    shape = (n, t, nx, nu, (a_s != 0).tobytes(), (b_s != 0).tobytes())
    pattern = core_pattern(*shape)
    # The values, by the pattern's `source` index into [1, -1, -A_s, -B_s, B_s].
    table = np.concatenate([[1.0, -1.0], -a_s.ravel(), -b_s.ravel(), b_s.ravel()])
    start_s = (s.starts / state_scale).ravel()
    goal_s = (s.goals / state_scale).ravel()
    n_dyn, n_w, n_slack = n * t * nx, 2 * n * t * nu, 2 * n * nx
    lo = np.concatenate([np.zeros(n_dyn), start_s, goal_s, np.zeros(n_w + n_slack)])
    hi = np.concatenate([np.zeros(n_dyn), start_s, goal_s, np.full(n_w, w_max), np.full(n_slack, np.inf)])
    q = np.zeros(lay.n_core)
    q[pattern.w_cols] = 1.0  # fuel in units of u_ref * dt
    q[pattern.slack_cols] = penalty
    return CoreData(shape, pattern.rows, pattern.cols, table[pattern.source], pattern.n_rows, lo, hi, q,
                    pattern.w_cols, pattern.slack_cols)
