"""Receding-horizon LP for CityLearn batteries, solved by HiGHS (highspy when installed, else scipy).

For every building b and look-ahead step k = 0..H-1 (step 0 is the time step the next action acts on):

    minimise   sum_{b,k} w_{b,k} g_{b,k} + eps (c_{b,k} + d_{b,k})
    subject to E_{b,k} = E_{b,k-1} + eta c_{b,k} - d_{b,k} / eta          (stored energy; E_{b,-1} = now)
               g_{b,k} >= base_{b,k} + c_{b,k} - d_{b,k},   g >= 0          (grid import)
               c_{b,k}, d_{b,k} <= P_b (4.2 - 4 E_{b,k-1} / C_b),  <= P_b   (CityLearn's capacity-power curve)
               0 <= E_{b,k} <= C_b (degraded),  c, d >= 0

where base = non-shiftable load - PV generation, w = electricity price + carbon intensity (the reward's weights),
and c/d are grid-side charge/discharge energy (CityLearn meters the battery on the grid side; eta = sqrt of the
round-trip efficiency). The buildings are independent blocks of one LP. Each re-plan only rewrites the right-hand
sides and the costs of a fixed constraint matrix, so highspy re-solves hot from the previous basis."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

EPS_THROUGHPUT = 1e-4  # tiny cost on battery throughput: break ties against pointless cycling


@dataclass
class BatterySpec:
    capacity: float        # nominal capacity [kWh] (the action is a fraction of it)
    nominal_power: float   # [kW] = kWh per hourly step
    eta: float             # one-way efficiency (sqrt of the round-trip efficiency)
    curve_soc: float = 0.8     # capacity-power curve: full power up to this SoC ...
    curve_end: float = 0.2     # ... then linearly down to this fraction of P at SoC 1


class BatteryLP:
    def __init__(self, specs: list[BatterySpec], horizon: int, backend: str = "auto"):
        self.specs, self.H, self.B = specs, int(horizon), len(specs)
        H, B = self.H, self.B
        self.n = n = B * H
        # column blocks: c, d, E, g  (each b-major, then k)
        self.ic, self.id, self.iE, self.ig = 0, n, 2 * n, 3 * n
        rows, cols, vals = [], [], []
        row_lo, row_hi = [], []
        self.r_dyn0, self.r_imp, self.r_pc0, self.r_pd0 = [], [], [], []
        r = 0
        inf = np.inf
        P = np.array([s.nominal_power for s in specs])
        C = np.array([s.capacity for s in specs])
        slope = np.array([(1.0 - s.curve_end) / (1.0 - s.curve_soc) for s in specs])  # 4 for the default curve
        self._slopes = slope * P / C
        self._tops = (1.0 + slope * np.array([s.curve_soc for s in specs])) * P      # 4.2 P
        for b, s in enumerate(specs):
            for k in range(H):
                j = b * H + k
                # dynamics: E_k - E_{k-1} - eta c_k + d_k / eta = 0 (rhs E_now for k = 0)
                rows += [r, r, r]; cols += [self.iE + j, self.ic + j, self.id + j]
                vals += [1.0, -s.eta, 1.0 / s.eta]
                if k > 0:
                    rows.append(r); cols.append(self.iE + j - 1); vals.append(-1.0)
                else:
                    self.r_dyn0.append(r)
                row_lo.append(0.0); row_hi.append(0.0); r += 1
                # import: g_k - c_k + d_k >= base_k
                rows += [r, r, r]; cols += [self.ig + j, self.ic + j, self.id + j]; vals += [1.0, -1.0, 1.0]
                self.r_imp.append(r); row_lo.append(0.0); row_hi.append(inf); r += 1
                # power curve for charge and for discharge: x_k + slope P / C E_{k-1} <= top P
                for blk, store in ((self.ic, self.r_pc0), (self.id, self.r_pd0)):
                    rows.append(r); cols.append(blk + j); vals.append(1.0)
                    if k > 0:
                        rows.append(r); cols.append(self.iE + j - 1); vals.append(self._slopes[b])
                    else:
                        store.append(r)
                    row_lo.append(-inf); row_hi.append(self._tops[b]); r += 1
        self.m = r
        self.A = sp.csc_matrix((vals, (rows, cols)), shape=(r, 4 * n))
        self.row_lo, self.row_hi = np.array(row_lo), np.array(row_hi)
        self.col_lo = np.zeros(4 * n)
        self.col_hi = np.concatenate([np.repeat(P, H), np.repeat(P, H), np.repeat(C, H), np.full(n, inf)])
        self.cost = np.concatenate([np.full(2 * n, EPS_THROUGHPUT), np.zeros(2 * n)])
        self.r_dyn0, self.r_imp = np.array(self.r_dyn0), np.array(self.r_imp)
        self.r_pc0, self.r_pd0 = np.array(self.r_pc0), np.array(self.r_pd0)
        self.backend = _pick_backend(backend)
        self._h = None
        if self.backend == "highspy":
            self._build_highs()

    # ------------------------------------------------------------------ problem data for one re-plan
    def _update(self, e_now, base, weight, cap):
        """e_now: (B,) stored energy now; base, weight: (B, H); cap: (B,) degraded capacity."""
        lo, hi = self.row_lo.copy(), self.row_hi.copy()
        lo[self.r_dyn0] = hi[self.r_dyn0] = e_now
        lo[self.r_imp] = np.asarray(base, np.float64).reshape(-1)
        hi[self.r_pc0] = hi[self.r_pd0] = self._tops - self._slopes * e_now
        cost = self.cost.copy()
        cost[self.ig:self.ig + self.n] = np.asarray(weight, np.float64).reshape(-1)
        col_hi = self.col_hi.copy()
        col_hi[self.iE:self.iE + self.n] = np.repeat(np.asarray(cap, np.float64), self.H)
        return lo, hi, cost, col_hi

    def solve(self, e_now, base, weight, cap) -> np.ndarray:
        """Return the planned grid-side battery energy for step 0, per building (kWh, + = charge)."""
        e_now = np.minimum(np.maximum(np.asarray(e_now, np.float64), 0.0), np.asarray(cap, np.float64))
        lo, hi, cost, col_hi = self._update(e_now, base, weight, cap)
        x = (self._solve_highs if self.backend == "highspy" else self._solve_scipy)(lo, hi, cost, col_hi)
        k0 = np.arange(self.B) * self.H
        return x[self.ic + k0] - x[self.id + k0]

    # ------------------------------------------------------------------ backends
    def _build_highs(self):
        import highspy
        h = highspy.Highs()
        h.setOptionValue("output_flag", False)
        lp = highspy.HighsLp()
        lp.num_col_, lp.num_row_ = self.A.shape[1], self.A.shape[0]
        lp.col_cost_, lp.col_lower_, lp.col_upper_ = self.cost, self.col_lo, self.col_hi
        lp.row_lower_, lp.row_upper_ = self.row_lo, self.row_hi
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_ = self.A.indptr.astype(np.int32)
        lp.a_matrix_.index_ = self.A.indices.astype(np.int32)
        lp.a_matrix_.value_ = self.A.data
        lp.a_matrix_.num_col_, lp.a_matrix_.num_row_ = lp.num_col_, lp.num_row_
        h.passModel(lp)
        self._h, self._hs = h, highspy
        self._all_rows = np.arange(self.m, dtype=np.int32)
        self._all_cols = np.arange(self.A.shape[1], dtype=np.int32)

    def _solve_highs(self, lo, hi, cost, col_hi):
        h = self._h
        h.changeRowsBounds(self.m, self._all_rows, lo, hi)
        h.changeColsCost(len(cost), self._all_cols, cost)
        h.changeColsBounds(len(cost), self._all_cols, self.col_lo, col_hi)
        h.run()
        if h.getModelStatus() != self._hs.HighsModelStatus.kOptimal:
            h.clearSolver()
            h.run()
            if h.getModelStatus() != self._hs.HighsModelStatus.kOptimal:
                raise RuntimeError(f"HiGHS: {h.modelStatusToString(h.getModelStatus())}")
        return np.asarray(h.getSolution().col_value)

    def _solve_scipy(self, lo, hi, cost, col_hi):
        from scipy.optimize import linprog
        eq = lo == hi
        ub_hi, ub_lo = np.isfinite(hi) & ~eq, np.isfinite(lo) & ~eq
        A = self.A.tocsr()
        A_ub = sp.vstack([A[ub_hi], -A[ub_lo]]).tocsc()
        b_ub = np.concatenate([hi[ub_hi], -lo[ub_lo]])
        res = linprog(cost, A_ub=A_ub, b_ub=b_ub, A_eq=A[eq], b_eq=lo[eq],
                      bounds=np.stack([self.col_lo, col_hi], 1), method="highs")
        if res.status != 0:
            raise RuntimeError(f"linprog(method='highs'): {res.message}")
        return res.x


def _pick_backend(backend: str) -> str:
    if backend in ("highspy", "scipy"):
        return backend
    try:
        import highspy  # noqa: F401
        return "highspy"
    except ImportError:
        return "scipy"
