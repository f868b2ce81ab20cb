"""run.sh: the experiment grids, the per-env settings, run names, skip/resume and the sbatch script.

Nothing trains here: the grids are read from --dry-run, and the runs that are launched go to a
copy of run.sh with a python stub that only records its arguments. run.sh is given the interpreter
that runs the tests ($PYTHON), whatever `python` on PATH is."""
import contextlib
import ctypes.util
import fcntl
import importlib
import importlib.util
import json
import math
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from algo_helpers import Child, read_metrics, run_child, wait_until
from conftest import load

ROOT = Path(__file__).resolve().parents[1]
RUN_SH = ROOT / "run.sh"
HEADER = ("step,time,sps,train_return,train_length,train_episodes,eval_return,eval_std,eval_success,critic_loss,"
          "actor_loss,q_mean,propensity_accuracy,beta_mean,beta_tilde_mean,ess\n")


def tool(name, monkeypatch):
    """tools/<name>.py imported afresh as run.sh runs it (tools/ first on sys.path), for the test that calls this."""
    monkeypatch.syspath_prepend(str(ROOT / "tools"))
    for module in (name, "kit"):
        sys.modules.pop(module, None)
    return importlib.import_module(name)


def run_sh(*args, script=RUN_SH, check=True, env=None):
    """run.sh with args, from an empty working folder of its own: its default ./runs holds nobody's runs."""
    with tempfile.TemporaryDirectory() as cwd:
        result = run_child(["bash", str(script), *map(str, args)], 60, cwd=cwd,
                           env={**os.environ, "PYTHON": sys.executable, **(env or {})})
    if check:
        assert result.returncode == 0, result.stderr
    return result


def assert_refused(*args, says, **kwargs):
    """run.sh with args exits with status 1, its one line on stderr 'run.sh: error: ' + says."""
    result = run_sh(*args, check=False, **kwargs)
    assert result.returncode == 1 and result.stderr.splitlines() == [f"run.sh: error: {says}"], result.stderr


# The refusals of a grid too large for this machine's free disk or memory: the dry run prints the grid all the same
# and then exits with status 1, as the run would
RESOURCES = re.compile(r"run\.sh: error: (the grid's checkpoints need .* more disk|a process of this grid needs .* at "
                       r"its peak)")


def cpus(folder, n):
    """An environment in which run.sh counts n CPUs: a `nproc` that prints n first on PATH."""
    (folder / "bin").mkdir(exist_ok=True)
    (folder / "bin" / "nproc").write_text(f"#!/bin/sh\necho {n}\n")
    (folder / "bin" / "nproc").chmod(0o755)
    return {"PATH": f"{folder / 'bin'}:{os.environ['PATH']}"}


def processes(*args, env=None, planned=False):
    """The processes of a --dry-run: one dict of flags (plus 'python' and 'file') per command line. Unless planned,
    with --no-plan, which skips the sizing of the grid (a Python process that imports torch and makes each env:
    seconds a dry run): for the tests of what a grid is, not of whether it fits."""
    result = run_sh(args[0], "--dry-run", *[] if planned else ["--no-plan"], *args[1:], check=False, env=env)
    assert result.returncode == 0 or RESOURCES.match(result.stderr.splitlines()[-1]), result.stderr
    out = result.stdout
    found = []
    for line in out.splitlines():
        if line.startswith(("#", "run.sh: ")):  # run.sh's notes: what it skips, resumes, plans
            continue
        words = shlex.split(line)
        flags, i = {"python": words[0], "file": Path(words[1]).name}, 2
        while i < len(words):
            key, _, value = words[i][2:].partition("=")
            if value or i + 1 == len(words) or words[i + 1].startswith("--"):
                flags[key] = value or True
                i += 1
            else:
                flags[key] = words[i + 1]
                i += 2
        found.append(flags)
    return found


def commands(*args, env=None, planned=False):
    """The runs of a --dry-run, one dict of flags per seed: each process's --seed .. --seed + --num-seeds - 1,
    its --run-name with {seed} filled in."""
    return [{**p, "seed": str(seed), "run-name": p["run-name"].replace("{seed}", str(seed))}
            for p in processes(*args, env=env, planned=planned)
            for seed in range(int(p["seed"]), int(p["seed"]) + int(p["num-seeds"]))]


# Grids whose planning (each process sized by the files, which make its env) cannot run here: ADROIT's env needs
# gymnasium-robotics, which the kit does not install
UNPLANNED = {"adroit": ["--no-plan"]}


def write_run(folder, steps, total, eval_last=True, checkpoint=False):
    """A fake run folder: metrics.csv with rows every 1000 steps up to `steps`, maybe a model.pt."""
    folder.mkdir(parents=True)
    (folder / "config.json").write_text("{}")
    rows = [f"{s},1,1,-100,200,1,{'-90' if eval_last or s < steps else ''},5,,,,,,,,\n"
            for s in range(1000, steps + 1, 1000)]
    (folder / "metrics.csv").write_text(HEADER + "".join(rows))
    if checkpoint:
        (folder / "model.pt").write_text("checkpoint")


@pytest.mark.parametrize("experiment, seeds, count", [
    ("table1", None, 6 * 3 * 10), ("table1", 2, 6 * 3 * 2), ("delay", 1, 2 * 4), ("propensity", 3, 3 * 3),
    ("adroit", 1, 2), ("ablation", 2, 5 * 2), ("quick", None, (2 * 3 + 1) * 3), ("mid", None, (2 * 3 + 3) * 3),
    ("hopper", None, (3 + 4) * 3), ("mujoco1m", None, (2 * 3 + 4 + 3 + 1 + 2 * 4) * 3), ("smoke", None, 2)])
def test_grid_sizes(experiment, seeds, count, tmp_path):
    """Each grid's runs, every one named apart, every seed there; the grid planned (sized) as a run would."""
    args = [experiment, "--output-dir", tmp_path, *(["--seeds", seeds] if seeds else []),
            *UNPLANNED.get(experiment, [])]
    runs = commands(*args, planned=True)
    assert len(runs) == count
    assert len({r["run-name"] for r in runs}) == count
    seeds = seeds or {"quick": 3, "mid": 3, "hopper": 3, "mujoco1m": 3, "smoke": 2}.get(experiment, 10)
    assert {int(r["seed"]) for r in runs} == set(range(1, seeds + 1))


def test_mid_grid(tmp_path):
    """mid: HalfCheetah and Walker2d at 300k steps with each file at its defaults, and on HalfCheetah at 100k ddpgpp
    with TD3's learning rate (1e-3), TD3's exploration noise (0.1), and both; 3 seeds each, the paper's per-env
    burn-in (10000 on HalfCheetah, 1000 on Walker2d)."""
    cells = {}
    for r in commands("mid", "--output-dir", tmp_path):
        arm = tuple((flag, r[flag]) for flag in ("learning-rate", "exploration-noise") if flag in r)
        cells.setdefault((r["env"], r["file"], r["total-timesteps"], arm), set()).add(int(r["seed"]))
        assert r["learning-starts"] == {"HalfCheetah-v4": "10000", "Walker2d-v4": "1000"}[r["env"]]
    rate, noise = ("learning-rate", "1e-3"), ("exploration-noise", "0.1")
    arms = [(rate,), (noise,), (rate, noise)]
    assert cells == {**{(f"{env}-v4", f"{algo}.py", "300000", ()): {1, 2, 3} for env in ("HalfCheetah", "Walker2d")
                        for algo in ("ddpg", "td3", "ddpgpp")},
                     **{("HalfCheetah-v4", "ddpgpp.py", "100000", arm): {1, 2, 3} for arm in arms}}


def test_mujoco1m_grid(tmp_path):
    """mujoco1m, 3 seeds at 1M each: HalfCheetah and Walker2d x ddpgpp --propensity, td3, ddpgpp; Humanoid x those and
    ddpg at the paper's learning rate for it (1e-4); ddpg on HalfCheetah, Walker2d and Hopper; td3 on HalfCheetah
    at CleanRL's settings (lr 3e-4, batch 256, 25000 random steps, its flags after run.sh's own, so that they hold);
    Ant (burn-in 10000) and Swimmer x ddpg, td3, ddpgpp and ddpgpp --propensity (Table 1's other rows).
    Each run's burn-in and learning rate are the last of its flags, as the file reads them."""
    cells = {}
    for r in commands("mujoco1m", "--output-dir", tmp_path):
        assert r["total-timesteps"] == "1000000"
        arm = tuple((flag, r[flag]) for flag in ("learning-rate", "batch-size", "learning-starts", "propensity")
                    if flag in r)
        cells.setdefault((r["env"], r["file"], arm), set()).add(int(r["seed"]))
    starts = {"HalfCheetah-v4": "10000", "Walker2d-v4": "1000", "Hopper-v4": "1000", "Humanoid-v4": "1000",
              "Ant-v4": "10000", "Swimmer-v4": "1000"}
    plain = {env: (("learning-starts", starts[env]),) for env in starts}
    humanoid = (("learning-rate", "1e-4"), ("learning-starts", "1000"))
    clean = (("learning-rate", "3e-4"), ("batch-size", "256"), ("learning-starts", "25000"))
    assert cells == {
        **{(env, file, plain[env] + extra): {1, 2, 3} for env in ("HalfCheetah-v4", "Walker2d-v4")
           for file, extra in (("ddpgpp.py", (("propensity", True),)), ("td3.py", ()), ("ddpgpp.py", ()))},
        **{("Humanoid-v4", file, humanoid + extra): {1, 2, 3} for file, extra in
           (("ddpgpp.py", (("propensity", True),)), ("ddpgpp.py", ()), ("td3.py", ()), ("ddpg.py", ()))},
        **{(env, "ddpg.py", plain[env]): {1, 2, 3} for env in ("HalfCheetah-v4", "Walker2d-v4", "Hopper-v4")},
        ("HalfCheetah-v4", "td3.py", clean): {1, 2, 3},
        **{(env, file, plain[env] + extra): {1, 2, 3} for env in ("Ant-v4", "Swimmer-v4") for file, extra in
           (("ddpg.py", ()), ("td3.py", ()), ("ddpgpp.py", ()), ("ddpgpp.py", (("propensity", True),)))}}


