"""The --threads default's candidates, timed as whole processes (docs/speed.md, issue 49): td3.py on Hopper-v4 for
--steps steps after --learning-starts 1000, one process alone and two started together, for each number of seeds K
and each candidate (a --threads value and the OpenMP settings put in its environment before torch starts), in
interleaved rounds; the median wall time of each, and for the pairs their time over one alone.

    python tools/threads_bench.py [--rounds N] [--ks '1 16'] [--steps N] [--candidates 'NAME ...']

A candidate: "t1" (--threads 1), "t0" (--threads 0: torch's default, one thread per core), "t0-passive" (t0 with
OMP_WAIT_POLICY=PASSIVE), "t0-spin10k" (t0 with GOMP_SPINCOUNT=10000: libgomp's threads spin 10k rounds, not 300k,
before they sleep), "default" (the file's default, nothing set)."""
import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CANDIDATES = {"t1": (["--threads", "1"], {}), "t0": (["--threads", "0"], {}),
              "t0-passive": (["--threads", "0"], {"OMP_WAIT_POLICY": "PASSIVE"}),
              "t0-spin10k": (["--threads", "0"], {"GOMP_SPINCOUNT": "10000"}), "default": ([], {})}


def command(k, steps, flags, out):
    return [sys.executable, str(ROOT / "td3.py"), "--env", "Hopper-v4", "--num-seeds", str(k), "--learning-starts",
            "1000", "--total-timesteps", str(1000 + steps), "--eval-every", str(10**9), "--eval-episodes", "1",
            "--no-save-model", "--output-dir", out, *flags]


def timed(cmds, env):
    """Seconds from starting every command at once to the last one's end."""
    start = time.perf_counter()
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for cmd in cmds]
    if any(p.wait() for p in procs):
        raise SystemExit(f"a run failed: {cmds[0]}")
    return time.perf_counter() - start


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--ks", default="1 16")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--candidates", default=" ".join(CANDIDATES))
    args = parser.parse_args()
    times = {}
    with tempfile.TemporaryDirectory() as out:
        for r in range(args.rounds):
            for k in map(int, args.ks.split()):
                for name in args.candidates.split():
                    flags, extra = CANDIDATES[name]
                    env = {**os.environ, **extra}
                    for together in (1, 2):
                        cmds = [command(k, args.steps, flags, f"{out}/{r}-{k}-{name}-{together}-{i}")
                                for i in range(together)]
                        times.setdefault((k, name, together), []).append(timed(cmds, env))
                        print(f"round {r + 1} K={k} {name} x{together}: {times[k, name, together][-1]:.1f} s",
                              flush=True)
    print("\n| K | candidate | alone (s) | two at once (s) | two / alone |\n|---|---|---|---|---|")
    for k in map(int, args.ks.split()):
        for name in args.candidates.split():
            alone, pair = statistics.median(times[k, name, 1]), statistics.median(times[k, name, 2])
            print(f"| {k} | {name} | {alone:.1f} | {pair:.1f} | {pair / alone:.2f} |")


if __name__ == "__main__":
    main()
