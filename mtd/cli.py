"""The ``mtd`` command: models, design checks, analysis, experiments, keys, deploy, reports.

Run ``mtd COMMAND --help`` for each command's options.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any, Sequence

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
    from .model import paper_model, save_model

    if not args.paper:
        print("only --paper generation is available (the paper's 'Numerical Example')", file=sys.stderr)
        return 2
    model = paper_model(args.seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_model(model, out)
    print(f"wrote {out}: l={model.n_modes} modes, n={model.n}, m={model.m}, N={model.epoch_length}")
    return 0


def cmd_design_check(args) -> int:
    from .design import design_report
    from .model import load_model

    model = load_model(args.model)
    checks = design_report(model)
    ok = all(c.ok for c in checks)
    if args.json:
        print(json.dumps({"ok": ok, "checks": [c.as_dict() for c in checks]}, indent=2, default=_json_default))
    else:
        for c in checks:
            print(f"[{'PASS' if c.ok else 'FAIL'}] {c.name}  ({c.method})")
            for key, val in c.evidence.items():
                if key == "sensors":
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
        print("all checks hold" if ok else "some checks FAIL")
    return 0 if ok else 1


def cmd_analyze_covariance(args) -> int:
    from .analysis import covariance_traces, read_modes
    from .model import load_model

    model = load_model(args.model)
    res = covariance_traces(model, read_modes(args.modes))
    _write_json(Path(args.json), res)
    print(f"{res['steps']} steps: mean tr P (KF) = {res['mean_kf_trace']:.4g}, mean tr P (fusion) = "
          f"{res['mean_fusion_trace']:.4g}, reduced dims {res['reduced_dims']} -> {args.json}")
    return 0


def cmd_experiment_paper(args) -> int:
    from .experiment import PaperSettings, print_progress, run_paper
    from .model import load_model, paper_model
    from .plots import paper_figures

    model = load_model(args.model) if args.model else paper_model(args.model_seed)
    out = Path(args.out)
    settings = PaperSettings(runs=args.runs, horizon=args.horizon, kappas=tuple(args.kappa), seed=args.seed,
                             workers=args.workers)
    print(f"paper experiment: {settings.runs} runs x (normal, oracle, guess at kappa {list(settings.kappas)}), "
          f"horizon {settings.horizon}, {settings.workers} workers", file=sys.stderr)
    summary, figs = run_paper(model, settings, progress=print_progress)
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
    print(f"{summary['elapsed_s']:.1f}s; wrote {out / 'summary.json'} and {len(paths)} figures")
    return 0


def cmd_experiment_identify(args) -> int:
    from .experiment import print_progress
    from .experiment_identify import IdentifySettings, identify_figure, run_identify
    from .model import load_model, paper_model

    model = load_model(args.model) if args.model else paper_model(args.model_seed)
    st = IdentifySettings(runs=args.runs, horizon=args.horizon, kappas=tuple(args.kappa), seed=args.seed,
                          q=args.q, alpha=args.alpha, workers=args.workers, glr_window=args.glr_window)
    out = Path(args.out)
    print(f"identification experiment: {st.runs} runs, kappa {list(st.kappas)} + mid-epoch + oracle + normal; "
          f"exclusion with q={st.q}, alpha={st.alpha:g} (per-step false-flag bound), windows {list(st.windows)}",
          file=sys.stderr)
    summary = run_identify(model, st, progress=print_progress)
    out.mkdir(parents=True, exist_ok=True)
    identify_figure(summary, out / "identify_times.png")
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
    c = summary["cost"]
    print(f"cost per step: candidate covariances {c['covariance_ms_per_step']:.2f} ms (data independent, shared by "
          f"all streams), means + tests + rule {c['means_and_rule_ms_per_step_per_stream']:.3f} ms per stream; "
          f"{summary['elapsed_s']:.0f}s; wrote {out / 'summary.json'}")
    return 0


def cmd_experiment_resilient(args) -> int:
    from .experiment import print_progress
    from .experiment_resilient import METHODS, ResilientSettings, run_resilient
    from .model import load_model, paper_model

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
    from .keys import default_nodes, init_keys

    nodes = args.nodes.split(",") if args.nodes else default_nodes(args.sensors)
    paths = init_keys(Path(args.dir), nodes, overwrite=args.force)
    print(f"wrote {len(paths)} key files to {args.dir} (mode 0600); give each service only its own file")
    return 0


def cmd_keys_certs(args) -> int:
    from .certs import default_cert_names, make_bundle, save_certs

    names = args.names.split(",") if args.names else default_cert_names()
    paths = save_certs(Path(args.dir), make_bundle(names, days=args.days), overwrite=args.force)
    print(f"wrote {len(paths)} files to {args.dir}: ca.pem and <name>.pem/<name>-key.pem for {', '.join(names)} "
          "(keys mode 0600); keep ca-key.pem off the running machines")
    return 0


def cmd_deploy(argv: list[str]) -> int:
    from deploy.launcher import main as deploy_main

    return deploy_main(argv)


def cmd_report(args) -> int:
    from .report import report_run

    paths = report_run(Path(args.run_dir))
    for p in paths:
        print(p)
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
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--model")
    e.add_argument("--model-seed", type=int, default=0)
    e.add_argument("--workers", type=int, default=2)
    e.add_argument("--out", required=True)
    e.set_defaults(func=cmd_experiment_identify)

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
    k.add_argument("--sensors", type=int, default=10, help="number of sensor nodes (default 10)")
    k.add_argument("--nodes", help="comma-separated node ids instead of the default set")
    k.add_argument("--force", action="store_true", help="overwrite existing key files")
    k.set_defaults(func=cmd_keys)
    k = keys.add_parser("certs", help="create a CA and one mTLS certificate per node (common name = node name)")
    k.add_argument("dir")
    k.add_argument("--names", help="comma-separated node names instead of the default set")
    k.add_argument("--days", type=int, default=30, help="validity in days (default 30)")
    k.add_argument("--force", action="store_true", help="overwrite existing files")
    k.set_defaults(func=cmd_keys_certs)

    sub.add_parser("deploy", help="compose-like launcher: up, down, ps, logs, stop|start|restart|kill "
                                  "(see mtd deploy --help)", add_help=False)

    r = sub.add_parser("report", help="redraw the figures of a recorded run")
    r.add_argument("run_dir")
    r.set_defaults(func=cmd_report)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "deploy":
        return cmd_deploy(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    from .model import ModelError

    try:
        return int(args.func(args))
    except (ModelError, FileNotFoundError, ValueError) as exc:
        print(f"mtd: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