@pytest.mark.parametrize("pattern", ["Hopper-v4__ddpg$", "__td3", "Humanoid|__ddpg$", "propensity", "^mujoco1m__"])
def test_only_runs_the_cells_whose_name_matches(tmp_path, pattern):
    """--only REGEX: the grid's runs whose name, less its __s<seed>, matches, with their flags as in the whole grid."""
    grid = commands("mujoco1m", "--output-dir", tmp_path)
    expected = [r for r in grid if re.search(pattern, r["run-name"].rsplit("__s", 1)[0])]
    assert expected
    assert commands("mujoco1m", "--only", pattern, "--output-dir", tmp_path) == expected


def test_seeds_per_process_is_5_by_default(tmp_path):
    """Without --seeds-per-process each grid cell's seeds run 5 to a process: table1's 10 seeds as 1-5 and 6-10."""
    groups = {(p["run-name"], int(p["seed"]), int(p["num-seeds"]))
              for p in processes("table1", "--output-dir", tmp_path)}
    assert {(first, count) for _, first, count in groups} == {(1, 5), (6, 5)} and len(groups) == 6 * 3 * 2


def test_table1_paper_settings(tmp_path):
    runs = commands("table1", "--seeds", 1, "--output-dir", tmp_path)
    envs = ("HalfCheetah", "Walker2d", "Hopper", "Humanoid", "Ant", "Swimmer")
    assert {(r["env"], r["file"]) for r in runs} == {(f"{e}-v4", f"{a}.py") for a in ("ddpg", "td3", "ddpgpp")
                                                     for e in envs}
    for r in runs:
        base = r["env"].split("-v")[0]
        assert r["learning-starts"] == ("10000" if base in ("HalfCheetah", "Ant") else "1000")
        assert r.get("learning-rate") == ("1e-4" if base == "Humanoid" else None)
        assert r["total-timesteps"] == ("3000000" if base == "Hopper" else "10000000")
        assert (r["eval-every"], r["log-every"]) == ("5000", "1000")
        assert r["checkpoint-every"] == ("50000" if base == "Humanoid" else "10000")  # (its buffer: 5-10x larger rows)
        assert r["exp-name"] == "table1" and r["output-dir"] == str(tmp_path)
        assert r["run-name"] == f"table1__{r['env']}__{r['file'][:-3]}__s1"


def test_env_version_and_env(tmp_path):
    assert {r["env"] for r in commands("table1", "--seeds", 1, "--env-version", 5)} == {
        f"{e}-v5" for e in ("HalfCheetah", "Walker2d", "Hopper", "Humanoid", "Ant", "Swimmer")}
    assert {r["env"] for r in commands("ablation", "--seeds", 1, "--env", "Walker2d")} == {"Walker2d-v4"}
    assert {r["env"] for r in commands("adroit", "--seeds", 1, "--env-version", 5, *UNPLANNED["adroit"])} == {
        "AdroitHandDoor-v1"}


@pytest.mark.parametrize("steps, starts", [(5000, {"Hopper-v4": "500", "HalfCheetah-v4": "500"}),
                                           (200000, {"Hopper-v4": "1000", "HalfCheetah-v4": "10000"})])
def test_steps_scaling(steps, starts):
    runs = commands("quick", "--seeds", 1, "--steps", steps)
    tenth = steps // 10
    for r in runs:
        assert r["total-timesteps"] == str(steps)
        assert r["learning-starts"] == starts[r["env"]]
        assert r["eval-every"] == str(min(5000, tenth))
        assert r["log-every"] == str(min(1000, tenth))
        assert r["checkpoint-every"] == str(min(10000, tenth))


def test_run_names_and_flags():
    runs = {r["run-name"]: r for e in ("quick", "ablation", "delay") for r in commands(e, "--seeds", 1)}
    assert runs["quick__Hopper-v4__ddpgpp__propensity__s1"]["propensity"] is True
    assert "quick__HalfCheetah-v4__ddpgpp__propensity__s1" not in runs
    assert runs["ablation__Hopper-v4__ddpgpp__policy-frequency-2__s1"]["policy-frequency"] == "2"
    assert runs["ablation__Hopper-v4__ddpgpp__policy-noise-0.2__s1"]["policy-noise"] == "0.2"
    assert runs["ablation__Hopper-v4__ddpgpp__no-actor-min-q__s1"]["no-actor-min-q"] is True
    assert "propensity" not in runs["ablation__Hopper-v4__ddpgpp__s1"]
    assert runs["delay__Hopper-v4__td3__policy-frequency-8__s1"]["policy-frequency"] == "8"
    assert {r["file"] for r in runs.values() if r["exp-name"] == "delay"} == {"td3.py"}
    propensity = commands("propensity", "--seeds", 1)
    assert [r["run-name"] for r in propensity] == ["propensity__Humanoid-v4__td3__s1",
                                                   "propensity__Humanoid-v4__ddpgpp__s1",
                                                   "propensity__Humanoid-v4__ddpgpp__propensity__s1"]


def test_jobs_threads_and_extra_flags(tmp_path):
    """--jobs N: each process gets --threads nproc / N (at least 1), on a machine run.sh counts 12 CPUs on."""
    twelve = cpus(tmp_path, 12)
    for jobs, threads in ((1, "12"), (2, "6"), (5, "2"), (12, "1"), (1000, "1")):
        assert {r["threads"] for r in commands("smoke", "--jobs", jobs, env=twelve)} == {threads}, jobs
    runs = commands("smoke", "--", "--device", "cuda", "--torch-deterministic")  # (unplanned: no CUDA to plan on)
    assert all(r["device"] == "cuda" and r["torch-deterministic"] is True for r in runs)


def test_seeds_pack_into_processes_of_k(tmp_path):
    """--seeds-per-process K: each grid cell's seeds 1..N in processes of K consecutive seeds (the last one
    smaller), --num-seeds and a --run-name with {seed}; every seed exactly once."""
    for k, sizes in ((1, [1] * 10), (4, [4, 4, 2]), (10, [10]), (16, [10])):
        found = processes("propensity", "--seeds-per-process", k, "--output-dir", tmp_path)
        by_method = {}
        for p in found:
            by_method.setdefault(p["run-name"], []).append((int(p["seed"]), int(p["num-seeds"])))
        assert len(by_method) == 3 and all(p["run-name"].endswith("__s{seed}") for p in found)
        for groups in by_method.values():
            assert [n for _, n in groups] == sizes
            assert [s for first, n in groups for s in range(first, first + n)] == list(range(1, 11))


def test_skip_resume_and_move_aside(tmp_path):
    """Within a process's seeds: finished ones are skipped, the rest run in groups of consecutive seeds of
    one state (a checkpoint: resumed; stale or new: started), each group one command."""
    d = tmp_path / "smoke__Pendulum-v1__ddpgpp__s"
    write_run(Path(f"{d}1"), 2000, 2000)                           # finished: skipped
    write_run(Path(f"{d}2"), 1000, 2000, checkpoint=True)          # unfinished, checkpoint: resumed
    out = run_sh("smoke", "--seeds", 4, "--output-dir", tmp_path, "--dry-run").stdout
    write_run(Path(f"{d}3"), 2000, 2000, eval_last=False)          # no final eval, no checkpoint: moved aside
    out3 = run_sh("smoke", "--seeds", 4, "--output-dir", tmp_path, "--dry-run").stdout
    assert f"# skip {d}1: finished" in out
    groups = [(int(p["seed"]), int(p["num-seeds"]), p.get("resume"))
              for p in processes("smoke", "--seeds", 4, "--output-dir", tmp_path)]
    assert groups == [(2, 1, f"{d}{{seed}}/model.pt"), (3, 2, None)]
    assert out.count("--resume") == 1
    assert f"# move aside {d}3: unfinished, no checkpoint" in out3
    assert Path(f"{d}3/metrics.csv").exists()                      # a dry run moves nothing


def test_seeds_resume_together_only_from_one_step(tmp_path):
    """Checkpoints at steps 1000, 1000, 2000 and a new seed: three groups, each one process."""
    d = tmp_path / "smoke__Pendulum-v1__ddpgpp__s"
    for seed, step in ((1, 1000), (2, 1000), (3, 1500)):
        write_run(Path(f"{d}{seed}"), step, 2000)
        torch.save({"step": step}, Path(f"{d}{seed}") / "model.pt")
    groups = [(int(p["seed"]), int(p["num-seeds"]), "resume" in p)
              for p in processes("smoke", "--seeds", 4, "--output-dir", tmp_path)]
    assert groups == [(1, 2, True), (3, 1, True), (4, 1, False)]


