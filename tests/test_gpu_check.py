"""tests/gpu_check.py, the GPU check (./run.sh gpu-check): its CPU half end to end, as a machine without CUDA runs
it (slow: about 2 minutes on two busy cores), and its plumbing (fast): a part that fails says why in one line and the
next part runs; a job that fails says why and the next job runs; a worker past its part's deadline is killed; the
CPU half's time budgets scale as the tests' limits do; run.sh starts it as a script."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

import algo_helpers
import gpu_check
from algo_helpers import Child, run_child, seconds
from conftest import ROOT


@pytest.fixture(autouse=True)
def no_subprocess_left():
    """After each test, every subprocess group of the check that it left alive (in gpu_check.LIVE: a worker of
    run_workers that an error cut off, say) killed, and LIVE empty: none outlives its test or reaches the next."""
    yield
    gpu_check.kill_all()


@pytest.mark.slow
@pytest.mark.skipif(torch.cuda.is_available(), reason="the CPU half is what a machine without CUDA runs")
def test_the_cpu_half_checks_each_file_and_measures_speed_and_a_grid(tmp_path):
    """Without CUDA, at tiny sizes on Hopper-v4: each file trains 3 seeds, stops on SIGTERM, resumes from its
    checkpoint (its replay buffer inside) to the end, and --eval-only of its last seed gives its logged final eval
    return; the stacked-update test passes; the sync harness runs every update; seed-steps per second of td3.py and
    ddpgpp.py --propensity at K = 1 and 2; a grid of three processes through run.sh; the CUDA part says it was skipped;
    gpu_check.txt holds the lines printed, gpu_check.json their numbers; exit status 0."""
    with Child([sys.executable, "tests/gpu_check.py", "--out", str(tmp_path)], cwd=ROOT, text=True,
               stdout=subprocess.PIPE, stderr=subprocess.PIPE, stop=signal.SIGTERM, grace=60) as proc:
        out, err = proc.collect(600)  # (past it, or on any way out: SIGTERM, on which the check kills its subprocesses)
    assert proc.returncode == 0, out[-3000:] + err[-3000:]
    printed = [line for line in out.splitlines() if line.startswith("[")]
    assert (tmp_path / "gpu_check.txt").read_text().splitlines() == printed
    data = json.loads((tmp_path / "gpu_check.json").read_text())
    assert all(part in data for part in gpu_check.PARTS) and "summary" in data
    runs = [e for e in data["correctness"] if "stopped_at" in e]
    assert [e["line"].split(": ")[1].split(":")[0] for e in runs] == ["ddpg.py", "td3.py", "ddpgpp.py --propensity"]
    size = gpu_check.SIZES["tiny"]
    for e in runs:
        assert e["ok"] and size["stop_at"] <= e["stopped_at"] < size["total"], e["line"]
        assert e["eval_only"] == pytest.approx(e["logged"], abs=0.006), e["line"]
    assert any("stacked update" in e["line"] and e["ok"] for e in data["correctness"])
    sync = [e for e in data["sync"] if "job" in e]
    assert len(sync) == 4 and all(e["ok"] and not e["checked"] for e in sync)
    speeds = {(e["job"]["file"], e["job"]["k"]): e["sps"] for e in data["speed-cpu"] if "sps" in e}
    assert set(speeds) == {(f, k) for f in ("td3", "ddpgpp") for k in size["cpu_ks"]} and min(speeds.values()) > 0
    [grid] = [e for e in data["grid"] if "sps" in e]
    assert grid["ok"] and grid["processes"] == 3 and grid["sps"] > 0 and len(grid["per_seed"]) == 6
    assert [e["line"].split(": ", 1)[1] for e in data["speed-cuda"]] == ["skipped: no CUDA device here"]
    assert data["summary"][0]["line"].endswith("; 0 checks failed")


def test_a_part_that_fails_says_why_in_one_line_and_the_next_part_runs(tmp_path, monkeypatch):
    """A part raising mid-way: one line naming the error, then the next part; a CUDA part skipped without CUDA;
    an unknown part named; the exit status 1 (a check failed)."""
    monkeypatch.setattr(gpu_check, "setup", lambda report, deadline: {"cpus": 2})  # no GPU, no subprocess
    ran = []

    def broken(ctx, deadline):
        raise RuntimeError("broken\non purpose")

    monkeypatch.setitem(gpu_check.PARTS, "sync", (40, False, broken))
    monkeypatch.setitem(gpu_check.PARTS, "grid", (40, False, lambda ctx, deadline: ran.append(deadline)))
    assert gpu_check.main(["--out", str(tmp_path), "--parts", "sync,grid,speed-cuda,nonsense"]) == 1
    lines = [line.split("] ", 1)[1] for line in (tmp_path / "gpu_check.txt").read_text().splitlines()]
    assert lines.pop(0).startswith("limits: the CPU half's time budgets, windows and limits x ")
    assert lines[0] == "sync: FAILED: RuntimeError: broken on purpose" and lines[1].startswith("sync: part done in")
    assert len(ran) == 1 and ran[0] > time.time() and lines[2].startswith("grid: part done in")
    assert lines[3] == "speed-cuda: skipped: no CUDA device here"
    assert lines[4].startswith("nonsense: unknown part (parts: correctness, sync,")
    assert lines[5].startswith("summary: no grid measured") and lines[5].endswith("; 2 checks failed")


def test_a_failed_job_says_why_and_a_worker_past_its_deadline_is_killed(tmp_path, monkeypatch):
    """One worker, three jobs: a run refused for a bad flag (its one-line error, and the next job runs); a run far
    longer than the part's deadline (killed there, reported timed out); and the job after it (reported not run)."""
    monkeypatch.setitem(gpu_check.SCRATCH, "cwd", tmp_path)  # (MuJoCo's log file)
    report = gpu_check.Report(tmp_path)
    job = {"kind": "speed", "device": "cpu", "mode": "eager", "batch": 100, "speed": [100, 10**6, 1000],
           "run": ["--hidden-size", "8"], "k": 1}
    jobs = [{**job, "file": "td3", "flags": ["--tau", "2"]}, {**job, "file": "td3", "flags": []},
            {**job, "file": "ddpg", "flags": []}]
    deadline = time.time() + seconds(15)  # (the refusal takes a few seconds, the 10^6-step run far longer)
    results = gpu_check.run_workers(report, "speed-cpu", jobs, deadline)
    assert time.time() < deadline + seconds(10)  # the worker killed at the deadline
    assert len(results) == 1 and not results[0]["ok"]
    lines = [line.split("] ", 1)[1] for line in report.lines]
    assert lines == ["speed-cpu: td3.py --tau 2 eager K=1: FAILED: SystemExit: td3.py: error: --tau must be in (0, 1], "
                     "got 2.0", "speed-cpu: td3.py eager K=1: timed out: the part's time was spent",
                     "speed-cpu: ddpg.py eager K=1: not run: the part's time was spent"]
    assert report.failed == 1


