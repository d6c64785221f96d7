"""The ``mtd`` command: models, design checks, analysis, experiments, keys, deploy, reports.

Run ``mtd COMMAND --help`` for each command's options.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

# Many small matrices, several processes on two cores: multithreaded BLAS is slower, not faster.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


def _json_default(o: Any):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serializable: {type(o)}")


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_json_default, allow_nan=True))
    tmp.replace(path)


def cmd_model_generate(args) -> int:
    from mtd.model import paper_model, save_model

    if not args.paper:
        print("only --paper generation is available (the paper's 'Numerical Example')", file=sys.stderr)
        return 2
    model = paper_model(args.seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_model(model, out)
    print(f"wrote {out}: l={model.n_modes} modes, n={model.n}, m={model.m}, N={model.epoch_length}")
    return 0


def _matrix_arg(text: str | None):
    """A number, a comma-separated diagonal, or a .npy file."""
    import numpy as np

    if text is None:
        return None
    if text.endswith(".npy"):
        return np.load(text, allow_pickle=False)
    return np.array([float(v) for v in text.split(",")])


def cmd_model_grid(args) -> int:
    from mtd.grid import GridSpec, build
    from mtd.model import save_model_atomic

    spec = GridSpec(measurements=args.measurements, group=args.group, sigma_flow=args.sigma_flow,
                    sigma_injection=args.sigma_injection, sigma_drift=args.sigma_drift,
                    sigma_prior=args.sigma_prior, epoch_length=args.epoch_length)
    eta = None
    if args.perturbations:
        import numpy as np

        eta = np.loadtxt(args.perturbations, delimiter=",", ndmin=2)
    dfacts = [d for d in args.dfacts.split(",") if d.strip()] if args.dfacts else None
    model, meta = build(args.case, dfacts=dfacts, n_dfacts=args.n_dfacts, size=args.size, modes=args.modes,
                        perturbations=eta, seed=args.seed, spec=spec, patterns=args.patterns)
    save_model_atomic(model, Path(args.out), meta)
    names = meta["grid_branch_names"][meta["grid_dfacts"]]
    print(f"wrote {args.out}: {args.case}, l={model.n_modes} modes, n={model.n} bus angles, m={model.m} meters "
          f"in {len(meta['units'])} units, N={model.epoch_length}; D-FACTS on {len(names)} branches "
          f"({meta['grid_dfacts_rule']}): {', '.join(names)}")
    return 0


def cmd_model_import(args) -> int:
    from mtd.model import save_model_atomic
    from mtd.statespace import load_modes, model_from_statespace

    modes = load_modes(args.modes)
    model, meta = model_from_statespace(modes, Q=_matrix_arg(args.Q), R=_matrix_arg(args.R),
                                        x0=_matrix_arg(args.x0), P0=_matrix_arg(args.P0),
                                        epoch_length=args.epoch_length, dt=args.dt, method=args.method)
    save_model_atomic(model, Path(args.out), meta)
    print(f"wrote {args.out}: l={model.n_modes} modes, n={model.n}, m={model.m}, p={model.p}, "
          f"N={model.epoch_length}" + (f", discretised with dt={args.dt:g} ({args.method})" if args.dt else ""))
    return 0


def cmd_design_check(args) -> int:
    from mtd.design import design_report
    from mtd.grid import units_of
    from mtd.model import load_metadata, load_model

    model = load_model(args.model)
    meta = load_metadata(args.model)
    checks = design_report(model, metadata=meta, units=units_of(meta, model.m))
    ok = all(c.ok for c in checks if c.applies)
    if args.json:
        print(json.dumps({"ok": ok, "checks": [c.as_dict() for c in checks]}, indent=2, default=_json_default))
    else:
        for c in checks:
            if not c.applies:
                print(f"[ N/A] {c.name}\n         does not apply: {c.note}")
                continue
            print(f"[{'PASS' if c.ok else 'FAIL'}] {c.name}  ({c.method})")
            for key, val in c.evidence.items():
                if key == "per_attack":
                    for r in val:
                        print(f"         state {r['state']}: units {r['units']}, exposure min "
                              f"{min(r['exposure'], default=0):.3f}, exposed units per mode {r['exposed_units']}, "
                              f"identifiable within one epoch {r['identifiable_units'] or r.get('identifiable_skipped')}")
                elif key == "sensors":
                    for s in val:
                        print(f"         sensor {s['sensor']}: reduced dim {s['reduced_dim']}, {s['method']}, "
                              f"PBH margin {s['pbh_margin']:.2e}, equal across modes: {s['equal_across_modes']}")
                elif key == "stealthy":
                    for s in val[:20]:
                        print(f"         stealthy wrong guess: sensor {s['sensor']}, true mode {s['true_mode']}, "
                              f"guessed mode {s['guessed_mode']}")
                    if len(val) > 20:
                        print(f"         ... and {len(val) - 20} more (use --json)")
                elif isinstance(val, list) and val and isinstance(val[0], float):
                    print(f"         {key}: min {min(val):.3g}, max {max(val):.3g}")
                else:
                    print(f"         {key}: {val}")
        print("all applicable checks hold" if ok else "some checks FAIL")
    return 0 if ok else 1


def cmd_analyze_covariance(args) -> int:
    from mtd.analysis import covariance_traces, read_modes
    from mtd.model import load_model

    model = load_model(args.model)
    res = covariance_traces(model, read_modes(args.modes))
    _write_json(Path(args.json), res)
    print(f"{res['steps']} steps: mean tr P (KF) = {res['mean_kf_trace']:.4g}, mean tr P (fusion) = "
          f"{res['mean_fusion_trace']:.4g}, reduced dims {res['reduced_dims']} -> {args.json}")
    return 0


def cmd_experiment_paper(args) -> int:
    from mtd.experiment import PaperSettings, print_progress, run_paper
    from mtd.model import load_model, paper_model
    from mtd.plots import paper_figures

    model = load_model(args.model) if args.model else paper_model(args.model_seed)
    out = Path(args.out)
    settings = PaperSettings(runs=args.runs, horizon=args.horizon, kappas=tuple(args.kappa), seed=args.seed,
                             workers=args.workers)
    print(f"paper experiment: {settings.runs} runs x (normal, oracle, guess at kappa {list(settings.kappas)}), "
          f"horizon {settings.horizon}, {settings.workers} workers", file=sys.stderr)
    summary, figs = run_paper(model, settings, progress=print_progress, reference=args.reference)
    summary["model"] = args.model or f"paper_model(seed={args.model_seed})"
    _write_json(out / "summary.json", summary)
    paths = paper_figures(figs, out)
    n, o = summary["normal"], summary["oracle"]
    print(f"normal:  MSE KF {n['mse_kf']:.3f}, MSE fusion {n['mse_fusion']:.3f} (ratio {n['ratio_fusion_over_kf']:.3f}),"
          f" false quarantines {n['false_quarantines']}")
    print(f"oracle:  fused error growth x{o['error_growth']:.3g}; alarm rate attacked {o['alarm_rate_attacked']:.2e},"
          f" honest {o['alarm_rate_honest']:.2e}; centralized detector alarm rate {o['central_alarm_rate']:.2f}")
    for kappa, gk in summary["guess_by_kappa"].items():
        d, i = gk["detect_steps"], gk["identify_steps"]
        print(f"guess (kappa {kappa}): detect median {d['median']} p90 {d['p90']}; identify median {i['median']} "
              f"p90 {i['p90']} (never: {i['never']}/{i['runs']}); false quarantines {gk['false_quarantines']}")
    print(f"{summary['elapsed_s']:.1f}s{' (reference path)' if args.reference else ''}; wrote {out / 'summary.json'} "
          f"and {len(paths)} figures")
    return 0


def cmd_experiment_identify(args) -> int:
    from mtd.experiment import print_progress
    from mtd.experiment_identify import (IdentifySettings, identify_figure, learning_figure, model_variant,
                                      run_identify)
    from mtd.model import load_model, paper_model

    model = load_model(args.model) if args.model else paper_model(args.model_seed)
    if args.epoch_length is not None or args.n_modes is not None or args.alike:
        model = model_variant(model, epoch_length=args.epoch_length, n_modes=args.n_modes, alike=args.alike)
    st = IdentifySettings(runs=args.runs, horizon=args.horizon, kappas=tuple(args.kappa), seed=args.seed,
                          q=args.q, alpha=args.alpha, workers=args.workers,
                          policies=None if args.policy is None else tuple(args.policy),
                          threshold=args.threshold, input_model=args.input_model,
                          feedback=not args.no_feedback, glr_window=args.glr_window, matched=args.matched)
    out = Path(args.out)
    what = (f"{', '.join(st.policies)} at" if st.policies else "guess at") + f" kappa {list(st.kappas)}"
    extra = "" if st.policies else " + mid-epoch + oracle + normal"
    loop = "off" if args.no_feedback else "on"
    print(f"identification experiment: {st.runs} runs, {what}{extra} "
          f"(l={model.n_modes}, N={model.epoch_length}, "
          f"feedback {loop}); exclusion with q={st.q}, alpha={st.alpha:g} (per-step false-flag bound), "
          f"windows {list(st.windows)}", file=sys.stderr)
    summary = run_identify(model, st, progress=print_progress, reference=args.reference)
    out.mkdir(parents=True, exist_ok=True)
    identify_figure(summary, out / "identify_times.png")
    curves = {name: sc["learning"] for name, sc in summary["scenarios"].items() if "learning" in sc}
    if curves:
        learning_figure(curves, out / "adaptive_learning.png")
    _write_json(out / "summary.json", summary)
    fmt = lambda d: "-" if d is None else f"{d:g}"
    print(f"{'scenario':14s} {'method':10s} {'detect med/p90':>15s} {'identify med/p90':>17s} {'<=10':>6s} "
          f"{'never':>6s} {'honest':>7s}")
    for name, sc in summary["scenarios"].items():
        for meth in ("paper", "exclusion", "combined"):
            e = sc[meth]
            if "identify_steps" in e:
                i, d = e["identify_steps"], e["detect_steps"]
                print(f"{name:14s} {meth:10s} {fmt(d.get('median')):>7s}/{fmt(d.get('p90')):<7s} "
                      f"{fmt(i.get('median')):>8s}/{fmt(i.get('p90')):<8s} {i.get('within_10', 0):6.2f} "
                      f"{i['never']:6d} {e['honest_flags']:7d}")
            else:
                print(f"{name:14s} {meth:10s} {'':15s} {'':17s} {'':6s} {'':6s} {e['honest_flags']:7d}")
        if "yardstick" in sc:
            y = sc["yardstick"]
            print(f"{name:14s} {'yardstick':10s} {'':15s} {fmt(y.get('median')):>8s}/{fmt(y.get('p90')):<8s}")
        pk, px = sc["peak_error"], sc["peak_error_exclusion"]
        print(f"{name:14s} {'damage':10s} peak ||x - x_fused|| median/p90 {pk['median']:.3g}/{pk['p90']:.3g} "
              f"(paper quarantining), {px['median']:.3g}/{px['p90']:.3g} (until exclusion identifies)")
        if "learning" in sc:
            p = sc["learning"]["p_right_by_step"]
            marks = [t for t in (0, 1, 2, 5, 10, 20, len(p) - 1) if t < len(p)]
            lc = sc["learning"]
            at = ", ".join(f"{t}: {p[t]:.2f}" for t in marks)
            print(f"{name:14s} {'learning':10s} P(right) at step " + at
                  + f"; overall {lc['p_right_overall']:.2f} (chance {lc['chance']:.2f})")
    c = summary["cost"]
    print(f"cost per step: candidate covariances {c['covariance_ms_per_step']:.2f} ms (data independent, shared by "
          f"all streams), means + tests + rule {c['means_and_rule_ms_per_step_per_stream']:.3f} ms per stream; "
          f"{summary['elapsed_s']:.0f}s{' (reference path)' if args.reference else ''}; wrote {out / 'summary.json'}")
    tm = summary["time"]
    print(f"time inside the workers: simulation {tm['simulation_s']:.1f}s, exclusion bank {tm['exclusion_s']:.1f}s "
          f"({100 * tm['exclusion_s'] / max(tm['simulation_s'] + tm['exclusion_s'], 1e-9):.0f}% of the two)")
    return 0


def cmd_experiment_grid(args) -> int:
    from mtd.experiment import print_progress
    from mtd.experiment_grid import GridSettings, grid_figure, prepare, run_grid, sweep_settings

    out = Path(args.out)
    results = {}
    fmt = lambda d: "-" if d is None else f"{d:g}"
    for case in args.case:
        st = GridSettings(case=case, size=args.size, n_dfacts=args.n_dfacts, modes=args.modes, kappa=args.kappa,
                          runs=args.runs, horizon=args.horizon, seed=args.seed, budget_ms=args.budget_ms, q=args.q,
                          workers=args.workers, patterns=args.patterns)
        runs = [st] + (sweep_settings(st, args.sweep_size, args.sweep_dfacts) if case == args.case[0] else [])
        for i, s in enumerate(runs):
            p = prepare(s)
            tag = (f"{case}" if i == 0 else f"{case}_size{s.size:g}_dfacts{s.n_dfacts}") + (
                "" if s.patterns == "random" else f"_{s.patterns}")
            print(f"{tag}: n={p['switching'].n}, m={p['switching'].m} meters in {len(p['units'])} units, "
                  f"q={p['q']} (bank cost per step {p['q_costs_ms']} ms, budget {s.budget_ms} ms), "
                  f"attacked units {p['target']['units']}, exposed {p['target']['exposed_units']}", file=sys.stderr)
            summary = run_grid(s, progress=print_progress, prepared=p)
            results[tag] = summary
            _write_json(out / f"{tag}.json", summary)
            print(f"{tag} (runs {s.runs}, horizon {summary['settings']['horizon']}, N {summary['settings']['epoch_length']}, "
                  f"q {summary['settings']['q']}):")
            print(f"  {'stream':22s} {'det<=N':>6s} {'paper med/p90':>13s} {'excl med/p90':>13s} "
                  f"{'ident exposed med/p90':>21s} {'never':>5s} {'honest':>6s} {'BDD':>5s} {'err deg':>7s}")
            for name, e in summary["streams"].items():
                dp, de, ie = e["detect_paper"], e["detect_exclusion"], e["identify_exposed_units"]
                print(f"  {name:22s} {e['detected_first_epoch']:6.2f} {fmt(dp['median']):>6s}/{fmt(dp['p90']):<6s} "
                      f"{fmt(de['median']):>6s}/{fmt(de['p90']):<6s} {fmt(ie['median']):>10s}/{fmt(ie['p90']):<10s} "
                      f"{ie['never']:5d} {e['runs_with_honest_flag_exclusion'] + e['runs_with_honest_quarantine_paper']:6d} "
                      f"{e['bdd_snapshot_rate_first_epoch']:5.3f} {e['err_kf_deg_rms']:7.3f}")
            print(f"  identifiable within one epoch per mode (q {summary['settings']['q']}): "
                  f"{summary['target']['identifiable_units_per_mode']}")
            for name, e in summary["streams"].items():
                if e["runs_with_identifiable_unit_epoch1"] or e["runs_identifiable_grew"]:
                    i1, ie2 = e["identify_identifiable_epoch1"], e["identify_identifiable_end"]
                    print(f"  {name:22s} all identifiable named: epoch 1 {e['runs_all_identifiable_named_epoch1']}/"
                          f"{e['runs_with_identifiable_unit_epoch1']} runs (med {fmt(i1['median'])}), by the end "
                          f"{e['runs_all_identifiable_named_end']}/{e['runs']} (med {fmt(ie2['median'])}; tie broken "
                          f"by a switch in {e['runs_identifiable_grew']}); named beyond identifiable "
                          f"{e['runs_named_beyond_identifiable']}")
            print(f"  cost per step: exclusion bank {summary['cost_ms_per_step']}; {summary['elapsed_s']:.0f}s")
    for key, vals in (("size", args.sweep_size), ("n_dfacts", args.sweep_dfacts)):
        if not vals:
            continue
        base = args.case[0]
        suffix = "" if args.patterns == "random" else f"_{args.patterns}"
        pts = [results[base + suffix]] + [results[t] for t in results if t.startswith(base + "_") and t != base + suffix and
                                 (f"_size{args.size:g}_" not in t if key == "size" else "dfactsNone" not in t)]
        if vals and len(pts) > 1:
            pts.sort(key=lambda s: (s["settings"][key] if s["settings"][key] is not None else len(s["settings"]["dfacts"])))
            grid_figure(pts, out / f"{base}_sweep_{key}.png", key)
    return 0


def cmd_experiment_resilient(args) -> int:
    from mtd.experiment import print_progress
    from mtd.experiment_resilient import METHODS, ResilientSettings, run_resilient
    from mtd.model import load_model, paper_model

    model = load_model(args.model) if args.model else paper_model(args.model_seed)
    kw = {}
    if args.variants:
        kw["variants"] = tuple(args.variants)
    if args.normal_variants:
        kw["normal_variants"] = tuple(args.normal_variants)
    if args.extra_variants is not None:
        kw["extra_variants"] = tuple(args.extra_variants)
    st = ResilientSettings(runs=args.runs, horizon=args.horizon, kappas=tuple(args.kappa), seed=args.seed,
                           glr_window=args.glr_window, alpha=args.alpha, workers=args.workers, policy=args.policy,
                           matched=args.matched,
                           **kw)
    out = Path(args.out)
    print(f"resilient experiment: {st.runs} runs, horizon {st.horizon}, feedback on, {st.policy} attacker at kappa "
          f"{list(st.kappas)} (+ {[e[0] for e in st.extra_scenarios]}), variants {list(st.variants)}; "
          f"methods available {list(METHODS)}", file=sys.stderr)
    summary = run_resilient(model, st, progress=print_progress)
    summary["model"] = args.model or f"paper_model(seed={args.model_seed})"
    _write_json(out / "summary.json", summary)
    fmt = lambda d: "-" if d is None else f"{d:g}"
    c = summary["clean"]
    print(f"clean ({c['baseline']}): median ||e|| {c['median_error']:.3f}, median ||x|| {c['median_state_norm']:.3f}, "
          f"MSE {c['mse']:.3f}")
    print(f"{'scenario':14s} {'variant':15s} {'ident med/p90':>13s} {'never':>5s} {'honest':>6s} "
          f"{'peak err med/p90 (x clean)':>27s} {'peak |x| med/p90 (x clean)':>27s} {'act/run':>7s} {'MSE ratio':>9s}")
    for name, sc in summary["scenarios"].items():
        for v, e in sc.items():
            if not isinstance(e, dict):
                continue
            if "identify_steps" in e:
                i, pe, ps = e["identify_steps"], e["peak_error"], e["peak_state"]
                print(f"{name:14s} {v:15s} {fmt(i.get('median')):>6s}/{fmt(i.get('p90')):<6s} {i['never']:5d} "
                      f"{e['honest_flags']:6d} {pe['median_over_clean']:12.2f}/{pe['p90_over_clean']:<12.2f}  "
                      f"{ps['median_over_clean']:12.2f}/{ps['p90_over_clean']:<12.2f}  {e['activations_per_run']:7.2f}")
            else:
                print(f"{name:14s} {v:15s} {'':13s} {'':5s} {e['honest_flags']:6d} {'':27s} {'':27s} "
                      f"{e['activations_per_run']:7.3f} {e['mse_ratio_to_baseline']:9.4f}")
    print(f"{summary['elapsed_s']:.0f}s; wrote {out / 'summary.json'}")
    return 0


def cmd_bench(args) -> int:
    from bench.core import main as bench_main

    return bench_main(args)


def cmd_keys(args) -> int:
    from mtd.keys import default_nodes, init_keys

    attacked = parse_index_list(args.attacker) if args.attacker else ()
    hosts = parse_hosts(args.host) if args.host else None
    m = sum(map(len, hosts.values())) if hosts else (10 if args.sensors is None else args.sensors)
    if hosts and args.sensors is not None and args.sensors != m:
        raise SystemExit(f"mtd keys init: --sensors {args.sensors} but the --host layout owns {m} sensors")
    if args.nodes:
        nodes = args.nodes.split(",") + (["attacker"] if attacked and "attacker" not in args.nodes.split(",") else [])
    else:
        try:
            nodes = default_nodes(m, attacker=bool(attacked), hosts=hosts)
        except ValueError as exc:
            raise SystemExit(f"mtd keys init: {exc}") from exc
    try:
        paths = init_keys(Path(args.dir), nodes, attacked=attacked, overwrite=args.force, hosts=hosts)
    except ValueError as exc:
        raise SystemExit(f"mtd keys init: {exc}") from exc
    print(f"wrote {len(paths)} key files to {args.dir} (mode 0600); give each service only its own file")
    if hosts:
        print("sensor hosts (one key file each): " + "; ".join(f"sensor-{h}.key owns {','.join(map(str, ids))}"
                                                             for h, ids in hosts.items()))
    if attacked:
        print(f"attacker.key holds the transducer keys of sensors {','.join(map(str, attacked))} (the scenario's "
              "compromise) and nothing else")
    return 0


def parse_hosts(values: list[str]) -> dict[str, tuple[int, ...]]:
    """``["c1=0-4", "c2=5-9"]`` -> ``{"c1": (0, ..., 4), "c2": (5, ..., 9)}``; a clear error otherwise."""
    hosts: dict[str, tuple[int, ...]] = {}
    for value in values:
        name, eq, ids = value.partition("=")
        if not eq or not name or not ids.strip():
            raise SystemExit(f"--host {value!r}: use NAME=SENSORS, e.g. --host c1=0-4")
        if name in hosts:
            raise SystemExit(f"--host {name!r} given twice")
        hosts[name] = parse_index_list(ids)
    return hosts


def parse_index_list(text: str) -> tuple[int, ...]:
    """``"5-9"`` or ``"1,3,5"`` -> a tuple of ints; a clear error for anything else."""
    out: list[int] = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        lo, _, hi = part.partition("-")
        if not lo.isdigit() or (hi and not hi.isdigit()):
            raise SystemExit(f"bad sensor list {text!r}: use indices like 5-9 or 1,3,5")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return tuple(out)


def cmd_keys_certs(args) -> int:
    from mtd.certs import default_cert_names, make_bundle, save_certs

    names = args.names.split(",") if args.names else default_cert_names()
    paths = save_certs(Path(args.dir), make_bundle(names, days=args.days), overwrite=args.force)
    print(f"wrote {len(paths)} files to {args.dir}: ca.pem and <name>.pem/<name>-key.pem for {', '.join(names)} "
          "(keys mode 0600); keep ca-key.pem off the running machines")
    return 0


def cmd_audit_verify(args) -> int:
    from services.recording import verify_audit

    from mtd.keys import load_node_keys, storage_key

    if not Path(args.log).exists():
        raise SystemExit(f"mtd audit verify: {args.log}: no such audit log")
    scan, ids = verify_audit(Path(args.log), storage_key(load_node_keys(Path(args.key_file))))
    for prob in scan.problems:
        print(f"row id {ids[prob.index]} (position {prob.index}): {prob.kind}: {prob.detail}")
    print(f"{len(scan.rows)} of {len(ids)} rows verify" + (f"; {len(scan.problems)} refused" if scan.problems else ""))
    return 1 if scan.problems else 0


def cmd_deploy(argv: list[str]) -> int:
    from deploy.launcher import main as deploy_main

    return deploy_main(argv)


def cmd_report(args) -> int:
    from mtd.report import report_run

    paths = report_run(Path(args.run_dir))
    for p in paths:
        print(p)
    if args.serve:
        from services.console.replay import serve_run

        return serve_run(Path(args.run_dir), port=args.port)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mtd", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    model = sub.add_parser("model", help="generate model files").add_subparsers(dest="sub", required=True)
    g = model.add_parser("generate", help="generate a model file (.npz, format mtd-model/1)")
    g.add_argument("--paper", action="store_true", help="the paper's example: l=7, n=15, m=10")
    g.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")
    g.add_argument("--out", required=True, help="output .npz file")
    g.set_defaults(func=cmd_model_generate)
    g = model.add_parser("grid", help="DC state-estimation model of an IEEE case with D-FACTS modes (docs/grid.md)")
    g.add_argument("case", help="case14, case30, case57 or case118 (pandapower package data)")
    g.add_argument("--dfacts", help="comma-separated D-FACTS branches (line3, trafo1 or bus pairs 4-5); default: "
                                    "a BFS spanning forest of the lines from the slack")
    g.add_argument("--n-dfacts", type=int, help="take the first N lines of the default placement")
    g.add_argument("--size", type=float, default=0.2, help="relative reactance perturbation (default 0.2)")
    g.add_argument("--modes", type=int, default=4, help="number of modes l, random +-size sign patterns "
                                                        "(default 4; 0: the static grid, one nominal mode)")
    g.add_argument("--patterns", choices=["random", "balanced"], default="random",
                   help="sign patterns of the modes: random, or balanced (every line '+' in half the modes, so a "
                        "switch changes each line with probability 1/2; docs/grid.md) (default random)")
    g.add_argument("--perturbations", help="CSV file, one row per mode, one column per D-FACTS branch: eta")
    g.add_argument("--measurements", default="flows+injections", choices=["flows+injections", "flows", "injections"])
    g.add_argument("--group", default="bus", choices=["bus", "none"],
                   help="trust units: one per bus (its injection and the flows metered there) or one per meter")
    g.add_argument("--sigma-flow", type=float, default=0.01, help="flow meter std, p.u. (default 0.01)")
    g.add_argument("--sigma-injection", type=float, default=0.01, help="injection meter std, p.u. (default 0.01)")
    g.add_argument("--sigma-drift", type=float, default=1e-3, help="angle random-walk std per step, rad")
    g.add_argument("--sigma-prior", type=float, default=0.1, help="prior std of the angles, rad")
    g.add_argument("--epoch-length", type=int, help="steps per mode (default 2n)")
    g.add_argument("--seed", type=int, default=0, help="seed of the sign patterns")
    g.add_argument("--out", required=True)
    g.set_defaults(func=cmd_model_grid)
    g = model.add_parser("import", help="model file from python-control StateSpace modes")
    g.add_argument("modes", help="file.py:NAME or module:NAME holding a list of StateSpace modes (or (A,B,C[,D]))")
    g.add_argument("--dt", type=float, help="sampling time for continuous modes (control.c2d)")
    g.add_argument("--method", default="zoh", help="c2d method (default zoh)")
    for opt, dflt in (("--Q", "1"), ("--R", "1"), ("--P0", "1"), ("--x0", None)):
        g.add_argument(opt, default=dflt, help="number (x I), comma-separated diagonal, or .npy file"
                                               + (" (default 0)" if dflt is None else f" (default {dflt})"))
    g.add_argument("--epoch-length", type=int, help="steps per epoch (default 2n)")
    g.add_argument("--out", required=True)
    g.set_defaults(func=cmd_model_import)

    design = sub.add_parser("design", help="design-recommendation checks").add_subparsers(dest="sub", required=True)
    d = design.add_parser("check", help="check recommendations 1-5, fusion's assumptions and Theorem det; "
                                        "exit 0 only if all hold")
    d.add_argument("model", help="model file")
    d.add_argument("--json", action="store_true", help="print the full report as JSON")
    d.set_defaults(func=cmd_design_check)

    an = sub.add_parser("analyze", help="data-independent analyses").add_subparsers(dest="sub", required=True)
    c = an.add_parser("covariance", help="per-step covariance traces of the centralized filter and of fusion")
    c.add_argument("model")
    c.add_argument("--modes", required=True, help="text file, one 0-based mode index per step")
    c.add_argument("--json", required=True, help="output JSON file")
    c.set_defaults(func=cmd_analyze_covariance)

    ex = sub.add_parser("experiment", help="Monte Carlo experiments").add_subparsers(dest="sub", required=True)
    e = ex.add_parser("paper", help="the paper's numerical example: normal, oracle and guessing attacks")
    e.add_argument("--runs", type=int, default=200, help="Monte Carlo runs per scenario (default 200)")
    e.add_argument("--horizon", type=int, default=240, help="steps per run (default 240)")
    e.add_argument("--kappa", type=float, nargs="+", default=[2.0],
                   help="attack scale(s) in initial innovation standard deviations (default 2)")
    e.add_argument("--seed", type=int, default=0, help="experiment seed (default 0)")
    e.add_argument("--model", help="model file (default: the paper generator with --model-seed)")
    e.add_argument("--model-seed", type=int, default=0, help="seed of the generated paper model (default 0)")
    e.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    e.add_argument("--reference", action="store_true",
                   help="simulate every scenario of every run on its own (the path before the scenarios of a run "
                        "went in lockstep): the same numbers, slower; to time or check the fast path")
    e.add_argument("--out", required=True, help="output folder for summary.json and figures")
    e.set_defaults(func=cmd_experiment_paper)

    e = ex.add_parser("identify", help="identification time: per-sensor chi-square vs exclusion, with a yardstick")
    e.add_argument("--runs", type=int, default=100, help="Monte Carlo runs (default 100)")
    e.add_argument("--horizon", type=int, default=240)
    e.add_argument("--kappa", type=float, nargs="+", default=[1.0, 2.0, 5.0], help="attack scales (default 1 2 5)")
    e.add_argument("--q", type=int, default=5, help="bound on the number of compromised sensors (default 5)")
    e.add_argument("--alpha", type=float, default=1e-6,
                   help="per-step false-rejection budget of a candidate's test = system-wide false-flag bound")
    e.add_argument("--glr-window", type=int, default=0,
                   help="add the window-limited GLR of this window to the exclusion tests (default 0: off, "
                        "the windowed chi-square of issue 5 alone)")
    e.add_argument("--matched", action="store_true",
                   help="add the matched-subspace GLR (per candidate, guessed mode and retained sensor, since "
                        "the epoch start; alpha split three ways); costly, see docs/identification.md")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--model")
    e.add_argument("--model-seed", type=int, default=0)
    e.add_argument("--workers", type=int, default=2)
    e.add_argument("--policy", nargs="+", choices=("guess", "oracle", "bias", "ramp", "adaptive"),
                   help="instead of the default scenarios: each of these policies at each kappa from k = 0")
    e.add_argument("--threshold", type=float, default=0.0,
                   help="adaptive: posterior the attacker needs before it injects in an epoch (default 0)")
    e.add_argument("--input-model", choices=("closed_loop", "noise"), default="closed_loop",
                   help="adaptive: how its mode bank treats the secret input (docs/adaptive.md)")
    e.add_argument("--no-feedback", action="store_true",
                   help="the paper's literal u = 0 (open loop, state grows like 1.1^k: short --horizon)")
    e.add_argument("--epoch-length", type=int, help="model variant: another epoch length N")
    e.add_argument("--n-modes", type=int, help="model variant: only the first l modes")
    e.add_argument("--alike", type=float, default=0.0,
                   help="model variant: blend A and the attacked sensors' C rows toward mode 0 (0..1)")
    e.add_argument("--reference", action="store_true",
                   help="simulate every scenario of every run on its own (the path before the scenarios of a run "
                        "went in lockstep): the same numbers, slower; to time or check the fast path")
    e.add_argument("--out", required=True)
    e.set_defaults(func=cmd_experiment_identify)

    e = ex.add_parser("grid", help="stealthy FDI on IEEE grids with and without D-FACTS switching (docs/grid.md)")
    e.add_argument("--case", nargs="+", default=["case14"], help="cases (default case14)")
    e.add_argument("--size", type=float, default=0.2, help="reactance perturbation size (default 0.2)")
    e.add_argument("--n-dfacts", type=int, help="first N lines of the default D-FACTS placement (default all)")
    e.add_argument("--modes", type=int, default=4)
    e.add_argument("--patterns", choices=["random", "balanced"], default="random",
                   help="sign patterns of the modes (mtd model grid --patterns; default random)")
    e.add_argument("--kappa", type=float, default=30.0, help="attack size: RMS of a_s / sigma_s (default 30)")
    e.add_argument("--runs", type=int, default=100)
    e.add_argument("--horizon", type=int, help="steps per run (default 3N)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--budget-ms", type=float, default=15.0, help="exclusion bank CPU per step that q must fit")
    e.add_argument("--q", type=int, help="exclusion bound in units (default: the largest within the budget)")
    e.add_argument("--sweep-size", type=float, nargs="*", default=[], help="also run these sizes (first case)")
    e.add_argument("--sweep-dfacts", type=int, nargs="*", default=[], help="also run these D-FACTS counts (first case)")
    e.add_argument("--workers", type=int, default=2)
    e.add_argument("--out", required=True)
    e.set_defaults(func=cmd_experiment_grid)

    e = ex.add_parser("resilient", help="plant safety between alarm and identification: resilient estimate, safe "
                                        "control and the sequential test against today's fusion (issue 10)")
    e.add_argument("--runs", type=int, default=200, help="Monte Carlo runs (default 200)")
    e.add_argument("--horizon", type=int, default=120, help="steps per run (default 120)")
    e.add_argument("--kappa", type=float, nargs="+", default=[2.0, 5.0], help="attack scales (default 2 5)")
    e.add_argument("--policy", default="guess", help="attack policy of the main scenarios (default guess)")
    e.add_argument("--variants", nargs="+", help="variants of the main scenarios: paper, today, a method "
                                                 "(centre, likely, lasso, median) or method_policy "
                                                 "(policy: limit, zero, agreed)")
    e.add_argument("--normal-variants", nargs="+", help="variants in normal operation")
    e.add_argument("--extra-variants", nargs="*", help="variants at kappa 1, mid-epoch start and oracle")
    e.add_argument("--glr-window", type=int, default=30, help="GLR window of the sequential test (0: off)")
    e.add_argument("--matched", action="store_true",
                   help="the resilient variants also run the matched-subspace GLR (costly, docs/identification.md)")
    e.add_argument("--alpha", type=float, default=1e-6, help="per-step false-flag bound (default 1e-6)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--model")
    e.add_argument("--model-seed", type=int, default=0)
    e.add_argument("--workers", type=int, default=2)
    e.add_argument("--out", required=True)
    e.set_defaults(func=cmd_experiment_resilient)

    b = sub.add_parser("bench", help="per-step cost of the centralized filter and the defender pipeline")
    b.add_argument("--steps", type=int, default=300)
    b.add_argument("--sensors", type=int, nargs="+", default=[10, 20, 40, 80])
    b.set_defaults(func=cmd_bench)

    keys = sub.add_parser("keys", help="key material").add_subparsers(dest="sub", required=True)
    k = keys.add_parser("init", help="create the root secret and one key file per node (mode 0600)")
    k.add_argument("dir")
    k.add_argument("--sensors", type=int, default=None,
                   help="number of sensors, each its own host sensor-<i> (default 10; with --host, what the hosts own)")
    k.add_argument("--host", action="append", metavar="NAME=SENSORS",
                   help="a sensor process (the trust unit) and the sensors it hosts, e.g. --host c1=0-4 --host "
                        "c2=5-9: writes sensor-NAME.key with one estimates key and those transducers; repeat for "
                        "every host (they must own 0..m-1 once each). Default: one host per sensor")
    k.add_argument("--nodes", help="comma-separated node ids instead of the default set")
    k.add_argument("--attacker", metavar="SENSORS",
                   help="also write attacker.key with the transducer keys of these sensors (e.g. 5-9): the "
                        "scenario's compromised transducers, and no other key")
    k.add_argument("--force", action="store_true", help="overwrite existing key files")
    k.set_defaults(func=cmd_keys)
    k = keys.add_parser("certs", help="create a CA and one mTLS certificate per node (common name = node name)")
    k.add_argument("dir")
    k.add_argument("--names", help="comma-separated node names instead of the default set")
    k.add_argument("--days", type=int, default=30, help="validity in days (default 30)")
    k.add_argument("--force", action="store_true", help="overwrite existing files")
    k.set_defaults(func=cmd_keys_certs)

    au = sub.add_parser("audit", help="fusion's audit log").add_subparsers(dest="sub", required=True)
    v = au.add_parser("verify", help="check every row of an audit log against its chained MAC; print the rows "
                                     "that fail (changed, removed or reordered at rest, or unsealed); exit 1 if any")
    v.add_argument("log", help="the SQLite audit log (fusion's --audit file)")
    v.add_argument("--key-file", required=True, help="fusion's key file (fusion.key): the storage key is derived from it")
    v.set_defaults(func=cmd_audit_verify)

    sub.add_parser("deploy", help="compose-like launcher: up, down, ps, logs, stop|start|restart|kill "
                                  "(see mtd deploy --help)", add_help=False)

    r = sub.add_parser("report", help="redraw the figures of a recorded run (and --serve it in the console page)")
    r.add_argument("run_dir")
    r.add_argument("--serve", action="store_true",
                   help="then serve the console's page over the run on 127.0.0.1 with a time slider (until Ctrl-C); "
                        "prints its address with the token")
    r.add_argument("--port", type=int, default=8766, help="with --serve: TCP port on 127.0.0.1 (0: any; default 8766)")
    r.set_defaults(func=cmd_report)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "deploy":
        return cmd_deploy(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    from mtd.model import ModelError

    try:
        return int(args.func(args))
    except (ModelError, FileNotFoundError, ValueError) as exc:
        print(f"mtd: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
