"""Command-line interface: ``stgpao demo | run | config | reproduce | validate | simulate | fit | evaluate | compare | bank | bank-select | convert | export``."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Sequence

__all__ = ["main", "build_parser", "system_words", "QUICK_OVERRIDES"]

#: What ``--quick`` changes in a configuration: a small telescope for tests and smoke runs.
QUICK_OVERRIDES = {"telescope": {"n_lenslets": 8, "diameter": 1.6}, "model": {"n_angles": 16}}


def _headline(summary: dict) -> str:
    """The printed table of a run: predictors ranked by the error expected under the configured atmosphere."""
    lines = []
    expected = summary.get("rms_dm_expected_nm", {})
    own, gains = summary.get("rms_dm_nm", {}), summary.get("gain_dm_expected", {})
    if expected:
        lines.append("  ranked by the DM-space error expected under the configured atmosphere (own = the model's own posterior):")
        for p in sorted(expected, key=expected.get):
            o = own.get("sgp_exact" if p == "sgp" else p, float("nan"))
            g = f"  gain {gains[p]['median']:.3f} [{gains[p]['min']:.3f}, {gains[p]['max']:.3f}]" if p in gains else ""
            label = "sgp (exact hold)" if p == "sgp" else p
            lines.append(f"  {label:16s} expected {expected[p]:8.2f} nm   own {o:8.2f} nm{g}")
    if "gain_dm" in summary:
        for p, g in summary["gain_dm"].items():
            lines.append(f"  gain_dm {p:5s} median {g['median']:.3f}  [{g['min']:.3f}, {g['max']:.3f}]  (own posterior, paper)")
    for p, v in own.items():
        what = {"sgp": "S-GP error budget", "sgp_exact": "exact hold error"}.get(p, "own posterior")
        lines.append(f"  rms_dm  {p:9s} {v:8.2f} nm  ({what})")
    for w in summary.get("warnings", []):
        lines.append(f"  WARNING {w}")
    lines.append(f"  elapsed {summary.get('elapsed_s', float('nan')):.1f} s")
    return "\n".join(lines)


def _dry_run(cfg: dict, what: str) -> int:
    """Print the sizes, the estimated peak memory and time of a prediction run; write nothing."""
    from .config import estimate_prediction
    from .resources import available_memory

    est = estimate_prediction(cfg)
    avail = available_memory()
    print(f"stgpao {what} --dry-run: nothing is computed or written")
    print(est.describe())
    verdict = "fits" if est.peak_bytes <= avail else "does NOT fit (refused unless --force)"
    print(f"  {'memory available':38s} {avail / 1e9:10.3f} GB: {verdict}")
    return 0


def system_words(cfg: dict) -> str:
    """What the demo runs: the paper's system, or the reduced ``--quick`` one, with its size."""
    from .config import default_config

    t = cfg["telescope"]
    name = "the paper's system" if t == default_config()["telescope"] else "a reduced system"
    return f"{name} ({t['n_lenslets']}x{t['n_lenslets']} lenslets, {t['diameter']:g} m)"


def _run_prediction(cfg: dict, args: argparse.Namespace) -> dict:
    """The prediction study of ``demo`` and ``run`` with the command's options."""
    from .experiments.prediction import run_prediction

    return run_prediction(
        cfg,
        args.out,
        progress=not args.no_progress,
        fits=args.fits,
        overwrite=args.overwrite,
        force=args.force,
        command=" ".join(["stgpao", *args.argv]),
    )


def _cmd_demo(args: argparse.Namespace) -> int:
    from .config import validate_config

    cfg = validate_config(QUICK_OVERRIDES if args.quick else {})
    if args.dry_run:
        return _dry_run(cfg, "demo")
    summary = _run_prediction(cfg, args)
    print(f"stgpao demo: {system_words(cfg)} at S={cfg['wfs']['S']}, S/N={cfg['wfs']['snr']:g} -> {args.out}")
    print(_headline(summary))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from .config import load_config

    cfg = load_config(args.config)
    if args.dry_run:
        return _dry_run(cfg, f"run {args.config}")
    summary = _run_prediction(cfg, args)
    print(f"stgpao run {args.config} -> {args.out}")
    print(_headline(summary))
    return 0


