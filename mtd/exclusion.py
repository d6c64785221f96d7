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

**Matched-subspace test (issue 10, optional: ``matched=True``).** The guessing attacker's signal on a
compromised sensor s is C^s(g) x*_k with x*_{k+1} = A(g) x*_k: inside an epoch, with guess g, it is
C^s(g) A(g)^t T_s^o xi for some xi in R^{r_s} (t steps into the epoch, T_s^o the basis of what s
observes). For each candidate c, guess g and retained sensor s, the response of c's filter to that
signal started at the epoch start is a data-independent whitened innovation sequence H_i xi; the GLR
for xi is v^T G^-1 v with v = sum_i H_i^T z_i and G = sum_i H_i^T H_i over the epoch so far,
chi-square with rank G <= r_s degrees of freedom under H0 (z_i white, H_i not data dependent). One
threshold chi2.isf(alpha_m / (l m), r_s) per (g, s): the union bound over the l guesses and m
sensors keeps the candidate's per-step false rejection at most alpha_m, the matched test's share.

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
from typing import Any, cast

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
    #: matched-subspace GLR per candidate, guessed mode and retained sensor, anchored at the epoch start
    matched: bool = False
    #: share of alpha given to the matched test (the other tests split the rest as without it)
    matched_share: float = 1.0 / 3.0

    def __post_init__(self) -> None:
        if self.q < 0:
            raise ValueError(f"q must be >= 0, found {self.q}")
        if not self.windows and self.glr_window < 1 and not self.matched:
            raise ValueError("windows must be positive integers (or a GLR window or the matched test given)")
        if self.windows and min(self.windows) < 1:
            raise ValueError("windows must be positive integers")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must be a probability in (0, 1), found {self.alpha}")
        if self.glr_window < 0:
            raise ValueError(f"glr_window must be >= 0, found {self.glr_window}")
        if self.glr_window and self.windows and not 0.0 < self.glr_share < 1.0:
            raise ValueError(f"glr_share must be in (0, 1) when both tests run, found {self.glr_share}")
        if self.matched and (self.windows or self.glr_window) and not 0.0 < self.matched_share < 1.0:
            raise ValueError(f"matched_share must be in (0, 1) when other tests run, found {self.matched_share}")

    @property
    def _rest(self) -> float:
        """Budget of the windowed chi-square and GLR together (alpha minus the matched test's share)."""
        if not self.matched:
            return self.alpha
        return self.alpha * (1.0 - self.matched_share) if (self.windows or self.glr_window) else 0.0

    @property
    def alpha_chi2(self) -> float:
        """Budget of the windowed chi-square tests (all windows together)."""
        if not self.windows:
            return 0.0
        return self._rest * (1.0 - self.glr_share) if self.glr_window else self._rest

    @property
    def alpha_glr(self) -> float:
        if not self.glr_window:
            return 0.0
        return self._rest * self.glr_share if self.windows else self._rest

    @property
    def alpha_matched(self) -> float:
        if not self.matched:
            return 0.0
        return self.alpha - self._rest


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
        self._store: dict[tuple[Any, ...], tuple[Any, ...]] = {}
        self._pinned: dict[tuple[Any, ...], tuple[Any, ...]] = {}

    def get(self, key: tuple[Any, ...], base: object) -> tuple[Any, ...] | None:
        hit = self._pinned.get(key) or self._store.get(key)
        return hit[1] if hit is not None and hit[0] is base else None

    def put(self, key: tuple[Any, ...], base: object, value: tuple[Any, ...], pinned: bool = False) -> None:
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
        self._whiten = bool(Wg or config.matched)
        self._k = 0                                   # step index of the next advance (epoch position)
        self._ms = _MatchedPlan(model, config, self.member) if config.matched else None
        self._ms_state: tuple[Any, ...] | None = None           # data-independent state of the matched test
        self._ms_state_before: tuple[Any, ...] | None = None
        self._ms_v: tuple[Any, ...] | None = None               # (anchor step, (N, l R, B) sums v since it)
        self.last_matched: np.ndarray | None = None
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
    def _static(model: Model, candidates: list[tuple[int, ...]]) -> tuple[Any, ...]:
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
    def advance_covariance(self, mode: int, prev_mode: int | None, k: int | None = None) -> None:
        """P^- = A_c P A_c^T + Q_c, gain and whitening for step k (the same for every stream).

        May run ahead of the data (the schedule is known ``lead`` epochs in advance);
        :meth:`undo_covariance` takes it back if the step then goes differently. ``k`` (the step's
        index, for the matched test's epoch position) defaults to one more than the last step.
        """
        self._P_before = self.P
        self._k_before = self._k
        k = self._k if k is None else int(k)
        self._ms_state_before = self._ms_state
        if self.share is not None:
            key = (id(self.P), mode, prev_mode, self._whiten, tuple(self.candidates),
                   k % self.model.epoch_length if self._ms is not None else None)
            hit = self.share.get(key, self.P)
            if hit is not None:
                self.P, self._K, self._Sinv, self._Cm, self._Wh, ms_state = hit
                if self._ms is not None:
                    self._ms_state = ms_state if ms_state is not None else self._ms.advance(
                        self._ms_state, k, prev_mode, self.A, self._Cm, self._K, self._Wh, self._retained)
                self._mode, self._prev = mode, prev_mode
                self._k = k + 1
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
        if self._whiten:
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
        if self._ms is not None:
            assert self._Wh is not None  # the matched test whitens
            self._ms_state = self._ms.advance(self._ms_state, k, prev_mode, self.A, C, K, self._Wh, self._retained)
        self._k = k + 1                     # only once the step's covariances exist (a failure counts nothing)
        if self.share is not None:
            # The matched state depends on this bank's own history too (a restart), so it is shared
            # only between banks that reached this posterior together (same base object).
            self.share.put(key, self._P_before, (self.P, K, Sinv, C, self._Wh if self._whiten else None,
                                                 self._ms_state))

    def undo_covariance(self) -> None:
        """Revert the last :meth:`advance_covariance` (before any :meth:`update_means` of that step)."""
        self.P = self._P_before
        self._k = self._k_before
        self._ms_state = self._ms_state_before

    def skip_step(self, mode: int, prev_mode: int | None, u_prev: np.ndarray | None = None,
                  k: int | None = None) -> None:
        """A step without a complete set of readings: every candidate filter predicts only (an exact
        Kalman filter with no measurement at that step) and the windows are left unchanged. The
        matched test restarts its sums at the next step (its hypothesis then starts there)."""
        self._k = (self._k if k is None else int(k)) + 1
        if self._ms is not None:
            self._ms_state, self._ms_v = None, None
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
        if self._eps is not None and self._glr_len is not None:
            self._eps[:] = 0.0
            self._glr_len[:] = -1
        self._glr_count = self._glr_pos = 0
        self._ms_state = self._ms_v = None
        self.identified[:] = False
        self.holdoff = holdoff

    def evidence(self, accepted: np.ndarray, stream: int = 0, limit: int = 8) -> dict[str, Any]:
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
        eps = self._Wh @ r if self._whiten and self._Wh is not None else None
        if self.config.glr_window:
            assert eps is not None  # the GLR whitens
            accepted &= self._glr(eps)
        if self._ms is not None:
            assert eps is not None  # the matched test whitens
            accepted &= self._matched(eps)
        return accepted

    def _matched(self, eps: np.ndarray) -> np.ndarray:
        """Matched-subspace GLR (see the module docstring): v += H_k^T eps_k per (candidate, guess,
        sensor basis), statistic v^T (G + delta I)^-1 v per (candidate, guess, sensor)."""
        st = self._ms_state
        if st is None:                          # no response model (not reached: advance makes one)
            self.last_matched = np.zeros((eps.shape[2], eps.shape[0]))
            return np.ones(self.last_matched.shape, dtype=bool)
        assert self._ms is not None  # a state comes from a plan
        stat, self._ms_v = self._ms.statistic(st, self._ms_v, eps)
        self.last_matched_stat = stat                                   # (N, l, m, B)
        ratio = stat / self._ms.gamma[None, None, :, None]
        worst = ratio.max(axis=(1, 2)).T                                # (B, N)
        self.last_matched = worst
        self.last_ratio = np.maximum(self.last_ratio, worst)
        result: np.ndarray = worst <= 1.0
        return result

    def _glr(self, eps: np.ndarray) -> np.ndarray:
        """Window-limited GLR for a bias of unknown direction theta in the whitened innovations
        ("A generalized change detection problem", Nikiforov 1995; Lai 2000, window-limited form).

        H1(j): eps_i = theta + noise for j <= i <= k. The MLE is theta_hat = mean of eps over j..k and
        g_j = ||sum_{i=j}^k eps_i||^2 / (k - j + 1), chi-square with dof_c under H0 for every j;
        statistic max_j g_j over the last ``glr_window`` start times against chi2.isf(alpha_glr / W, dof_c).
        """
        # Running sums: slot i holds sum_{i' >= j_i} eps_i' for the change time j_i it was opened at;
        # the slot of the oldest change time is reopened for the newest (k itself).
        S, n_terms, gamma = self._eps, self._glr_len, self._glr_gamma
        assert S is not None and n_terms is not None and gamma is not None  # made with glr_window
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
        self.last_ratio = np.maximum(self.last_ratio, stat / gamma[None, :])
        result: np.ndarray = stat <= gamma[None, :]
        return result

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
        return cast("np.ndarray", new)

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
        if c.matched:
            tests.append(f"matched-subspace GLR per guessed mode and retained sensor s since the epoch start "
                         f"below chi2.isf({c.alpha_matched:.3g}/(l m), r_s)")
        return (f"identification by exclusion: {self.n_candidates} candidate sets |K'| <= {c.q}; each accepted "
                f"while its retained filter's whitened innovations z pass: {'; '.join(tests)}; per-step "
                f"system-wide false-flag probability <= {c.alpha:.3g}")