STUB_LOG = "# kit commit unknown\nstub ran\n"  # a run.log of the fake kit (no git checkout) after a stub's process


@pytest.fixture
def fake_kit(tmp_path):
    """A copy of run.sh beside a python stub (its $PYTHON) that, instead of training, writes its arguments to
    $OUT_ARGS/seed-<its --seed> (or $OUT_ARGS/test), waits until the file $STUB_UNTIL exists (where it is set: a test
    lets it go on once it has done what it does while the run runs) and prints "stub ran"."""
    kit = tmp_path / "kit"
    (kit / ".venv" / "bin").mkdir(parents=True)
    shutil.copy(RUN_SH, kit / "run.sh")
    stub = kit / ".venv" / "bin" / "python"
    stub.write_text('#!/usr/bin/env bash\nname=test args=("$@")\n'
                    'for i in "${!args[@]}"; do [[ ${args[i]} == --seed ]] && name=seed-${args[i + 1]}; done\n'
                    'echo "$@" > "$OUT_ARGS/$name"\n'
                    'while [[ -n ${STUB_UNTIL:-} && ! -e $STUB_UNTIL ]]; do sleep 0.05; done\necho "stub ran"\n')
    stub.chmod(0o755)
    (tmp_path / "args").mkdir()
    return kit


def test_local_run_skips_resumes_and_moves_aside(fake_kit, tmp_path):
    out, d = tmp_path / "runs", tmp_path / "runs" / "smoke__Pendulum-v1__ddpgpp__s"
    write_run(Path(f"{d}1"), 2000, 2000)
    write_run(Path(f"{d}2"), 1000, 2000, checkpoint=True)
    write_run(Path(f"{d}3"), 1000, 2000)
    result = run_sh("smoke", "--seeds", 4, "--jobs", 2, "--output-dir", out, "--no-plan",
                    script=fake_kit / "run.sh",  # (the stub cannot plan the grid)
                    env={"OUT_ARGS": str(tmp_path / "args"), "PYTHON": str(fake_kit / ".venv" / "bin" / "python")})
    assert "4 runs in 1 processes: 1 finished before, 3 started, 0 processes failed or stopped" in result.stdout
    ran = {p.name: p.read_text().split() for p in (tmp_path / "args").iterdir()}
    assert sorted(ran) == ["seed-2", "seed-3"]  # seed 2 resumed alone, then seeds 3-4 together
    assert ran["seed-2"][-2:] == ["--resume", f"{d}{{seed}}/model.pt"] and "--resume" not in ran["seed-3"]
    assert ran["seed-3"][ran["seed-3"].index("--num-seeds") + 1] == "2"
    assert len(list(out.glob("smoke__Pendulum-v1__ddpgpp__s3.stale-*"))) == 1
    assert (Path(f"{d}3") / "run.log").read_text() == (Path(f"{d}4") / "run.log").read_text() == STUB_LOG
    assert (Path(f"{d}2") / "run.log").read_text() == STUB_LOG
    assert ran["seed-3"][0].endswith("kit/ddpgpp.py")


def git(folder, *args):
    """git -C folder args, which must succeed; its output."""
    result = run_child(["git", "-C", str(folder), "-c", "user.name=kit", "-c", "user.email=kit@localhost", *args], 30)
    assert result.returncode == 0, result.stderr
    return result.stdout.strip()


def commit_all(folder):
    """Every file under folder committed (folder a git checkout, made so if need be); the commit's sha."""
    git(folder, "init", "-q")
    git(folder, "add", "-A")
    git(folder, "commit", "-q", "-m", "kit")
    return git(folder, "rev-parse", "HEAD")


@pytest.mark.parametrize("checkout", ["its own", "none", "a folder's above it"])
def test_each_process_start_records_the_kits_commit_in_its_run_log(fake_kit, tmp_path, checkout):
    """Each process run.sh starts, here and as an array task, first writes "# kit commit SHA" into each of its seeds'
    run.log: the kit's commit as it starts (a commit between the start and a resume shows), where the kit is a git
    checkout of its own; else "unknown" (no checkout, or a kit inside another one's folders)."""
    out, folder = tmp_path / "runs", tmp_path / "runs" / "smoke__Pendulum-v1__ddpgpp__s1"
    env = {"OUT_ARGS": str(tmp_path / "args"), "PYTHON": str(fake_kit / ".venv" / "bin" / "python")}
    commits = {"its own": lambda: commit_all(fake_kit), "none": lambda: "unknown",
               "a folder's above it": lambda: commit_all(tmp_path) and "unknown"}[checkout]
    args = ["smoke", "--seeds", 1, "--output-dir", out, "--no-plan"]
    first = commits()
    run_sh(*args, script=fake_kit / "run.sh", env=env)
    assert (folder / "run.log").read_text() == f"# kit commit {first}\nstub ran\n"
    (folder / "model.pt").write_text("checkpoint")  # (so that the next process resumes it)
    (fake_kit / "run.sh").write_text((fake_kit / "run.sh").read_text() + "# an edit\n")
    second = commits()
    assert (first == second) == (checkout != "its own")
    run_sh(*args, script=fake_kit / "run.sh", env=env)
    task = tmp_path / "task.sh"
    task.write_text(run_sh(*args, "--slurm", "--dry-run", script=fake_kit / "run.sh", env=env).stdout)
    assert run_child(["bash", str(task)], 30, env={**os.environ, **env, "SLURM_ARRAY_TASK_ID": "0"}).returncode == 0
    logged = [f"# kit commit {commit}\nstub ran\n" for commit in (first, second, second)]
    assert (folder / "run.log").read_text() == "".join(logged)
    resumed = tmp_path / "args" / "seed-1"  # (the array task's, as the second's)
    assert resumed.read_text().split()[-2:] == ["--resume", str(out / "smoke__Pendulum-v1__ddpgpp__s{seed}/model.pt")]


def test_no_plan_runs_the_grid_unsized(tmp_path):
    """--no-plan: no planner runs (here a file whose plan would fail), no process is sized: the commands alone, and an
    sbatch script without --mem unless one is given."""
    script = kit_with(tmp_path, "def plan(argv):\n    raise RuntimeError('no room')\n")
    dry = run_sh("smoke", "--dry-run", "--no-plan", "--output-dir", tmp_path / "runs", script=script).stdout
    assert [line for line in dry.splitlines() if line.startswith("#")] == [] and dry.count("ddpgpp.py") == 1
    assert "cannot plan the grid" in run_sh("smoke", "--dry-run", script=script, check=False).stderr  # (planned)
    sbatch = run_sh("smoke", "--slurm", "--dry-run", "--no-plan", script=script).stdout.splitlines()
    assert not [line for line in sbatch if line.startswith("#SBATCH --mem")]
    assert "#SBATCH --mem=2G" in run_sh("smoke", "--slurm", "--dry-run", "--no-plan", "--mem", "2G",
                                        script=script).stdout.splitlines()


def test_the_python_it_runs(fake_kit, tmp_path):
    """$PYTHON, else an active venv's, else a conda env's, else the checkout's .venv, else python3: as an
    absolute path in the commands (and so in the SLURM script)."""
    venv, conda = tmp_path / "venv", tmp_path / "conda"
    for prefix in (venv, conda):
        (prefix / "bin").mkdir(parents=True)
        shutil.copy(fake_kit / ".venv" / "bin" / "python", prefix / "bin" / "python")
    plain = {k: v for k, v in os.environ.items() if k not in ("PYTHON", "VIRTUAL_ENV", "CONDA_PREFIX")}

    def python(**env):
        result = run_child(["bash", str(fake_kit / "run.sh"), "smoke", "--dry-run", "--output-dir", str(tmp_path),
                            "--no-plan"], 60, env={**plain, **env}, cwd=tmp_path)  # (stubs: no plan)
        return shlex.split(result.stdout.splitlines()[-1])[0]

    assert python(PYTHON="/opt/some/python", VIRTUAL_ENV=str(venv)) == "/opt/some/python"
    assert python(PYTHON="rel/python") == f"{tmp_path}/rel/python"
    assert python(VIRTUAL_ENV=str(venv), CONDA_PREFIX=str(conda)) == f"{venv}/bin/python"
    assert python(CONDA_PREFIX=str(conda)) == f"{conda}/bin/python"
    assert python() == str(fake_kit / ".venv" / "bin" / "python")
    shutil.rmtree(fake_kit / ".venv")
    found = python()
    assert found.startswith("/") and Path(found).name.startswith("python3")