def _cmd_config(args: argparse.Namespace) -> int:
    from .config import DEFAULT_TOML

    sys.stdout.write(DEFAULT_TOML)
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from .experiments.reproduce import run

    speed = args.waff_speed
    try:
        speed = float(speed)
    except ValueError:
        pass  # a named reading; run() checks it
    results = run(
        args.experiment,
        Path(args.out),
        quick=args.quick,
        progress=not args.no_progress,
        waff_speed=speed,
        overwrite=args.overwrite,
    )
    print(f"stgpao reproduce {args.experiment} -> {args.out}")
    print(json.dumps(results.get("headline", {}), indent=2))
    return 0


def _cmd_validate(args: argparse.Namespace) -> int:
    from .experiments.hcipy_validation import run
    from .files import run_folder

    record = {"simulator": args.simulator, "quick": args.quick, "seed": args.seed}
    with run_folder(args.out, record, overwrite=args.overwrite, command=" ".join(["stgpao", *args.argv])):
        results = run(Path(args.out), quick=args.quick, progress=not args.no_progress, seed=args.seed)
    print(f"stgpao validate hcipy -> {args.out}")
    for key in ("open_loop", "closed_loop"):
        if key in results:
            print(key, json.dumps(results[key], indent=2))
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    import time

    from .config import load_config
    from .files import check_output_file, remove_stale_temporaries
    from .telemetry import simulate_telemetry, write_telemetry
    from .telemetry.screens import N_FEATURES

    out = check_output_file(args.out, args.overwrite)  # before the simulation, not after it
    cfg = load_config(args.config)
    remove_stale_temporaries(out)  # of a killed earlier write of this file
    t0 = time.perf_counter()
    tel = simulate_telemetry(
        cfg,
        args.frames,
        engine=args.engine,
        seed=args.seed,
        loop=args.loop,
        gain=args.gain,
        delay=args.delay,
        progress=not args.no_progress,
        remainder=args.remainder,
        max_memory_gb=args.max_memory_gb,
        remainder_features=N_FEATURES if args.remainder_features is None else args.remainder_features,
    )
    path = write_telemetry(args.out, tel, args.format)
    print(
        f"stgpao simulate {args.config}: {tel.n_frames} frames x {tel.n_slopes} slopes, {args.engine} engine, "
        f"{tel.loop} loop, noise variance {tel.truth['noise_variance']:.4g} rad^2/m^2 -> {path} "
        f"({time.perf_counter() - t0:.1f} s)"
    )
    return 0


def _cmd_fit(args: argparse.Namespace) -> int:
    from .estimation.report import parse_fix, parse_frames, run_fit
    from .files import check_output_folder

    check_output_folder(args.out)  # a read-only or file parent is found before the fit, not after it
    layers = args.layers if args.layers == "auto" else _layers_arg(args.layers)
    res = run_fit(
        args.telemetry,
        args.out,
        layers=layers,
        fix=parse_fix(args.fix),
        frames=parse_frames(args.frames),
        progress=not args.no_progress,
        per_slope_noise=args.per_slope_noise,
        overwrite=args.overwrite,
        command=" ".join(["stgpao", *args.argv]),
        uncertainty=args.uncertainty,
        replicas=args.replicas,
        seed=args.seed,
        wfs=args.wfs,
    )
    print(f"stgpao fit {args.telemetry} -> {args.out} ({res.frames_used} frames, {res.dropouts} dropouts, {res.elapsed_s:.1f} s)")
    for line in res.summary_lines():
        print(f"  {line}")
    return 0


