"""``stgpao compare``: predictive controllers side by side on the same telemetry.

On test telemetry with true DM coefficients (simulated, ``truth/dm_coefficients``)
every controller is scored by the same measured DM-space residual: the
frame and node average of ``(Π H (c* − ĉ))²`` over the same target frames
(:func:`stgpao.endtoend.open_loop.dm_residual_variance`), open loop:

* ``integrator``: the plain integrator at its best gain and leak on the
  training telemetry, run on the test telemetry's pseudo-open-loop slopes
  (:mod:`stgpao.controllers.integrator`: the linear-sensor closed loop);
* ``modal_integrator``: per-KL-mode gains from the training spectra
  (Gendron & Léna), the noise propagated from the fitted slope noise;
* ``sgp``, ``waff_fit``, ``ff_fit``: S-GP reconstruct-and-hold, WAFF-GP and
  FF-GP built from the fit of the training telemetry
  (:func:`stgpao.estimation.fit_telemetry` on its first ``fit_seconds``);
* ``ff_truth``: FF-GP of the true atmosphere and noise (the file's ``truth``);
* ``eof``: the EOF predictor (:mod:`stgpao.controllers.eof`) trained on the
  first ``T`` seconds of the training telemetry, for each ``T``.

All controllers share the latest-frame reconstructor ``R₀`` (the fitted
S-GP one) and the KL modes of the fitted S-GP prior; the GP predictors and
EOF use the latest ``order`` frames and predict ``delay`` frames ahead.

With ``window`` (seconds) the test telemetry is also cut into segments:
before each segment, EOF is retrained and the GP refitted on the preceding
``window`` seconds of the test telemetry itself (a sliding window), and both
are scored on the segment beside the controllers trained once on the
training file: the case of a wind that turns during the test.

``closed_loop`` runs the best of each kind in the HCIPy closed loop
(:func:`run_closed_loop_comparison`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..atmosphere import rad_to_nm
from ..files import atomic_path, check_output_folder, run_folder, save_figure, software_version, write_json

__all__ = ["DEFAULT_TRAIN_SECONDS", "CompareSettings", "run_compare", "parse_seconds", "markdown_tables"]

#: Training lengths (s) of the EOF curve.
DEFAULT_TRAIN_SECONDS: tuple[float, ...] = (0.5, 1.0, 2.0, 5.0, 10.0, 20.0)
_WARMUP = 50  # frames before the first scored target (the integrators' transient)
_INTEGRATOR_TUNING_FRAMES = 5000  # at most this many training frames tune the plain integrator
LABELS = {
    "integrator": "integrator (best gain)",
    "modal_integrator": "modal-gain integrator",
    "sgp": "S-GP hold",
    "waff_fit": "WAFF-GP (fit)",
    "ff_fit": "FF-GP (fit)",
    "ff_truth": "FF-GP (truth)",
    "eof": "EOF",
    "reconstruction": "latest-frame reconstruction, no delay (reference)",
}


def parse_seconds(text: str) -> tuple[float, ...]:
    """``"0.5,1,2"`` → (0.5, 1.0, 2.0); each a positive finite number of seconds."""
    out = []
    for part in str(text).split(","):
        try:
            v = float(part)
        except ValueError:
            raise ValueError(f"--train-seconds must be comma-separated positive seconds, e.g. 0.5,1,2; got {text!r}") from None
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"--train-seconds must be comma-separated positive seconds, e.g. 0.5,1,2; got {text!r}")
        out.append(v)
    return tuple(out)


def _key(seconds: float) -> str:
    return f"{seconds:g}"


class _Scorer:
    """The common target frames of the test telemetry and the DM-space residual of any controller on them."""

    def __init__(
        self,
        system,
        slopes: NDArray[np.float64],
        truth_dm: NDArray[np.float64],
        order: int,
        delay: int,
        start: int = 0,
        stop: int | None = None,
    ) -> None:
        from ..lags import evaluable_frames

        self.fit = system.dm_least_squares()
        self.slopes, self.truth_dm, self.delay = slopes, truth_dm, delay
        self.lam = system.atmosphere.wavelength
        stop = slopes.shape[0] if stop is None else stop
        ok = np.isfinite(slopes).all(axis=1)
        self.frames = evaluable_frames(ok, tuple(range(order)), delay, max(start, _WARMUP - delay), stop)
        if self.frames.size == 0:
            raise ValueError(f"the test telemetry has no frame with {order + delay} valid frames around it after the warm-up")

    def entry(self, var: float) -> dict[str, float]:
        return {
            "residual_nm": float(rad_to_nm(math.sqrt(max(var, 0.0)), self.lam)),
            "residual_rad2": float(var),
            "frames": int(self.frames.size),
        }

    def predictor(self, R: NDArray[np.float64], lags: tuple[int, ...]) -> dict[str, float]:
        from ..endtoend.open_loop import PredictorSpec, dm_residual_variance

        spec = PredictorSpec("c", R, tuple(lags), np.zeros(0), np.zeros(0))
        vmap, _ = dm_residual_variance(spec, self.slopes, self.truth_dm, self.fit, self.frames, self.delay)
        return self.entry(float(np.mean(vmap)))

    def commands(self, commands: NDArray[np.float64]) -> dict[str, float]:
        """Score the commands in force (T, n_act): target frame ``k + d`` against ``commands[k + d]``."""
        t = self.frames + self.delay
        acc = 0.0
        for a in range(0, t.size, 1000):
            tt = t[a : a + 1000]
            acc += float(np.sum(self.fit.surface(self.truth_dm[tt] - commands[tt]) ** 2))
        return self.entry(acc / (t.size * self.fit.n))


def _gp_reconstructors(system, order: int, delay: int) -> dict[str, tuple[NDArray[np.float64], tuple[int, ...]]]:
    from .evaluate import predictor_specs

    specs = predictor_specs(system, ["sgp", "waff", "ff"], tuple(range(order)), float(delay))
    return {k: (v.R, v.lags) for k, v in specs.items()}


def _fitted_system(tel, frames: slice, progress: bool, layers: int | str = "auto"):
    from ..config import build_system
    from ..estimation import fit_telemetry

    t0 = time.time()
    fit = fit_telemetry(tel, layers=layers, frames=frames, progress=progress)
    system = build_system(fit.to_config())
    record = {
        "frames": [frames.start, frames.stop],
        "seconds": (frames.stop - frames.start) * tel.dt,
        "layers": [l.to_dict() for l in fit.layers],
        "r0_m": fit.r0_m,
        "L0_m": fit.L0_m,
        "noise_variance_rad2_per_m2": fit.noise_variance,
        "elapsed_s": time.time() - t0,
    }
    return system, record


def _modal_noise(system, R0: NDArray[np.float64], basis) -> NDArray[np.float64]:
    """Noise variance of each modal coefficient ``P R₀ n`` for the system's (fitted) slope noise (rad²)."""
    w = system.wfs().slope_noise_variance(system.noise_variance)
    PR = basis.projection @ R0
    return (PR**2) @ w


