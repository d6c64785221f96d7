"""What a grid attack lets identification name (mtd.fdi.exact_explanations), the unit candidates, and
the pieces of the grid14 deployment that do not need processes (deploy file, bus map, --belief)."""

import json
import tomllib
from itertools import combinations
from math import comb
from pathlib import Path

import numpy as np
import pytest

from mtd.defender import Defender, DefenderConfig
from mtd.exclusion import ExclusionConfig
from mtd.fdi import attack_table, exact_explanations, identifiable_units
from mtd.grid import GridError, build, load_case, unit_candidates, units_of
from mtd.model import save_model_atomic

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def grid():
    model, meta = build("case14", case=load_case("case14"))
    return model, meta, units_of(meta, model.m)


def bus(meta, name):
    return [str(u) for u in meta["units"]].index(name)


def rank_exact(model, units, seen, K):
    """Independent check: K' explains the data exactly iff appending the injections to the retained rows
    does not raise the rank (a_ret in col H_ret, stacked over the epochs seen)."""
    keep = np.ones(model.m, dtype=bool)
    for u in K:
        keep[list(units[u])] = False
    sig = np.sqrt(np.diag(model.R))[keep]
    M = np.vstack([model.C[j][keep] / sig[:, None] for j, _ in seen])
    b = np.concatenate([np.asarray(a)[keep] / sig for _, a in seen])
    if not np.any(b):
        return True
    tol = 1e-7 * np.linalg.norm(M, 2)
    return np.linalg.matrix_rank(np.column_stack([M, b]), tol) == np.linalg.matrix_rank(M, tol)


def test_exact_explanations_agree_with_a_rank_test(grid):
    """For every union of <= 2 units, one mode and two modes stacked: lstsq residual and rank agree."""
    model, meta, units = grid
    H = np.asarray(meta["grid_H_nominal"])
    rng = np.random.default_rng(3)
    for state in (1, 10, int(rng.integers(model.n))):
        a = H[:, state]
        for seen in ([(0, a)], [(3, a)], [(0, a), (3, a)]):
            got = set(exact_explanations(model, units, seen, 2))
            want = {K for r in range(3) for K in combinations(range(len(units)), r)
                    if rank_exact(model, units, seen, K)}
            assert got == want


def test_case14_bus3_attack_is_explained_two_ways_within_a_mode(grid):
    """The attack on bus 3's angle: {bus2, bus3} and {bus3, bus4} are both exact in every mode (only bus3
    can be named); modes that differ on line 2-3 (mode 3 vs the others) leave {bus2, bus3} alone; at
    q = 3, {bus1, bus2, bus4} is exact too and nothing can be named."""
    model, meta, units = grid
    a = np.asarray(meta["grid_H_nominal"])[:, 1]
    b2, b3, b4, b1 = (bus(meta, f"bus{i}") for i in (2, 3, 4, 1))
    eta = np.asarray(meta["grid_perturbations"])
    line23 = list(meta["grid_branch_names"][meta["grid_dfacts"]]).index("line2")
    for j in range(model.n_modes):
        assert set(exact_explanations(model, units, [(j, a)], 2)) == {(b2, b3), (b3, b4)}
        assert identifiable_units(exact_explanations(model, units, [(j, a)], 2)) == [b3]
        assert (b1, b2, b4) in exact_explanations(model, units, [(j, a)], 3)
        assert identifiable_units(exact_explanations(model, units, [(j, a)], 3)) == []
    for i, j in combinations(range(model.n_modes), 2):
        both = identifiable_units(exact_explanations(model, units, [(i, a), (j, a)], 2))
        assert both == ([b2, b3] if eta[i, line23] != eta[j, line23] else [b3])


def test_identifiable_units_are_attacked_units_for_every_single_state_attack(grid):
    """The exposed support supp((H' - H(j)) e_i) is itself an exact explanation inside the attacked units,
    so what every exact explanation of at most q >= |supp| units contains is attacked: naming it flags no
    honest unit (checked at q = 2 for the attacks whose exposed support has at most 2 units)."""
    model, meta, units = grid
    rows = attack_table(model, units, np.asarray(meta["grid_H_nominal"]), list(range(model.n_modes)), q=2)
    checked = 0
    for row in rows:
        if max(map(len, row["exposed_units"])) > 2:
            continue
        checked += 1
        for D, I in zip(row["exposed_units"], row["identifiable_units"], strict=True):
            assert set(I) <= set(D) <= set(row["units"])
            if D:
                a = np.asarray(meta["grid_H_nominal"])[:, row["state"]]
                j = row["exposed_units"].index(D)
                assert tuple(D) in exact_explanations(model, units, [(j, a)], len(D))
    assert checked >= 8


def test_unit_candidates_are_all_unions_of_at_most_q_units(grid):
    _model, _meta, units = grid
    cand = unit_candidates(units, 2)
    assert len(cand) == sum(comb(len(units), r) for r in range(3)) == 106 and cand[0] == ()
    unit_of = {s: u for u, ss in enumerate(units) for s in ss}
    assert all(list(c) == sorted(c) and len({unit_of[s] for s in c}) <= 2 for c in cand)
    assert all(set(c) == {s for u in {unit_of[s] for s in c} for s in units[u]} for c in cand)
    with pytest.raises(GridError, match="q must be"):
        unit_candidates(units, -1)


def test_defender_runs_exclusion_on_the_given_candidates(grid):
    model, _meta, units = grid
    cand = unit_candidates(units, 1)
    d = Defender(model, DefenderConfig(exclusion=ExclusionConfig(q=1)), candidates=cand)
    assert d.exclusion.candidates == cand and d.exclusion.n_candidates == 15