def _layers_arg(text: str) -> int:
    try:
        k = int(text)
    except ValueError:
        raise ValueError(f"--layers must be 'auto' or a number of layers >= 1, got {text!r}") from None
    return k


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from .estimation.report import parse_frames
    from .experiments.evaluate import run_evaluate

    res = run_evaluate(
        args.telemetry,
        args.config,
        args.out,
        frames=parse_frames(args.frames),
        progress=not args.no_progress,
        overwrite=args.overwrite,
        command=" ".join(["stgpao", *args.argv]),
        wfs=args.wfs,
        allow_model_mismatch=args.allow_model_mismatch,
    )
    print(f"stgpao evaluate {args.telemetry} --config {args.config} -> {args.out}")
    for group, table in (("config", res["config_priors"]), ("truth", res.get("truth", {}))):
        for prior, v in table.items():
            key, what = ("measured", "measured") if "measured_rad2" in v else ("measured_reconstructed", "measured (LS rec.)")
            print(
                f"  {group:6s} {prior:5s} {what} {v[key + '_rad2']:.5g} rad^2 ({v[key + '_nm']:.1f} nm)"
                f"  predicted (own) {v['predicted_rad2']:.5g} rad^2  expected {v['expected_rad2']:.5g} rad^2"
            )
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from .experiments.compare import DEFAULT_TRAIN_SECONDS, parse_seconds, run_compare

    seconds = DEFAULT_TRAIN_SECONDS if args.train_seconds is None else parse_seconds(args.train_seconds)
    res = run_compare(
        args.train,
        args.test,
        args.out,
        train_seconds=seconds,
        order=args.order,
        delay=args.delay,
        n_modes=args.modes,
        regressors=args.regressors,
        fit_seconds=args.fit_seconds,
        fit_layers=_layers_arg(args.fit_layers) if args.fit_layers != "auto" else "auto",
        window=args.window,
        closed_loop=args.closed_loop,
        closed_loop_frames=args.closed_loop_frames,
        progress=not args.no_progress,
        overwrite=args.overwrite,
        command=" ".join(["stgpao", *args.argv]),
        wfs=args.wfs,
    )
    print(f"stgpao compare --train {args.train} --test {args.test} -> {args.out}/results.json")
    print(res["markdown"], end="")
    return 0


def _cmd_convert(args: argparse.Namespace) -> int:
    from .files import check_output_file
    from .telemetry import convert_telemetry

    out = check_output_file(args.target, args.overwrite, "target")
    tel = convert_telemetry(args.source, out, format=args.format, wfs=args.wfs)
    print(
        f"stgpao convert {args.source} -> {out}: {tel.n_frames} frames x {tel.n_slopes} slopes, {tel.loop} loop, "
        f"{int(tel.dropouts.sum())} dropouts"
    )
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from .controller_file import export_controller

    ctrl = export_controller(
        args.config,
        args.out,
        prior=args.prior,
        telemetry=args.telemetry,
        wfs=args.wfs,
        overwrite=args.overwrite,
        format=args.format,
    )
    print(
        f"stgpao export {args.config} --prior {args.prior} -> {args.out}: R {ctrl.R.shape[0]} x {ctrl.R.shape[1]} "
        f"({ctrl.units.command_unit} per {ctrl.units.slope_unit}), lags {list(ctrl.lags)}, delay {ctrl.delay:g} frames"
    )
    return 0


def _cmd_bank(args: argparse.Namespace) -> int:
    from .bank import build_bank, load_grid
    from .config import load_config

    cfg = load_config(args.config)
    grid = load_grid(args.grid)
    rep = build_bank(
        cfg,
        grid,
        args.out,
        scheduler=args.scheduler,
        workers=args.workers,
        blas_threads=args.blas_threads,
        progress=not args.no_progress,
        echo=print,
        command=" ".join(["stgpao", *args.argv]),
        force=args.force,
    )
    print(
        f"stgpao bank {args.config} --grid {args.grid} -> {args.out}: {rep.n_entries} entries, {rep.computed} computed, "
        f"{rep.skipped} finished before ({rep.elapsed_s:.1f} s)"
    )
    return 0


