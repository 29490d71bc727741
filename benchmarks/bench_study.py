"""Benchmark of the simulated user study (sim/study.py).

1. The full study (12 subjects x 3 conditions x 8 trials) at the benchmark rate (servo
   ``--servo-hz``, physics >= ``--min-physics-hz``) with all workers, then with one worker
   in the same run: wall times and speed-up. Target: <= 60 s.
2. Rate check on a subset (``--subset-subjects`` x ``--subset-trials`` x 3 conditions,
   the same seeds): the benchmark rate against the service's 1 kHz. Per metric, the mean
   paired difference (low rate - 1 kHz) with its 95 % CI, against the between-trial
   standard deviation (the noise the study's statistics work with); outcomes compared
   trial by trial. The 1 kHz full-study time is extrapolated from the subset.

Usage: ``.venv/bin/python benchmarks/bench_study.py [--skip-serial] [--skip-rates] [--json out.json]``
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim.metrics import METRIC_NAMES
from sim.study import LocalExecutor, SerialExecutor, StudyConfig, StudyResult, run_study


def _summary(result: StudyResult) -> dict[str, Any]:
    out: dict[str, Any] = {"wall_s": result.wall_s, "workers": result.workers, "failures": result.failures()}
    for c in result.failures():
        ok = [r for r in result.rows if r["condition"] == c and r["outcome"] == "success"]
        out[c] = {m: float(np.mean([r[m] for r in ok])) if ok else math.nan for m in METRIC_NAMES}
    return out


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _run_local(cfg: StudyConfig, workers: int, progress: bool = False) -> tuple[StudyResult, float]:
    """Run with a local pool; returns the result and the CPU seconds its workers used."""
    ex = LocalExecutor(workers)
    before = _children_cpu()
    try:
        result = run_study(cfg, ex, progress=progress)
    finally:
        ex.close()  # reaps the workers, so their CPU time is counted
    return result, _children_cpu() - before


def rate_check(servo_hz: float, min_physics_hz: float, subjects: int, trials: int, workers: int) -> dict[str, Any]:
    """Same subset at the benchmark rate and at 1 kHz; paired comparison."""
    low_cfg = StudyConfig(subjects=subjects, trials=trials, servo_hz=servo_hz, min_physics_hz=min_physics_hz)
    ref_cfg = StudyConfig(subjects=subjects, trials=trials, servo_hz=1000.0)
    low = _run_local(low_cfg, workers)[0]
    ref = _run_local(ref_cfg, workers)[0]
    key = [(r["subject"], r["condition"], r["trial"]) for r in ref.rows]
    low_by = {(r["subject"], r["condition"], r["trial"]): r for r in low.rows}
    pairs = [(low_by[k], r) for k, r in zip(key, ref.rows, strict=True)]
    same_outcome = sum(a["outcome"] == b["outcome"] for a, b in pairs)
    both_ok = [(a, b) for a, b in pairs if a["outcome"] == b["outcome"] == "success"]
    metrics: dict[str, Any] = {}
    for m in METRIC_NAMES:
        d = np.array([a[m] - b[m] for a, b in both_ok])
        sd = float(np.std([b[m] for _, b in both_ok], ddof=1)) if len(both_ok) > 1 else math.nan
        half = 1.96 * float(np.std(d, ddof=1)) / math.sqrt(len(d)) if len(d) > 1 else math.nan
        metrics[m] = {
            "mean_diff": float(d.mean()) if len(d) else math.nan,
            "ci95": [float(d.mean()) - half, float(d.mean()) + half] if len(d) else [math.nan, math.nan],
            "mean_abs_diff": float(np.abs(d).mean()) if len(d) else math.nan,
            "between_trial_sd": sd,
            "ref_mean": float(np.mean([b[m] for _, b in both_ok])) if both_ok else math.nan,
        }
    return {
        "trials": len(pairs),
        "same_outcome": same_outcome,
        "failures_low": low.failures(),
        "failures_1khz": ref.failures(),
        "wall_low_s": low.wall_s,
        "wall_1khz_s": ref.wall_s,
        "metrics": metrics,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--servo-hz", type=float, default=25.0)
    ap.add_argument("--min-physics-hz", type=float, default=50.0)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--subset-subjects", type=int, default=4)
    ap.add_argument("--subset-trials", type=int, default=2)
    ap.add_argument("--skip-serial", action="store_true", help="no one-worker run (no speed-up figure)")
    ap.add_argument("--skip-rates", action="store_true", help="no 1 kHz subset comparison")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    args = ap.parse_args()
    res: dict[str, Any] = {"servo_hz": args.servo_hz, "min_physics_hz": args.min_physics_hz, "cpus": os.cpu_count()}
    cfg = StudyConfig(servo_hz=args.servo_hz, min_physics_hz=args.min_physics_hz)
    t0 = time.perf_counter()
    res["loadavg_before"] = os.getloadavg()
    par, par_cpu = _run_local(cfg, args.workers, progress=True)
    res["loadavg_after_parallel"] = os.getloadavg()
    res["parallel"] = _summary(par)
    res["parallel_worker_cpu_s"] = par_cpu
    res["parallel_ideal_wall_s"] = par_cpu / args.workers
    print(f"full study {len(par.rows)} trials, {args.workers} workers: {par.wall_s:.1f} s "
          f"(target <= 60 s) failures {par.failures()}; load average {res['loadavg_before'][0]:.1f} before, "
          f"{res['loadavg_after_parallel'][0]:.1f} after; workers used {par_cpu:.1f} CPU s, i.e. "
          f"{par_cpu / args.workers:.1f} s on {args.workers} dedicated cores")  # fmt: skip
    if not args.skip_serial:
        cpu0 = time.process_time()
        ser = run_study(cfg, SerialExecutor(), progress=True)
        cpu = time.process_time() - cpu0
        res["serial"] = _summary(ser)
        res["serial_cpu_s"] = cpu
        res["speedup"] = ser.wall_s / par.wall_s
        same = ser.rows == par.rows
        res["serial_rows_identical"] = same
        print(f"one worker: {ser.wall_s:.1f} s wall, {cpu:.1f} s CPU (a dedicated core; the machine is shared); "
              f"speed-up {res['speedup']:.2f}x; identical tables: {same}; "
              f"ideal {args.workers}-worker wall {cpu / args.workers:.1f} s")  # fmt: skip
    if not args.skip_rates:
        rc = rate_check(args.servo_hz, args.min_physics_hz, args.subset_subjects, args.subset_trials, args.workers)
        res["rate_check"] = rc
        n_full = len(par.rows)
        res["full_1khz_estimate_s"] = rc["wall_1khz_s"] / rc["trials"] * n_full
        print(f"rate check on {rc['trials']} trials: same outcome {rc['same_outcome']}/{rc['trials']}; "
              f"failures {rc['failures_low']} vs 1 kHz {rc['failures_1khz']}; "
              f"wall {rc['wall_low_s']:.1f} s vs {rc['wall_1khz_s']:.1f} s at 1 kHz")  # fmt: skip
        for m, v in rc["metrics"].items():
            print(f"  {m:12s} 1 kHz mean {v['ref_mean']:.3f}; diff {v['mean_diff']:+.3f} "
                  f"(95% CI {v['ci95'][0]:+.3f}..{v['ci95'][1]:+.3f}), |diff| {v['mean_abs_diff']:.3f}, "
                  f"between-trial sd {v['between_trial_sd']:.3f}")  # fmt: skip
        print(f"full study at 1 kHz, estimated from the subset: {res['full_1khz_estimate_s']:.0f} s")
    res["total_s"] = time.perf_counter() - t0
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