def _train_eofs(slopes, R0, basis, seconds, dt, order, delay, regressors, progress) -> dict[str, Any]:
    from tqdm.auto import tqdm

    from ..controllers.eof import train_eof

    out: dict[str, Any] = {}
    for sec in tqdm(seconds, desc="EOF training", disable=not progress, leave=False):
        n = int(round(sec / dt))
        if n > slopes.shape[0]:
            out[_key(sec)] = None
            continue
        t0 = time.time()
        eof = train_eof(slopes[:n], R0, basis, order=order, delay=delay, regressors=regressors)
        out[_key(sec)] = (eof, time.time() - t0)
    return out


@dataclass(frozen=True)
class CompareSettings:
    """What :func:`run_compare` runs (``stgpao compare``'s options).

    Parameters
    ----------
    train_seconds : tuple of float
        EOF training lengths (s); lengths beyond the training file are reported as skipped.
    order : int
        Past frames ``p`` of every predictor.
    delay : int
        Frames ahead ``d`` of every predictor.
    n_modes : int or None
        KL modes of the EOF filter (default: all).
    regressors : "modal" or "slopes"
        What EOF regresses on (:func:`stgpao.controllers.eof.train_eof`).
    fit_seconds : float
        Seconds of training telemetry the GP fit uses (from the start).
    fit_layers : "auto" or int
        Layers of the GP fit (:func:`stgpao.estimation.fit_telemetry`).
    window : float or None
        Sliding-window retraining on the test telemetry (s), or none.
    closed_loop : bool
        Also run the HCIPy closed loop (needs ``stgpao[hcipy]``), ``closed_loop_frames`` scored frames
        after 50 of warm-up, for the best integrator (the better one in open loop), FF-GP fitted and of
        the truth, and EOF trained on the longest length.
    closed_loop_frames : int
        Scored frames of the closed loop.
    """

    train_seconds: tuple[float, ...] = DEFAULT_TRAIN_SECONDS
    order: int = 5
    delay: int = 2
    n_modes: int | None = None
    regressors: str = "modal"
    fit_seconds: float = 2.0
    fit_layers: int | str = "auto"
    window: float | None = None
    closed_loop: bool = False
    closed_loop_frames: int = 200

    def checked(self) -> "CompareSettings":
        """The same settings as plain numbers, training lengths sorted (ValueError naming the setting)."""
        from ..checks import check_int, check_positive

        if self.regressors not in ("modal", "slopes"):
            raise ValueError(f"regressors must be 'modal' or 'slopes', got {self.regressors!r}")
        if not self.train_seconds:
            raise ValueError("train_seconds must list at least one training length (s)")
        return dataclasses.replace(
            self,
            order=check_int("order", self.order, 1),
            delay=check_int("delay", self.delay, 1),
            fit_seconds=check_positive("fit_seconds", self.fit_seconds),
            train_seconds=tuple(sorted(check_positive("train_seconds", s) for s in self.train_seconds)),
            window=None if self.window is None else check_positive("window", self.window),
            n_modes=None if self.n_modes is None else check_int("n_modes", self.n_modes, 1),
            closed_loop_frames=check_int("closed_loop_frames", self.closed_loop_frames, 1),
        )