@pytest.mark.parametrize("per_process, tasks", [(1, 36), (2, 18)])
def test_sbatch_script(tmp_path, per_process, tasks):
    """One array task per process of --seeds-per-process seeds, each a launch_pack line with the run folder
    template, its seeds and the command, run by the interpreter run.sh was given."""
    script = run_sh("table1", "--seeds", 2, "--slurm", "--dry-run", "--output-dir", tmp_path, "--partition", "gpu",
                    "--time", "12:00:00", "--mem", "16G", "--account", "rl", "--cpus-per-task", 4,
                    "--seeds-per-process", per_process).stdout
    lines = script.splitlines()
    assert lines[0] == "#!/usr/bin/env bash"
    for line in (f"#SBATCH --array=0-{tasks - 1}", "#SBATCH --signal=B:TERM@300", "#SBATCH --requeue",
                 "#SBATCH --partition=gpu", "#SBATCH --time=12:00:00", "#SBATCH --mem=16G", "#SBATCH --account=rl",
                 "#SBATCH --cpus-per-task=4",
                 f"#SBATCH --output={tmp_path}/slurm-%A_%a.out"):
        assert line in lines
    assert "launch_pack ()" in script and "kit_commit ()" in script and "tee -ia" in script
    assert f"KIT={shlex.quote(str(ROOT))}" in lines  # (kit_commit's folder)
    found = [line.strip() for line in lines if line.strip()[:1].isdigit() and ") launch_pack " in line]
    assert [int(t.split(")")[0]) for t in found] == list(range(tasks))
    seeds = set()
    for t in found:
        words = shlex.split(t.split(") ", 1)[1].rstrip(";"))
        total, template, first, count = words[1:5]
        assert words[0] == "launch_pack" and template.endswith("__s{seed}") and template.startswith(f"{tmp_path}/")
        assert total == words[words.index("--total-timesteps") + 1] and int(count) == per_process
        assert words[5] == sys.executable and words[6].endswith(".py") and words[words.index("--threads") + 1] == "4"
        seeds |= {(template, s) for s in range(int(first), int(first) + int(count))}
    assert len(seeds) == 36
    assert run_child(["bash", "-n"], 30, input=script).returncode == 0
    bare = run_sh("smoke", "--slurm", "--dry-run", "--seeds-per-process", 1).stdout
    assert "#SBATCH --array=0-1" in bare and "--partition" not in bare and "--time" not in bare
    limited = run_sh("smoke", "--slurm", "--dry-run", "--jobs", 1, "--seeds-per-process", 1).stdout
    assert "#SBATCH --array=0-1%1" in limited


def test_sbatch_task_skips_a_finished_run(tmp_path):
    write_run(tmp_path / "smoke__Pendulum-v1__ddpgpp__s2", 2000, 2000)
    script = tmp_path / "job.sh"
    script.write_text(run_sh("smoke", "--slurm", "--dry-run", "--output-dir", tmp_path, "--seeds-per-process", 1)
                      .stdout)
    result = run_child(["bash", str(script)], 30, env={**os.environ, "SLURM_ARRAY_TASK_ID": "1"})
    assert result.returncode == 0 and "skip" in result.stdout and "finished" in result.stdout


# The files' flags that went with the one-file checkpoint (issue 57): run.sh names none of them, nor its help
GONE = ("--no-save-buffer", "--save-buffer", "--no-check-resources", "--check-resources", "--capture-video",
        "--compile", "--cudagraphs")


def test_help_test_bench_and_errors(fake_kit, tmp_path, td3):
    text = run_sh("--help").stdout
    for word in ("table1", "delay", "propensity", "adroit", "ablation", "quick", "smoke", "test", "bench", "--seeds",
                 "--steps", "--env", "--env-version", "--jobs", "--output-dir", "--dry-run", "--slurm", "--partition",
                 "--time", "--mem", "--account", "--cpus-per-task", "run.log", "mid", "--seeds-per-process", "$PYTHON",
                 "--no-plan", "# kit commit"):
        assert word in text
    assert [flag for flag in GONE if re.search(f"{flag}\\b", RUN_SH.read_text())] == []
    advised = [flag for example in re.findall(r"-- (--[^)]*)", text) for flag in re.findall(r"--[a-z-]+", example)]
    assert advised and set(advised) <= {f"--{name.replace('_', '-')}" for name in td3.Args.__dataclass_fields__}
    bench = run_sh("bench", "--bogus", check=False)
    assert bench.returncode == 1 and "bench takes" in bench.stderr
    bench = run_sh("bench", "--against", tmp_path, check=False)  # a folder without the kit's files
    assert bench.returncode == 1 and bench.stderr.strip().endswith(
        f"got --against '{tmp_path}', a folder without the kit's ddpg.py, td3.py and ddpgpp.py"), bench.stderr
    run_sh("test", "-k", "x", script=fake_kit / "run.sh", env={"OUT_ARGS": str(tmp_path / "args"),
                                                                "PYTHON": str(fake_kit / ".venv" / "bin" / "python")})
    assert (tmp_path / "args" / "test").read_text().split() == ["-m", "pytest", "-n", "2", "--dist", "loadgroup", "-q",
                                                                 "-k", "x"]


@pytest.mark.parametrize("args, says", [
    *[(["quick", flag, value, "--dry-run"], f"{flag} takes a positive integer, got {value}")
      for flag in ("--seeds", "--steps", "--jobs", "--seeds-per-process", "--cpus-per-task")
      for value in ("0", "-1", "1.5", "x", "")],
    *[(["quick", flag], f"{flag} needs a value") for flag in ("--seeds", "--env", "--output-dir", "--mem", "--only")],
    (["quick", "--only", "ddpg(", "--dry-run"], "--only takes a regular expression (bash's =~), got ddpg("),
    (["quick", "--only", "Walker2d", "--dry-run"], "--only Walker2d matches no run of quick"),
    (["table1", "--env-version", "3", "--dry-run"], "--env-version must be 4 or 5, got 3"),
    (["nosuch", "--dry-run"], "unknown experiment nosuch (see --help)"),
    (["quick", "--bogus"], "unknown option --bogus (see --help)"),
    (["quick", "smoke"], "one experiment at a time (got quick and smoke)"),
    (["smoke", "--slurm", "--dry-run", "--mem", "lots"],
     "--mem takes a number of MB, or one with K, M, G or T (SLURM's form), got lots"),
    (["publish", "somewhere"], "publish takes RUN_DIR ... RESULTS_DIR")])
def test_bad_options_are_refused_in_one_line_naming_them(args, says):
    assert_refused(*args, says=says)


def test_bash_syntax():
    result = run_child(["bash", "-n", str(RUN_SH)], 30)
    assert result.returncode == 0, result.stderr


@pytest.mark.skipif(not shutil.which("shellcheck"), reason="shellcheck is not installed here (CI installs it)")
def test_shellcheck():
    result = run_child(["shellcheck", str(RUN_SH)], 60)
    assert result.returncode == 0, result.stdout


@pytest.mark.slow
def test_bench_prints_every_configuration_and_the_breakdown():
    """A functional check of `run.sh bench` at a tiny budget on Pendulum (its numbers mean nothing here):
    a row per file and batch with a cell per K, and the propensity, random-stream and denormal lines.
    Slow: 32 short training runs and their FLOP counts (6 minutes here beside a training sweep)."""
    result = run_child(["bash", str(RUN_SH), "bench", "--env", "Pendulum-v1", "--rounds", "1", "--steps", "100",
                        "--learning-starts", "20", "--ks", "1 2", "--batches", "100 256"], 400,
                       env={**os.environ, "PYTHON": sys.executable})
    assert result.returncode == 0, result.stderr[-2000:]
    rows = [line.split("|")[1:-1] for line in result.stdout.splitlines() if line.startswith("| ") and ".py" in line]
    labels = [(cells[0].strip(), cells[1].strip()) for cells in rows]
    assert labels == [(f"{name}.py{flag}", batch) for batch in ("100", "256") for name, flag in
                      (("ddpg", ""), ("td3", ""), ("ddpgpp", ""), ("ddpgpp", " --propensity"))]
    for cells in rows:
        assert float(cells[2]) > 0 and all(float(c.split()[0]) > 0 for c in cells[3:5]) and "(K=" in cells[5]
    for batch in ("100", "256"):
        assert f"batch {batch}: --propensity adds to ddpgpp.py's step: K=1" in result.stdout
    assert "per-seed random streams" in result.stdout and "K=2" in result.stdout.split("per-seed random streams")[1]
    assert "torch.set_flush_denormal(True): td3.py" in result.stdout


@pytest.mark.slow
def test_bench_against_another_checkout_gives_each_configurations_ratio(tmp_path):
    """`run.sh bench --against DIR` with DIR a copy of the kit's own three files: each configuration is timed beside
    DIR's in the same rounds, and a table gives this checkout's rate over DIR's for every file, batch and K (a
    finite, positive ratio; its value means nothing at this budget). Slow: 16 short training runs."""
    for name in ("ddpg", "td3", "ddpgpp"):
        shutil.copy(RUN_SH.parent / f"{name}.py", tmp_path)
    result = run_child(["bash", str(RUN_SH), "bench", "--env", "Pendulum-v1", "--rounds", "1", "--steps", "100",
                        "--learning-starts", "20", "--ks", "1 2", "--batches", "100", "--against", str(tmp_path)],
                       400, env={**os.environ, "PYTHON": sys.executable})
    assert result.returncode == 0, result.stderr[-2000:]
    table = result.stdout.split(f"this checkout over --against {tmp_path}")[1]
    rows = [line.split("|")[1:-1] for line in table.splitlines() if line.startswith("| ") and ".py" in line]
    assert [cells[0].strip() for cells in rows] == ["ddpg.py", "td3.py", "ddpgpp.py", "ddpgpp.py --propensity"]
    for cells in rows:
        assert cells[1].strip() == "100" and all(0 < float(c.split()[0]) < math.inf for c in cells[2:4]), cells