def test_attacker_belief_option(grid, tmp_path):
    from services.attacker.__main__ import _belief

    model, meta, _ = grid
    save_model_atomic(model, tmp_path / "g.npz", meta)
    assert np.array_equal(_belief("nominal", tmp_path / "g.npz"), np.asarray(meta["grid_H_nominal"]))
    assert _belief("2", tmp_path / "g.npz") == 2 and _belief("guess", tmp_path / "g.npz") == "guess"
    with pytest.raises(SystemExit, match="mode index, guess or nominal"):
        _belief("paper", tmp_path / "g.npz")
    save_model_atomic(model, tmp_path / "plain.npz")
    with pytest.raises(SystemExit, match="no nominal H"):
        _belief("nominal", tmp_path / "plain.npz")


def _ids(text):
    from services.protocol import parse_ids

    return tuple(parse_ids(text))


def _arg(cmd, flag):
    return cmd[cmd.index(flag) + 1] if flag in cmd else None


def test_grid14_deploy_file_matches_the_model(tmp_path):
    """One sensor process per bus hosting exactly that bus's meters, the attacked ones tampered, and the
    attacker and fusion configured as the demo prepares the run folder."""
    from deploy.demo import GRID, prepare_grid

    attacked = prepare_grid(tmp_path / "run", *GRID["grid14"])
    spec = tomllib.loads((REPO / "deploy" / "grid14.toml").read_text())["services"]
    info = json.loads((tmp_path / "run" / "run.json").read_text())["grid"]
    su = info["sensor_unit"]
    for u, name in enumerate(info["units"]):
        cmd = spec[f"sensors_{name}"]["command"]
        hosted = [s for s in range(len(su)) if su[s] == u]
        assert _ids(_arg(cmd, "--ids")) == tuple(hosted)
        tampered = _arg(cmd, "--tampered")
        assert (_ids(tampered) if tampered else ()) == tuple(s for s in hosted if s in attacked)
    sensors = sorted(s for s in spec if s.startswith("sensors_"))
    assert len(sensors) == len(info["units"]) == 14
    att = spec["attacker"]["command"]
    assert _ids(_arg(att, "--sensors")) == attacked and _arg(att, "--policy") == "fdi"
    assert _arg(att, "--belief") == "nominal"
    fus = spec["fusion"]["command"]
    assert "--exclusion-units" in fus and "--no-feedback" in fus and int(_arg(fus, "--exclusion-q")) == info["q"]
    assert set(spec["plant"]["depends_on"]) >= set(sensors) | {"fusion", "attacker"}
    keys = {p.name for p in (tmp_path / "run" / "keys").iterdir()}
    assert {f"sensor-{name}.key" for name in info["units"]} <= keys and "attacker.key" in keys
    assert not any(k.startswith("sensor-") and k[len("sensor-"):-len(".key")].isdigit() for k in keys)


def test_bus_map_line_names_buses_and_what_was_identifiable(tmp_path):
    from deploy.demo import GRID, bus_map_line, prepare_grid

    run = tmp_path / "run"
    prepare_grid(run, *GRID["grid14"])
    info = json.loads((run / "run.json").read_text())["grid"]
    su = info["sensor_unit"]
    with open(run / "plant.jsonl", "w") as fh:
        fh.writelines(json.dumps({"k": k, "mode": 0 if k < 26 else 3, "x": [0.0] * 13}) + "\n" for k in range(52))
    b3 = info["units"].index("bus3")
    b6 = info["units"].index("bus6")
    quarantined = [s for s in range(len(su)) if su[s] == b3] + [su.index(b6)]
    line = bus_map_line(run, {"identified": quarantined})
    assert line.startswith("bus map: quarantined bus3 (2/2 meters), bus6 (1/4 meters);")
    assert "attacked bus2, bus3, bus4;" in line
    assert "(q = 2 buses): bus2, bus3;" in line and line.endswith("honest buses quarantined: bus6")
    assert "\n" not in line
    with open(run / "plant.jsonl", "w") as fh:
        fh.write(json.dumps({"k": 0, "mode": 1, "x": [0.0] * 13}) + "\n")
    assert "(q = 2 buses): bus3;" in bus_map_line(run, {"identified": []})


@pytest.mark.parametrize("k,l", [(10, 4), (3, 4), (6, 3), (29, 8)])
def test_balanced_patterns_change_every_line_at_half_the_switches(k, l):
    """Every column has floor(l/2) or ceil(l/2) '+' modes, rows are distinct, entries are +-size; so two
    IID uniform modes differ on a given line with probability 2 p (1 - p), 1/2 for even l."""
    from mtd.grid import sign_patterns

    eta = sign_patterns(k, l, 0.2, np.random.default_rng(1), "balanced")
    assert eta.shape == (l, k) and np.all(np.abs(eta) == 0.2)
    assert len({tuple(r) for r in eta}) == l
    plus = (eta > 0).sum(axis=0)
    assert set(plus.tolist()) <= {l // 2, l - l // 2}
    p_change = np.array([np.mean([eta[i, e] != eta[j, e] for i in range(l) for j in range(l)]) for e in range(k)])
    assert np.allclose(p_change, 2 * plus / l * (1 - plus / l))
    if l % 2 == 0:
        assert np.allclose(p_change, 0.5)
    with pytest.raises(GridError, match="pattern rule"):
        sign_patterns(k, l, 0.2, np.random.default_rng(1), "latin")
    with pytest.raises(GridError, match="do not exist"):
        sign_patterns(1, 4, 0.2, np.random.default_rng(1), "balanced")
