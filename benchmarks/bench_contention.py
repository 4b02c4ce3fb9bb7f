"""Benchmark: a short generate idle vs with one other CPU-bound process running, in one run.

Each thread setting runs in a fresh worker process (OpenMP reads its environment when torch is
first imported): the worker loads the shipped model, times a short sampling of one K-frame
animation of the ~5,000-vertex face (median of ``--repeats``; default dpm++2m at 10 steps, the
whole network work of `animateme generate` minus file writing), then starts one busy-looping
process (``while True: pass``), times the same again, stops it, and reports both. The parent
prints, per setting, idle and loaded seconds and the ratio loaded / idle (the issue's target:
at most 2x), and which setting is fastest loaded.

Settings: ``N`` = N torch threads with OpenMP's default wait policy (libgomp spins a while on
every barrier before sleeping), ``N:passive`` = N threads with OMP_WAIT_POLICY=PASSIVE (waiting
threads sleep at once), ``cli`` = what the `animateme` CLI does by default
(:func:`animateme.threads.early_configure` with no ``--threads``, which chooses from the load it
sees at start): timed idle, then with the busy process arriving mid-run, then in a second worker
started beside the busy process (the issue's case: a command run on a loaded machine).

    python benchmarks/bench_contention.py [--settings 1,2,2:passive,cli] [--sampler dpm++2m]
        [--steps 10] [--frames 40] [--repeats 3] [--json out.json]

The machine is shared: "idle" means without the extra busy process, whatever else runs (the load
average is printed); compare the ratios of one run only.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def worker(args) -> dict:
    busy = None
    if args.start_loaded:  # the busy process runs before the command starts (it sees the load)
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        time.sleep(0.5)
    if args.setting == "cli":
        from animateme.threads import early_configure

        early_configure([])
    else:
        n, _, policy = args.setting.partition(":")
        os.environ["OMP_NUM_THREADS"] = n
        os.environ["MKL_NUM_THREADS"] = n
        if policy == "passive":
            os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
        else:
            os.environ.pop("OMP_WAIT_POLICY", None)
    import numpy as np
    import torch

    if args.setting != "cli":
        torch.set_num_threads(int(args.setting.partition(":")[0]))
    else:
        from animateme.threads import set_threads

        set_threads(None)
    from animateme.expression import animation_signal, progression_curve
    from animateme.generation import load_checkpoint, load_neutral, sample_deformations

    model = load_checkpoint(None)
    neu, _ = load_neutral(None, model.template)
    w = np.zeros(len(model.classes), np.float32)
    w[0] = 1.0
    sig = animation_signal(w, progression_curve("linear", args.frames), 1.0)

    def run() -> float:
        t0 = time.perf_counter()
        sample_deformations(model, neu, sig, sampler=args.sampler, steps=args.steps, seed=0)
        return time.perf_counter() - t0

    run()  # warm-up
    info = {"setting": args.setting, "threads": torch.get_num_threads(),
            "wait_policy": os.environ.get("OMP_WAIT_POLICY", "default"),
            "spincount": os.environ.get("GOMP_SPINCOUNT", "default")}
    if busy is not None:
        try:
            loaded = sorted(run() for _ in range(args.repeats))[args.repeats // 2]
        finally:
            busy.kill()
            busy.wait()
        return {**info, "loaded_s": loaded}
    idle = sorted(run() for _ in range(args.repeats))[args.repeats // 2]
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)
        loaded = sorted(run() for _ in range(args.repeats))[args.repeats // 2]
    finally:
        busy.kill()
        busy.wait()
    return {**info, "idle_s": idle, "loaded_s": loaded, "ratio": loaded / idle}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--settings", default="1,2,2:passive,cli")
    ap.add_argument("--sampler", default="dpm++2m")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--start-loaded", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        args.setting = args.worker
        print(json.dumps(worker(args)))
        return 0
    print(f"{os.cpu_count()} cores, load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}; "
          f"{args.sampler}-{args.steps}, K={args.frames}, median of {args.repeats}")
    rows = []
    for s in [s.strip() for s in args.settings.split(",") if s.strip()]:
        env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OMP_WAIT_POLICY")}
        cmd = [sys.executable, __file__, "--worker", s, "--sampler", args.sampler, "--steps", str(args.steps),
               "--frames", str(args.frames), "--repeats", str(args.repeats)]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
        r = json.loads(out)
        rows.append(r)
        print(f"{s:<12} threads {r['threads']}  wait {r['wait_policy']:<8}  idle {r['idle_s']:6.2f} s  "
              f"loaded {r['loaded_s']:6.2f} s  loaded/idle {r['ratio']:5.2f}x (target <= 2x)"
              + ("  (load arriving mid-run)" if s == "cli" else ""), flush=True)
        if s == "cli":  # the CLI chooses at start: the command started beside the busy process
            out = subprocess.run(cmd + ["--start-loaded"], env=env, capture_output=True, text=True,
                                 check=True).stdout.strip().splitlines()[-1]
            r2 = json.loads(out)
            r["started_loaded"] = r2
            print(f"{'cli':<12} threads {r2['threads']}  wait {r2['wait_policy']:<8}  started beside the busy "
                  f"process: {r2['loaded_s']:6.2f} s  / idle {r2['loaded_s'] / r['idle_s']:5.2f}x (target <= 2x)",
                  flush=True)
    best = min(rows, key=lambda r: r["loaded_s"])
    best_idle = min(rows, key=lambda r: r["idle_s"])
    print(f"fastest loaded: {best['setting']} ({best['loaded_s']:.2f} s); fastest idle: {best_idle['setting']} "
          f"({best_idle['idle_s']:.2f} s)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