@dataclass
class _Run:
    """One comparison: its settings, the two telemetry files, their slopes and the parts every controller shares."""

    cs: CompareSettings
    tr: Any
    te: Any
    s_tr: NDArray[np.float64]
    s_te: NDArray[np.float64]
    n_fit: int
    progress: bool
    timings: dict[str, float] = field(default_factory=dict)
    fitted: Any = None
    truth_system: Any = None
    scorer: Any = None
    R0: Any = None
    D: Any = None
    W: Any = None
    basis: Any = None
    basis_full: Any = None


def _settings(settings: CompareSettings | None, options: dict[str, Any]) -> CompareSettings:
    """The checked settings: ``settings``, or a :class:`CompareSettings` of the keyword ``options``."""
    if settings is not None and options:
        raise ValueError(f"give either settings or the options {sorted(options)}, not both")
    if settings is None:
        known = {f.name for f in dataclasses.fields(CompareSettings)}
        bad = sorted(set(options) - known)
        if bad:
            raise ValueError(f"unknown compare option(s) {bad}; accepted: {sorted(known)}")
        settings = CompareSettings(**options)
    elif not isinstance(settings, CompareSettings):
        raise ValueError(f"settings must be a CompareSettings, got {type(settings).__name__}")
    return settings.checked()


def _read_pair(train: str | Path, test: str | Path, wfs: str | None) -> tuple[Any, Any]:
    """The training and test telemetry, checked to come from one system, the test file with its truth."""
    from ..telemetry import read_telemetry

    tr, te = read_telemetry(train, wfs=wfs), read_telemetry(test, wfs=wfs)  # wfs: an AOT file's sensor
    if tr.n_slopes != te.n_slopes or not math.isclose(tr.dt, te.dt, rel_tol=1e-9) or tr.config != te.config:
        raise ValueError(
            f"train {str(train)!r} and test {str(test)!r} telemetry must come from the same system "
            "(config, slopes per frame and frame period)"
        )
    if te.truth_dm is None or te.truth is None:
        raise ValueError(
            f"test telemetry {str(test)!r} has no truth group with dm_coefficients: the DM-space residual "
            "cannot be measured (use simulated telemetry)"
        )
    return tr, te