def test_the_cpu_half_scales_its_time_budgets_as_the_tests_limits_are(tmp_path, monkeypatch):
    """Without CUDA (here with KIT_TIMEOUT_SCALE 3) each time budget and limit of the check is its seconds times
    algo_helpers.seconds(1), the scale of every limit of the tests, said in one line: a part's (its budget x slack),
    the whole check's (480 x slack, what a part whose budget is the share 1 of what is left gets), and the windows
    and limits inside the parts (Context.seconds); the setup's limit on either half. With CUDA: as written."""
    monkeypatch.setattr(algo_helpers, "TIMEOUT_SCALE", 3.0)
    scale, seen = seconds(1), {}
    assert scale >= 3

    def recorder(name):
        def part(ctx, deadline):
            seen[name] = (ctx, deadline - time.time())
        return part
    monkeypatch.setitem(gpu_check.PARTS, "sync", (40, False, recorder("sync")))
    monkeypatch.setitem(gpu_check.PARTS, "grid", (1.0, False, recorder("grid")))
    for gpu, factor in [(None, scale), ("a GPU", 1.0)]:
        seen.clear()

        def setup(report, deadline, gpu=gpu):
            seen["setup"] = deadline - time.time()
            return {"cpus": 2, "gpu": gpu}
        monkeypatch.setattr(gpu_check, "setup", setup)
        out = tmp_path / str(factor)
        assert gpu_check.main(["--out", str(out), "--parts", "sync,grid"]) == 0
        slack = gpu_check.SIZES["full" if gpu else "tiny"]["slack"]
        assert seen["setup"] == pytest.approx(30 * scale, abs=2)
        assert seen["sync"][0].scale == factor and seen["sync"][0].seconds(20) == 20 * factor
        assert seen["sync"][1] == pytest.approx(40 * slack * factor, abs=2)
        assert seen["grid"][1] == pytest.approx(480 * slack * factor, abs=5)
        lines = [line.split("] ", 1)[1] for line in (out / "gpu_check.txt").read_text().splitlines()]
        said = [line for line in lines if line.startswith("limits: ")]
        assert said == ([] if gpu else [f"limits: the CPU half's time budgets, windows and limits x {scale:.2f} "
                                        f"(this machine's slowness {algo_helpers.slowness():.2f} x "
                                        "KIT_TIMEOUT_SCALE=3), as the tests' are"])


def test_run_sh_starts_the_check_as_a_script(tmp_path):
    """./run.sh gpu-check runs tests/gpu_check.py as a script (tests/ first on sys.path, whence it imports the
    tests' time scale): setup, the limits line, a part it does not know, the summary; exit status 1."""
    result = run_child(["bash", str(ROOT / "run.sh"), "gpu-check", "--parts", "nonsense", "--out", str(tmp_path)], 120,
                       env={**os.environ, "PYTHON": sys.executable})
    parts = [line.split("] ", 1)[1].split(":")[0] for line in result.stdout.splitlines()]
    want = ["setup", *([] if torch.cuda.is_available() else ["limits"]), "nonsense", "summary"]
    assert result.returncode == 1 and parts == want, result.stdout + result.stderr
