"""Benchmark of the simulated user study (sim/study.py).

1. The default study, as ``haptic-cbf study`` runs it (12 subjects x 3 conditions x 8
   trials at the calibrated rates, servo 100 Hz / physics 200 Hz, without the passivity
   controller), on all workers.
   Target: <= 60 s on 2 cores. ``--serial`` adds a one-worker run for the speed-up.
2. The same full study at the service's 1 kHz, and the two side by side: the paper's seven
   findings at each rate, outcomes trial by trial (same seeds), and the differences
   (1 kHz - the calibrated rate) of failures per condition, of the log failure-rate
   ratios and of each metric's condition means, with 95 % CIs from a bootstrap over
   subjects.
3. A 5x larger study (60 subjects) on the local executor and on Ray with the same CPUs:
   wall times and Ray's speed-up over local.

Usage: ``.venv/bin/python benchmarks/bench_study.py [--serial] [--skip-rates] [--skip-ray] [--json out.json]``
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


def _by_key(rows: list[dict[str, Any]]) -> dict[tuple[int, str, int], dict[str, Any]]:
    return {(r["subject"], r["condition"], r["trial"]): r for r in rows}


def rate_comparison(low: StudyResult, ref: StudyResult, reps: int = 2000, seed: int = 0) -> dict[str, Any]:
    """The full study at the calibrated rate against 1 kHz, trial by trial (same seeds).

    Differences are 1 kHz minus the calibrated rate, with 95 % CIs from a bootstrap over
    subjects (the study's unit): failures per condition, the log failure-rate ratios
    behind findings 2-4, and each metric's condition mean over successful trials."""
    conds = list(low.failures())
    a, b = _by_key(low.rows), _by_key(ref.rows)
    keys = sorted(a)
    subjects = sorted({k[0] for k in keys})
    same_outcome = sum(a[k]["outcome"] == b[k]["outcome"] for k in keys)
    fail = {name: np.array([[sum(bool(rows[k]["failed"]) for k in keys if k[0] == s and k[1] == c) for c in conds]
                            for s in subjects], dtype=float) for name, rows in (("low", a), ("ref", b))}  # fmt: skip
    metric_sum = {}
    for name, rows in (("low", a), ("ref", b)):
        for m in METRIC_NAMES:
            arr = np.full((len(subjects), len(conds), 2), 0.0)  # sum, count of successes
            for k in keys:
                r = rows[k]
                if r["outcome"] == "success":
                    arr[subjects.index(k[0]), conds.index(k[1])] += (r[m], 1.0)
            metric_sum[(name, m)] = arr
    rng = np.random.default_rng(seed)
    pairs = [("CBF", "N"), ("CBF", "PRF"), ("PRF", "N")]

    def stats(idx: np.ndarray) -> dict[str, float]:
        out: dict[str, float] = {}
        for j, c in enumerate(conds):
            out[f"failures {c}"] = fail["ref"][idx, j].sum() - fail["low"][idx, j].sum()
        for x, y in pairs:
            if x in conds and y in conds:
                i, j = conds.index(x), conds.index(y)

                def log_rr(f: np.ndarray, i: int = i, j: int = j) -> float:
                    return math.log((f[idx, i].sum() + 0.5) / (f[idx, j].sum() + 0.5))

                out[f"log RR {x}/{y}"] = log_rr(fail["ref"]) - log_rr(fail["low"])
        for m in METRIC_NAMES:
            for j, c in enumerate(conds):
                lo_s, ref_s = metric_sum[("low", m)][idx, j].sum(axis=0), metric_sum[("ref", m)][idx, j].sum(axis=0)
                out[f"{m} {c}"] = ref_s[0] / max(ref_s[1], 1) - lo_s[0] / max(lo_s[1], 1)
        return out

    point = stats(np.arange(len(subjects)))
    boot = [stats(rng.integers(0, len(subjects), len(subjects))) for _ in range(reps)]
    ci = {k: (float(np.percentile([bb[k] for bb in boot], 2.5)), float(np.percentile([bb[k] for bb in boot], 97.5)))
          for k in point}  # fmt: skip
    return {"trials": len(keys), "same_outcome": same_outcome, "diff": point, "ci95": ci}


def _findings(result: StudyResult) -> list[Any]:
    from sim.findings import judge_findings
    from sim.stats import analyse

    return judge_findings(analyse(result.rows, [c.value for c in result.config.conditions]))


def _print_side_by_side(low: StudyResult, ref: StudyResult, cmp: dict[str, Any]) -> None:
    fl, fr = _findings(low), _findings(ref)
    lo_hz, ref_hz = low.config.servo_hz, ref.config.servo_hz
    print(f"\nthe paper's findings, {lo_hz:g} Hz (calibrated) | {ref_hz:g} Hz, side by side:")
    for a, b in zip(fl, fr, strict=True):
        mark_a, mark_b = ("yes" if f.reproduced else "no" for f in (a, b))
        print(f"  {a.key:18s} {mark_a:3s} {a.this_run:60.60s} | {mark_b:3s} {b.this_run:.60s}")
    print(f"  reproduced: {sum(f.reproduced for f in fl)}/7 at {lo_hz:g} Hz, {sum(f.reproduced for f in fr)}/7 at "
          f"{ref_hz:g} Hz")  # fmt: skip
    print(f"same outcome in {cmp['same_outcome']}/{cmp['trials']} trials; differences ({ref_hz:g} Hz - {lo_hz:g} Hz), "
          "95 % CI over subjects (bootstrap):")  # fmt: skip
    for k, v in cmp["diff"].items():
        lo, hi = cmp["ci95"][k]
        print(f"  {k:22s} {v:+8.3f}  ({lo:+.3f} .. {hi:+.3f}){'' if lo <= 0.0 <= hi else '  *'}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--serial", action="store_true", help="also run the study on one worker (speed-up figure)")
    ap.add_argument("--skip-rates", action="store_true", help="no full study at 1 kHz")
    ap.add_argument("--skip-ray", action="store_true", help="no 5x study on Ray")
    ap.add_argument("--ray-scale", type=int, default=5, help="the Ray comparison's study size, x the default (5)")
    ap.add_argument("--ray-repeats", type=int, default=2, help="interleaved local / Ray pairs (2)")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    args = ap.parse_args()
    cfg = StudyConfig()  # the default: the calibrated rates
    res: dict[str, Any] = {"servo_hz": cfg.servo_hz, "min_physics_hz": cfg.min_physics_hz, "cpus": os.cpu_count()}
    t0 = time.perf_counter()
    res["loadavg_before"] = os.getloadavg()
    par, par_cpu = _run_local(cfg, args.workers, progress=True)
    res["default"] = _summary(par)
    res["default_worker_cpu_s"] = par_cpu
    print(f"default study ({cfg.servo_hz:g} Hz servo, physics >= {cfg.min_physics_hz:g} Hz), {len(par.rows)} trials, "
          f"{args.workers} workers: {par.wall_s:.1f} s (target <= 60 s); failures {par.failures()}; load average "
          f"{res['loadavg_before'][0]:.1f} before; the workers used {par_cpu:.1f} CPU s")  # fmt: skip
    if args.serial:
        cpu0 = time.process_time()
        ser = run_study(cfg, SerialExecutor(), progress=True)
        res["serial_wall_s"] = ser.wall_s
        res["serial_speedup"] = ser.wall_s / par.wall_s
        print(f"one worker: {ser.wall_s:.1f} s ({time.process_time() - cpu0:.1f} CPU s); speed-up "
              f"{res['serial_speedup']:.2f}x; identical tables: {ser.rows == par.rows}")  # fmt: skip
    if not args.skip_rates:
        ref_cfg = StudyConfig(servo_hz=1000.0, min_physics_hz=100.0)
        ref, ref_cpu = _run_local(ref_cfg, args.workers, progress=True)
        res["1khz"] = _summary(ref)
        print(f"the same study at 1 kHz: {ref.wall_s:.1f} s ({ref_cpu:.0f} CPU s); failures {ref.failures()}; "
              f"{ref.wall_s / par.wall_s:.1f}x the calibrated rate's time")  # fmt: skip
        cmp = rate_comparison(par, ref)
        res["rate_comparison"] = cmp
        _print_side_by_side(par, ref, cmp)
    if not args.skip_ray:
        from sim.study import RayExecutor

        big = StudyConfig(subjects=cfg.subjects * args.ray_scale)
        try:
            import ray  # noqa: F401
        except ImportError:
            print("ray is not installed: pip install -e '.[ray]'")
        else:
            # interleaved, local then Ray, ``--ray-repeats`` times: this machine is shared
            # and its speed drifts (steal) over minutes
            local_s: list[float] = []
            ray_s: list[float] = []
            identical = True
            for _ in range(args.ray_repeats):
                local, _ = _run_local(big, args.workers)
                ray_ex = RayExecutor(workers=args.workers)
                try:
                    remote = run_study(big, ray_ex, progress=False)
                finally:
                    ray_ex.close()
                local_s.append(local.wall_s)
                ray_s.append(remote.wall_s)
                identical &= remote.rows == local.rows
                print(f"{args.ray_scale}x study ({len(remote.rows)} trials): local {args.workers} workers "
                      f"{local.wall_s:.1f} s, Ray {remote.workers} CPUs {remote.wall_s:.1f} s: Ray's speed-up over "
                      f"local {local.wall_s / remote.wall_s:.2f}x; identical tables: {remote.rows == local.rows}")
            ratios = [a / b for a, b in zip(local_s, ray_s, strict=True)]
            res["ray"] = {"trials": len(big.conditions) * big.subjects * big.trials, "local_wall_s": local_s,
                          "ray_wall_s": ray_s, "speedup_ray_over_local": ratios, "identical": identical}  # fmt: skip
            print(f"Ray over local, {args.ray_repeats} interleaved pairs: "
                  + ", ".join(f"{a / b:.2f}x" for a, b in zip(local_s, ray_s, strict=True)))
    res["total_s"] = time.perf_counter() - t0
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
