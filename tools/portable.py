"""Rounding that no CPU kind changes: the portable mode, its probe, and the committed policies' returns in it.

A run's float rounding depends on the CPU: MKL picks its kernels by the instruction set (AVX-512 on a Xeon, AVX2 on an
EPYC), and so do torch's own vectorised kernels; MuJoCo then amplifies a last-digit difference over an episode. The
portable mode, MODE below, fixes both: MKL's "compatible" branch (Intel's oneMKL guide, "Getting Started with
Conditional Numerical Reproducibility": the same results on Intel and Intel-compatible CPUs, at a fixed thread count)
and torch's scalar kernels (ATEN_CPU_CAPABILITY=default). Set both before Python starts, with --threads fixed:

    MKL_CBWR=COMPATIBLE ATEN_CPU_CAPABILITY=default python td3.py --threads 1 ...

  python tools/portable.py probe [MODE ...]
      the committed mujoco1m__Walker2d-v4__td3 argv (3 seeds, --threads 1) cut to 3,000 steps under each MODE
      ("VAR=VALUE ..."; "default" for none): seed 1's q_mean at step 3,000, against other kinds' (docs/testing.md)
  python tools/portable.py eval POLICY.pt ...
      each policy's first evaluation episode (seeded seed + 100) at one thread in the portable mode, as JSON: what
      `run.sh publish` records in RESULTS_DIR/policies/portable.json, and tests/test_policies.py checks on any CPU
"""
import contextlib
import csv
import io
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import kit

MODE = {"MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "default"}
ROOT = Path(__file__).resolve().parents[1]
RUN = ROOT / "results" / "runs" / "mujoco1m__Walker2d-v4__td3__s1"
CANDIDATES = ["default", "MKL_CBWR=COMPATIBLE", " ".join(f"{k}={v}" for k, v in MODE.items())]


def q_mean(mode, folder):
    """Seed 1's q_mean at step 3,000 of the committed argv cut to 3,000 steps, under `mode`'s variables."""
    argv = json.loads((RUN / "config.json").read_text())["argv"]
    flags = {**dict(zip(argv[1::2], argv[2::2])), "--total-timesteps": "3000", "--output-dir": str(folder),
             "--checkpoint-every": "0", "--run-name": "probe__s{seed}"}
    variables = dict(pair.split("=", 1) for pair in mode.split()) if mode != "default" else {}
    subprocess.run([sys.executable, str(ROOT / argv[0]), *[x for kv in flags.items() for x in kv], "--no-save-model"],
                   env={**os.environ, **variables}, check=True, stdout=subprocess.DEVNULL)
    rows = csv.DictReader(open(folder / "probe__s1" / "metrics.csv"))
    return next(row["q_mean"] for row in rows if row["step"] == "3000")


def portable_returns(policies):
    """{name: return} of each policy's first evaluation episode in the portable mode, from a child process (the mode's
    variables are read as torch starts), with this CPU's kind under "cpu"."""
    child = subprocess.run([sys.executable, __file__, "eval", *map(str, policies)], env={**os.environ, **MODE},
                           capture_output=True, text=True)
    if child.returncode:
        raise SystemExit((child.stderr.strip().splitlines() or [f"exit status {child.returncode}"])[-1])
    return json.loads(child.stdout)


def record(policies, results):
    """Each policy's portable return into RESULTS_DIR/policies/portable.json, with the CPU kind that computed it (the
    kinds that reproduced them all, "reproduced_on", are added by hand once a check there has passed)."""
    path = Path(results) / "policies" / "portable.json"
    book = json.loads(path.read_text()) if path.is_file() else {"mode": MODE, "episodes": 1, "reproduced_on": []}
    found = portable_returns(policies)
    book["policies"] = {**book.get("policies", {}), **{name: {"return": value, "cpu": found["cpu"]}
                                                       for name, value in found["returns"].items()}}
    book["policies"] = dict(sorted(book["policies"].items()))
    path.write_text(json.dumps(book, indent=1) + "\n")
    return found


def evaluate(policies):
    """portable_returns' child: the mode must be set on this process, before torch starts."""
    if any(os.environ.get(key) != value for key, value in MODE.items()):
        raise SystemExit("run.sh: error: tools/portable.py eval runs in the portable mode: " +
                         " ".join(f"{k}={v}" for k, v in MODE.items()))
    import torch
    returns, files = {}, {}
    for path in map(Path, policies):
        policy = torch.load(path, map_location="cpu", weights_only=False)
        if policy["algo"] not in files:  # (each file imported once)
            files[policy["algo"]] = kit.load(policy["algo"])
        with contextlib.redirect_stdout(io.StringIO()):  # (main's line of the return)
            result = files[policy["algo"]].main(["--env", policy["env"], "--hidden-size", str(policy["hidden_size"]),
                                                 "--eval-only", "--threads", "1", "--eval-episodes", "1",
                                                 "--checkpoint", str(path)])
        returns[path.stem] = result["eval_return"]
    return {"cpu": kit.load("td3").cpu_kind(), "returns": returns}


if __name__ == "__main__":
    kit.require()
    command, *rest = sys.argv[1:] or ["probe"]
    if command == "eval":
        print(json.dumps(evaluate(rest)))
    elif command == "probe":
        print(f"cpu: {kit.load('td3').cpu_kind()}")
        for mode in rest or CANDIDATES:
            with tempfile.TemporaryDirectory() as folder:
                print(f"{mode}: q_mean {q_mean(mode, Path(folder))} at step 3000 (seed 1)", flush=True)
    else:
        raise SystemExit(f"run.sh: error: tools/portable.py takes probe [MODE ...] or eval POLICY.pt ..., not "
                         f"{command}")