def test_bench_times_cleanrls_file_and_td3_as_their_users_run_them(tmp_path, monkeypatch):
    """`run.sh bench --cleanrl DIR` starts CleanRL's TD3 file with DIR's own Python, from DIR's checkout (PYTHONPATH),
    and td3.py with this Python, both in the user's environment without any variable the kit sets (threads, OpenMP
    waits, MKL and ATen settings, torch's caches), the same env, batch and learning starts, two budgets apart by the
    steps timed; the rate is the steps over the difference of the two processes' wall times. CleanRL's file at one
    thread gets OMP_NUM_THREADS=1 and nothing else of the kit's."""
    kit_variables = {"OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "KMP_BLOCKTIME": "0",
                     "ATEN_CPU_CAPABILITY": "avx2", "TORCHINDUCTOR_CACHE_DIR": str(tmp_path)}
    for name, value in {**kit_variables, "A_USER_SETTING": "kept"}.items():
        monkeypatch.setenv(name, value)
    bench = tool("bench", monkeypatch)
    (tmp_path / "cleanrl").mkdir()
    (tmp_path / "cleanrl" / "td3_continuous_action.py").write_text("")
    bench.A = bench.parse(["--cleanrl", str(tmp_path), "--env", "Walker2d-v4", "--learning-starts", "700"])
    calls = []

    def run(cmd, cwd, env, **kwargs):  # a process whose wall time is 50 ms per 1000 steps of its budget
        calls.append((cmd, env))
        time.sleep(int(cmd[cmd.index("--total-timesteps") + 1]) / 2e4)
        return subprocess.CompletedProcess(cmd, 0)
    monkeypatch.setattr(bench.subprocess, "run", run)
    rates = [bench.process_rate(command, 1, 600) for command in (bench.cleanrl_command("256"),
                                                                    bench.kit_command("256", 1))]
    assert all(0 < rate < math.inf for rate in rates)
    assert [cmd[:2] for cmd, _ in calls[::2]] == [
        [str(tmp_path / ".venv" / "bin" / "python"), str(tmp_path / "cleanrl" / "td3_continuous_action.py")],
        [sys.executable, str(ROOT / "td3.py")]]
    for cmd, env in calls:
        assert not set(env) & set(kit_variables) and env["A_USER_SETTING"] == "kept"
        flag = {"--env-id": "Walker2d-v4", "--env": "Walker2d-v4", "--learning-starts": "700", "--batch-size": "256"}
        assert all(cmd[cmd.index(f) + 1] == v for f, v in flag.items() if f in cmd) and "--batch-size" in cmd
    assert [env.get("PYTHONPATH") for _, env in calls[::2]] == [str(tmp_path), os.environ.get("PYTHONPATH")]
    totals = [int(cmd[cmd.index("--total-timesteps") + 1]) for cmd, _ in calls]
    assert totals[1] - totals[0] == totals[3] - totals[2] == 600
    cmd, env = bench.cleanrl_command("256", one_thread=True)  # CleanRL's file on one core: that variable alone
    assert cmd == bench.cleanrl_command("256")[0] and set(env) & set(kit_variables) == {"OMP_NUM_THREADS"}
    assert env["OMP_NUM_THREADS"] == "1" and env["A_USER_SETTING"] == "kept"


def test_bench_divides_each_file_by_its_cleanrl_counterpart(tmp_path, monkeypatch, capsys):
    """`run.sh bench --cleanrl DIR --files 'ddpg td3 ddpgpp'`: ddpg.py is timed against CleanRL's
    ddpg_continuous_action.py, td3.py and ddpgpp.py against its td3_continuous_action.py, each at every batch and
    at K seeds, every ratio over the counterpart's rate of the same round and batch, as run and at one thread."""
    bench = tool("bench", monkeypatch)
    (tmp_path / "cleanrl").mkdir()
    for algo in ("ddpg", "td3"):
        (tmp_path / "cleanrl" / f"{algo}_continuous_action.py").write_text("")
    bench.A = bench.parse(["--cleanrl", str(tmp_path), "--files", "ddpg td3 ddpgpp", "--rounds", "1", "--ks", "1 4",
                           "--batches", "100 256"])
    rate = {"ddpg_continuous_action.py": 100, "td3_continuous_action.py": 50, "ddpg.py": 150, "td3.py": 60,
            "ddpgpp.py": 40}
    monkeypatch.setattr(bench, "process_rate", lambda command, seeds, steps: rate[Path(command[0][1]).name] * seeds
                        / (1 + (command[1].get("OMP_NUM_THREADS") == "1")))  # (CleanRL at one thread: half)
    bench.compare_with_cleanrl()
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ") and ".py" in line]
    ratios = {c[0].strip(): [x.split()[0] for x in c[2:]] for c in (line.split("|")[1:-1] for line in lines)}
    rows = {label: as_run for label, (as_run, _) in ratios.items()}  # over CleanRL's as run; then at one thread:
    assert ratios["td3.py, batch 256"][1] == "2.40x" and ratios["ddpg.py --num-seeds 4, batch 100"][1] == "12.00x"
    assert ratios["CleanRL td3_continuous_action.py at OMP_NUM_THREADS=1, batch 100"][1] == "1.00x"
    assert rows == {**{f"CleanRL {a}_continuous_action.py{one}, batch {b}": r for a in ("ddpg", "td3")
                       for b in ("100", "256") for one, r in (("", "1.00x"), (" at OMP_NUM_THREADS=1", "0.50x"))},
                    **{f"{f}.py, batch {b}": ratio for f, ratio in (("ddpg", "1.50x"), ("td3", "1.20x"),
                                                                      ("ddpgpp", "0.80x")) for b in ("100", "256")},
                    "ddpg.py --num-seeds 4, batch 100": "6.00x", "td3.py --num-seeds 4, batch 100": "4.80x",
                    "ddpgpp.py --num-seeds 4, batch 100": "3.20x"}
    for bad in ("sac", ""):
        with pytest.raises(SystemExit, match="--files"):
            bench.parse(["--cleanrl", str(tmp_path), "--files", bad])


def test_bench_profile_gives_each_files_step_in_phases_and_the_updates_shares():
    """`run.sh bench --profile`: a row per file, batch and K, at the threads the file takes for K seeds, with each
    phase's ms (positive) and the update's matmul, Adam and other shares of its self time (percentages adding to 100,
    the matmuls a part of every update)."""
    result = run_child(["bash", str(RUN_SH), "bench", "--profile", "--env", "Pendulum-v1", "--ks", "1 2",
                        "--batches", "64"], 300, env={**os.environ, "PYTHON": sys.executable})
    assert result.returncode == 0, result.stderr[-2000:]
    rows = [line.split("|")[1:-1] for line in result.stdout.splitlines() if line.startswith("| ") and ".py" in line]
    assert [(c[0].strip(), c[1].strip(), c[2].strip()) for c in rows] == [
        (f"{name}.py{flag}", "64", k) for name, flag in (("ddpg", ""), ("td3", ""), ("ddpgpp", ""),
                                                         ("ddpgpp", " --propensity")) for k in ("1", "2")]
    for cells in rows:
        assert int(cells[3]) == min(int(cells[2]), len(os.sched_getaffinity(0)))
        assert all(float(c) > 0 for c in cells[4:8]), cells
        shares = [int(c.strip().rstrip("%")) for c in cells[8:]]
        assert shares[0] > 0 and abs(sum(shares) - 100) <= 2, cells

# The smoke grid's process (Pendulum-v1, ddpgpp, hidden 256, 2 seeds, 2000 steps), sized by hand: the buffers
# 2 x 2000 rows x 36 bytes; per seed an actor 3-256-256-1 (67073 weights and biases) and two critics 4-256-256-1
# (67329 each); memory = the buffers + one seed's rows (a checkpoint's clone) + 3 x 4 bytes x parameters (gradients,
# Adam's moments); disk = each seed's model.pt (its rows, networks, targets and moments: 4 x 4 bytes x parameters)
# twice, the last checkpoint's and the next's.
SMOKE_PARAMS = 2 * (67073 + 2 * 67329)
SMOKE_MEMORY = 2 * 2000 * 36 + 2000 * 36 + 12 * SMOKE_PARAMS
SMOKE_DISK = 2 * (2 * 2000 * 36 + 16 * SMOKE_PARAMS)


def test_dry_run_prints_each_processes_memory_and_disk(tmp_path):
    out = run_sh("smoke", "--dry-run", "--output-dir", tmp_path).stdout.splitlines()
    assert out[0] == f"# peak memory {SMOKE_MEMORY / 1e9:.2f} GB (cpu), checkpoints {SMOKE_DISK / 1e9:.2f} GB of disk"
    assert "ddpgpp.py" in out[1] and not (tmp_path / "smoke__Pendulum-v1__ddpgpp__s1").exists()


PEAK = f"{SMOKE_MEMORY / 1e9:.2f} GB"  # (5.1 MB)


@pytest.mark.parametrize("mb, says", [  # (SLURM's MB are 2^20 bytes)
    (8, f"running 1 processes at once, not 2: each needs up to {PEAK} of memory, {8 * 2**20 / 1e9:.2f} GB free"),
    (20, None),  # both fit
    (5, f"a process of this grid needs {PEAK} of memory at its peak, over 90 % of the {5 * 2**20 / 1e9:.2f} GB free: "
        "use fewer --seeds-per-process, or -- --buffer-size N")])
