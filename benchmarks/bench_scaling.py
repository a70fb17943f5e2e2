"""How stgpao's time and memory grow: N = 8…40 lenslets (S = 4, p = 5) and p = 1…16 at N = 40.

Each point is the end-to-end DM-space computation of ``bench_xao40`` (tables,
``C_WW`` factorised in place, ``R_DM`` in float32 and the posterior variance
map) from nothing cached, on telescopes of the paper's 0.2 m pitch
(``D = 0.2 N``, 14 % obstruction), the paper's seven FF layers.  Peak memory
is the process's own maximum resident set during the point (high-water mark
reset between points).  For the N sweep the Cholesky floor of each size is
timed too.  Growth exponents are least-squares slopes in log–log, over all
points and over the largest three; a PNG shows both sweeps.

The p sweep at N = 40 is long (p = 16 alone is a 39,680² ``C_WW``, 12.6 GB):
``--p-list`` picks the histories (default 1…16, about 25 minutes on 2 cores);
``--sweep N`` runs only the N sweep (about 3 minutes).

Run: ``python benchmarks/bench_scaling.py --json out/scaling.json``
(``--sweep N`` for the quick part, ``--p-list 1 2 4 8`` for a shorter p sweep).
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


import _common as C  # noqa: E402
from bench_xao40 import cholesky_floor, run_stgpao  # noqa: E402


def exponents(x: list[float], y: list[float]) -> dict:
    """Power-law exponents of ``y(x)`` over all points and over the largest three."""
    out = {"all": C.fit_power_law(x, y)[0] if len(x) >= 2 else None}
    out["largest3"] = C.fit_power_law(x[-3:], y[-3:])[0] if len(x) >= 3 else None
    return out


def sweep_point(N: int, p: int, floor: bool) -> dict:
    info, R, var = run_stgpao(N, 0.2 * N, p)
    del R, var
    gc.collect()
    if floor:
        info.update(cholesky_floor(N, 0.2 * N, p))
        info["ratio_to_floor"] = info["total_s"] / info["cholesky_floor_s"]
    info.update({"N": N, "p": p, "loadavg_1min": os.getloadavg()[0]})
    print(
        f"  N={N:3d} p={p:2d}: 2pM={info['n_data']:6d}  {info['total_s']:8.2f} s  peak {info['peak_gb']:.2f} GB"
        f"  (load {info['loadavg_1min']:.2f})",
        flush=True,
    )
    return info


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from stgpao.files import save_figure

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, key, xlabel in ((axes[0], "N_sweep", "lenslets across N (S=4, p=5)"), (axes[1], "p_sweep", "history p (N=40)")):
        pts = results.get(key, {}).get("points", [])
        if not pts:
            ax.set_visible(False)
            continue
        x = [q["N"] if key == "N_sweep" else q["p"] for q in pts]
        ax.loglog(x, [q["total_s"] for q in pts], "o-", label="stgpao total (s)")
        if key == "N_sweep":
            ax.loglog(x, [q["cholesky_floor_s"] for q in pts], "s--", label="one Cholesky of C_WW (s)")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("seconds")
        ax.grid(True, which="both", alpha=0.3)
        ax2 = ax.twinx()
        ax2.loglog(x, [q["peak_gb"] for q in pts], "^:", color="tab:red", label="peak RSS (GB)")
        ax2.set_ylabel("peak resident set (GB)", color="tab:red")
        e = results[key]["time_exponent"]["largest3"] or results[key]["time_exponent"]["all"]
        ax.set_title(f"{key.replace('_', ' ')}: time ∝ {'N' if key == 'N_sweep' else 'p'}^{e:.2f}")
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, loc="upper left", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--png", default=None, help="plot path (default: the JSON path with .png)")
    ap.add_argument("--sweep", choices=["N", "p", "both"], default="both")
    ap.add_argument("--N-list", type=int, nargs="+", default=[8, 16, 24, 32, 40])
    ap.add_argument("--p-list", type=int, nargs="+", default=list(range(1, 17)))
    ap.add_argument("--p-N", type=int, default=40, help="N of the p sweep (default 40)")
    ap.add_argument("--tiny", action="store_true", help="smoke test: N 4 6 8, p 1 2 at N=8")
    args = ap.parse_args(argv)
    if args.tiny:
        args.N_list, args.p_list, args.p_N = [4, 6, 8], [1, 2, 3], 8
    png = Path(args.png) if args.png else Path(args.json).with_suffix(".png")
    C.header(f"bench_scaling sweep={args.sweep}")
    results: dict = {}
    if args.sweep in ("N", "both"):
        pts = [sweep_point(N, 5, floor=True) for N in args.N_list]
        results["N_sweep"] = {
            "p": 5,
            "points": pts,
            "time_exponent": exponents([q["N"] for q in pts], [q["total_s"] for q in pts]),
            "time_exponent_vs_n_data": exponents([q["n_data"] for q in pts], [q["total_s"] for q in pts]),
            "peak_exponent": exponents([q["N"] for q in pts], [q["peak_gb"] for q in pts]),
        }
        C.write_results(args.json, results, vars(args))
    if args.sweep in ("p", "both"):
        pts = []
        results["p_sweep"] = {"N": args.p_N, "points": pts}
        for p in args.p_list:
            pts.append(sweep_point(args.p_N, p, floor=False))
            results["p_sweep"]["time_exponent"] = exponents([q["p"] for q in pts], [q["total_s"] for q in pts])
            results["p_sweep"]["peak_exponent"] = exponents([q["p"] for q in pts], [q["peak_gb"] for q in pts])
            C.write_results(args.json, results, vars(args))  # partial results survive an interrupted sweep
    for key, var in (("N_sweep", "N"), ("p_sweep", "p")):
        if key not in results:
            continue
        pts = results[key]["points"]
        cols = ["N", "p", "2pM", "total_s", "peak_GB", "load"] + (["floor_s", "x_floor"] if key == "N_sweep" else [])
        C.print_table(
            cols,
            [
                [q["N"], q["p"], q["n_data"], q["total_s"], q["peak_gb"], q["loadavg_1min"]]
                + ([q["cholesky_floor_s"], q["ratio_to_floor"]] if key == "N_sweep" else [])
                for q in pts
            ],
            title=f"{key}: time exponent in {var}: {results[key]['time_exponent']}",
        )
    results["plot"] = str(png)
    plot(results, png)
    C.write_results(args.json, results, vars(args))
    print(f"wrote {args.json} and {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