class _MatchedPlan:
    """The data-independent part of the matched-subspace test: attack bases, every candidate filter's
    response to them since the epoch start, and the Gram matrices G (inverted here, off the
    critical path, as inverse Cholesky factors). Columns are ordered (guess g, sensor s, basis vector of T_s^o)."""

    def __init__(self, model: Model, config: ExclusionConfig, member: np.ndarray):
        m, l = model.m, model.n_modes
        subs = subspaces(model.A, model.C)
        self.r = np.array([subs[s].T_o.shape[1] for s in range(m)])
        self.off = np.r_[0, np.cumsum(self.r)]
        R = int(self.off[-1])
        self.T = np.hstack([subs[s].T_o for s in range(m)])              # (n, R)
        # colmask[s, j]: column j belongs to sensor s's basis
        self.colmask = np.zeros((m, R))
        for s in range(m):
            self.colmask[s, self.off[s]:self.off[s + 1]] = 1.0
        self.Am, self.Cm, self.l, self.m, self.R = model.A, model.C, l, m, R
        self.N = model.epoch_length
        # union bound over the l guesses and m sensors of a candidate
        self.gamma = np.array([chi2_threshold(config.alpha_matched / (l * m), int(r)) for r in self.r])
        self.retains = ~member                                           # (N, m)

    def advance(self, state: tuple[Any, ...] | None, k: int, prev_mode: int | None, A: np.ndarray, C: np.ndarray,
                K: np.ndarray, Wh: np.ndarray, retained: np.ndarray) -> tuple[Any, ...]:
        """State after step k: (epoch start, Xi (l, n, R), Gamma (N, n, l R), H (N, m, l R), Ginv per s)."""
        Nc, m, l, R = K.shape[0], self.m, self.l, self.R
        if k % self.N == 0 or state is None or prev_mode is None:
            start = k
            Xi = np.broadcast_to(self.T, (l,) + self.T.shape).copy()      # x*_start = T xi, per guess
            Gam_pred = np.zeros((Nc, self.T.shape[0], l * R))
            G = None
        else:
            start, Xi, Gam, _, G, _ = state
            # x*_{k} = A(g) x*_{k-1} for the guess g; the candidate filter predicts with the true mode
            Xi = self.Am @ Xi
            Gam_pred = A[prev_mode] @ Gam
        # attack readings: row s carries C^s(g) x* through sensor s's own basis columns only
        M = (self.Cm @ Xi) * self.colmask[None]                           # (l, m, R)
        M = M.transpose(1, 0, 2).reshape(m, l * R)
        # innovation response rho = M - C Gamma^- on the retained rows; Gamma = Gamma^- + K rho
        rho = (M[None] - C @ Gam_pred) * retained[:, :, None]
        Gam = Gam_pred + K @ rho
        H = Wh @ rho                                                       # whitened (N, m, l R)
        Hg = np.ascontiguousarray(H.reshape(Nc, m, l, R).transpose(0, 2, 3, 1))   # (N, l, R, m)
        blocks = []
        for s in range(m):
            Hs = Hg[:, :, self.off[s]:self.off[s + 1], :]                 # (N, l, r_s, m)
            # G_s += H_s^T H_s for each (candidate, guess)
            inc = Hs @ Hs.transpose(0, 1, 3, 2)
            blocks.append(inc if G is None else G[s] + inc)
        Ginv = []
        for s in range(m):
            Gs = blocks[s]
            r = Gs.shape[-1]
            # G + delta I = L L^T; statistic ||L^-1 v||^2 = v^T (G + delta I)^-1 v <= v^T G^+ v (so the
            # chi2(r_s) threshold stays valid), a sum of squares (no cancellation for small delta)
            delta = 1e-10 * np.trace(Gs, axis1=-2, axis2=-1)[..., None, None] / r + 1e-30
            Ginv.append(np.linalg.inv(np.linalg.cholesky(Gs + delta * np.eye(r))))
        return (start, Xi, Gam, H, blocks, Ginv)

    def statistic(self, state: tuple[Any, ...], v: tuple[Any, ...] | None, eps: np.ndarray) -> tuple[np.ndarray, tuple[Any, ...]]:
        """Add this step's H^T eps to the sums v = (epoch start, (N, l R, B)) of the same start (else
        start afresh) and return the statistics (N, l, m, B) and the new sums."""
        start, _, _, H, _, Ginv = state
        inc = H.transpose(0, 2, 1) @ eps                                  # (N, l R, B)
        sums: np.ndarray = inc if v is None or v[0] != start else v[1] + inc
        Nc, B = sums.shape[0], sums.shape[2]
        vg = sums.reshape(Nc, self.l, self.R, B)
        stat = np.empty((Nc, self.l, self.m, B))
        for s in range(self.m):
            vs = vg[:, :, self.off[s]:self.off[s + 1], :]                 # (N, l, r_s, B)
            stat[:, :, s, :] = ((Ginv[s] @ vs) ** 2).sum(axis=2)
        return stat, (start, sums)