def _settings_record(run: _Run, train: str, test: str) -> dict[str, Any]:
    """The settings of a comparison as ``results.json`` records them (and its run folder's manifest)."""
    cs, tr, te = run.cs, run.tr, run.te
    return {
        "train": train,
        "test": test,
        "train_frames": tr.n_frames,
        "test_frames": te.n_frames,
        "dt_s": tr.dt,
        "train_seconds": list(cs.train_seconds),
        "order": cs.order,
        "delay": cs.delay,
        "n_modes": cs.n_modes,
        "regressors": cs.regressors,
        "fit_seconds": run.n_fit * tr.dt,
        "fit_layers": cs.fit_layers,
        "window_s": cs.window,
        "closed_loop": cs.closed_loop,
        "closed_loop_frames": cs.closed_loop_frames,
        "warmup_frames": _WARMUP,
        "config": tr.config,
        "truth": te.truth,
    }


def run_compare(
    train: str | Path,
    test: str | Path,
    out: str | Path,
    settings: CompareSettings | None = None,
    progress: bool = True,
    overwrite: bool = False,
    command: str = "stgpao compare",
    wfs: str | None = None,
    **options: Any,
) -> dict[str, Any]:
    """Run the comparison (module notes); write ``results.json``, ``results.md`` and figures into ``out``.

    Parameters
    ----------
    train : path
        Training telemetry file (:func:`stgpao.telemetry.read_telemetry`).
    test : path
        Test telemetry of the same system, with ``truth/dm_coefficients``.
    out : path
        The run folder (:func:`stgpao.files.run_folder`).
    settings : CompareSettings, optional
        What to run; default :class:`CompareSettings` of ``options``.
    progress : bool
        Progress bars.
    overwrite : bool
        Replace a folder holding another run.
    command : str
        The command line recorded in the manifest.
    wfs : str, optional
        The Shack-Hartmann of AOT files that hold several.
    **options :
        :class:`CompareSettings` fields by name (``order=5, window=2.0``), instead of ``settings``.
    """
    from ..telemetry import pseudo_open_loop_slopes

    t_start = time.time()
    cs = _settings(settings, options)
    check_output_folder(out)  # a read-only or file parent is found before the work, not after it
    tr, te = _read_pair(train, test, wfs)
    held = tr.n_frames * tr.dt
    if all(int(round(sec / tr.dt)) > tr.n_frames for sec in cs.train_seconds):
        raise ValueError(
            f"train_seconds {list(cs.train_seconds)} s: every EOF training length exceeds the training "
            f"telemetry {str(train)!r}, which holds {held:g} s ({tr.n_frames} frames); give at least one "
            f"length <= {held:g} s"
        )
    placeholder = tr.system()  # the file's own system: its DM forms the pseudo-open-loop slopes
    run = _Run(
        cs,
        tr,
        te,
        pseudo_open_loop_slopes(tr, placeholder),
        pseudo_open_loop_slopes(te, placeholder),
        min(int(round(cs.fit_seconds / tr.dt)), tr.n_frames),
        progress,
    )
    record = _settings_record(run, str(train), str(test))
    with run_folder(out, record, overwrite=overwrite, command=command):
        fit_record = _prepare(run, placeholder)
        open_loop, integ, modal, gps, truth_gps, eofs = _open_loop(run)
        results: dict[str, Any] = {
            "open_loop": open_loop,
            "fit": fit_record,
            "integrator": {"gain": integ.info["gain"], "leak": integ.leak, "scan": integ.info["scan"]},
            "modal_integrator": {"gains": modal.info["gains"], "noise": modal.info["noise"]},
            "n_modes": run.basis.n_modes,
        }
        trained = [(k, v[0]) for k, v in eofs.items() if v is not None]
        if cs.window is not None:
            t0 = time.time()
            results["sliding_window"] = _sliding(run, trained[-1][1], gps, truth_gps)
            run.timings["sliding_window_s"] = time.time() - t0
        cl_curves = None
        if cs.closed_loop:
            t0 = time.time()
            results["closed_loop"], cl_curves = _closed_loop(run, open_loop, (integ, modal), gps, truth_gps, trained)
            run.timings["closed_loop_s"] = time.time() - t0
        run.timings["total_s"] = time.time() - t_start
        results.update({"settings": record, "timings": run.timings, "version": software_version()})
        write_json(Path(out) / "results.json", results)
        md = markdown_tables(results)
        with atomic_path(Path(out) / "results.md") as tmp:
            tmp.write_text(md)
        _figures(Path(out), results, cl_curves)
    results["markdown"] = md
    return results