def _cmd_bank_select(args: argparse.Namespace) -> int:
    from .bank import Bank, conditions_from_fit, fit_system_config
    from .bank.select import FITTED_CONFIG
    from .files import check_output_file, software_version, write_json

    if args.out:
        check_output_file(args.out)
    bank = Bank(args.bank)
    fit_path = Path(args.fit)
    try:
        fit = json.loads(fit_path.read_text())
    except OSError as exc:
        raise ValueError(f"fit file (--fit) {str(fit_path)!r} cannot be read: {exc.strerror or exc}") from None
    except ValueError:
        raise ValueError(f"fit file (--fit) {str(fit_path)!r} is not JSON; give the fit.json written by `stgpao fit`") from None
    if not isinstance(fit, dict):
        raise ValueError(f"fit file (--fit) {str(fit_path)!r} is not a fit.json record")
    fit_config = fit_system_config(fit_path)
    query, missing = conditions_from_fit(bank, fit, fit_config=fit_config)
    if not query:
        raise ValueError(f"the fit measures none of the bank's axes {bank.grid.names}")
    entry = bank.nearest(query)
    entry.verify()  # never print an entry whose file is gone or edited
    dist = bank.distance(query, entry)
    print(f"stgpao bank-select {args.bank} --fit {args.fit}: entry {entry.id} at distance {dist:.3f} (grid steps)")
    if fit_config is None:
        print(
            f"  note: no {FITTED_CONFIG} beside the fit file, so the fit's telescope, sensor and DM were not "
            "compared with the bank's"
        )
    for axis in bank.grid.names:
        measured = f"{query[axis]:.4g}" if axis in query else "not measured by the fit"
        print(f"  {axis:18s} entry {entry.conditions[axis]!s:>10}   fit {measured}")
    if args.out:
        write_json(
            args.out,
            {
                "bank": str(args.bank),
                "fit": str(args.fit),
                "entry": entry.id,
                "file": str(entry.path),
                "conditions": entry.conditions,
                "measured": query,
                "not_measured": missing,
                "distance": dist,
                "version": software_version(),
            },
        )
        print(f"  -> {args.out}")
    return 0


_WFS_HELP = "the Shack-Hartmann (AOT uid) to read from an AOT file that holds several"
_OVERWRITE_HELP = "replace an earlier run in --out (its files are removed first); without it such a folder is refused"
_NO_PROGRESS_HELP = "no progress bars (for logs and batch jobs); the results are the same"


def _run_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)
    parser.add_argument("--force", action="store_true", help="run even if the estimated peak memory exceeds the memory available")
    parser.add_argument(
        "--dry-run", action="store_true", help="print the sizes, the estimated peak memory and time; compute nothing"
    )


def build_parser() -> argparse.ArgumentParser:
    """The ``stgpao`` argument parser."""
    from .version import __version__

    p = argparse.ArgumentParser(
        prog="stgpao",
        description="Predictive wavefront control with spatiotemporal Gaussian processes (FF-GP, WAFF-GP, S-GP).",
    )
    p.add_argument("--version", action="version", version=f"stgpao {__version__}")
    p.add_argument("--debug", action="store_true", help="show the Python traceback of an error (default: one line)")
    sub = p.add_subparsers(dest="command", required=True)

    _add_study_commands(sub)
    _add_telemetry_commands(sub)
    _add_controller_commands(sub)
    _add_file_commands(sub)
    return p


def _add_study_commands(sub: argparse._SubParsersAction) -> None:
    """Subcommands of the prediction study: demo, run, config, reproduce, validate."""
    d = sub.add_parser("demo", help="run the built-in default: the paper's system at S=4, S/N=100, p=5, delay 2")
    d.add_argument("--out", default="stgpao-demo", help="output folder (default ./stgpao-demo)")
    d.add_argument("--quick", action="store_true", help="a reduced 8x8-lenslet system (seconds)")
    d.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    d.add_argument("--fits", action="store_true", help="also write the float32 reconstructors as FITS (astropy)")
    _run_options(d)
    d.set_defaults(func=_cmd_demo)

    r = sub.add_parser("run", help="run the prediction study for a system described in a TOML file")
    r.add_argument("config", help="TOML configuration (see `stgpao config`)")
    r.add_argument("--out", default="stgpao-run", help="output folder (default ./stgpao-run)")
    r.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    r.add_argument("--fits", action="store_true", help="also write the float32 reconstructors as FITS (astropy)")
    _run_options(r)
    r.set_defaults(func=_cmd_run)

    c = sub.add_parser("config", help="print the default configuration as TOML (a template for `stgpao run`)")
    c.set_defaults(func=_cmd_config)

    rep = sub.add_parser("reproduce", help="reproduce the paper's numerical experiments (sections 5.2-5.4)")
    rep.add_argument("experiment", choices=["variance", "discretization", "history", "greedy", "all"])
    rep.add_argument("--out", required=True, help="output folder")
    rep.add_argument("--quick", action="store_true", help="reduced size for tests (under a minute)")
    rep.add_argument(
        "--waff-speed",
        default="vector_mean",
        help="WAFF-GP speed: vector_mean (|Cn2-weighted mean wind|, the paper's, default), mean_speed, moment_53, optimal, m/s",
    )
    rep.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    rep.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)
    rep.set_defaults(func=_cmd_reproduce)

    v = sub.add_parser("validate", help="validate against an independent simulator")
    v.add_argument("simulator", choices=["hcipy"])
    v.add_argument("--out", required=True, help="output folder")
    v.add_argument("--quick", action="store_true", help="reduced size for tests")
    v.add_argument("--seed", type=int, default=0, help="random seed")
    v.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    v.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)
    v.set_defaults(func=_cmd_validate)


