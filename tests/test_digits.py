"""Every number to the digit: each file's Hopper-v4 run of 5,000 steps (learning starts 1,000), alone and as a group
of 3 seeds, run straight through and stopped at step 3,000 then resumed, gives the metrics.csv rows (every column but
time and sps) and the final network weights that the fixture holds. The fixture, tests/fixtures/digits.json, was
made by the files that trained the committed runs (commit and CPU kind in it), so a change that moves a number fails
here on that kind of CPU. On another kind the runs' floats round differently (torch's kernels, then MuJoCo over an
episode), so there the comparison cannot hold and the test is skipped, saying so (an expected skip of .ci/run).

Regenerate (only when a change is meant to move the numbers, and say so in its commit):
    python tests/test_digits.py KIT_DIR tests/fixtures/digits.json"""
import csv
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

FIXTURE = Path(__file__).parent / "fixtures" / "digits.json"
BUDGET = ["--env", "Hopper-v4", "--total-timesteps", "5000", "--learning-starts", "1000", "--threads", "1"]
CONFIGS = {"ddpg": ("ddpg", []), "td3": ("td3", []), "ddpgpp": ("ddpgpp", []),
           "ddpgpp-propensity": ("ddpgpp", ["--propensity"])}
NETWORKS = ("actor", "critic", "actor_target", "critic_target")


def weights_hash(path):
    """sha256 of a checkpoint's network tensors, by network and parameter name."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    h = hashlib.sha256()
    for net in NETWORKS:
        for name, tensor in sorted(ckpt[net].items()):
            h.update(f"{net}.{name}".encode())
            h.update(tensor.contiguous().numpy().tobytes())
    return h.hexdigest()


def outcome(folder):
    """A run folder's rows (without time and sps) and weights hash."""
    with open(folder / "metrics.csv") as f:
        rows = [{k: v for k, v in row.items() if k not in ("time", "sps")} for row in csv.DictReader(f)]
    return {"rows": rows, "weights": weights_hash(folder / "model.pt")}


def run(kit, config, seeds, out, stop=False, timeout=None):
    """The config's run of `seeds` seeds in `out` (straight, or stopped at step 3,000 and resumed): each seed's
    outcome."""
    algo, flags = CONFIGS[config]
    cmd = [sys.executable, str(Path(kit) / f"{algo}.py"), *BUDGET, *flags, "--num-seeds", str(seeds),
           "--output-dir", str(out), "--run-name", "digits"]
    names = ["digits"] if seeds == 1 else [f"digits__s{s}" for s in range(1, seeds + 1)]
    legs = [cmd + ["--stop-after-step", "3000"],
            cmd + ["--resume", str(Path(out) / ("digits" if seeds == 1 else "digits__s{seed}") / "model.pt")]]
    for leg in legs if stop else [cmd]:
        done = subprocess.run(leg, capture_output=True, text=True, timeout=timeout)
        assert done.returncode == 0, done.stderr[-2000:]
    return [outcome(Path(out) / name) for name in names]


def cpu_of(kit):
    code = f"import sys; sys.path.insert(0, {str(kit)!r}); import ddpg; print(ddpg.cpu_kind())"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          timeout=120).stdout.strip()


# Each configuration alone straight through and as a group of 3 stopped and resumed; KIT_DIGITS=all: all four cases of
# each (alone and grouped, straight and resumed), as the fixture holds them
ALL = os.environ.get("KIT_DIGITS") == "all"
CASES = [(config, seeds, stop) for config in CONFIGS
         for seeds, stop in (((1, False), (1, True), (3, False), (3, True)) if ALL else ((1, False), (3, True)))]


@pytest.mark.slow
@pytest.mark.parametrize("config,seeds,stop", CASES)
def test_every_number_is_the_fixtures_to_the_digit(config, seeds, stop, tmp_path):
    from algo_helpers import seconds
    from conftest import KIT_DIR
    fixture = json.loads(FIXTURE.read_text())
    if cpu_of(KIT_DIR) != fixture["cpu"]:
        pytest.skip(f"the fixture was made on {fixture['cpu']}: this CPU's kind rounds otherwise")
    got = run(KIT_DIR, config, seeds, tmp_path, stop, timeout=seconds(300))
    assert got == fixture["runs"][f"{config} seeds={seeds} stop={stop}"]


if __name__ == "__main__":
    kit, path = Path(sys.argv[1]).resolve(), Path(sys.argv[2])
    import tempfile
    runs = {}
    for config in sys.argv[3:] or CONFIGS:  # (a subset: the configs named after the path)
        for seeds in (1, 3):
            for stop in (False, True):
                with tempfile.TemporaryDirectory() as out:
                    runs[f"{config} seeds={seeds} stop={stop}"] = run(kit, config, seeds, out, stop)
                print(config, seeds, stop, flush=True)
    commit = subprocess.run(["git", "-C", str(kit), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
    old = json.loads(path.read_text())["runs"] if path.is_file() and sys.argv[3:] else {}
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps({"commit": commit.strip(), "cpu": cpu_of(kit), "runs": {**old, **runs}}, indent=1)
                    + "\n")