def _prepare(run: _Run, placeholder: Any) -> dict[str, Any]:
    """Fit the training telemetry and build the shared parts (R₀, the KL modes, the metric, D); the fit's record."""
    from ..controllers.modes import kl_basis, surface_metric
    from ..telemetry import interaction_matrix

    t0 = time.time()
    run.fitted, fit_record = _fitted_system(run.tr, slice(0, run.n_fit), run.progress, run.cs.fit_layers)
    run.timings["gp_fit_s"] = time.time() - t0
    run.truth_system = run.te.truth_system()
    run.scorer = _Scorer(run.fitted, run.s_te, run.te.truth_dm, run.cs.order, run.cs.delay)
    hold = run.fitted.hold_baseline(delay=float(run.cs.delay))
    run.R0 = hold.reconstructor_dm()
    run.basis_full = kl_basis(hold.spatial.prior_covariance_dm, run.fitted.dm_least_squares())
    run.basis = run.basis_full if run.cs.n_modes is None else run.basis_full.truncated(run.cs.n_modes)
    run.W = surface_metric(run.fitted.dm_least_squares())
    run.D = interaction_matrix(placeholder)
    return fit_record


def _open_loop(run: _Run):
    """Open-loop scores on the test telemetry of every controller; ``run.timings`` gains the training times."""
    from ..controllers.eof import modal_series
    from ..controllers.integrator import run_integrator, tune_integrator, tune_modal_integrator

    tr, te, s_tr, s_te, scorer, R0 = run.tr, run.te, run.s_tr, run.s_te, run.scorer, run.R0
    order, delay, dt = run.cs.order, run.cs.delay, tr.dt
    open_loop: dict[str, Any] = {}
    t0 = time.time()
    n_int = min(tr.n_frames, _INTEGRATOR_TUNING_FRAMES)
    integ = tune_integrator(s_tr[:n_int], R0, run.D, run.W, delay)
    modal_tr = modal_series(s_tr[: max(n_int, run.n_fit)], R0, run.basis_full)
    modal = tune_modal_integrator(
        modal_tr, run.basis_full, dt, delay, noise_variance=_modal_noise(run.fitted, R0, run.basis_full)
    )
    run.timings["integrator_tuning_s"] = time.time() - t0
    for name, st in (("integrator", integ), ("modal_integrator", modal)):
        c, _ = run_integrator(s_te, R0, run.D, st.gain_matrix, st.leak, delay)
        open_loop[name] = {
            **scorer.commands(c),
            **(
                {"gain": st.info["gain"], "leak": st.leak}
                if name == "integrator"
                else {"gain_median": float(np.median(st.info["gains"]))}
            ),
        }
    gps = _gp_reconstructors(run.fitted, order, delay)
    for name, key in (("sgp", "sgp"), ("waff_fit", "waff"), ("ff_fit", "ff")):
        open_loop[name] = scorer.predictor(*gps[key])
    # the latest frame's reconstruction error (delay 0, measured): what EOF, trained to predict the
    # future reconstruction, cannot see below
    t_now = scorer.frames + delay
    rec = s_te[t_now] @ R0.T
    open_loop["reconstruction"] = scorer.entry(float(np.mean(scorer.fit.surface(te.truth_dm[t_now] - rec) ** 2)))
    truth_gps = _gp_reconstructors(run.truth_system, order, delay)
    open_loop["ff_truth"] = scorer.predictor(*truth_gps["ff"])
    t0 = time.time()
    eofs = _train_eofs(s_tr, R0, run.basis, run.cs.train_seconds, dt, order, delay, run.cs.regressors, run.progress)
    run.timings["eof_training_s"] = time.time() - t0
    open_loop["eof"] = {}
    for key, val in eofs.items():
        if val is None:
            open_loop["eof"][key] = {"residual_nm": None, "skipped": f"the training file holds {tr.n_frames * dt:g} s"}
            continue
        eof, t_train = val
        open_loop["eof"][key] = {
            **scorer.predictor(eof.reconstructor_dm(), eof.lags),
            "training_frames": eof.info["training_frames"],
            "rho": eof.info["rho"],
            "train_s": t_train,
        }
    return open_loop, integ, modal, gps, truth_gps, eofs