def _add_telemetry_commands(sub: argparse._SubParsersAction) -> None:
    """Subcommands on telemetry: simulate, fit, evaluate."""
    sm = sub.add_parser("simulate", help="simulate WFS telemetry (HDF5) of the system and atmosphere in a TOML file")
    sm.add_argument("config", help="TOML configuration (see `stgpao config`)")
    sm.add_argument("--frames", type=int, required=True, help="number of frames (period atmosphere.dt)")
    sm.add_argument("--out", required=True, help="telemetry file to write (HDF5; AOT FITS for a .fits name or --format aot)")
    sm.add_argument("--format", choices=["hdf5", "aot"], help="file layout (default: aot for .fits/.fit/.fts, else hdf5)")
    sm.add_argument(
        "--engine",
        choices=["stgpao", "hcipy"],
        default="stgpao",
        help="stgpao: linear sensor on exact translating screens; hcipy: physical Shack-Hartmann (open or closed loop; needs stgpao[hcipy])",
    )
    sm.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    sm.add_argument("--loop", choices=["open", "closed"], default="open", help="open loop, or an integrator driving the DM")
    sm.add_argument("--gain", type=float, default=0.5, help="closed-loop integrator gain (default 0.5)")
    sm.add_argument("--delay", type=int, default=2, help="closed-loop delay in frames (default 2)")
    sm.add_argument(
        "--remainder",
        choices=["frozen", "white", "none"],
        default="frozen",
        help="the power beyond the screens' band: frozen with each layer (default), "
        "an independent draw per frame (white), or left out (none); stgpao engine only",
    )
    # the default is stgpao.telemetry.screens.N_FEATURES, not imported here: `stgpao --help` stays light
    sm.add_argument(
        "--remainder-features",
        type=int,
        default=None,
        metavar="M",
        help="random Fourier features per layer of the frozen remainder (default 1024; more: finer-scale "
        "statistics closer to von Karman, at a cost linear in M)",
    )
    sm.add_argument(
        "--max-memory-gb",
        type=float,
        default=None,
        metavar="GIB",
        help="refuse a simulation estimated above this memory (GiB; default: the memory available, cgroup limits included)",
    )
    sm.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    sm.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    sm.set_defaults(func=_cmd_simulate)

    ft = sub.add_parser("fit", help="estimate the turbulence layers, r0, L0 and slope noise from WFS telemetry (HDF5)")
    ft.add_argument("telemetry", help="telemetry file (HDF5, `stgpao simulate` layout)")
    ft.add_argument("--out", required=True, help="output folder: fit.json, fitted.toml, fit.h5, figures")
    ft.add_argument("--wfs", metavar="NAME", help=_WFS_HELP)
    ft.add_argument("--layers", default="auto", help="number of layers K, or 'auto' (held-out prediction error; default)")
    ft.add_argument(
        "--fix",
        action="append",
        metavar="NAME=VALUE",
        help="hold a parameter fixed, e.g. L0=20; 'none' fits L0 (default: L0 fitted where the "
        "held-out prediction error resolves it, else held at 20 m)",
    )
    ft.add_argument("--frames", metavar="A:B", help="use frames A..B-1 only (either side may be empty)")
    ft.add_argument("--per-slope-noise", action="store_true", help="also estimate a noise variance per slope")
    ft.add_argument(
        "--uncertainty",
        choices=["jackknife", "bootstrap"],
        default="jackknife",
        help="1-sigma from a block jackknife (fast, a lower bound; default) or a parametric bootstrap "
        "(replicas simulated from the fit: the whole sampling error, one simulation and refit each)",
    )
    ft.add_argument("--replicas", type=int, default=10, help="bootstrap replicas (default 10)")
    ft.add_argument("--seed", type=int, default=0, help="seed of the bootstrap replicas (default 0)")
    ft.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)
    ft.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    ft.set_defaults(func=_cmd_fit)

    ev = sub.add_parser("evaluate", help="apply the predictors of a config to telemetry: measured vs predicted DM-space residual")
    ev.add_argument("telemetry", help="telemetry file (HDF5)")
    ev.add_argument("--config", required=True, help="TOML configuration whose predictors to apply (e.g. a fitted.toml)")
    ev.add_argument("--out", required=True, help="output folder: evaluate.json")
    ev.add_argument("--wfs", metavar="NAME", help=_WFS_HELP)
    ev.add_argument("--frames", metavar="A:B", help="evaluate on frames A..B-1 only (e.g. held-out telemetry)")
    ev.add_argument(
        "--allow-model-mismatch",
        action="store_true",
        help="accept a sensor model or discretization (wfs S, model, noise) other than the file's, for a "
        "model-error study; the differing fields are recorded in evaluate.json",
    )
    ev.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)
    ev.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    ev.set_defaults(func=_cmd_evaluate)


