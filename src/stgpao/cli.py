"""Command-line interface: ``stgpao demo | run | config | reproduce | validate | simulate``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

__all__ = ["main", "QUICK_OVERRIDES"]

#: What ``--quick`` changes in a configuration: a small telescope for tests and smoke runs.
QUICK_OVERRIDES = {"telescope": {"n_lenslets": 8, "diameter": 1.6}, "model": {"n_angles": 16}}


def _headline(summary: dict) -> str:
    lines = []
    if "gain_dm" in summary:
        for p, g in summary["gain_dm"].items():
            lines.append(f"  gain_dm {p:5s} median {g['median']:.3f}  [{g['min']:.3f}, {g['max']:.3f}]")
    for p, v in summary.get("rms_dm_nm", {}).items():
        lines.append(f"  rms_dm  {p:9s} {v:8.2f} nm")
    lines.append(f"  elapsed {summary.get('elapsed_s', float('nan')):.1f} s")
    return "\n".join(lines)


def _cmd_demo(args: argparse.Namespace) -> int:
    from .config import validate_config
    from .experiments.prediction import run_prediction

    cfg = validate_config(QUICK_OVERRIDES if args.quick else {})
    summary = run_prediction(cfg, args.out, progress=not args.no_progress, fits=args.fits)
    print(f"stgpao demo: the paper's system at S={cfg['wfs']['S']}, S/N={cfg['wfs']['snr']:g} -> {args.out}")
    print(_headline(summary))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from .config import load_config
    from .experiments.prediction import run_prediction

    cfg = load_config(args.config)
    summary = run_prediction(cfg, args.out, progress=not args.no_progress, fits=args.fits)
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
    results = run(args.experiment, Path(args.out), quick=args.quick, progress=not args.no_progress, waff_speed=speed)
    print(f"stgpao reproduce {args.experiment} -> {args.out}")
    print(json.dumps(results.get("headline", {}), indent=2))
    return 0


def _cmd_validate(args: argparse.Namespace) -> int:
    from .experiments.hcipy_validation import run

    results = run(Path(args.out), quick=args.quick, progress=not args.no_progress, seed=args.seed)
    print(f"stgpao validate hcipy -> {args.out}")
    for key in ("open_loop", "closed_loop"):
        if key in results:
            print(key, json.dumps(results[key], indent=2))
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    import time

    from .config import load_config
    from .telemetry import simulate_telemetry, write_telemetry

    cfg = load_config(args.config)
    t0 = time.perf_counter()
    tel = simulate_telemetry(
        cfg, args.frames, engine=args.engine, seed=args.seed, loop=args.loop, gain=args.gain, delay=args.delay,
        progress=not args.no_progress,
    )
    path = write_telemetry(args.out, tel)
    print(
        f"stgpao simulate {args.config}: {tel.n_frames} frames x {tel.n_slopes} slopes, {args.engine} engine, "
        f"{tel.loop} loop, noise variance {tel.truth['noise_variance']:.4g} rad^2/m^2 -> {path} "
        f"({time.perf_counter() - t0:.1f} s)"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``stgpao`` argument parser."""
    from . import __version__

    p = argparse.ArgumentParser(
        prog="stgpao",
        description="Predictive wavefront control with spatiotemporal Gaussian processes (FF-GP, WAFF-GP, S-GP).",
    )
    p.add_argument("--version", action="version", version=f"stgpao {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run the built-in default: the paper's system at S=4, S/N=100, p=5, delay 2")
    d.add_argument("--out", default="stgpao-demo", help="output folder (default ./stgpao-demo)")
    d.add_argument("--quick", action="store_true", help="a reduced 8x8-lenslet system (seconds)")
    d.add_argument("--no-progress", action="store_true", help="no progress bar")
    d.add_argument("--fits", action="store_true", help="also write the float32 reconstructors as FITS (astropy)")
    d.set_defaults(func=_cmd_demo)

    r = sub.add_parser("run", help="run the prediction study for a system described in a TOML file")
    r.add_argument("config", help="TOML configuration (see `stgpao config`)")
    r.add_argument("--out", default="stgpao-run", help="output folder (default ./stgpao-run)")
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--fits", action="store_true", help="also write the float32 reconstructors as FITS (astropy)")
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
        help="WAFF-GP speed: vector_mean (|Cn2-weighted mean wind velocity|, default), mean_speed, or m/s",
    )
    rep.add_argument("--no-progress", action="store_true")
    rep.set_defaults(func=_cmd_reproduce)

    v = sub.add_parser("validate", help="validate against an independent simulator")
    v.add_argument("simulator", choices=["hcipy"])
    v.add_argument("--out", required=True, help="output folder")
    v.add_argument("--quick", action="store_true", help="reduced size for tests")
    v.add_argument("--seed", type=int, default=0, help="random seed")
    v.add_argument("--no-progress", action="store_true")
    v.set_defaults(func=_cmd_validate)

    sm = sub.add_parser("simulate", help="simulate WFS telemetry (HDF5) of the system and atmosphere in a TOML file")
    sm.add_argument("config", help="TOML configuration (see `stgpao config`)")
    sm.add_argument("--frames", type=int, required=True, help="number of frames (period atmosphere.dt)")
    sm.add_argument("--out", required=True, help="telemetry file to write (HDF5)")
    sm.add_argument("--engine", choices=["stgpao", "hcipy"], default="stgpao",
                    help="stgpao: linear sensor on exact translating screens; hcipy: physical Shack-Hartmann (open loop)")
    sm.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    sm.add_argument("--loop", choices=["open", "closed"], default="open", help="open loop, or an integrator driving the DM")
    sm.add_argument("--gain", type=float, default=0.5, help="closed-loop integrator gain (default 0.5)")
    sm.add_argument("--delay", type=int, default=2, help="closed-loop delay in frames (default 2)")
    sm.add_argument("--no-progress", action="store_true")
    sm.set_defaults(func=_cmd_simulate)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``stgpao`` command."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ValueError as exc:
        print(f"stgpao: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