def _closed_loop(run: _Run, open_loop, integrators, gps, truth_gps, trained):
    """The best of each kind in the HCIPy closed loop: the integrator that did better in open loop,
    FF-GP fitted and of the truth, and EOF trained on the longest length."""
    from ..controllers.integrator import IntegratorController
    from ..endtoend.closed_loop import PseudoOpenLoop
    from .compare_closed_loop import run_closed_loop_comparison

    integ, modal = integrators
    best_int = min(("integrator", "modal_integrator"), key=lambda k: open_loop[k]["residual_nm"])
    best_eof = trained[-1][1]
    controllers = {
        best_int: IntegratorController(integ if best_int == "integrator" else modal, run.R0),
        "ff_fit": PseudoOpenLoop(*gps["ff"]),
        "ff_truth": PseudoOpenLoop(*truth_gps["ff"]),
        "eof": PseudoOpenLoop(best_eof.reconstructor_dm(), best_eof.lags),
    }
    record, curves = run_closed_loop_comparison(
        run.truth_system, controllers, run.cs.closed_loop_frames, delay=run.cs.delay, progress=run.progress
    )
    record["eof"]["training_seconds"] = float(trained[-1][0])
    return record, curves


def _sliding(run: _Run, static_eof, gps, truth_gps) -> dict[str, Any]:
    """EOF retrained and GP refitted on the preceding ``window`` s of the test telemetry, scored segment by segment."""
    from ..controllers.eof import train_eof

    te, s_te, cs = run.te, run.s_te, run.cs
    order, delay, window = cs.order, cs.delay, float(cs.window)
    n_w = int(round(window / te.dt))
    step = max(n_w // 2, order + delay + 1)
    if n_w + step > te.n_frames:
        raise ValueError(
            f"window = {window:g} s needs at least {(n_w + step) * te.dt:g} s of test telemetry, "
            f"the file holds {te.n_frames * te.dt:g} s"
        )
    rows = []
    for a in range(0, te.n_frames - n_w - step + 1, step):
        seg = (a + n_w, a + n_w + step)
        sc = _Scorer(run.fitted, s_te, te.truth_dm, order, delay, start=seg[0], stop=seg[1])
        refit, rec = _fitted_system(te, slice(a, a + n_w), run.progress, cs.fit_layers)
        eof = train_eof(s_te[a : a + n_w], run.R0, run.basis, order=order, delay=delay, regressors=cs.regressors)
        re_gps = _gp_reconstructors(refit, order, delay)
        row = {
            "train_frames": [a, a + n_w],
            "score_frames": list(seg),
            "eof_window": sc.predictor(eof.reconstructor_dm(), eof.lags)["residual_nm"],
            "ff_refit": sc.predictor(*re_gps["ff"])["residual_nm"],
            "waff_refit": sc.predictor(*re_gps["waff"])["residual_nm"],
            "sgp_refit": sc.predictor(*re_gps["sgp"])["residual_nm"],
            "eof_static": sc.predictor(static_eof.reconstructor_dm(), static_eof.lags)["residual_nm"],
            "ff_fit_static": sc.predictor(*gps["ff"])["residual_nm"],
            "ff_truth_initial": sc.predictor(*truth_gps["ff"])["residual_nm"],
            "refit_layers": rec["layers"],
        }
        rows.append(row)
    keys = ["eof_window", "ff_refit", "waff_refit", "sgp_refit", "eof_static", "ff_fit_static", "ff_truth_initial"]
    mean = {k: float(np.sqrt(np.mean([r[k] ** 2 for r in rows]))) for k in keys}
    return {"window_s": window, "step_s": step * te.dt, "segments": rows, "rms_over_segments_nm": mean}


def markdown_tables(results: dict[str, Any]) -> str:
    """The tables of ``results.json`` in Markdown (open loop, EOF curve, sliding window, closed loop)."""
    ol = results["open_loop"]
    lines = ["| controller | residual (nm) |", "|---|---|"]
    for name in ("integrator", "modal_integrator", "sgp", "waff_fit", "ff_fit", "ff_truth", "reconstruction"):
        extra = ""
        if name == "integrator":
            extra = f" (g = {ol[name]['gain']:.2f}, leak {ol[name]['leak']:g})"
        lines.append(f"| {LABELS[name]}{extra} | {ol[name]['residual_nm']:.1f} |")
    lines += ["", "| EOF training (s) | frames | ρ (CV) | residual (nm) | training time (s) |", "|---|---|---|---|---|"]
    for key, e in ol["eof"].items():
        if e.get("residual_nm") is None:
            lines.append(f"| {key} | – | – | skipped ({e['skipped']}) | – |")
        else:
            lines.append(f"| {key} | {e['training_frames']} | {e['rho']:.1e} | {e['residual_nm']:.1f} | {e['train_s']:.1f} |")
    sw = results.get("sliding_window")
    if sw:
        keys = ["eof_window", "ff_refit", "waff_refit", "sgp_refit", "eof_static", "ff_fit_static", "ff_truth_initial"]
        lines += ["", "| scored frames | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
        for r in sw["segments"]:
            lines.append(
                f"| {r['score_frames'][0]}–{r['score_frames'][1] - 1} | " + " | ".join(f"{r[k]:.1f}" for k in keys) + " |"
            )
        lines.append("| rms over segments | " + " | ".join(f"{sw['rms_over_segments_nm'][k]:.1f}" for k in keys) + " |")
    cl = results.get("closed_loop")
    if cl:
        lines += [
            "",
            "| closed loop (HCIPy) | RMS (nm) | Strehl H | contrast 2–10 λ/D | halo contrast |",
            "|---|---|---|---|---|",
        ]
        for name, e in cl.items():
            if isinstance(e, dict) and "rms_nm" in e:
                lines.append(
                    f"| {LABELS.get(name, name)} | {e['rms_nm']:.1f} | {e['strehl_h']:.3f} | {e['contrast_2_10']:.2e} | "
                    f"{e['halo_contrast']:.2e} |"
                )
    return "\n".join(lines) + "\n"


def _figures(out: Path, results: dict[str, Any], cl_curves) -> None:
    import matplotlib.pyplot as plt

    ol = results["open_loop"]
    pts = [(float(k), e["residual_nm"]) for k, e in ol["eof"].items() if e.get("residual_nm") is not None]
    fig, ax = plt.subplots(figsize=(8.6, 4.2))
    ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", color="k", label="EOF (trained on T s)")
    styles = {
        "integrator": ("tab:gray", ":"),
        "modal_integrator": ("tab:brown", ":"),
        "sgp": ("tab:red", "--"),
        "waff_fit": ("tab:orange", "--"),
        "ff_fit": ("tab:blue", "--"),
        "ff_truth": ("tab:green", "-"),
        "reconstruction": ("tab:purple", "-."),
    }
    for name, (col, ls) in styles.items():
        ax.axhline(ol[name]["residual_nm"], color=col, ls=ls, label=LABELS[name])
    ax.set_xscale("log")
    ax.set_xlabel("EOF training telemetry T (s)")
    ax.set_ylabel("DM-space residual on the test telemetry (nm)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    ax.grid(alpha=0.3)
    save_figure(fig, out / "residual_vs_training.png")
    plt.close(fig)
    if cl_curves is not None:
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        r = cl_curves["radius_lambda_over_d"]
        for name, prof in cl_curves["profiles"].items():
            ax.semilogy(r, prof, label=LABELS.get(name, name))
        ax.set_xlabel("separation (λ/D, H band)")
        ax.set_ylabel("azimuthally averaged raw contrast")
        ax.axvspan(2, 10, color="0.9", zorder=0)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        save_figure(fig, out / "contrast_curves.png")
        plt.close(fig)