def _add_file_commands(sub: argparse._SubParsersAction) -> None:
    """Subcommands on files: convert (telemetry layouts), export (the controller for an RTC)."""
    cv = sub.add_parser("convert", help="convert telemetry between stgpao's HDF5 layout and AOT FITS (either way)")
    cv.add_argument("source", help="telemetry file to read (HDF5 or AOT FITS, recognised by its content)")
    cv.add_argument("target", help="file to write (AOT FITS for .fits/.fit/.fts or --format aot, else HDF5)")
    cv.add_argument("--format", choices=["hdf5", "aot"], help="layout of the target (default: by its suffix)")
    cv.add_argument("--wfs", metavar="NAME", help=_WFS_HELP)
    cv.add_argument("--overwrite", action="store_true", help="replace an existing target")
    cv.set_defaults(func=_cmd_convert)

    ex = sub.add_parser("export", help="write a predictor of a configuration as a controller file for an RTC (FITS)")
    ex.add_argument("config", help="TOML configuration (e.g. the fitted.toml of `stgpao fit`): system, atmosphere, lags, delay")
    ex.add_argument("--out", required=True, help="controller file to write (FITS)")
    ex.add_argument("--prior", default="ff", help="predictor to export: ff (default), waff, mix or sgp")
    ex.add_argument(
        "--telemetry",
        help="the telemetry the system came from: R is written in its units (an AOT file's slope unit and metres of DM surface)",
    )
    ex.add_argument("--wfs", metavar="NAME", help=_WFS_HELP)
    ex.add_argument(
        "--format",
        choices=["fits", "aot"],
        default="fits",
        help="fits (default: R with its lags and conventions) or aot (an AOT control loop; one-frame controllers)",
    )
    ex.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    ex.set_defaults(func=_cmd_export)


