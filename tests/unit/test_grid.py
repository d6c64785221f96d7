"""Grid models (mtd.grid), the fdi policy (mtd.fdi), the static design checks and python-control import."""

import numpy as np
import pytest

from mtd.attacks import PublicKnowledge, make_policy
from mtd.design import design_report
from mtd.grid import Branch, GridCase, GridError, build, dc_matrix, default_dfacts, grid_model, load_case
from mtd.model import load_metadata, load_model, save_model_atomic
from mtd.statespace import StateSpaceError, model_from_statespace


@pytest.fixture(scope="module")
def case14():
    return load_case("case14")


def toy_case() -> GridCase:
    """4 buses, a ring 0-1-2-3-0 plus the chord 0-2 (no pandapower needed)."""
    br = [("line0", 0, 1, 0.1), ("line1", 1, 2, 0.2), ("line2", 2, 3, 0.25), ("line3", 3, 0, 0.1),
          ("line4", 0, 2, 0.5)]
    return GridCase("toy", ("1", "2", "3", "4"), 0, tuple(Branch(*b) for b in br), np.zeros(4))


def brute_force_H(case: GridCase, x: np.ndarray) -> np.ndarray:
    """Flows and injections from the branch list by finite differences of the power-flow equations."""
    def readings(theta):
        flows = [(theta[b.f] - theta[b.t]) / xe for b, xe in zip(case.branches, x, strict=True)]
        inj = np.zeros(case.n_bus)
        for b, f in zip(case.branches, flows, strict=True):
            inj[b.f] += f
            inj[b.t] -= f
        return np.concatenate([flows, inj])
    cols = []
    for i in case.state_buses:
        e = np.zeros(case.n_bus)
        e[i] = 1.0
        cols.append(readings(e) - readings(np.zeros(case.n_bus)))
    return np.array(cols).T


def test_dc_matrix_equals_brute_force_from_the_branch_list(case14):
    """H from the incidence formula equals the power-flow equations evaluated bus by bus (nominal and perturbed)."""
    x = np.array([b.x for b in case14.branches])
    assert np.allclose(dc_matrix(case14), brute_force_H(case14, x), atol=1e-12)
    x2 = x * np.random.default_rng(0).uniform(0.8, 1.2, x.size)
    assert np.allclose(dc_matrix(case14, x2), brute_force_H(case14, x2), atol=1e-12)
    assert dc_matrix(case14).shape == (20 + 14, 13)


def test_case14_has_the_published_branch_count_and_slack(case14):
    """pandapower's case14: 20 branches (15 lines, 5 transformers), slack at bus 1."""
    assert len(case14.branches) == 20 and case14.bus_names[case14.slack] == "1"
    assert sum(b.name.startswith("line") for b in case14.branches) == 15


def test_default_dfacts_is_a_spanning_forest_of_the_lines(case14):
    """The default placement is acyclic, uses lines only, and touches every bus a line touches."""
    idx = default_dfacts(case14)
    assert all(case14.branches[e].name.startswith("line") for e in idx)
    parent = list(range(case14.n_bus))

    def find(a):
        while parent[a] != a:
            a = parent[a]
        return a
    for e in idx:
        a, b = find(case14.branches[e].f), find(case14.branches[e].t)
        assert a != b, "cycle"
        parent[a] = b
    line_buses = {v for b in case14.branches if b.name.startswith("line") for v in (b.f, b.t)}
    covered = {v for e in idx for v in (case14.branches[e].f, case14.branches[e].t)}
    assert covered == line_buses


def wls_residual(H, R, y):
    W = np.linalg.inv(R)
    x = np.linalg.solve(H.T @ W @ H, H.T @ W @ y)
    return y - H @ x


