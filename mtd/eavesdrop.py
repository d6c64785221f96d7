"""What a keyless observer of the wire can infer about the secret mode: the eavesdropper's analysis.

Pure (no sockets): :func:`observe` turns one overheard payload into an :class:`Observation` using only
what anyone on ``mtd/<deployment>/**`` has, the key expression, the arrival time, the size and every
field that decodes without a key. The inferences, each scored per step against the plant's ground
truth and chance (1/l) by :func:`score`:

- :func:`plaintext_modes` ("Attacker Information": the control inputs must be secret): wherever a
  fused estimate ``x`` and the input ``u`` computed from it are readable, the mode of the step is the
  ``j`` that best explains ``u = -L(j) x`` with the public per-mode feedback gains. On the wire before
  sealing this recovered 964 of 964 steps. Only plaintext bodies feed it; sealed ones give it nothing.
- :func:`metadata_features` and :func:`supervised_loglik`: traffic analysis. Per step, the body
  sizes, counts and arrival delays (after the step's first message) of every stream; a Gaussian
  naive-Bayes classifier per mode is *trained with the true modes* (a generous attacker: a real one
  has no labels), cross-validated over interleaved groups of epochs so that every step is scored by
  a classifier that never saw it. Scored twice: per step from that step's traffic alone
  (:func:`per_step_modes`), and per epoch from all its steps together (:func:`per_epoch_modes`, the
  epoch boundaries being public). If sizes or timing depended on the mode, this would find it.
- with a leaked key that opens ``switch`` (the oracle case), the modes themselves; the service does
  this, the score is the same function.

A decoded inference (plaintext, leaked key) is chance within ``1/l + 3 standard errors``; the traffic
classifier's verdict is :func:`permutation_pvalue` (``p > ALPHA``), since its steps are not independent. What is not tried here: side channels of
the hosts (CPU, cache, power), the Zenoh routers' own timestamps beyond arrival order, unsupervised
clustering (dominated by the labelled classifier on the same features), and anything that needs a
key.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

# The traffic verdict: a keyless classifier is at chance unless fewer than ALPHA of the epoch shuffles
# score as well as the real schedule (about the tail of a 3-sigma bound, and a test that can fail:
# 1 / (PERMUTATIONS + 1) < ALPHA).
ALPHA = 0.002
PERMUTATIONS = 999

__all__ = ["ALPHA", "PERMUTATIONS", "Observation", "observe", "stream_kind", "plaintext_modes", "metadata_features",
           "supervised_loglik", "per_step_modes", "per_epoch_modes", "permutation_pvalue", "score", "KINDS"]

#: Stream kinds in feature order (the key expressions of DESIGN section 4).
KINDS = ("input", "reading", "tampered", "estimate", "control", "fused", "event", "switch", "other")


@dataclass(frozen=True)
class Observation:
    """One overheard message: what is visible without a key (``body`` only when not sealed)."""

    t: float
    kind: str
    key: str
    type: str
    source: str
    seq: int
    step: int
    epoch: int
    size: int
    body_size: int
    body: Mapping[str, Any] | None


def stream_kind(key: str) -> str:
    """``"estimate"`` for a sensor host's ``.../sensor/c1/estimates`` and so on; ``"other"`` for anything
    unknown (the per-sensor ``sensor/<name>/estimate`` of earlier releases included, which no one sends)."""
    parts = key.split("/")
    tail = parts[2:] if len(parts) > 2 and parts[0] == "mtd" else parts
    path = "/".join(tail)
    if path.startswith("plant/reading/"):
        return "reading"
    if path.startswith("tampered/"):
        return "tampered"
    if path.startswith("sensor/") and path.endswith("/estimates") and path.count("/") == 2:
        return "estimate"
    return {"plant/input": "input", "fusion/control": "control", "fusion/estimate": "fused",
            "fusion/event": "event", "sched/switch": "switch"}.get(path, "other")


def _plain(value: Any) -> Any:
    """A decoded body with array maps turned into arrays (no checks: this is an attacker's parser)."""
    if isinstance(value, dict):
        if value.get("__nd__") == 1:
            try:
                return np.frombuffer(value["data"], dtype=value["dtype"]).reshape(value["shape"])
            except (KeyError, TypeError, ValueError):
                return None
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def observe(payload: bytes, key: str, t: float) -> Observation | None:
    """What a keyless observer learns from one payload; None if it is not an envelope at all."""
    try:
        doc = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # noqa: BLE001 - garbage (the noise attacker's, say) teaches nothing
        return None
    if not isinstance(doc, dict):
        return None
    head = [doc.get(f) for f in ("t", "src", "seq", "k", "e")]
    if not (isinstance(head[0], str) and isinstance(head[1], str)
            and all(isinstance(v, int) and not isinstance(v, bool) for v in head[2:])):
        return None
    b = doc.get("b")
    sealed = isinstance(b, dict) and set(b) == {"c"} and isinstance(b["c"], bytes)
    body = None if sealed or not isinstance(b, dict) else _plain(b)
    # The body's own size (the ciphertext when sealed): the header's ints grow with the step number,
    # which is public, so the body is where a mode-dependent size would show.
    body_size = len(b["c"]) if sealed and b is not None else len(msgpack.packb(b, use_bin_type=True))
    t_, src, seq, k, e = head
    assert isinstance(t_, str) and isinstance(src, str) and isinstance(seq, int) and isinstance(k, int) \
        and isinstance(e, int)  # checked above
    return Observation(t, stream_kind(key), key, t_, src, seq, k, e, len(payload), body_size, body)


# --------------------------------------------------------------------------- inference from plaintext


def plaintext_modes(obs: Iterable[Observation], L: np.ndarray) -> dict[int, int]:
    """Step -> the mode j minimising ||u_k + L(j) x_k||, wherever x_k and u_k of one step are readable.

    ``x`` comes from a plaintext fused estimate of step k; ``u`` from the same message (the old wire
    format carried both) or from a plaintext control message of step k. ``L`` is (l, p, n).
    """
    xs: dict[int, np.ndarray] = {}
    us: dict[int, np.ndarray] = {}
    for o in obs:
        if o.body is None:
            continue
        if o.kind == "fused" and isinstance(o.body.get("x"), np.ndarray):
            xs[o.step] = o.body["x"]
        if o.kind in ("fused", "control") and o.body.get("has_u") and isinstance(o.body.get("u"), np.ndarray):
            us[o.step] = o.body["u"]
    out = {}
    for k in sorted(set(xs) & set(us)):
        x, u = xs[k], us[k]
        if x.shape != (L.shape[2],) or u.shape != (L.shape[1],):
            continue
        # u_k = -L(j) x_k for the true mode j: the residual vanishes there (up to rounding).
        residual = np.linalg.norm(u[None, :] + L @ x, axis=1)
        out[k] = int(np.argmin(residual))
    return out


# --------------------------------------------------------------------------- traffic analysis


def metadata_features(obs: Sequence[Observation]) -> tuple[np.ndarray, np.ndarray]:
    """Per step: for every stream kind, mean body size, count, mean and max arrival delay after the
    step's first overheard message. Returns ``(steps, X)`` with X of shape (len(steps), 4 * len(KINDS))."""
    by_step: dict[int, list[Observation]] = defaultdict(list)
    for o in obs:
        if o.kind != "switch":  # commands are keyed by epoch and published ahead: not a step's traffic
            by_step[o.step].append(o)
    steps = np.array(sorted(by_step), dtype=int)
    X = np.zeros((len(steps), 4 * len(KINDS)))
    for row, k in enumerate(steps):
        msgs = by_step[int(k)]
        t0 = min(o.t for o in msgs)
        for c, kind in enumerate(KINDS):
            mine = [o for o in msgs if o.kind == kind]
            if mine:
                delays = [o.t - t0 for o in mine]
                X[row, 4 * c:4 * c + 4] = (np.mean([o.body_size for o in mine]), len(mine), np.mean(delays), max(delays))
    return steps, X


def _naive_bayes(Xt: np.ndarray, yt: np.ndarray, Xs: np.ndarray, n_modes: int) -> np.ndarray:
    """Per-row, per-mode log-likelihood of ``Xs`` under Gaussian naive Bayes fitted to ``(Xt, yt)``."""
    keep = Xt.std(axis=0) > 0  # constant features carry no information
    loglik = np.full((len(Xs), n_modes), -1e300)
    if not keep.any():
        return np.zeros((len(Xs), n_modes))  # nothing varies: every mode equally likely
    Xt, Xs = Xt[:, keep], Xs[:, keep]
    floor = 1e-3 * Xt.var(axis=0) + 1e-18
    for j in range(n_modes):
        rows = Xt[yt == j]
        if len(rows) == 0:
            continue
        mu, var = rows.mean(axis=0), rows.var(axis=0) + floor
        # log N(x; mu, var) per feature, summed (naive Bayes), plus the class's log frequency.
        loglik[:, j] = (-0.5 * (((Xs - mu) ** 2) / var + np.log(2 * np.pi * var)).sum(axis=1)
                        + math.log(len(rows) / len(Xt)))
    return loglik


def supervised_loglik(steps: np.ndarray, X: np.ndarray, truth: Mapping[int, int], n_modes: int,
                      epoch_length: int, *, folds: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Cross-validated naive-Bayes log-likelihoods of every mode at every step with a known mode.

    The epochs are split into ``folds`` interleaved groups; the steps of each group are scored by a
    classifier trained on the other groups *with their true modes*, so no step is scored by a
    classifier that saw it. Returns ``(steps, loglik)`` with loglik of shape (len(steps), l).
    """
    known = np.array([int(k) in truth for k in steps], dtype=bool)
    steps, X = steps[known], X[known]
    loglik = np.zeros((len(steps), n_modes))
    if len(steps) < 2 * folds:
        return steps[:0], loglik[:0]
    y = np.array([truth[int(k)] for k in steps])
    group = (steps // epoch_length) % folds
    scored = np.zeros(len(steps), dtype=bool)
    for f in range(folds):
        test = group == f
        if not test.any() or test.all():
            continue
        loglik[test] = _naive_bayes(X[~test], y[~test], X[test], n_modes)
        scored |= test
    return steps[scored], loglik[scored]


def per_step_modes(steps: np.ndarray, loglik: np.ndarray) -> dict[int, int]:
    """Step -> the most likely mode from that step's traffic alone (predictions nearly independent, so
    the per-step standard error of :func:`score` applies)."""
    return {int(k): int(np.argmax(row)) for k, row in zip(steps, loglik, strict=True)}


def per_epoch_modes(steps: np.ndarray, loglik: np.ndarray, epoch_length: int) -> dict[int, int]:
    """Epoch -> the most likely mode from all of its steps' traffic (the stronger attacker: the epoch
    boundaries are public and the mode is constant over an epoch; score it per epoch)."""
    sums: dict[int, np.ndarray] = {}
    for k, row in zip(steps, loglik, strict=True):
        e = int(k) // epoch_length
        sums[e] = sums.get(e, 0.0) + row
    return {e: int(np.argmax(v)) for e, v in sums.items()}


def permutation_pvalue(steps: np.ndarray, X: np.ndarray, truth: Mapping[int, int], n_modes: int,
                       epoch_length: int, *, folds: int = 5, n_perm: int = PERMUTATIONS,
                       seed: int = 0) -> dict[str, Any]:
    """How often the traffic classifier does as well on epochs whose modes were shuffled among them.

    The standard error of :func:`score` assumes independent steps; traffic features that drift over a
    run (machine load, growing buffers) make the steps of one epoch alike whatever its mode, so a
    per-step score can pass its 3-sigma bound by chance far more often than 0.1 %. Shuffling the
    modes among whole epochs keeps every such correlation and destroys only the link to the mode:
    the p-value is the share of ``n_perm`` shuffles (plus the observed one) scoring at least as well,
    per step and per epoch. The traffic verdict is ``p > ALPHA``; with ``PERMUTATIONS`` shuffles the
    smallest p is ``1 / (PERMUTATIONS + 1)``, below ``ALPHA``, so a leak can fail it.
    """
    epochs = sorted({int(k) // epoch_length for k in truth})
    epoch_mode = {e: truth[next(k for k in truth if k // epoch_length == e)] for e in epochs}
    accuracy = _ShuffleScorer(steps, X, set(truth), n_modes, epoch_length, folds).accuracies
    observed = accuracy(epoch_mode)
    rng = np.random.default_rng(seed)
    labels = np.array([epoch_mode[e] for e in epochs])
    at_least = np.zeros(2)
    for _ in range(n_perm):
        perm = dict(zip(epochs, (int(v) for v in rng.permutation(labels)), strict=True))
        at_least += np.array(accuracy(perm)) >= np.array(observed)
    p = (1 + at_least) / (1 + n_perm)
    return {"permutations": n_perm, "alpha": ALPHA, "accuracy_step": observed[0], "accuracy_epoch": observed[1],
            "p_step": float(p[0]), "p_epoch": float(p[1])}


class _ShuffleScorer:
    """The scores of :func:`supervised_loglik` + :func:`per_step_modes` / :func:`per_epoch_modes` for
    many labellings that are constant over epochs, without refitting from the rows each time.

    A fold's training rows, feature mask and variance floor do not depend on the labels, and a class's
    mean and variance are sums of per-epoch sums, so each labelling costs l small reductions per fold
    (about 30x faster than refitting; equal to it, tests/unit/test_eavesdrop.py).
    """

    def __init__(self, steps: np.ndarray, X: np.ndarray, known: set[int], n_modes: int, epoch_length: int,
                 folds: int) -> None:
        rows = np.array([int(k) in known for k in steps], dtype=bool)
        steps, X = steps[rows], X[rows]
        self.n_modes = n_modes
        # Epochs as indices 0..E-1 (a labelling is then one array of E modes).
        self.epochs, self.row_epoch = np.unique(steps // epoch_length, return_inverse=True)
        self.folds: list[tuple[Any, ...]] = []
        if len(steps) < 2 * folds:
            return
        group = self.epochs[self.row_epoch] % folds
        for f in range(folds):
            test = group == f
            if not test.any() or test.all():
                continue
            Xt = X[~test]
            keep = Xt.std(axis=0) > 0
            if not keep.any():
                self.folds.append((test, None))
                continue
            centre = Xt[:, keep].mean(axis=0)  # centred sums: no cancellation in E[x^2] - E[x]^2
            Xt, Xs = Xt[:, keep] - centre, X[test][:, keep] - centre
            floor = 1e-3 * Xt.var(axis=0) + 1e-18
            train_epochs, inverse = np.unique(self.row_epoch[~test], return_inverse=True)
            count = np.bincount(inverse, minlength=len(train_epochs)).astype(float)
            s1 = np.zeros((len(train_epochs), Xt.shape[1]))
            s2 = np.zeros_like(s1)
            np.add.at(s1, inverse, Xt)
            np.add.at(s2, inverse, Xt ** 2)
            self.folds.append((test, (train_epochs, count, s1, s2, Xs, floor, float(len(Xt)))))

    def loglik(self, mapping: Mapping[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row mask of the scored rows, their log-likelihoods, the modes per epoch index) for the
        epoch -> mode ``mapping``."""
        n, modes = len(self.row_epoch), np.array([mapping[int(e)] for e in self.epochs])
        out, scored = np.zeros((n, self.n_modes)), np.zeros(n, dtype=bool)
        for test, fit in self.folds:
            scored |= test
            if fit is None:
                continue  # nothing varies: every mode equally likely (zeros)
            train_epochs, count, s1, s2, Xs, floor, n_train = fit
            labels = modes[train_epochs]
            ll = np.full((len(Xs), self.n_modes), -1e300)
            for j in range(self.n_modes):
                sel = labels == j
                c = count[sel].sum()
                if c == 0:
                    continue
                mu = s1[sel].sum(axis=0) / c
                var = np.maximum(s2[sel].sum(axis=0) / c - mu ** 2, 0.0) + floor
                ll[:, j] = (-0.5 * (((Xs - mu) ** 2) / var + np.log(2 * np.pi * var)).sum(axis=1)
                            + math.log(c / n_train))
            out[test] = ll
        return scored, out[scored], modes

    def accuracies(self, mapping: Mapping[int, int]) -> tuple[float, float]:
        """(per-step accuracy, per-epoch accuracy) of the classifier trained on ``mapping``."""
        scored, ll, modes = self.loglik(mapping)
        if not scored.any():
            return 0.0, 0.0
        epochs = self.row_epoch[scored]
        st = float(np.mean(ll.argmax(axis=1) == modes[epochs]))
        ep_index, inverse = np.unique(epochs, return_inverse=True)
        sums = np.zeros((len(ep_index), self.n_modes))
        np.add.at(sums, inverse, ll)
        ep = float(np.mean(sums.argmax(axis=1) == modes[ep_index]))
        return st, ep


def score(predicted: Mapping[int, int], truth: Mapping[int, int], n_modes: int) -> dict[str, Any]:
    """Per-step accuracy of ``predicted`` against ``truth``, with chance 1/l and its 3-sigma bound.

    ``standard_error`` is that of an accuracy at chance over the scored steps, ``sqrt(p (1 - p) / n)``
    with ``p = 1/l``; ``at_chance`` is ``accuracy <= 1/l + 3 standard errors``.
    """
    scored = [k for k in predicted if k in truth]
    n = len(scored)
    chance = 1.0 / n_modes
    if not n:
        return {"steps": 0, "accuracy": None, "chance": chance, "standard_error": None, "bound": None,
                "at_chance": None}
    se = math.sqrt(chance * (1 - chance) / n)
    acc = sum(predicted[k] == truth[k] for k in scored) / n
    return {"steps": n, "accuracy": acc, "chance": chance, "standard_error": se, "bound": chance + 3 * se,
            "at_chance": acc <= chance + 3 * se}