def _add_controller_commands(sub: argparse._SubParsersAction) -> None:
    """Subcommands that compare and bank controllers: compare, bank, bank-select."""
    cp = sub.add_parser("compare", help="EOF, integrators and the GP predictors side by side on the same test telemetry")
    cp.add_argument("--train", required=True, help="training telemetry (HDF5): EOF, integrators and the GP fit learn from it")
    cp.add_argument("--test", required=True, help="test telemetry of the same system, with truth/dm_coefficients")
    cp.add_argument("--out", required=True, help="output folder: results.json, results.md, figures")
    cp.add_argument("--wfs", metavar="NAME", help=_WFS_HELP)
    cp.add_argument("--train-seconds", metavar="T1,T2,...", help="EOF training lengths in s (default 0.5,1,2,5,10,20)")
    cp.add_argument("--fit-seconds", type=float, default=2.0, help="training seconds the GP fit uses (default 2)")
    cp.add_argument("--fit-layers", default="auto", help="layers of the GP fit: K or 'auto' (default)")
    cp.add_argument("--order", type=int, default=5, help="past frames of every predictor (default 5)")
    cp.add_argument("--delay", type=int, default=2, help="frames predicted ahead (default 2)")
    cp.add_argument("--modes", type=int, help="KL modes of the EOF filter (default all)")
    cp.add_argument("--regressors", choices=["modal", "slopes"], default="modal", help="EOF regressors (default modal)")
    cp.add_argument(
        "--window",
        type=float,
        metavar="SECONDS",
        help="also retrain EOF and refit the GP on a sliding window of the test telemetry",
    )
    cp.add_argument(
        "--closed-loop",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="also run the best of each kind in the HCIPy closed loop (needs stgpao[hcipy])",
    )
    cp.add_argument("--closed-loop-frames", type=int, default=200, help="scored closed-loop frames (default 200)")
    cp.add_argument("--overwrite", action="store_true", help=_OVERWRITE_HELP)
    cp.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    cp.set_defaults(func=_cmd_compare)

    bk = sub.add_parser("bank", help="build a bank of reconstructors over a grid of conditions (Dask; resumable)")
    bk.add_argument("config", help="TOML configuration: the system, priors, frames and delay of every entry")
    bk.add_argument(
        "--grid",
        required=True,
        help="TOML file with one [grid] table: axes r0, snr, speed_scale, direction_offset, dotted config keys",
    )
    bk.add_argument("--out", required=True, help="bank folder (a rerun skips the finished entries)")
    bk.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler (default: a local cluster)")
    bk.add_argument(
        "--workers", type=int, help="local worker processes (default: the cores; 0: no cluster, one task after another)"
    )
    bk.add_argument("--blas-threads", type=int, help="BLAS threads per task (default: cores // workers; 1 on a scheduler)")
    bk.add_argument(
        "--force", action="store_true", help="build a grid of more points than the default limit (each point is seconds of work)"
    )
    bk.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    bk.set_defaults(func=_cmd_bank)

    bs = sub.add_parser("bank-select", help="the bank entry nearest to the conditions of a telemetry fit (fit.json)")
    bs.add_argument("bank", help="bank folder (stgpao bank)")
    bs.add_argument("--fit", required=True, help="fit.json written by `stgpao fit`")
    bs.add_argument("--out", help="also write the choice as JSON")
    bs.set_defaults(func=_cmd_bank_select)


def _error_line(exc: BaseException) -> str:
    """One line describing an error a bad input caused."""
    if isinstance(exc, OSError) and exc.strerror:
        where = f" {str(exc.filename)!r}" if exc.filename is not None else ""
        text = f"{exc.strerror}:{where}"
    elif isinstance(exc, MemoryError):
        text = (
            f"out of memory ({exc or 'an allocation failed'}); use fewer past frames, fewer lenslets or a lower "
            "wfs.S (`stgpao run CONFIG --dry-run` prints the estimate)"
        )
    elif isinstance(exc, (OverflowError, ZeroDivisionError, FloatingPointError)):
        text = f"a value is too extreme for the computation ({type(exc).__name__}: {exc}); check the configuration"
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(text.split())


#: Errors that bad input (configuration, paths, sizes) can cause: one line and exit code 2.
_INPUT_ERRORS = (ValueError, OSError, ArithmeticError, MemoryError)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``stgpao`` command.

    An error caused by the input (a bad value, a path, a system too large)
    is reported as one line ``stgpao: error: ...`` with exit code 2; any other
    error as ``stgpao: internal error: ...`` with exit code 1.  ``--debug``
    shows the traceback instead.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    # The command line only writes figures to files: a non-interactive backend unless the user chose one.
    os.environ.setdefault("MPLBACKEND", "Agg")
    args = build_parser().parse_args(argv)
    args.argv = argv
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        if args.debug:
            raise
        print("stgpao: interrupted", file=sys.stderr)
        return 130
    except _INPUT_ERRORS as exc:
        if args.debug:
            raise
        print(f"stgpao: error: {_error_line(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:  # a bug, not the input: say so, without a traceback unless --debug
        if args.debug:
            raise
        print(
            f"stgpao: internal error: {type(exc).__name__}: {_error_line(exc)} (run with --debug for the traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