def test_fdi_is_invisible_under_its_own_H_and_visible_under_a_perturbed_one(case14):
    """a = H c leaves the WLS residual unchanged under H and changes it under H(j) != H."""
    model, meta = build("case14", case=case14)
    H0 = np.asarray(meta["grid_H_nominal"])
    static, _ = build("case14", modes=0, case=case14)
    # the meters of units bus2..bus4 (their injections and the flows metered there): bus 3's angle is
    # seen by no other meter, so a stealthy direction exists
    su = np.asarray(meta["sensor_unit"])
    sensors = tuple(int(s) for s in np.flatnonzero(np.isin(su, [1, 2, 3])))
    pol = make_policy("fdi", static, sensors, kappa=30.0, rng=np.random.default_rng(1), belief=0)
    a = np.zeros(model.m)
    a[list(pol.sensors)] = pol.injection(0)
    y = H0 @ model.x0 + np.random.default_rng(2).standard_normal(model.m) * 0.01
    r0 = wls_residual(H0, model.R, y)
    assert np.allclose(wls_residual(H0, model.R, y + a), r0, atol=1e-10)
    r1 = wls_residual(model.C[0], model.R, y + a) - wls_residual(model.C[0], model.R, y)
    assert np.linalg.norm(r1) > 1e-3 * np.linalg.norm(a)


def test_fdi_belief_guess_and_bad_belief(case14):
    """'guess' draws one mode per epoch; an unknown belief string is refused."""
    model, meta = build("case14", case=case14)
    pub = PublicKnowledge.of(model)
    from mtd.fdi import FdiAttack
    sensors = tuple(int(s) for s in np.flatnonzero(np.isin(np.asarray(meta["sensor_unit"]), [1, 2, 3])))
    att = FdiAttack(pub, sensors, belief="guess", rng=np.random.default_rng(0))
    for k in range(0, 5 * model.epoch_length, 7):
        att.injection(k)
    assert set(att.guesses) == set(range(5)) and all(0 <= g < model.n_modes for g in att.guesses.values())
    with pytest.raises(ValueError, match="belief"):
        FdiAttack(pub, (1,), belief="nominal", rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="no stealthy attack"):
        FdiAttack(pub, (0,), belief=0, rng=np.random.default_rng(0))


def test_design_check_on_a_grid_model(case14, tmp_path):
    """Spectral checks are N/A on A = I; switching exposes single-state attacks that the static grid cannot."""
    model, meta = build("case14", case=case14)
    save_model_atomic(model, tmp_path / "g.npz", meta)
    meta2 = load_metadata(tmp_path / "g.npz")
    assert str(meta2["grid_case"]) == "case14" and list(meta2["grid_dfacts"]) == list(meta["grid_dfacts"])
    from mtd.grid import units_of
    checks = design_report(load_model(tmp_path / "g.npz"), metadata=meta2, units=units_of(meta2, model.m))
    na = [c.name[:2] for c in checks if not c.applies]
    assert "1." in na and "2." in na
    buys = checks[-1].evidence["with_switching"]["detectable_in_every_mode"]
    assert 0 < buys <= model.n
    static, smeta = build("case14", modes=0, case=case14)
    sc = design_report(static, metadata=smeta, units=units_of(smeta, static.m))
    assert not sc[-2].ok            # nothing switches: col H(j) equals the nominal
    assert sc[-1].evidence["with_switching"]["detectable_in_every_mode"] == 0


def test_toy_case_exposure_needs_a_dfacts_line_at_the_bus():
    """Bus 4 (only lines 2-3, 3-0): exposed iff one of its lines is perturbed."""
    case = toy_case()
    for dfacts, exposed in (([0], False), ([2], True)):
        model, meta = grid_model(case, dfacts, np.array([[0.2]]))
        from mtd.fdi import attack_table
        row = attack_table(model, [(s,) for s in range(model.m)], np.asarray(meta["grid_H_nominal"]), [0])[2]
        assert (row["exposure"][0] > 1e-6) == exposed


# --- bad input: clear error naming the item, nothing written ---------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    (dict(dfacts=["line99"]), "line99"),
    (dict(dfacts=["7-13"]), "7-13"),
    (dict(perturbations=np.array([[-1.0] * 10])), "reactance"),
    # bus 8 hangs on the 7-8 transformer alone: a (near) infinite reactance there cuts it off
    (dict(dfacts=["7-8"], perturbations=np.array([[1e13]])), "unobservable"),
    (dict(perturbations=np.zeros((2, 3))), "shape"),
])
def test_bad_grid_input_names_the_item_and_writes_nothing(case14, tmp_path, kwargs, match):
    out = tmp_path / "m.npz"
    with pytest.raises(GridError, match=match):
        model, meta = build("case14", case=case14, **kwargs)
        save_model_atomic(model, out, meta)
    assert not list(tmp_path.iterdir())


