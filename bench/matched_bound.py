"""What a matched-subspace test can give at best on the identification window (issue 10).

``python -m bench.matched_bound --runs 0 14``: the guessing attacker on sensors 5-9 (paper model,
kappa 2, feedback on, the paper's detector in the loop, the run seeds of ``mtd experiment identify``),
horizon 60. For each run it records, per candidate explanation and step, the acceptance of

* ``win``: the windowed chi-square (alpha / 3), ``glr``: the window-limited GLR (alpha / 3);
* ``U``: an *oracle-structured* matched test (alpha / 3) that is told the attacked set K and the
  attacker's guess of each epoch: per candidate c, the GLR for x* in the span of c's whitened
  innovation response to C^{K cap R_c}(g_e) A(g_e)^t x*, from the epoch start, plus (after the first
  epoch) the filter's deviation at the epoch start as a nuisance. No test can know K or g_e: this is
  an upper bound on what matching the subspace buys;
* ``S``: the practical family, one hypothesis per (guess g, retained sensor s): sensor s alone
  carries C^s(g) A(g)^t T_s^o xi, threshold chi2.isf(alpha / 3 / (l m), rank) (the union over l
  guesses and m sensors), with the same nuisance. Computed for s in K only: for an honest s the
  hypothesis holds under H0 and only adds false rejections (<= its alpha share), so identification
  times are the same up to those.

Responses are computed by running a second bank on basis signals with a zero prior (the filters are
linear), the statistic by eigendecomposition of the Gram matrix (numerical rank, threshold at that
rank). Identification applies the exclusion rule to the AND of the chosen tests. Slow (minutes per
run): a measuring tool, not a service path. Results go to ``--out`` (one npz per run) and the table
to stdout.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import glob
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from mtd.exclusion import ExclusionBank, ExclusionConfig
from mtd.experiment_identify import run_modes
from mtd.model import paper_model
from mtd.observability import subspaces
from mtd.sim import AttackSpec, Simulation

K = [5, 6, 7, 8, 9]
COMBOS = {"base (windows + GLR)": ["win", "glr"], "+ U (oracle-structured)": ["win", "glr", "U"],
          "+ S (per guess and sensor)": ["win", "glr", "S"], "windows + S (no GLR)": ["win", "S"]}


class _Cap(ExclusionBank):
    """Keeps the whitened innovations of the last step."""

    def _glr(self, eps):
        self.eps = eps.copy()
        return super()._glr(eps)


def one_run(model, run: int, kappa: float, T: int, alpha: float, start: int, out: Path) -> None:
    n, m, l, Np = model.n, model.m, model.n_modes, model.epoch_length
    subs = subspaces(model.A, model.C)
    E = (T + Np - 1) // Np
    modes, ps = run_modes(model, 0, run, T)
    sim = Simulation(model, modes, seed=ps, attack=AttackSpec("guess", tuple(K), kappa, start), feedback=True)
    for k in range(T):
        sim.step(k)
    rec, guesses = sim.rec, sim.attacker.policy.guesses
    win = ExclusionBank(model, ExclusionConfig(alpha=alpha / 3, glr_window=0), batch=1)
    glr = _Cap(model, ExclusionConfig(alpha=alpha / 3, windows=()), batch=1)
    spec, fam = [], {}

    def add(name, e, rows, g, basis):
        fam[(name, e)] = list(range(len(spec), len(spec) + basis.shape[1]))
        for b in range(basis.shape[1]):
            spec.append((e, rows, g, basis[:, b]))

    for e in range(E):
        add("U", e, K, guesses.get(e, guesses[max(guesses)]), np.eye(n))
        for g in range(l):
            for s in K:
                add(("S", g, s), e, [s], g, subs[s].T_o)
        add("nu", e, None, None, np.eye(n))
    NB = len(spec)
    Yb = np.zeros((T, NB, m))
    for c_, (e, rows, g, xs) in enumerate(spec):
        if rows is None:
            continue
        mask = np.zeros(m)
        mask[rows] = 1
        for i in range(e * Np, min((e + 1) * Np, T)):
            Yb[i, c_] = (model.C[g] @ xs) * mask
            xs = model.A[g] @ xs
    bb = _Cap(model, ExclusionConfig(windows=(1,), glr_window=1), batch=NB)
    aw, ag, z, H = [], [], [], []
    for k in range(T):
        mode, prev = int(modes[k]), (int(modes[k - 1]) if k else None)
        u = rec.u[k - 1][None] if k else None
        for b_ in (win, glr):
            b_.advance_covariance(mode, prev)
        aw.append(win.update_means(rec.y[k][None], u)[0])
        ag.append(glr.update_means(rec.y[k][None], u)[0])
        z.append(glr.eps[:, :, 0])
        bb.advance_covariance(mode, prev)
        if k % Np == 0 and k > 0:
            for j, c_ in enumerate(fam[("nu", k // Np)]):
                bb.x[:, :, c_] = bb._Pi[:, :, j]
        bb.update_means(Yb[k], None, np.zeros(NB))
        H.append(bb.eps.astype(np.float32))
    Nc = bb.n_candidates

    def mstat(name, a):
        acc = np.ones((T, Nc), bool)
        for k in range(T):
            e = k // Np
            if k == e * Np:
                cs = fam[(name, e)] + (fam[("nu", e)] if e > 0 else [])
                G = np.zeros((Nc, len(cs), len(cs)))
                s = np.zeros((Nc, len(cs)))
            Hk = H[k][:, :, cs].astype(float)
            G += np.einsum("cmd,cme->cde", Hk, Hk)
            s += np.einsum("cmd,cm->cd", Hk, z[k])
            w, V = np.linalg.eigh(G)
            keep = w > 1e-9 * np.maximum(w[:, -1:], 1e-300)
            proj = np.einsum("cdk,cd->ck", V, s)
            st = np.where(keep, proj ** 2 / np.where(keep, w, 1), 0).sum(1)
            acc[k] = st <= chi2.isf(a, np.maximum(keep.sum(1), 1))
        return acc

    aU = mstat("U", alpha / 3)
    aS = np.ones((T, Nc), bool)
    for g in range(l):
        for s in K:
            aS &= mstat(("S", g, s), alpha / 3 / l / m)
    np.savez(out / f"run_{run}.npz", win=np.array(aw), glr=np.array(ag), U=aU, S=aS, member=bb.member,
             start=start)


def rule(member: np.ndarray, acc_seq: np.ndarray) -> np.ndarray:
    """The exclusion rule over a run: step at which each sensor is identified (-1: never)."""
    m = member.shape[1]
    ident, t = np.zeros(m, bool), np.full(m, -1)
    for k, acc in enumerate(acc_seq):
        A = acc & np.all(member | ~ident[None], axis=1)
        if A.any():
            new = np.all(np.where(A[:, None], member, True), axis=0) & ~ident
            t[new] = k
            ident |= new
    return t


def table(pattern: str) -> None:
    files = sorted(glob.glob(pattern), key=lambda f: int(Path(f).stem.split("_")[-1]))
    res = {c: [] for c in COMBOS}
    honest = 0
    last = Counter()
    for f in files:
        d = np.load(f)
        T, start = d["win"].shape[0], int(d["start"])
        for c, parts in COMBOS.items():
            acc = np.ones_like(d["win"])
            for p in parts:
                acc &= d[p]
            t = rule(d["member"], acc)
            res[c].append(int(t[K].max()) - start if np.all(t[K] >= 0) else None)
            honest += sum(1 for s in range(10) if s not in K and t[s] >= 0)
        # the last competitor standing under the base tests
        member, acc = d["member"], d["win"] & d["glr"]
        ident, blockers = np.zeros(10, bool), None
        for a in acc:
            A = a & np.all(member | ~ident[None], axis=1)
            if A.any():
                inter = np.all(np.where(A[:, None], member, True), axis=0)
                rem = [s for s in K if not (ident | inter)[s]]
                if rem:
                    blockers = tuple(tuple(int(x) for x in np.flatnonzero(member[c]))
                                     for c in np.flatnonzero(A & ~np.all(member[:, rem], axis=1)))
                ident |= inter
            if ident[K].all():
                break
        last[blockers] += 1
    print(f"runs {[int(Path(f).stem.split('_')[-1]) for f in files]}; identification (steps from the attack "
          "start; None = not within the horizon)")
    for c, v in res.items():
        x = np.array([T + 1000 if e is None else e for e in v])
        print(f"  {c:28s} median {np.median(x):5.1f}  p90 {np.percentile(x, 90):5.1f}  {v}")
    print(f"honest sensors identified (all variants, all runs): {honest}")
    print("last competitor(s) rejected under the base tests:", last.most_common(5))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, nargs=2, default=(0, 4), metavar=("FIRST", "END"),
                    help="run indices FIRST..END-1 (the seeds of mtd experiment identify)")
    ap.add_argument("--kappa", type=float, default=2.0)
    ap.add_argument("--horizon", type=int, default=60)
    ap.add_argument("--start", type=int, default=0, help="attack start step")
    ap.add_argument("--alpha", type=float, default=1e-6)
    ap.add_argument("--model-seed", type=int, default=0)
    ap.add_argument("--out", default="runs/matched_bound")
    ap.add_argument("--table-only", action="store_true", help="only print the table of the npz files in --out")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if not a.table_only:
        model = paper_model(a.model_seed)
        for run in range(*a.runs):
            one_run(model, run, a.kappa, a.horizon, a.alpha, a.start, out)
            print(f"run {run} done", flush=True)
    table(str(out / "run_*.npz"))


if __name__ == "__main__":
    main()
