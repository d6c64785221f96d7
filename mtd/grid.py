"""Power-grid models: a pandapower IEEE case -> a DC state-estimation model with D-FACTS modes.

DC measurement model (bus voltage angles theta as the state, the slack bus removed):

    flow of branch e = (f, t):   P_e = b_e (theta_f - theta_t),     b_e = 1 / (x_e tau_e)
    injection at bus i:          P_i = sum_e A[e, i] P_e           (A the branch-bus incidence, +1 at f, -1 at t)
    so  H = [diag(b) A; A^T diag(b) A]  with the slack column dropped.

Quasi-static state: theta_{k+1} = theta_k + w_k, w ~ N(0, sigma_drift^2 I); readings y_k = H(j) theta_k + v_k,
v ~ N(0, R), R diagonal from the stated meter accuracies. Mode j is a set of reactance perturbations on the
D-FACTS branches: x_e(j) = x_e (1 + eta[j, e]). The transformer taps tau_e enter b_e; phase shifts are zero in
the IEEE cases and would only add a known constant, so they are ignored.

Default D-FACTS placement (stated rule): the branches of a breadth-first spanning forest of the *lines*
(transformers excluded: D-FACTS are line devices) grown from the slack bus, in BFS order; ``count`` takes a
prefix of that order. A spanning tree is what the MTD literature asks of the D-FACTS set so that every bus
angle's column of H changes (Lakshminarayana and Yau); buses reached only through transformers are not covered.

Default modes: ``l`` sign patterns eta[j, e] = +-size, drawn from a seeded generator, all distinct, none the
nominal (eta = 0). Pure: :func:`load_case` is the only function that touches pandapower (imported lazily, its
warnings silenced); everything else works on a :class:`GridCase`.

Errors::

    ValueError
     └── ModelError
          └── GridError       unknown case or branch, non-positive reactance, unobservable mode
"""

from __future__ import annotations

import functools
import logging
import warnings
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .model import Model, ModelError

CASES = ("case14", "case30", "case57", "case118")
MEASUREMENTS = ("flows+injections", "flows", "injections")
GROUPS = ("bus", "none")
#: Relative singular-value tolerance below which H(j) is declared rank deficient (unobservable).
RANK_RTOL = 1e-9


class GridError(ModelError):
    """Bad grid input (case, branch, perturbation); the message names the item."""


@dataclass(frozen=True)
class Branch:
    name: str          # "line3" / "trafo2": pandapower table and row
    f: int             # from bus (0-based position in the case's bus list)
    t: int
    x: float           # series reactance in p.u. on the system base, tap included (x tau)


@dataclass(frozen=True)
class GridCase:
    name: str
    bus_names: tuple[str, ...]
    slack: int
    branches: tuple[Branch, ...]
    theta0: np.ndarray          # DC load-flow angles (rad), slack = 0

    @property
    def n_bus(self) -> int:
        return len(self.bus_names)

    @property
    def state_buses(self) -> np.ndarray:
        return np.array([i for i in range(self.n_bus) if i != self.slack])

    def __post_init__(self) -> None:
        for br in self.branches:
            if not br.x > 0.0 or not np.isfinite(br.x):
                raise GridError(f"branch {br.name} ({self.bus_names[br.f]}-{self.bus_names[br.t]}) of {self.name} "
                                f"has reactance {br.x:g} p.u.; the DC model needs a positive one")