def test_unknown_case_is_named():
    with pytest.raises(GridError, match="case15"):
        load_case("case15")


def test_cli_grid_error_writes_nothing(tmp_path, capsys):
    from cli import main
    out = tmp_path / "x.npz"
    assert main(["model", "grid", "case14", "--dfacts", "line0,line42", "--out", str(out)]) == 2
    assert "line42" in capsys.readouterr().err and not out.exists()


# --- python-control import ---------------------------------------------------------------------------

def test_c2d_matches_the_closed_form_for_a_scalar_system():
    """dx/dt = a x + b u sampled with ZOH: A_d = e^{a T}, B_d = (e^{a T} - 1) b / a."""
    import control
    a, b, T = -0.7, 2.0, 0.3
    model, meta = model_from_statespace([control.ss([[a]], [[b]], [[1.0]], [[0.0]]),
                                         control.ss([[2 * a]], [[b]], [[1.0]], [[0.0]])], dt=T, epoch_length=4)
    assert model.A[0, 0, 0] == pytest.approx(np.exp(a * T), rel=1e-12)
    assert model.B[0, 0, 0] == pytest.approx((np.exp(a * T) - 1) * b / a, rel=1e-12)
    assert model.A[1, 0, 0] == pytest.approx(np.exp(2 * a * T), rel=1e-12)
    assert float(meta["statespace_dt"]) == T


def test_discrete_modes_pass_through_and_design_check_runs():
    import control
    A1 = np.array([[0.9, 0.2], [0.0, 1.05]])
    A2 = np.array([[0.7, 0.1], [0.3, 1.1]])
    C = np.array([[1.0, 0.0], [0.0, 1.0]])
    modes = [control.ss(A1, np.eye(2), C, np.zeros((2, 2)), 0.1), control.ss(A2, np.eye(2), C, np.zeros((2, 2)), 0.1)]
    model, _ = model_from_statespace(modes, Q=0.1, R=[0.5, 0.2], P0=1.0)
    assert np.array_equal(model.A[1], A2) and model.R[1, 1] == 0.2 and model.epoch_length == 4
    checks = design_report(model)
    assert checks[0].applies and checks[0].ok           # disjoint spectra decided as for any dynamic model


@pytest.mark.parametrize("modes, match", [
    ([(np.ones((2, 3)), np.ones((2, 1)), np.ones((1, 3)))], "mode 0: A must be square"),
    ([(np.eye(2), np.ones((2, 1)), np.ones((1, 2))), (np.eye(3), np.ones((3, 1)), np.ones((1, 3)))],
     "mode 1: A has shape"),
    ([(np.eye(2), np.ones((2, 1)), np.ones((1, 3)))], "mode 0: incompatible dimensions of C"),
    ([(np.eye(2), np.ones((2, 1)), np.ones((1, 2)), np.ones((1, 1)))], "D is nonzero"),
    ([], "no modes"),
])
def test_bad_statespace_modes_are_named(modes, match):
    with pytest.raises(StateSpaceError, match=match):
        model_from_statespace(modes)


def test_continuous_mode_without_dt_is_refused():
    import control
    with pytest.raises(StateSpaceError, match="mode 0 is continuous"):
        model_from_statespace([control.ss([[-1.0]], [[1.0]], [[1.0]], [[0.0]])])


def test_cli_import_writes_a_model(tmp_path):
    from cli import main
    src = tmp_path / "modes.py"
    src.write_text("import control\nmodes = [control.ss([[-1.0]], [[1.0]], [[1.0]], [[0.0]]),"
                   " control.ss([[-3.0]], [[1.0]], [[1.0]], [[0.0]])]\n")
    out = tmp_path / "m.npz"
    assert main(["model", "import", f"{src}:modes", "--dt", "0.5", "--Q", "0.01", "--out", str(out)]) == 0
    model = load_model(out)
    assert model.A[1, 0, 0] == pytest.approx(np.exp(-1.5)) and model.Q[0, 0] == 0.01
    bad = tmp_path / "bad.npz"
    assert main(["model", "import", f"{src}:modes", "--out", str(bad)]) == 2 and not bad.exists()
