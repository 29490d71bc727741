"""``haptic-cbf study``: run the paper's user study with simulated pilots.

Writes ``trials.csv`` (one row per trial), ``subjects.csv`` (pilot parameters and
condition orders), ``report.md`` and the figures into ``--out``. Not (yet) available:
running trials through the full MAVLink path (emulator + service), which needs the
service (``companion.service``).
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from companion.errors import ConfigError
from companion.feedback import Condition
from companion.params import RECTANGLE_BARRIERS, CoreParams
from sim.study import CALIBRATED_PHYSICS_HZ, CALIBRATED_SERVO_HZ

__all__ = ["calibration_text", "register", "run"]


def register(subparsers: Any) -> None:
    """Add the ``study`` subcommand to the ``haptic-cbf`` parser."""
    p = subparsers.add_parser(
        "study",
        help="run the paper's user study with simulated pilots (statistics, figures, report)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--subjects", type=int, default=12, help="number of simulated subjects (12)")
    p.add_argument("--trials", type=int, default=8, help="trials per condition and subject (8)")
    p.add_argument("--conditions", default="N,PRF,CBF", help="comma-separated conditions (N,PRF,CBF)")
    p.add_argument("--map", default="paper_hallway", help="map name or TOML path (paper_hallway)")
    p.add_argument("--seed", type=int, default=0, help="seed of subjects and trials (0)")
    p.add_argument("--servo-hz", type=float, default=CALIBRATED_SERVO_HZ,
                   help=f"control-law rate, Hz ({CALIBRATED_SERVO_HZ:g}: the rate the pilot model was calibrated at; "
                   "the service runs 1000)")  # fmt: skip
    p.add_argument("--min-physics-hz", type=float, default=CALIBRATED_PHYSICS_HZ,
                   help=f"lowest stylus/vehicle integration rate, Hz ({CALIBRATED_PHYSICS_HZ:g}, calibrated)")
    p.add_argument("--max-trial-s", type=float, default=150.0, help="trial time limit, s (150; 'timeout')")
    p.add_argument("--executor", choices=("local", "serial", "ray"), default="local", help="where trials run")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--params", type=Path, default=None, help="TOML with [cbf], [force], [teleop] core parameters")
    p.add_argument("--passivity", choices=("off", "on"), default=None,
                   help="the port's passivity controller (off: the paper's rendering, what the model is "
                   "calibrated with; on: the service's; default off unless --params sets force.passivity)")
    p.add_argument("--cbf-p", type=float, default=None, help="CBF gain p (1/s)")
    p.add_argument("--rectangle-barrier", choices=RECTANGLE_BARRIERS, default=None,
                   help="a box's CBF barrier: the paper's super-ellipse (default) or the signed distance "
                   "(see companion/barriers.py and the README's study section)")
    p.add_argument("--k-f", type=float, default=None, help="CBF force gain K_f (N per m/s^2)")
    p.add_argument("--prf-d0", type=float, default=None, help="PRF boundary width d0 (m)")
    p.add_argument("--prf-k", type=float, default=None, help="PRF gain K_PRF (N)")
    p.add_argument("--prf-decel", type=float, default=None, help="PRF critical-region deceleration (m/s^2)")
    p.add_argument("--pop", action="append", default=[], metavar="NAME=A,B[,..]",
                   help="override a pilot-population distribution, e.g. v_pref=1.6,0.15")  # fmt: skip
    p.add_argument("--force-response", action="append", default=[], metavar="NAME=VALUE",
                   help="change a value of the pilots' response to force (sim.pilot.ForceResponse), e.g. "
                   "compliance_gain=1.0; the run is then not the calibrated one and CBF is not held out")  # fmt: skip
    p.add_argument("--out", type=Path, default=Path("study_out"), help="output directory (study_out)")
    p.add_argument("--no-report", action="store_true", help="write the tables only")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--tlx-form", action="store_true", help="print a NASA-TLX form (for real studies) and exit")
    p.add_argument(
        "--live-trial", metavar="N", type=int, default=None,
        help="fly trial N of the protocol (0-based) both in-process and through the full MAVLink path "
        "(emulator + service on loopback, real time) and compare the two paths; then exit",
    )  # fmt: skip
    p.set_defaults(func=run)


def _device_text(params: CoreParams) -> str:
    """The CBF's gain p and force gain K_f, and whether they are the service's defaults
    (the paper reports neither; ``python -m sim.device`` flies CBF over a grid of both)."""
    default = CoreParams()
    text = f"p {params.cbf.p:g} 1/s, K_f {params.force.k_f:g} N per m/s^2"
    if (params.cbf.p, params.force.k_f) == (default.cbf.p, default.force.k_f):
        return text + " (the service's defaults; the paper reports neither)"
    return (text + f" (changed from the service's p {default.cbf.p:g}, K_f {default.force.k_f:g}; the paper reports "
            "neither: CBF's findings are predictions for this device only if it was not chosen by them)")


def _params(args: argparse.Namespace) -> CoreParams:
    """The study's core parameters: :func:`sim.study.study_params`, then ``--params``
    (a TOML over the core's defaults; passivity stays off unless it sets it), then the flags."""
    from sim.study import study_params

    base = study_params()
    if args.params is not None:
        with args.params.open("rb") as fh:
            table = tomllib.load(fh)
        base = CoreParams.from_mapping(table, where=str(args.params))
        force_table = table.get("force")
        if not (isinstance(force_table, dict) and "passivity" in force_table):
            base = base.with_updates(force={"passivity": study_params().force.passivity})
    cbf: dict[str, float | str] = {}
    force: dict[str, float | bool] = {}
    if args.passivity is not None:
        force["passivity"] = args.passivity == "on"
    if args.cbf_p is not None:
        cbf["p"] = args.cbf_p
    if args.rectangle_barrier is not None:
        cbf["rectangle_barrier"] = args.rectangle_barrier
    if args.k_f is not None:
        force["k_f"] = args.k_f
    if args.prf_d0 is not None:
        force["prf_d0_m"] = args.prf_d0
    if args.prf_k is not None:
        force["prf_k"] = args.prf_k
    if args.prf_decel is not None:
        force["prf_max_decel"] = args.prf_decel
    updates: dict[str, Mapping[str, float | bool | str]] = {}
    if cbf:
        updates["cbf"] = cbf
    if force:
        updates["force"] = force
    return base.with_updates(**updates) if updates else base


def force_response_changes(items: Sequence[str]) -> dict[str, float]:
    """``--force-response NAME=VALUE`` items -> {name: value}, each checked against
    :class:`sim.pilot.ForceResponse` (an unknown name or a bad value is a ConfigError)."""
    from sim.pilot import ForceResponse

    out: dict[str, float] = {}
    for item in items:
        name, eq, raw = item.partition("=")
        name = name.strip()
        try:
            if not eq:
                raise ValueError("expected NAME=VALUE")
            value = float(raw)
            ForceResponse().with_updates(**{name: value})
        except ValueError as exc:
            raise ConfigError(f"--force-response {item!r}: {exc}") from None
        out[name] = value
    return out


def calibration_text(population: Any) -> str:
    """The calibration paragraph of the report, with the population used."""
    from sim import pilot

    doc = pilot.__doc__ or ""
    start = doc.find("Calibration (")
    para = doc[start:].strip() if start >= 0 else ""
    dist = "\n".join(f"  - `{k}`: {v}" for k, v in asdict(population).items())
    return (
        "The pilot model and the source of each parameter are documented in `sim/pilot.py`; its "
        "calibration note:\n\n```text\n" + para + "\n```\n\n"
        "Population used (lognormal: median, sigma of log; normal: mean, sd, lo, hi; uniform: lo, hi):\n\n" + dist
    )


def _live(config: object, index: int) -> int:
    """One trial in-process and live; print both and how far their paths are apart."""
    from dataclasses import replace

    from sim.live_trial import compare_paths, run_live_trial
    from sim.study import StudyConfig, run_trial, trial_specs

    assert isinstance(config, StudyConfig)
    # the in-process reference at the service's own 1 kHz, whatever the study's rate
    specs = trial_specs(replace(config, keep_trajectories=True, servo_hz=1000.0, min_physics_hz=100.0))
    if not 0 <= index < len(specs):
        raise ConfigError(f"--live-trial: trial {index} does not exist (0..{len(specs) - 1})")
    spec = specs[index]
    print(f"trial {index}: subject {spec.subject}, condition {spec.condition.value}, trial {spec.trial}")
    in_process = run_trial(spec)
    print(f"in-process: {in_process.row['outcome']}, {in_process.row['targets_reached']} targets")
    live = run_live_trial(spec)
    print(f"live (MAVLink): {'crash' if live.crashed else 'no crash'}, {live.reached} targets")
    assert in_process.trajectory is not None
    c = compare_paths(in_process.trajectory.position, live.positions)
    print(
        f"paths: mean distance {c.mean_m:.3f} m, max {c.max_m:.3f} m "
        f"(lengths {c.length_in_process_m:.1f} m in-process, {c.length_live_m:.1f} m live)"
    )
    return 0


def run(args: argparse.Namespace) -> int:
    """Run the study and write tables, figures and the report; returns the exit code."""
    if args.tlx_form:
        from sim.tlx import form_markdown

        sys.stdout.write(form_markdown())
        return 0
    from sim.pilot import Population
    from sim.report import write_report
    from sim.study import StudyConfig, make_executor, run_study

    try:
        conditions = tuple(Condition(c.strip().upper()) for c in args.conditions.split(",") if c.strip())
    except ValueError as exc:
        raise ConfigError(f"--conditions: {exc} (choose from N, PRF, CBF)") from None
    population = Population()
    for item in args.pop:
        name, _, values = item.partition("=")
        try:
            population = population.with_updates(**{name.strip(): tuple(float(v) for v in values.split(","))})
        except ValueError as exc:
            raise ConfigError(f"--pop {item!r}: {exc}") from None
    force_changes = force_response_changes(args.force_response)
    if force_changes:
        from sim.calibrate import force_population

        population = force_population(population, force_changes)
    try:
        config = StudyConfig(
            subjects=args.subjects, trials=args.trials, conditions=conditions, map_name=args.map,
            params=_params(args), servo_hz=args.servo_hz, seed=args.seed, population=population,
            max_trial_s=args.max_trial_s, min_physics_hz=args.min_physics_hz,
        )  # fmt: skip
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if args.live_trial is not None:
        return _live(config, args.live_trial)
    executor = make_executor(args.executor, args.workers, args.ray_address)
    try:
        result = run_study(config, executor, progress=not args.no_progress)
    finally:
        executor.close()
    out: Path = args.out
    result.to_csv(out / "trials.csv")
    result.subjects_csv(out / "subjects.csv")
    fails = result.failures()
    print(f"study: {len(result.rows)} trials in {result.wall_s:.1f} s on {result.workers} worker(s); "
          f"failures {fails}; tables in {out}")  # fmt: skip
    if not args.no_report:
        setup = {
            "subjects x trials": f"{config.subjects} x {config.trials} per condition",
            "conditions": ", ".join(c.value for c in conditions),
            "map": config.map_name,
            "servo rate": f"{config.servo_hz:g} Hz (physics >= {config.min_physics_hz:g} Hz)",
            "passivity controller": "on (the service's rendering; the model was calibrated without it)"
            if config.params.force.passivity
            else "off (the paper's rendering, as calibrated)",
            "rectangle barrier": "the paper's super-ellipse"
            if config.params.cbf.rectangle_barrier == "super_ellipse"
            else f"{config.params.cbf.rectangle_barrier} (not the paper's super-ellipse)",
            "CBF device": _device_text(config.params),
            "force response": "as published (calibrated on PRF)"
            if not force_changes
            else "changed from the published: " + ", ".join(f"{k} {v:g}" for k, v in force_changes.items())
            + " (not calibrated; CBF is not held out)",
            "seed": config.seed,
            "core params": str(asdict(config.params)),
            "wall time": f"{result.wall_s:.1f} s on {result.workers} worker(s)",
            "orders": "; ".join(f"S{i + 1}: {'-'.join(o)}" for i, o in enumerate(result.orders)),
        }
        from sim.calibrate import fit_rows

        report = write_report(result.rows, [c.value for c in conditions], out, setup=setup,
                              calibration=calibration_text(population),
                              held_out=("CBF",), calibrated=not force_changes,
                              notice_n=population.force_response.notice_n,
                              calibration_fit=fit_rows(result.rows, force_changes))  # fmt: skip
        print(f"study: report {report}")
    return 0