def test_a_grid_runs_no_more_processes_at_once_than_fit(tmp_path, mb, says):
    """Two processes of the smoke grid's size (2 seeds each) at --jobs 2 on 4 CPUs, under a SLURM allocation of `mb`
    MB: the dry run says what the run would, gives each process the --threads of the number at once (4 alone, 2 each
    for two), and exits as the run would (1 where no process fits)."""
    result = run_sh("smoke", "--seeds", 4, "--seeds-per-process", 2, "--jobs", 2, "--dry-run", "--output-dir", tmp_path,
                    env={"SLURM_MEM_PER_NODE": str(mb), **cpus(tmp_path, 4)}, check=False)
    notes = [line for line in (result.stdout + result.stderr).splitlines() if line.startswith("run.sh: ")]
    assert notes == ([] if says is None else [("run.sh: error: " if mb == 5 else "run.sh: ") + says]), notes
    assert result.returncode == (1 if mb == 5 else 0)
    threads = [shlex.split(line) for line in result.stdout.splitlines() if "ddpgpp.py" in line]
    assert len(threads) == 2  # printed all the same
    assert {words[words.index("--threads") + 1] for words in threads} == {{8: "4", 20: "2", 5: "2"}[mb]}  # 4 CPUs


def test_slurm_mem_is_the_largest_tasks_need_and_a_lower_mem_is_refused(tmp_path):
    need = SMOKE_MEMORY * 12 // 10 // 2**20 + 1024  # MB: its peak + 20 % + 1 GiB
    script = run_sh("smoke", "--slurm", "--dry-run", "--output-dir", tmp_path).stdout
    assert f"#SBATCH --mem={need}M" in script.splitlines()
    assert "#SBATCH --mem=2G" in run_sh("smoke", "--slurm", "--dry-run", "--mem", "2G").stdout.splitlines()
    assert_refused("smoke", "--slurm", "--dry-run", "--mem", "1G", says=f"--mem 1G is below the {need} MB the "
                   "largest task needs (its peak memory, plus 20 % and 1 GiB)")