@functools.lru_cache(maxsize=len(CASES))
def load_case(name: str) -> GridCase:
    """One of :data:`CASES` from pandapower's package data (no network); cached per process."""
    if name not in CASES:
        raise GridError(f"unknown case {name!r}; choose from {', '.join(CASES)}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        logging.getLogger("pandapower").setLevel(logging.ERROR)
        import pandapower as pp
        import pandapower.networks as pn
        from pandapower.converter.pypower.to_ppc import to_ppc

        net = getattr(pn, name)()
        ppc = to_ppc(net, init="flat", trafo_model="pi")
        pp.rundcpp(net)
    lookup = net._pd2ppc_lookups["bus"]
    if not np.array_equal(lookup[: len(net.bus)], np.arange(len(net.bus))):
        raise GridError(f"{name}: pandapower bus order differs from its internal order; not supported")
    br = ppc["branch"].real
    spans = net._pd2ppc_lookups["branch"]
    names: list[str] = []
    for table in ("line", "trafo"):
        if table in spans:
            start, stop = spans[table]
            names += [f"{table}{int(i)}" for i in getattr(net, table).index[: stop - start]]
    branches = []
    for row, nm in zip(br, names, strict=True):
        if row[10] < 0.5:          # BR_STATUS: out of service
            continue
        tap = row[8] if row[8] != 0 else 1.0
        branches.append(Branch(nm, int(row[0]), int(row[1]), float(row[3] * tap)))
    slack = int(net.ext_grid.bus.values[0])
    bus_names = tuple(str(b) for b in net.bus.name.values)
    theta = np.radians(net.res_bus.va_degree.values.astype(float))
    theta = theta - theta[slack]
    theta.setflags(write=False)
    return GridCase(name, bus_names, slack, tuple(branches), theta)


def incidence(case: GridCase) -> np.ndarray:
    """A (L, N): +1 at the from bus, -1 at the to bus of each branch."""
    A = np.zeros((len(case.branches), case.n_bus))
    for e, br in enumerate(case.branches):
        A[e, br.f] += 1.0
        A[e, br.t] -= 1.0
    return A


def dc_matrix(case: GridCase, x: np.ndarray | None = None,
              measurements: str = "flows+injections") -> np.ndarray:
    """H (m, n) of the DC model for reactances ``x`` (L,) (default: the case's), slack column removed."""
    if measurements not in MEASUREMENTS:
        raise GridError(f"unknown measurement set {measurements!r}; choose from {MEASUREMENTS}")
    A = incidence(case)
    xs = np.array([br.x for br in case.branches]) if x is None else np.asarray(x, float)
    # flows = diag(b) A theta ; injections = A^T diag(b) A theta
    F = (1.0 / xs)[:, None] * A
    blocks = {"flows": [F], "injections": [A.T @ F], "flows+injections": [F, A.T @ F]}[measurements]
    return np.vstack(blocks)[:, case.state_buses]


def measurement_layout(case: GridCase, measurements: str = "flows+injections") -> tuple[list[str], np.ndarray]:
    """Sensor names and the bus each sensor's meter sits at (flows: the from end; injections: the bus)."""
    names: list[str] = []
    at: list[int] = []
    if measurements in ("flows+injections", "flows"):
        for br in case.branches:
            names.append(f"P{case.bus_names[br.f]}-{case.bus_names[br.t]}:{br.name}")
            at.append(br.f)
    if measurements in ("flows+injections", "injections"):
        for i, b in enumerate(case.bus_names):
            names.append(f"P{b}")
            at.append(i)
    return names, np.array(at, dtype=int)


def branch_index(case: GridCase, item: str) -> int:
    """A branch by pandapower name (``line3``, ``trafo1``) or bus pair (``4-5``, bus names; first match)."""
    item = str(item).strip()
    for e, br in enumerate(case.branches):
        if br.name == item:
            return e
    if "-" in item:
        a, b = item.split("-", 1)
        for e, br in enumerate(case.branches):
            if {case.bus_names[br.f], case.bus_names[br.t]} == {a.strip(), b.strip()}:
                return e
    raise GridError(f"branch {item!r} is not in {case.name}: give a pandapower name (line0..line"
                    f"{sum(1 for b in case.branches if b.name.startswith('line')) - 1}, trafo..) or a bus pair "
                    f"such as {case.bus_names[case.branches[0].f]}-{case.bus_names[case.branches[0].t]}")


def default_dfacts(case: GridCase, count: int | None = None) -> list[int]:
    """BFS spanning forest of the lines from the slack bus (see the module docstring), first ``count``."""
    adj: dict[int, list[tuple[int, int]]] = {i: [] for i in range(case.n_bus)}
    for e, br in enumerate(case.branches):
        if br.name.startswith("line"):
            adj[br.f].append((br.t, e))
            adj[br.t].append((br.f, e))
    seen = {case.slack}
    order: list[int] = []
    roots = [case.slack] + [i for i in range(case.n_bus) if i != case.slack]
    for root in roots:
        if root in seen and root != case.slack:
            continue
        seen.add(root)
        queue = deque([root])
        while queue:
            u = queue.popleft()
            for v, e in sorted(adj[u]):
                if v not in seen:
                    seen.add(v)
                    order.append(e)
                    queue.append(v)
    if count is not None:
        if not 0 <= count <= len(order):
            raise GridError(f"D-FACTS count {count} out of range: the line spanning forest of {case.name} has "
                            f"{len(order)} lines")
        order = order[:count]
    return order


PATTERNS = ("random", "balanced")


def sign_patterns(k: int, l: int, size: float, rng: np.random.Generator, rule: str = "random") -> np.ndarray:
    """(l, k) perturbations eta = +-size, rows distinct (as far as 2^k allows).

    ``random``: each row an independent uniform sign pattern. ``balanced``: every column (D-FACTS line)
    has floor(l/2) or ceil(l/2) '+' modes, so that at a switch between two IID uniform modes each line's
    reactance changes with the largest probability two levels allow, 2 p (1 - p) = 1/2 (l even); among
    seeded draws of such tables the one with the largest smallest Hamming distance between modes is
    kept. Why it matters (docs/grid.md): an attacked bus whose explanation is ambiguous inside a mode is
    told apart only at a switch that changes the reactance of a D-FACTS line at that bus.
    """
    if l < 1:
        raise GridError(f"number of modes must be >= 1, found {l}")
    if rule not in PATTERNS:
        raise GridError(f"unknown pattern rule {rule!r}; choose from {PATTERNS}")
    if k == 0 or size == 0.0:
        return np.zeros((l, k))
    if rule == "balanced":
        if l == 1 or 2 ** k < l:
            raise GridError(f"{l} balanced distinct sign patterns do not exist on {k} D-FACTS lines")
        best, best_d = None, -1
        half = np.array([1.0] * (l // 2) + [-1.0] * (l - l // 2))
        for _ in range(200):
            # each column: a random arrangement of l // 2 '+' (the odd mode out drawn at random)
            cols = [rng.permutation(half if rng.random() < 0.5 or l % 2 == 0 else -half) for _ in range(k)]
            T = np.array(cols).T
            if len({tuple(r) for r in T}) < l:
                continue
            d = min(int(np.sum(T[i] != T[j])) for i in range(l) for j in range(i + 1, l))
            if d > best_d:
                best, best_d = T, d
        if best is None:
            raise GridError(f"no {l} distinct balanced sign patterns found on {k} D-FACTS lines")
        return size * best
    rows: list[np.ndarray] = []
    for _ in range(1000 * l):
        s = rng.choice([-1.0, 1.0], k)
        if not any(np.array_equal(s, r) for r in rows):
            rows.append(s)
        if len(rows) == l:
            break
    if len(rows) < l:
        raise GridError(f"{l} distinct sign patterns do not exist on {k} D-FACTS lines")
    return size * np.array(rows)


@dataclass(frozen=True)
class GridSpec:
    """What a grid model is built from (recorded in the model file's metadata)."""

    measurements: str = "flows+injections"
    group: str = "bus"
    sigma_flow: float = 0.01          # p.u. (1 MW on the 100 MVA base)
    sigma_injection: float = 0.01     # p.u.
    sigma_drift: float = 1e-3         # rad per step (random walk of the angles)
    sigma_prior: float = 0.1          # rad (P0 = sigma_prior^2 I around the DC load flow)
    epoch_length: int | None = None   # default 2n


def grid_model(case: GridCase, dfacts: Sequence[int], perturbations: np.ndarray,
               spec: GridSpec = GridSpec(), rule: str = "user") -> tuple[Model, dict[str, Any]]:
    """The model (l = len(perturbations) modes) and its metadata.

    Parameters
    ----------
    dfacts : sequence of branch indices (into ``case.branches``)
    perturbations : (l, k) array_like
        Relative reactance change of each D-FACTS branch in each mode: x_e(j) = x_e (1 + eta[j, e]).
    """
    if spec.group not in GROUPS:
        raise GridError(f"unknown grouping {spec.group!r}; choose from {GROUPS}")
    for nm in ("sigma_flow", "sigma_injection", "sigma_prior"):
        if not getattr(spec, nm) > 0:
            raise GridError(f"{nm} must be positive, found {getattr(spec, nm)}")
    if not spec.sigma_drift >= 0:
        raise GridError(f"sigma_drift must be >= 0, found {spec.sigma_drift}")
    dfacts = [int(e) for e in dfacts]
    if len(set(dfacts)) != len(dfacts):
        raise GridError(f"D-FACTS branches listed twice: {[case.branches[e].name for e in dfacts]}")
    for e in dfacts:
        if not 0 <= e < len(case.branches):
            raise GridError(f"D-FACTS branch index {e} is not in {case.name} (0..{len(case.branches) - 1})")
    eta = np.asarray(perturbations, dtype=float)
    if eta.ndim != 2 or eta.shape[1] != len(dfacts) or eta.shape[0] < 1:
        raise GridError(f"perturbations must have shape (l, {len(dfacts)}) with l >= 1, found {eta.shape}")
    if not np.all(np.isfinite(eta)):
        raise GridError("perturbations have non-finite entries")
    x_nom = np.array([br.x for br in case.branches])
    n = case.n_bus - 1
    H_nom = dc_matrix(case, x_nom, spec.measurements)
    C = []
    for j, row in enumerate(eta):
        x = x_nom.copy()
        for e, r in zip(dfacts, row, strict=True):
            x[e] = x_nom[e] * (1.0 + r)
            if not x[e] > 0.0:
                br = case.branches[e]
                raise GridError(f"mode {j}: perturbation {r:+g} of branch {br.name} "
                                f"({case.bus_names[br.f]}-{case.bus_names[br.t]}) makes its reactance "
                                f"{x[e]:g} p.u. (must stay positive: eta > -1)")
        H = dc_matrix(case, x, spec.measurements)
        sv = np.linalg.svd(H, compute_uv=False)
        rank = int(np.sum(sv > RANK_RTOL * sv[0]))
        if rank < n:
            changed = [f"{case.branches[e].name} {r:+g}" for e, r in zip(dfacts, row, strict=True) if r != 0]
            raise GridError(f"mode {j} (perturbations {', '.join(changed) or 'none'}) makes the grid unobservable "
                            f"from the {spec.measurements} meters: rank H = {rank} < n = {n} "
                            f"(relative tolerance {RANK_RTOL:g})")
        C.append(H)
    names, at = measurement_layout(case, spec.measurements)
    m = len(names)
    n_flows = len(case.branches) if spec.measurements != "injections" else 0
    sig = np.where(np.arange(m) < n_flows, spec.sigma_flow, spec.sigma_injection)
    l = len(C)
    N = spec.epoch_length if spec.epoch_length is not None else 2 * n
    model = Model(A=np.broadcast_to(np.eye(n), (l, n, n)).copy(), C=np.array(C),
                  Q=spec.sigma_drift ** 2 * np.eye(n), R=np.diag(sig ** 2),
                  x0=case.theta0[case.state_buses], P0=spec.sigma_prior ** 2 * np.eye(n), epoch_length=N,
                  sensor_names=tuple(names))
    unit = at if spec.group == "bus" else np.arange(m)
    unit_names = [f"bus{b}" for b in case.bus_names] if spec.group == "bus" else list(names)
    used = sorted({int(u) for u in unit})
    remap = {u: i for i, u in enumerate(used)}
    meta: dict[str, Any] = {
        "kind": "grid/dc",
        "grid_case": case.name,
        "grid_bus_names": np.array(case.bus_names),
        "grid_slack": case.slack,
        "grid_state_buses": case.state_buses,
        "grid_branch_names": np.array([br.name for br in case.branches]),
        "grid_branch_from": np.array([br.f for br in case.branches]),
        "grid_branch_to": np.array([br.t for br in case.branches]),
        "grid_branch_x": x_nom,
        "grid_dfacts": np.array(dfacts, dtype=int),
        "grid_dfacts_rule": rule,
        "grid_perturbations": eta,
        "grid_measurements": spec.measurements,
        "grid_accuracy": np.array([spec.sigma_flow, spec.sigma_injection, spec.sigma_drift, spec.sigma_prior]),
        "grid_H_nominal": H_nom,
        "units": np.array([unit_names[u] for u in used]),
        "sensor_unit": np.array([remap[int(u)] for u in unit], dtype=int),
    }
    return model, meta


def units_of(meta: dict[str, Any], m: int) -> list[tuple[int, ...]]:
    """Sensor groups (trust units) from a model's metadata: one per scalar sensor when absent."""
    if "sensor_unit" not in meta:
        return [(s,) for s in range(m)]
    su = np.asarray(meta["sensor_unit"], dtype=int)
    return [tuple(int(s) for s in np.flatnonzero(su == u)) for u in range(int(su.max()) + 1)]


def unit_candidates(units: list[tuple[int, ...]], q: int) -> list[tuple[int, ...]]:
    """Candidate attacked sets for identification by exclusion when the trust unit is a group of meters (a
    substation's RTU): every union of at most ``q`` units, as sorted sensor tuples, smallest first (the
    empty set first). A unit is flagged or cleared as a whole, and q counts units, not meters."""
    from itertools import combinations

    if q < 0:
        raise GridError(f"q must be >= 0, found {q}")
    return [tuple(sorted(s for u in c for s in units[u])) for r in range(min(q, len(units)) + 1)
            for c in combinations(range(len(units)), r)]


def build(case_name: str, *, dfacts: Sequence[str] | None = None, n_dfacts: int | None = None,
          size: float = 0.2, modes: int = 4, perturbations: np.ndarray | None = None, seed: int = 0,
          spec: GridSpec = GridSpec(), case: GridCase | None = None,
          patterns: str = "random") -> tuple[Model, dict[str, Any]]:
    """`mtd model grid`: case name -> (model, metadata). ``modes = 0`` or ``size = 0``: the static grid
    (one nominal mode, no switching)."""
    case = case if case is not None else load_case(case_name)
    if dfacts:
        idx = [branch_index(case, d) for d in dfacts]
        rule = "user"
    else:
        idx = default_dfacts(case, n_dfacts)
        rule = ("BFS spanning forest of the lines from the slack bus (transformers excluded)"
                + (f", first {n_dfacts} in BFS order" if n_dfacts is not None else ""))
    if perturbations is not None:
        eta = np.atleast_2d(np.asarray(perturbations, dtype=float))
    elif modes == 0 or size == 0.0:
        idx, eta, rule = [], np.zeros((1, 0)), "none (static grid, one mode)"
    else:
        if not size > 0:
            raise GridError(f"perturbation size must be positive, found {size}")
        eta = sign_patterns(len(idx), modes, size, np.random.default_rng(seed), patterns)
        rule += f"; {patterns} sign patterns"
    return grid_model(case, idx, eta, spec, rule)
