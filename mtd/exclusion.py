"""Identification by exclusion: cross-sensor consistency tests over candidate attacked sets.

(Beyond the paper; DESIGN section 2, issue 5.) For every candidate attacked set K' with |K'| <= q, a
time-varying Kalman filter runs on the retained sensors S \\ K'. K' is *accepted* at step k when the
retained filter's whitened innovations pass windowed chi-square tests over several windows (default
1, 3, 10 and 30 steps, the false-alarm budget alpha split evenly among them). Rule: sensor s is
identified when every accepted K' that contains the already identified sensors also contains s; if
nothing is accepted, nothing is identified.

**False-flag bound.** If the true attacked set K (|K| <= q) is accepted, every accepted explanation
used by the rule may or may not contain an honest sensor, but K itself does not, so the intersection
contains no honest sensor. Hence an honest sensor can be flagged at step k only if K's own test
rejects, whose probability (union bound over the windows) is at most alpha under any attack: the
retained sensors of K are honest, so their innovations are white with the covariance the filter
computes, whatever the attacker does. The bound is per step and system-wide (all honest sensors
together); over T steps it is at most T * alpha.

**Sequential test (issue 10).** Beside the windowed chi-square, a window-limited GLR (Lai 2000;
Nikiforov 1995) tests each candidate for a bias theta of unknown direction in its whitened innovations
z_k = L_k^-1 r_k (S_k = L_k L_k^T) that started at some j in the last W steps: g_j = ||sum_{i=j}^k z_i||^2
/ (k - j + 1) is chi-square with dof_c degrees of freedom under H0 for every j (the z_i of the true
explanation are white N(0, I)), so max_j g_j against chi2.isf(alpha_glr / W, dof_c) rejects with
probability <= alpha_glr per step (union bound over the W start times). alpha is split between the
two tests (``glr_share``), so the false-flag bound above is unchanged.

**Why the moving target matters.** The complement explanation (the honest sensors are the attacked
ones) is consistent with the data as long as the attacked sensors' readings are consistent with the
true dynamics on their own; a guessing attacker is not (its bias follows the wrong mode), so the
retained filter of the complement sees a bias and rejects. Against the oracle the complement stays
consistent and nothing is identified by exclusion (the honest and attacked groups each explain the
data).

**What it cannot see.** A retained set need not observe the whole state: its filter runs on the
projection onto the subspace it observes (V V^T A V V^T is exact there because the unobservable
subspace is A-invariant), so the unobserved part neither enters the innovations nor grows in the
numbers.

**Cost.** All candidate filters are stacked and advanced with batched numpy. Their covariances and
gains depend only on the modes (never on data): one covariance recursion serves every scenario fed in
the same batch, and a service that knows the schedule ``lead`` epochs ahead can run it off the
critical path (:meth:`ExclusionBank.advance_covariance` then :meth:`ExclusionBank.update_means`).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations
from math import comb

import numpy as np

from .detect import chi2_threshold
from .model import Model
from .observability import subspaces


@dataclass(frozen=True)
class ExclusionConfig:
    q: int = 5                                  # bound on the number of compromised sensors
    windows: tuple[int, ...] = (1, 3, 10, 30)
    alpha: float = 1e-6                         # per-step false-rejection budget of one candidate's test
    #: window-limited GLR for a bias of unknown direction in the whitened innovations (0: off)
    glr_window: int = 30
    #: share of alpha given to the GLR (the windowed chi-square tests get the rest)
    glr_share: float = 0.5

    def __post_init__(self) -> None:
        if self.q < 0:
            raise ValueError(f"q must be >= 0, found {self.q}")
        if not self.windows and self.glr_window < 1:
            raise ValueError("windows must be positive integers (or a GLR window given)")
        if self.windows and min(self.windows) < 1:
            raise ValueError("windows must be positive integers")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must be a probability in (0, 1), found {self.alpha}")
        if self.glr_window < 0:
            raise ValueError(f"glr_window must be >= 0, found {self.glr_window}")
        if self.glr_window and self.windows and not 0.0 < self.glr_share < 1.0:
            raise ValueError(f"glr_share must be in (0, 1) when both tests run, found {self.glr_share}")

    @property
    def alpha_chi2(self) -> float:
        """Budget of the windowed chi-square tests (all windows together)."""
        if not self.windows:
            return 0.0
        return self.alpha * (1.0 - self.glr_share) if self.glr_window else self.alpha

    @property
    def alpha_glr(self) -> float:
        if not self.glr_window:
            return 0.0
        return self.alpha * self.glr_share if self.windows else self.alpha


def candidate_sets(m: int, q: int) -> list[tuple[int, ...]]:
    """All K' subset of {0..m-1} with |K'| <= q, smallest first (the empty set is index 0)."""
    return [c for size in range(min(q, m) + 1) for c in combinations(range(m), size)]


def count_candidates(m: int, q: int) -> int:
    return sum(comb(m, k) for k in range(min(q, m) + 1))


class CovarianceShare:
    """Lets banks that run the same candidates on the same mode sequence in lockstep (the variants of
    one in-process run) compute each step's covariances once: the first bank to advance from a given
    posterior (by identity) stores the result, the others reuse it. Only the newest few are kept."""

    def __init__(self, keep: int = 4):
        self.keep = keep
        self._store: dict[tuple, tuple] = {}
        self._pinned: dict[tuple, tuple] = {}

    def get(self, key: tuple, base: object) -> tuple | None:
        hit = self._pinned.get(key) or self._store.get(key)
        return hit[1] if hit is not None and hit[0] is base else None

    def put(self, key: tuple, base: object, value: tuple, pinned: bool = False) -> None:
        if pinned:
            self._pinned[key] = (base, value)
            return
        self._store[key] = (base, value)
        while len(self._store) > self.keep:
            self._store.pop(next(iter(self._store)))


class ExclusionBank:
    """All candidate retained-set filters, stacked; a batch dimension B runs several data streams
    (scenarios sharing the mode sequence) through one covariance recursion.

    Parameters
    ----------
    model : Model
    config : ExclusionConfig
    candidates : list of tuples, optional
        The candidate attacked sets (default: all with |K'| <= q). The false-flag bound needs the true
        attacked set among them.
    batch : int
        Number of data streams B.
    """

    def __init__(self, model: Model, config: ExclusionConfig = ExclusionConfig(),
                 candidates: list[tuple[int, ...]] | None = None, batch: int = 1,
                 share: CovarianceShare | None = None):
        self.model, self.config, self.batch = model, config, batch
        self.share = share
        m, n = model.m, model.n
        self.candidates = candidates if candidates is not None else candidate_sets(m, config.q)
        N = len(self.candidates)
        key = ("static", id(model), tuple(self.candidates))
        static = share.get(key, model) if share is not None else None
        if static is None:
            static = self._static(model, self.candidates)
            if share is not None:
                share.put(key, model, static, pinned=True)
        (self.member, self._retained, self._Pi, self.A, self.At, self.Q, self.P0, self.x0, self.B, self.C, self.Ct,
         self.R, self.dof, self.full) = static
        self.eye = np.eye(n)
        W = max(config.windows, default=1)
        self._sq = np.zeros((W, batch, N))
        self._count = 0
        self._pos = 0
        a_w = config.alpha_chi2 / max(len(config.windows), 1)
        self._gamma = {w: np.array([[chi2_threshold(a_w, int(d) * j) if d > 0 else np.inf for d in self.dof]
                                    for j in range(1, w + 1)]) for w in config.windows}
        # Window-limited GLR (Lai 2000): one test per change time j in the last glr_window steps, each
        # chi-square with dof_c degrees of freedom under H0; union bound over the glr_window start times.
        Wg = config.glr_window
        self._glr_gamma = np.array([chi2_threshold(config.alpha_glr / Wg, int(d)) if d > 0 else np.inf
                                    for d in self.dof]) if Wg else None
        self._eps = np.zeros((Wg, N, m, batch)) if Wg else None
        self._glr_count = self._glr_pos = 0
        self._glr_len = np.full(Wg, -1) if Wg else None          # terms in each running sum (-1: unused)
        self._Wh: np.ndarray | None = None
        self.last_glr: np.ndarray | None = None
        self.last_glr_start: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.x: np.ndarray | None = None
        self._K: np.ndarray | None = None
        self._Sinv: np.ndarray | None = None
        self._Cm: np.ndarray | None = None
        self.identified = np.zeros((batch, m), dtype=bool)
        self.holdoff = 0

    @staticmethod
    def _static(model: Model, candidates: list[tuple[int, ...]]) -> tuple:
        """The per-candidate projected models (data and stream independent; shared through a
        :class:`CovarianceShare` by banks of the same model and candidates)."""
        m, n = model.m, model.n
        N = len(candidates)
        member = np.zeros((N, m), dtype=bool)               # member[c, s]: s in K'_c
        for c, K in enumerate(candidates):
            member[c, list(K)] = True
        retained = ~member
        subs = subspaces(model.A, model.C)
        Pi = np.zeros((N, n, n))
        for c in range(N):
            blocks = [subs[s].T_o for s in np.flatnonzero(retained[c])]
            if blocks:
                U, sv, _ = np.linalg.svd(np.hstack(blocks), full_matrices=False)
                V = U[:, sv > 1e-9 * sv[0]]
                Pi[c] = V @ V.T
        # Projected model of each candidate: A_c = Pi A Pi, Q_c = Pi Q Pi, P0_c = Pi P0 Pi, B_c = Pi B.
        A = np.ascontiguousarray(Pi[None] @ model.A[:, None] @ Pi[None])            # (l, N, n, n)
        At = np.ascontiguousarray(A.transpose(0, 1, 3, 2))
        Q = Pi @ model.Q @ Pi
        P0 = Pi @ model.P0 @ Pi
        x0 = Pi @ model.x0
        B = None if model.B is None else Pi[None] @ model.B[:, None]
        # Retained rows of C; excluded rows are zero with unit, uncorrelated noise, so their
        # innovation is exactly 0 and adds nothing to the statistic (dof counts retained rows only).
        C = np.where(retained[None, :, :, None], model.C[:, None, :, :], 0.0)
        Ct = np.ascontiguousarray(C.transpose(0, 1, 3, 2))
        keep = retained[:, :, None] & retained[:, None, :]
        R = np.where(keep, model.R[None], 0.0) + np.where(~retained, 1.0, 0.0)[:, :, None] * np.eye(m)
        dof = retained.sum(axis=1)                          # (N,)
        full = np.abs(Pi - np.eye(n)[None]).max(axis=(1, 2)) <= 1e-9   # (N,) observes all of x
        return (member, retained.astype(float), Pi, A, At, Q, P0, x0, B, C, Ct, R, dof, full)

    @property
    def n_candidates(self) -> int:
        return len(self.candidates)

    # --- covariance part: data independent ---------------------------------------------------
    def advance_covariance(self, mode: int, prev_mode: int | None) -> None:
        """P^- = A_c P A_c^T + Q_c, gain and whitening for step k (the same for every stream).

        May run ahead of the data (the schedule is known ``lead`` epochs in advance);
        :meth:`undo_covariance` takes it back if the step then goes differently.
        """
        self._P_before = self.P
        if self.share is not None:
            key = (id(self.P), mode, prev_mode, bool(self.config.glr_window), tuple(self.candidates))
            hit = self.share.get(key, self.P)
            if hit is not None:
                self.P, self._K, self._Sinv, self._Cm, self._Wh = hit
                self._mode, self._prev = mode, prev_mode
                return
        if self.P is None:
            P_pred = self.P0
        else:
            A = self.A[prev_mode]
            P_pred = A @ self.P @ self.At[prev_mode] + self.Q
        C = self.C[mode]
        # S = C P^- C^T + R ; K = P^- C^T S^-1 ; statistic r^T S^-1 r
        PCt = P_pred @ self.Ct[mode]
        S = C @ PCt + self.R
        S = 0.5 * (S + S.transpose(0, 2, 1))
        # Only r^T S^-1 r enters the tests, so S^-1 replaces a square root (one batched inverse).
        if self.config.glr_window:
            # S = L L^T ; whitened innovation eps = L^-1 r (white N(0, I) for the true explanation)
            Wh = np.linalg.inv(np.linalg.cholesky(S))
            self._Wh = Wh
            Sinv = Wh.transpose(0, 2, 1) @ Wh
        else:
            Sinv = np.linalg.inv(S)
        Sinv = 0.5 * (Sinv + Sinv.transpose(0, 2, 1))
        K = PCt @ Sinv
        # P = P^- - K S K^T = P^- - K (P^- C^T)^T (optimal gain; symmetrized; a test checks it against
        # the Joseph-form centralized filter on the same retained sensors)
        P = P_pred - K @ PCt.transpose(0, 2, 1)
        self.P = 0.5 * (P + P.transpose(0, 2, 1))
        self._K, self._Sinv, self._Cm = K, Sinv, C
        self._mode, self._prev = mode, prev_mode
        if self.share is not None:
            self.share.put(key, self._P_before, (self.P, K, Sinv, C, self._Wh if self.config.glr_window else None))

    def undo_covariance(self) -> None:
        """Revert the last :meth:`advance_covariance` (before any :meth:`update_means` of that step)."""
        self.P = self._P_before

    def skip_step(self, mode: int, prev_mode: int | None, u_prev: np.ndarray | None = None) -> None:
        """A step without a complete set of readings: every candidate filter predicts only (an exact
        Kalman filter with no measurement at that step) and the windows are left unchanged."""
        if self.P is None:
            self.P = self.P0.copy()
            self.x = self.x0[:, :, None] * np.ones(self.batch)[None, None, :]
        else:
            self.P = self.A[prev_mode] @ self.P @ self.At[prev_mode] + self.Q
            x = self.A[prev_mode] @ self.x
            if u_prev is not None and self.B is not None:
                x = x + self.B[prev_mode] @ np.asarray(u_prev, float).T[None]
            self.x = x
        self._prev = mode

    def restart(self, x_prior: np.ndarray, P_prior: np.ndarray, holdoff: int) -> None:
        """Start every candidate filter afresh from the prior N(x_prior, P_prior) at the next step
        (after a fusion restart), and identify nothing for ``holdoff`` steps while the filters forget
        that prior and the windows fill: the decisions need filters whose innovations are white."""
        self.x0 = self._Pi @ np.asarray(x_prior, float)
        self.P0 = self._Pi @ np.asarray(P_prior, float) @ self._Pi
        self.P = self.x = None
        self._sq[:] = 0.0
        self._count = self._pos = 0
        if self._eps is not None:
            self._eps[:] = 0.0
            self._glr_len[:] = -1
        self._glr_count = self._glr_pos = 0
        self.identified[:] = False
        self.holdoff = holdoff

    def evidence(self, accepted: np.ndarray, stream: int = 0, limit: int = 8) -> dict:
        """The accepted explanations (up to ``limit``) and how many were rejected, for the audit log."""
        acc = np.flatnonzero(accepted[stream])
        return {"accepted": [list(self.candidates[c]) for c in acc[:limit]], "n_accepted": int(acc.size),
                "n_rejected": int(self.n_candidates - acc.size), "alpha": self.config.alpha}

    # --- mean part: per stream ---------------------------------------------------------------
    def update_means(self, y: np.ndarray, u_prev: np.ndarray | None = None,
                     prior_weight: np.ndarray | None = None) -> np.ndarray:
        """Advance every stream's estimates with the readings y (B, m); returns accepted (B, N).

        ``u_prev`` (B, p) is the input applied at k-1 (None: none). ``prior_weight`` (B,) scales the
        prior mean x0 (0 runs a stream from a zero prior, e.g. the attack signal alone).
        Estimates are kept as (N, n, B) so every operation is one batched matrix product.
        """
        B = self.batch
        if self.x is None:
            w = np.ones(B) if prior_weight is None else np.asarray(prior_weight, float)
            x_pred = self.x0[:, :, None] * w[None, None, :]
        else:
            x_pred = self.A[self._prev] @ self.x
            if u_prev is not None and self.B is not None:
                x_pred = x_pred + self.B[self._prev] @ np.asarray(u_prev, float).T[None]
        # Excluded sensors' readings are not used: their innovation is set to 0 (C row 0, unit noise).
        r = (np.asarray(y, float).T[None] - self._Cm @ x_pred) * self._retained[:, :, None]
        # ||z||^2 = r^T S^-1 r, chi-square with |retained| degrees of freedom under H0
        sq = (r * (self._Sinv @ r)).sum(axis=1).T                       # (B, N)
        self.x = x_pred + self._K @ r
        self.last_sq = sq
        # last_ratio: max over this candidate's tests of statistic / threshold (accepted iff <= 1)
        self.last_ratio = np.zeros(sq.shape)
        accepted = self._windows(sq) if self.config.windows else np.ones(sq.shape, dtype=bool)
        if self.config.glr_window:
            accepted &= self._glr(self._Wh @ r)
        return accepted

    def _glr(self, eps: np.ndarray) -> np.ndarray:
        """Window-limited GLR for a bias of unknown direction theta in the whitened innovations
        ("A generalized change detection problem", Nikiforov 1995; Lai 2000, window-limited form).

        H1(j): eps_i = theta + noise for j <= i <= k. The MLE is theta_hat = mean of eps over j..k and
        g_j = ||sum_{i=j}^k eps_i||^2 / (k - j + 1), chi-square with dof_c under H0 for every j;
        statistic max_j g_j over the last ``glr_window`` start times against chi2.isf(alpha_glr / W, dof_c).
        """
        # Running sums: slot i holds sum_{i' >= j_i} eps_i' for the change time j_i it was opened at;
        # the slot of the oldest change time is reopened for the newest (k itself).
        S, n_terms = self._eps, self._glr_len
        W = S.shape[0]
        pos = self._glr_pos
        S[pos] = 0.0
        n_terms[pos] = 0
        S += eps[None]
        n_terms[n_terms >= 0] += 1
        self._glr_pos = (pos + 1) % W
        self._glr_count = min(self._glr_count + 1, W)
        live = np.flatnonzero(n_terms > 0)
        g = (S[live] ** 2).sum(axis=2).transpose(0, 2, 1) / n_terms[live][:, None, None]   # (J, B, N)
        j = g.argmax(axis=0)                                                  # (B, N)
        stat = np.take_along_axis(g, j[None], axis=0)[0]
        # change time of the maximizing slot, as steps back from k
        self.last_glr, self.last_glr_start = stat, n_terms[live][j] - 1
        self.last_ratio = np.maximum(self.last_ratio, stat / self._glr_gamma[None, :])
        return stat <= self._glr_gamma[None, :]

    def _windows(self, sq: np.ndarray) -> np.ndarray:
        W = self._sq.shape[0]
        self._sq[self._pos] = sq
        self._pos = (self._pos + 1) % W
        self._count = min(self._count + 1, W)
        accepted = np.ones(sq.shape, dtype=bool)
        self.last_stats = {}
        for w in self.config.windows:
            j = min(w, self._count)
            idx = [(self._pos - 1 - i) % W for i in range(j)]
            stat = self._sq[idx].sum(axis=0)
            self.last_stats[w] = stat
            gamma = self._gamma[w][j - 1][None, :]
            accepted &= stat <= gamma
            self.last_ratio = np.maximum(self.last_ratio, stat / gamma)
        return accepted

    def identify(self, accepted: np.ndarray) -> np.ndarray:
        """Apply the rule; returns the newly identified sensors (B, m) and updates ``identified``."""
        if self.holdoff > 0:
            self.holdoff -= 1
            return np.zeros_like(self.identified)
        I = self.identified
        # K' contains the identified sensors: member | ~I over all sensors
        sup = np.all(self.member[None, :, :] | ~I[:, None, :], axis=2)          # (B, N)
        A = accepted & sup
        inter = np.all(np.where(A[:, :, None], self.member[None], True), axis=1)  # (B, m)
        new = inter & ~I & A.any(axis=1)[:, None]
        self.identified = I | new
        return new

    def step(self, mode: int, prev_mode: int | None, y: np.ndarray, u_prev: np.ndarray | None = None,
             prior_weight: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One step: returns (accepted (B, N), newly identified (B, m))."""
        self.advance_covariance(mode, prev_mode)
        accepted = self.update_means(y, u_prev, prior_weight)
        return accepted, self.identify(accepted)

    def describe(self) -> str:
        c = self.config
        tests = []
        if c.windows:
            tests.append(f"sum of ||z||^2 over windows {list(c.windows)} below chi2.isf({c.alpha_chi2:.3g}/"
                         f"{len(c.windows)}, dof)")
        if c.glr_window:
            tests.append(f"window-limited GLR max_j ||sum_(i>=j) z_i||^2/(k-j+1) over the last {c.glr_window} "
                         f"start times below chi2.isf({c.alpha_glr:.3g}/{c.glr_window}, dof)")
        return (f"identification by exclusion: {self.n_candidates} candidate sets |K'| <= {c.q}; each accepted "
                f"while its retained filter's whitened innovations z pass: {'; '.join(tests)}; per-step "
                f"system-wide false-flag probability <= {c.alpha:.3g}")