@pytest.mark.skipif(os.geteuid() != 0 or sys.platform != "linux", reason="mounting a tmpfs needs root on Linux")
def test_a_grid_whose_checkpoints_do_not_fit_on_the_disk_is_refused(tmp_path):
    """On a 16 MB disk: the smoke grid's two processes need 2 x 13 MB, finished runs included; one fits."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if run_child(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(disk)], 30).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        one = run_sh("smoke", "--seeds", 2, "--seeds-per-process", 2, "--output-dir", disk, "--dry-run")
        assert "run.sh: " not in one.stdout + one.stderr  # one process's 13 MB fit
        grid = run_sh("smoke", "--seeds", 4, "--seeds-per-process", 2, "--output-dir", disk, check=False)
        assert grid.returncode == 1 and "run.sh: error: the grid's checkpoints need 0.03 GB more disk" in grid.stderr
        assert "over 90 % of the 0.02 GB free under" in grid.stderr and not list(disk.iterdir())
    finally:
        run_child(["umount", str(disk)], 30)


def test_publish_keeps_the_records_with_relative_paths_and_what_eval_only_needs(tmp_path):
    """./run.sh publish RUN RESULTS: RESULTS/runs/RUN gets the run's metrics.csv and its config.json with every path
    relative to the repository (RESULTS's parent), a resume's too: its --output-dir as results/runs, its file by name;
    RESULTS/policies/RUN.pt the final actor and its metadata alone (no buffer, critics, targets or optimizer state), the
    CPU's kind and a probe, which --eval-only evaluates to the run's logged final return, seeded from the policy's seed;
    the config's "git_commit" the one run.sh logged as the run started, "git_commits" each one, as it resumed at
    another. A folder that is not a finished run, or a record naming a path outside its run's folder and the kit, is
    refused in one line."""
    flags = ["--env", "Pendulum-v1", "--hidden-size", "32", "--batch-size", "32", "--threads", "1",
             "--eval-episodes", "2", "--seed", "7", "--learning-starts", "300"]
    out, results = tmp_path / "elsewhere" / "runs", tmp_path / "results"
    for steps, more in ((400, ["--output-dir", str(out), "--run-name", "r"]), (600, ["--resume", f"{out}/r/model.pt"])):
        run = run_child([sys.executable, str(ROOT / "td3.py"), *flags, "--total-timesteps", str(steps), *more], 120)
        assert run.returncode == 0, run.stderr
    shas = ["a1" * 20, "b2" * 20]  # (a start at one commit, a resume at another, as run.sh logs them)
    (out / "r" / "run.log").write_text(f"# kit commit {shas[0]}\nstarted\n# kit commit {shas[1]}\nresumed\n")
    stdout = run_sh("publish", out / "r", results).stdout
    policy = results / "policies" / "r.pt"
    book = json.loads((results / "policies" / "portable.json").read_text())
    portable = book["policies"]["r"]["return"]  # (its first evaluation episode in the portable mode)
    assert stdout.strip() == (f"{policy}: td3, Pendulum-v1, seed 7, step 600; {results / 'runs' / 'r'}; portable "
                              f"return {portable:.2f} (policies/portable.json)")
    assert book["mode"] == {"MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "default"}
    assert list(book["policies"]) == ["r"]
    assert book["policies"]["r"]["cpu"].endswith("torch DEFAULT")  # (computed with torch's scalar kernels)
    config = json.loads((results / "runs" / "r" / "config.json").read_text())
    assert (results / "runs" / "r" / "metrics.csv").read_bytes() == (out / "r" / "metrics.csv").read_bytes()
    assert config["argv"][0] == config["resumes"][0]["argv"][0] == "td3.py" and len(config["resumes"]) == 1
    assert config["git_commit"] == shas[0] and config["git_commits"] == shas
    assert config["args"]["output_dir"] == "results/runs"  # (a resume's is unused: its --resume names the folder)
    assert config["resumes"][0]["args"]["resume"] == "results/runs/r/model.pt"
    assert "results/runs/r/model.pt" in config["resumes"][0]["argv"] and str(tmp_path) not in json.dumps(config)
    saved = torch.load(policy, weights_only=False)
    assert set(saved) == {"algo", "env", "hidden_size", "seed", "obs_dim", "act_dim", "step", "args", "actor", "cpu",
                          "probe"}
    assert saved["cpu"] == load("td3").cpu_kind() and saved["probe"]["obs"].shape == (50, 3)
    assert policy.stat().st_size < (out / "r" / "model.pt").stat().st_size / 4
    logged = read_metrics(out / "r" / "metrics.csv")[-1]["eval_return"]
    evaluated = run_child([sys.executable, str(ROOT / "td3.py"), *flags[:-4], "--eval-only", "--checkpoint",
                           str(policy)], 60).stdout
    assert f"eval return {float(logged):.2f} " in evaluated and "episodes of seed 7" in evaluated
    in_mode = run_child([sys.executable, str(ROOT / "td3.py"), *flags[:-6], "--eval-episodes", "1", "--eval-only",
                         "--checkpoint", str(policy)], 60, env={**os.environ, **book["mode"]}).stdout
    assert f"eval return {portable:.2f} +- 0.00 over 1 episodes" in in_mode
    record = json.loads((out / "r" / "config.json").read_text())
    (out / "r" / "config.json").write_text(json.dumps({**record, "args": {**record["args"], "checkpoint": "/x.pt"}}))
    for folder, reason in ((out / "r", f"{out / 'r'}/config.json names /x.pt, outside its run's folder and the kit"),
                           (tmp_path, f"{tmp_path} is not a run folder with config.json, metrics.csv and model.pt")):
        assert_refused("publish", folder, results, says=reason)


@pytest.mark.parametrize("log, recorded", [
    (None, {}), ("# kit commit unknown\nstub ran\n", {}), ("ran\n# kit commit 1234567\n", {"git_commit": "1234567"}),
    (f"# kit commit {'c' * 40}\nran\n# kit commit {'c' * 40}\nresumed\n", {"git_commit": "c" * 40})])
def test_publish_records_the_commit_that_run_sh_logged_as_the_run_started(tmp_path, monkeypatch, log, recorded):
    """The commit of the first "# kit commit SHA" line of run.log, every one only where they differ; none where run.log
    names none (no run.log: a file run alone; "unknown": a kit that was no git checkout)."""
    if log is not None:
        (tmp_path / "run.log").write_text(log)
    assert tool("publish", monkeypatch).commits(tmp_path) == recorded


# A grid that no disk holds: smoke's seeds with 10^13-row buffers (720 TB of checkpoints), sized and never run
HUGE = ["--steps", 10**13, "--", "--buffer-size", 10**13]


@pytest.mark.parametrize("case", ["disk", "memory"])
def test_a_dry_run_refuses_what_the_run_refuses_with_its_status(tmp_path, case):
    """What a run here refuses (its checkpoints over the free disk, a process over the free memory: here a SLURM
    allocation of 5 MB), the dry run refuses too, in the same line and with status 1, after printing the grid;
    neither touches the output folder."""
    args, env, refusal = {"disk": (HUGE, {}, "the grid's checkpoints need"),
                          "memory": ([], {"SLURM_MEM_PER_NODE": "5"}, "a process of this grid needs")}[case]
    out = tmp_path / "runs"
    dry = run_sh("smoke", "--output-dir", out, "--dry-run", *args, env=env, check=False)
    real = run_sh("smoke", "--output-dir", out, *args, env=env, check=False)
    assert real.returncode == dry.returncode == 1, dry.stderr + real.stderr
    assert real.stderr.startswith(f"run.sh: error: {refusal}") and len(real.stderr.splitlines()) == 1
    gbs = r"\d+\.\d\d GB"  # (the free disk drifts between the two)
    assert re.sub(gbs, "", dry.stderr.splitlines()[-1]) == re.sub(gbs, "", real.stderr.splitlines()[-1])
    assert "ddpgpp.py" in dry.stdout.splitlines()[-1] and not out.exists()


def bare_python(folder):
    """A Python without the kit's packages: this one without its site-packages (-S)."""
    path = folder / "bare-python"
    path.write_text(f'#!/bin/sh\nexec {shlex.quote(sys.executable)} -S "$@"\n')
    path.chmod(0o755)
    return path


@pytest.mark.parametrize("command", ["dry run", "run", "bench", "publish"])
def test_a_python_without_the_kits_packages_is_told_in_one_line(tmp_path, command):
    """PYTHON=a Python that lacks torch and the rest: one line naming it, what it lacks and how to install them, or to
    point PYTHON at another; no traceback, and no folder made."""
    out = tmp_path / "runs"
    args = {"dry run": ["smoke", "--dry-run", "--output-dir", out], "run": ["smoke", "--output-dir", out],
            "bench": ["bench"], "publish": ["publish", tmp_path / "run", out]}[command]
    result = run_sh(*args, env={"PYTHON": str(bare_python(tmp_path))}, check=False)
    lines = result.stderr.splitlines()
    assert result.returncode == 1 and len(lines) == 1, result.stderr
    assert lines[0].startswith("run.sh: error: ")
    assert f"{sys.executable} lacks torch, gymnasium, mujoco, numpy" in lines[0]
    assert "pip install torch==2.13.0 && pip install -r requirements.txt" in lines[0] and "PYTHON=" in lines[0]
    assert not out.exists()


def kit_with(tmp_path, ddpgpp):
    """A copy of run.sh and tools/ in tmp_path/kit beside a ddpgpp.py of the source `ddpgpp`; returns its run.sh."""
    shutil.copytree(ROOT / "tools", tmp_path / "kit" / "tools", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(RUN_SH, tmp_path / "kit" / "run.sh")
    (tmp_path / "kit" / "ddpgpp.py").write_text(ddpgpp)
    return tmp_path / "kit" / "run.sh"


def test_the_grid_is_sized_by_each_files_plan_alone(tmp_path):
    """A ddpgpp.py with nothing but plan(argv) is planned: each process's argv (its command's flags) goes to plan,
    and its answer is what the dry run prints and what decides the processes at once (here 2 of --jobs 3)."""
    script = kit_with(tmp_path, "import json, pathlib\n\n\ndef plan(argv):\n"
                                "    with open(pathlib.Path(__file__).with_name('argv.jsonl'), 'a') as f:\n"
                                "        f.write(json.dumps(argv) + '\\n')\n"
                                "    return {'memory': 3 * 10**9, 'disk': 2 * 10**6, 'held': 0, 'device': 'cpu', "
                                "'free_memory': 7 * 10**9}\n")
    out = run_sh("smoke", "--seeds", 6, "--seeds-per-process", 2, "--jobs", 3, "--dry-run", "--output-dir",
                 tmp_path / "runs", script=script).stdout.splitlines()
    def unthreaded(flags):  # the flags but --threads N
        i = flags.index("--threads")
        return flags[:i] + flags[i + 2:]

    commands = [unthreaded(shlex.split(line)[2:]) for line in out if "ddpgpp.py" in line]  # (--threads follows the 2)
    planned = [unthreaded(json.loads(line)) for line in (tmp_path / "kit" / "argv.jsonl").read_text().splitlines()]
    assert planned == commands and len(commands) == 3
    assert out[0] == "run.sh: running 2 processes at once, not 3: each needs up to 3.00 GB of memory, 7.00 GB free"
    assert out.count("# peak memory 3.00 GB (cpu), checkpoints 0.00 GB of disk") == 3


@pytest.mark.parametrize("source, says", [
    ("def plan(argv):\n    raise RuntimeError('no room')\n", "ddpgpp.py's plan(argv) failed: RuntimeError: no room"),
    ("def main(argv=None):\n    pass\n", "ddpgpp.py has no plan(argv), nor the parts run.sh sizes a grid with"),
    ("import nosuchpackage\n", "ddpgpp.py cannot be imported: ModuleNotFoundError: No module named 'nosuchpackage'"),
    (None, "ddpgpp.py: error: argument --hidden-size: invalid int value: 'wide'")])
def test_any_failure_of_the_planner_is_one_line(tmp_path, source, says):
    """A file whose plan(argv) raises, a file without plan, one that cannot be imported, a bad flag: the grid is not
    planned, in one line (no traceback), with status 1, for a dry run as for a run."""
    script = RUN_SH if source is None else kit_with(tmp_path, source)
    for dry in (["--dry-run"], []):
        result = run_sh("smoke", *dry, "--output-dir", tmp_path / "runs", "--", "--hidden-size",
                        "wide" if source is None else "64", script=script, check=False)
        lines = result.stderr.splitlines()
        assert result.returncode == 1 and len(lines) == 1, result.stderr
        assert lines[0].startswith("run.sh: error: cannot plan the grid: ") and says in lines[0], lines[0]
    assert not (tmp_path / "runs").exists()


@contextlib.contextmanager
def holding(folder):
    """Hold folder/.lock as a run does (flock, "<pid> <host>" in it), from this test's process."""
    with open(folder / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        lock.write(f"{os.getpid()} {socket.gethostname()}\n")
        lock.flush()
        yield


def files_of(folder):
    """Every file under folder (and its name's .stale-* siblings) with its bytes: what a run or run.sh may change."""
    return {p: p.read_bytes() for d in (folder, *folder.parent.glob(folder.name + ".stale-*"))
            for p in d.rglob("*") if p.is_file()}


def test_a_second_run_sh_of_one_grid_is_refused_while_the_first_runs(fake_kit, tmp_path):
    """./run.sh smoke started twice on one --output-dir: while the first runs (its run holding seed 1's .lock, as the
    files do), the second and its dry run are refused in one line naming the grid's lock and the first's pid, before
    they touch any folder; the first goes on alone (each seed's run.log holds one run's output)."""
    out, stub = tmp_path / "runs", fake_kit / ".venv" / "bin" / "python"
    go = tmp_path / "go"  # (the first's run waits for it)
    env = {"OUT_ARGS": str(tmp_path / "args"), "PYTHON": str(stub), "STUB_UNTIL": str(go)}
    cmd = ["bash", str(fake_kit / "run.sh"), "smoke", "--output-dir", str(out), "--no-plan"]
    with Child(cmd, env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as first:
        wait_until((tmp_path / "args" / "seed-1").exists, 30, "start of the first one's process of the grid", first)
        lock = out / ".run.sh-smoke.lock"
        says = (f"run.sh: error: another run.sh smoke runs into {out}: its lock {lock} is held by pid {first.pid} on "
                f"{socket.gethostname()}; wait for it, or stop it")
        seeds = [out / f"smoke__Pendulum-v1__ddpgpp__s{seed}" for seed in (1, 2)]
        with holding(seeds[0]):
            folders = files_of(seeds[0]) | files_of(seeds[1])
            for dry in (["--dry-run"], []):
                second = run_child(cmd[:3] + dry + cmd[3:], 60, env={**os.environ, **env})
                assert second.returncode == 1 and second.stderr.splitlines() == [says], second.stderr
            assert files_of(seeds[0]) | files_of(seeds[1]) == folders and first.poll() is None
        go.touch()
        stdout, stderr = first.collect(60)
    assert first.returncode == 0, stderr
    assert "smoke: 2 runs in 1 processes: 0 finished before, 2 started, 0 processes failed" in stdout
    assert [(folder / "run.log").read_text() for folder in seeds] == [STUB_LOG] * 2
    assert sorted(p.name for p in (tmp_path / "args").iterdir()) == ["seed-1"]


@pytest.mark.parametrize("state", ["stale", "resume", "finished"])
def test_a_folder_whose_lock_a_run_holds_is_left_as_it_is(fake_kit, tmp_path, state):
    """Seed 1's folder, held by a run (this test holds its .lock as the files do, "<pid> <host>" in it), would be
    moved aside (stale), resumed or skipped: run.sh, its dry run and a SLURM array task each refuse its process in
    one line naming the folder and the pid, with status 1, and leave the folder as it is; nothing runs."""
    out, stub = tmp_path / "runs", fake_kit / ".venv" / "bin" / "python"
    folder = out / "smoke__Pendulum-v1__ddpgpp__s1"
    write_run(folder, 2000 if state == "finished" else 1000, 2000, eval_last=state == "finished",
              checkpoint=state == "resume")
    env = {"OUT_ARGS": str(tmp_path / "args"), "PYTHON": str(stub)}
    script = tmp_path / "job.sh"
    script.write_text(run_sh("smoke", "--slurm", "--dry-run", "--output-dir", out, "--no-plan",
                             script=fake_kit / "run.sh", env=env).stdout)
    says = f"run.sh: error: {folder} is in use: its .lock is held by pid {os.getpid()} on {socket.gethostname()}; " \
           "left as it is"
    with holding(folder):
        held = files_of(folder)
        for how in ("run", "dry run", "slurm task"):
            if how == "slurm task":
                result = run_child(["bash", str(script)], 60, env={**os.environ, **env, "SLURM_ARRAY_TASK_ID": "0"})
            else:
                result = run_sh("smoke", *(["--dry-run"] if how == "dry run" else []), "--output-dir", out,
                                "--no-plan", script=fake_kit / "run.sh", env=env, check=False)
            assert result.returncode == 1 and says in result.stderr.splitlines(), (how, result.stderr)
            assert files_of(folder) == held and not list((tmp_path / "args").iterdir()), how
            if how == "run":
                assert result.stdout.splitlines()[-1] == (
                    "smoke: 2 runs in 1 processes: 0 finished before, 0 started, 0 processes failed or stopped (see "
                    "their run.log); 1 processes refused, their folders in use (see above)")


@contextlib.contextmanager
def smoke_grid_started(fake_kit, tmp_path, env, started):
    """`run.sh smoke` of the fake kit, a Child for the with block (its group killed as the block ends), once
    tmp_path/args/<started> exists."""
    with Child(["bash", str(fake_kit / "run.sh"), "smoke", "--output-dir", str(tmp_path / "runs"), "--no-plan"],
               env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as run:
        wait_until((tmp_path / "args" / started).exists, 30, f"args/{started} of the grid's first process", run)
        yield run


def test_a_run_sh_edited_while_its_grid_runs_ends_as_it_began(fake_kit, tmp_path):
    """run.sh changed on disk (a git pull) while its grid runs: bash reads a script as it goes, so run.sh must have
    read all it runs by then; it ends with its summary and status 0, not in the new file's middle."""
    stub, script = fake_kit / ".venv" / "bin" / "python", fake_kit / "run.sh"
    env = {"OUT_ARGS": str(tmp_path / "args"), "PYTHON": str(stub), "STUB_UNTIL": str(tmp_path / "go")}
    with smoke_grid_started(fake_kit, tmp_path, env, "seed-1") as run:  # (its run waits for tmp_path/go)
        text = script.read_text()
        script.write_text(text.replace("\n", "\n# a line more, as an edit shifts what follows\n", 1))
        (tmp_path / "go").touch()
        stdout, stderr = run.collect(60)
    assert run.returncode == 0 and stderr == "", stderr
    assert stdout.splitlines()[-1].startswith("smoke: 2 runs in 1 processes: 0 finished before, 2 started")


def test_a_sigterm_to_the_whole_process_group_still_logs_the_runs_last_words(fake_kit, tmp_path):
    """SIGTERM to run.sh's whole process group (kill -- -PGID, as a service manager or a job scheduler may send): the
    run, which checkpoints and then says how it stopped, still has its log (before: tee died first, so the run's
    last lines met a closed pipe; a real run then died there without its final checkpoint)."""
    stub = fake_kit / ".venv" / "bin" / "python"
    stub.write_text('#!/usr/bin/env bash\ntrap \'sleep 1; echo "stopped by SIGTERM"; exit 1\' TERM\n'
                    'echo started > "$OUT_ARGS/started"\necho "stub ran"\nsleep 60 & wait\n')
    logs = [tmp_path / "runs" / f"smoke__Pendulum-v1__ddpgpp__s{seed}" / "run.log" for seed in (1, 2)]
    with smoke_grid_started(fake_kit, tmp_path, {"OUT_ARGS": str(tmp_path / "args"), "PYTHON": str(stub)},
                            "started") as run:
        # the run's first words in both logs: tee has started, and set itself to ignore the signal (what a fixed
        # sleep stood for)
        wait_until(lambda: all(log.exists() and log.read_text() == STUB_LOG for log in logs), 30,
                   "'stub ran' in both run.logs", run)
        os.killpg(run.pid, signal.SIGTERM)
        run.collect(60)
    assert [log.read_text() for log in logs] == [STUB_LOG + "stopped by SIGTERM\n"] * 2


# ---------------------------------------------------------------------------------------------
# tools/video.py: a GIF of a checkpoint's first evaluation episode
# ---------------------------------------------------------------------------------------------
@pytest.fixture
def pendulum_policy(td3, tmp_path):
    """A td3.py run's model.pt on InvertedPendulum-v4 (MuJoCo; an untrained policy's episodes end within tens of
    steps) and its logged final eval return, that of one episode, seeded 101."""
    td3.main(["--env", "InvertedPendulum-v4", "--hidden-size", "32", "--batch-size", "1", "--threads", "1",
              "--total-timesteps", "2", "--learning-starts", "1", "--eval-every", "2", "--eval-episodes", "1",
              "--output-dir", str(tmp_path / "runs"), "--run-name", "r"])
    return tmp_path / "runs" / "r" / "model.pt", float(read_metrics(tmp_path / "runs" / "r" / "metrics.csv")[-1][
        "eval_return"])


def video(*args, gl):
    """tools/video.py with args, MUJOCO_GL=gl (None: unset, its default egl)."""
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"} | ({} if gl is None else {"MUJOCO_GL": gl})
    return run_child([sys.executable, str(ROOT / "tools" / "video.py"), *map(str, args)], 120, env=env)


def filmed(result, gif, episode_return, seed):
    """Whether video.py wrote its GIF (status 0, its line naming the episode's return, seed and frames: under 2 MB,
    half of MuJoCo's 480 x 480 frames, at most 64 colours each) or, that failing, said in one line that no renderer
    started (status 1, no GIF)."""
    if result.returncode == 1 and re.fullmatch(r"video\.py: no video: .*MUJOCO_GL.*\n", result.stderr):
        assert result.stdout == "" and not gif.exists()
        return False
    import imageio.v3 as iio
    frames = iio.imread(gif, index=None)
    said = (f"GIF of an episode of return {episode_return:.2f} (td3, InvertedPendulum-v4, seed {seed}: episode seed "
            f"{seed + 100}) written to {gif}: {len(frames)} of {len(frames)} frames, {gif.stat().st_size / 1e6:.2f} MB")
    assert result.returncode == 0 and result.stdout.splitlines() == [said], result.stdout + result.stderr
    assert gif.stat().st_size < 2_000_000 and frames.shape[1:] == (240, 240, 3)
    assert max(len(np.unique(frame.reshape(-1, 3), axis=0)) for frame in frames) <= 64
    return True


@pytest.mark.parametrize("gl", [None, "osmesa", "nosuchgl"])
def test_video_films_the_first_evaluation_episode_or_says_why_not_in_one_line(td3, pendulum_policy, gl):
    """python tools/video.py CHECKPOINT: its GIF beside it in videos/, of the episode its run evaluated (the return
    the run logged), or one line where no renderer starts: always for a MUJOCO_GL that MuJoCo does not know, and
    for osmesa without its library; --seed S --out GIF films the episode seeded S + 100, which --eval-only with
    --seed S returns."""
    path, logged = pendulum_policy
    gif = path.parent / "videos" / "model-seed1.gif"
    rendered = filmed(video(path, gl=gl), gif, logged, 1)
    if gl == "nosuchgl" or gl == "osmesa" and not ctypes.util.find_library("OSMesa"):
        assert not rendered, f"a GIF with MUJOCO_GL={gl}"
    if rendered:
        other = td3.main(["--env", "InvertedPendulum-v4", "--hidden-size", "32", "--eval-only", "--eval-episodes",
                          "1", "--checkpoint", str(path), "--seed", "4"])["eval_return"]
        gif = path.parent / "a.gif"
        assert filmed(video(path, "--seed", 4, "--out", gif, gl=gl), gif, other, 4)


def test_video_says_in_one_line_what_it_lacks(pendulum_policy, tmp_path, monkeypatch):
    """Without imageio (an optional package), and for a checkpoint it cannot read: one line each."""
    tools_video = tool("video", monkeypatch)
    with pytest.raises(SystemExit) as stopped:
        tools_video.video(tmp_path / "nothing.pt")
    assert stopped.value.code.startswith(f"video.py: cannot read checkpoint {tmp_path / 'nothing.pt'}: ")
    find = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "imageio" else find(name, *a))
    with pytest.raises(SystemExit) as stopped:
        tools_video.video(pendulum_policy[0])
    assert stopped.value.code == ("video.py: needs the imageio package, which the kit does not install: pip install "
                                  "imageio")


def test_video_films_from_the_track_camera_where_the_model_has_one(td3, monkeypatch):
    """HalfCheetah's model has a "track" camera, which follows the body: the env video.py makes (through the file's
    make_env, keeping every frame) films from it, not from gymnasium's default; InvertedPendulum's, without one,
    from the default."""
    import gymnasium
    tools_video = tool("video", monkeypatch)
    for env_id in ("HalfCheetah-v4", "InvertedPendulum-v4"):
        env, default = tools_video.rendering_env(td3, env_id), gymnasium.make(env_id, render_mode="rgb_array").unwrapped
        model, camera = env.unwrapped.model, env.unwrapped.mujoco_renderer.camera_id
        tracks = "track" in [model.camera(i).name for i in range(model.ncam)]
        assert tracks == (env_id == "HalfCheetah-v4") and env.render_mode == "rgb_array_list"
        assert camera == (model.camera("track").id if tracks else default.mujoco_renderer.camera_id)
        assert tracks != (camera == default.mujoco_renderer.camera_id)  # (gymnasium's default is not the track one)
