"""run.sh: the experiment grids, the per-env settings, run names, skip/resume and the sbatch script.

Nothing trains here: the grids are read from --dry-run, and the runs that are launched go to a
copy of run.sh whose .venv/bin/python is a stub that only records its arguments."""
import os
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RUN_SH = ROOT / "run.sh"
HEADER = ("step,time,sps,train_return,train_length,train_episodes,eval_return,eval_std,eval_success,critic_loss,"
          "actor_loss,q_mean,propensity_accuracy,beta_mean,beta_tilde_mean,ess\n")


def run_sh(*args, script=RUN_SH, check=True, env=None):
    result = subprocess.run(["bash", str(script), *map(str, args)], capture_output=True, text=True, timeout=60,
                            env={**os.environ, **(env or {})})
    if check:
        assert result.returncode == 0, result.stderr
    return result


def commands(*args):
    """The runs of a --dry-run: one dict of flags (plus 'file') per command line."""
    out = run_sh(args[0], "--dry-run", *args[1:]).stdout
    runs = []
    for line in out.splitlines():
        if line.startswith("#"):
            continue
        words = shlex.split(line)
        flags, i = {"file": Path(words[1]).name}, 2
        while i < len(words):
            key, _, value = words[i][2:].partition("=")
            if value or i + 1 == len(words) or words[i + 1].startswith("--"):
                flags[key] = value or True
                i += 1
            else:
                flags[key] = words[i + 1]
                i += 2
        runs.append(flags)
    return runs


def write_run(folder, steps, total, eval_last=True, checkpoint=False):
    """A fake run folder: metrics.csv with rows every 1000 steps up to `steps`, maybe a model.pt."""
    folder.mkdir(parents=True)
    (folder / "config.json").write_text("{}")
    rows = [f"{s},1,1,-100,200,1,{'-90' if eval_last or s < steps else ''},5,,,,,,,,\n" for s in range(1000, steps + 1, 1000)]
    (folder / "metrics.csv").write_text(HEADER + "".join(rows))
    if checkpoint:
        (folder / "model.pt").write_text("checkpoint")


@pytest.mark.parametrize("experiment, seeds, count", [
    ("table1", None, 6 * 3 * 10), ("table1", 2, 6 * 3 * 2), ("delay", 1, 2 * 4), ("propensity", 3, 3 * 3),
    ("adroit", 1, 2), ("ablation", 2, 5 * 2), ("quick", None, (2 * 3 + 1) * 3), ("smoke", None, 2)])
def test_grid_sizes(experiment, seeds, count, tmp_path):
    args = [experiment, "--output-dir", tmp_path] + (["--seeds", seeds] if seeds else [])
    runs = commands(*args)
    assert len(runs) == count
    assert len({r["run-name"] for r in runs}) == count
    assert {int(r["seed"]) for r in runs} == set(range(1, (seeds or {"quick": 3, "smoke": 2}.get(experiment, 10)) + 1))


def test_table1_paper_settings(tmp_path):
    runs = commands("table1", "--seeds", 1, "--output-dir", tmp_path)
    assert {(r["env"], r["file"]) for r in runs} == {(f"{e}-v4", f"{a}.py") for a in ("ddpg", "td3", "ddpgpp")
                                                     for e in ("HalfCheetah", "Walker2d", "Hopper", "Humanoid", "Ant", "Swimmer")}
    for r in runs:
        base = r["env"].split("-v")[0]
        assert r["learning-starts"] == ("10000" if base in ("HalfCheetah", "Ant") else "1000")
        assert r.get("learning-rate") == ("1e-4" if base == "Humanoid" else None)
        assert r["total-timesteps"] == ("3000000" if base == "Hopper" else "10000000")
        assert (r["eval-every"], r["log-every"], r["checkpoint-every"]) == ("5000", "1000", "50000")
        assert r["exp-name"] == "table1" and r["output-dir"] == str(tmp_path)
        assert r["run-name"] == f"table1__{r['env']}__{r['file'][:-3]}__s1"


def test_env_version_and_env(tmp_path):
    assert {r["env"] for r in commands("table1", "--seeds", 1, "--env-version", 5)} == {
        f"{e}-v5" for e in ("HalfCheetah", "Walker2d", "Hopper", "Humanoid", "Ant", "Swimmer")}
    assert {r["env"] for r in commands("ablation", "--seeds", 1, "--env", "Walker2d")} == {"Walker2d-v4"}
    assert {r["env"] for r in commands("adroit", "--seeds", 1, "--env-version", 5)} == {"AdroitHandDoor-v1"}
    assert run_sh("table1", "--env-version", 3, "--dry-run", check=False).returncode == 1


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
        assert r["checkpoint-every"] == str(min(50000, tenth))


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
    assert [r["run-name"] for r in propensity] == ["propensity__Humanoid-v4__td3__s1", "propensity__Humanoid-v4__ddpgpp__s1",
                                                   "propensity__Humanoid-v4__ddpgpp__propensity__s1"]


def test_jobs_threads_and_extra_flags():
    assert {r["threads"] for r in commands("smoke", "--jobs", 2)} == {str(max(1, len(os.sched_getaffinity(0)) // 2))}
    assert {r["threads"] for r in commands("smoke", "--jobs", 1000)} == {"1"}
    assert all(r["device"] == "cuda" and r["save-buffer"] is True for r in commands("smoke", "--", "--device", "cuda", "--save-buffer"))


def test_skip_resume_and_move_aside(tmp_path):
    d = tmp_path / "smoke__Pendulum-v1__ddpgpp__s"
    write_run(Path(f"{d}1"), 2000, 2000)                           # finished: skipped
    write_run(Path(f"{d}2"), 1000, 2000, checkpoint=True)          # unfinished, checkpoint: resumed
    out = run_sh("smoke", "--seeds", 4, "--output-dir", tmp_path, "--dry-run").stdout
    write_run(Path(f"{d}3"), 2000, 2000, eval_last=False)          # no final eval, no checkpoint: moved aside
    out3 = run_sh("smoke", "--seeds", 4, "--output-dir", tmp_path, "--dry-run").stdout
    assert f"# skip {d}1: finished" in out
    assert "--run-name smoke__Pendulum-v1__ddpgpp__s1 " not in out
    resume = [line for line in out.splitlines() if "__s2 " in line]
    assert len(resume) == 1 and resume[0].endswith(f"--resume {d}2/model.pt")
    assert out.count("--resume") == 1
    assert f"# move aside {d}3: unfinished, no checkpoint" in out3
    assert "--run-name smoke__Pendulum-v1__ddpgpp__s3 " in out3 and "--run-name smoke__Pendulum-v1__ddpgpp__s4 " in out3
    assert Path(f"{d}3/metrics.csv").exists()                      # a dry run moves nothing


@pytest.fixture
def fake_kit(tmp_path):
    """A copy of run.sh whose python stub, instead of training, writes its arguments to
    $OUT_ARGS/<its --run-name> (or $OUT_ARGS/test) and prints "stub ran"."""
    kit = tmp_path / "kit"
    (kit / ".venv" / "bin").mkdir(parents=True)
    shutil.copy(RUN_SH, kit / "run.sh")
    stub = kit / ".venv" / "bin" / "python"
    stub.write_text('#!/usr/bin/env bash\nname=test args=("$@")\n'
                    'for i in "${!args[@]}"; do [[ ${args[i]} == --run-name ]] && name=${args[i + 1]}; done\n'
                    'echo "$@" > "$OUT_ARGS/$name"\necho "stub ran"\n')
    stub.chmod(0o755)
    (tmp_path / "args").mkdir()
    return kit


def test_local_run_skips_resumes_and_moves_aside(fake_kit, tmp_path):
    out, d = tmp_path / "runs", tmp_path / "runs" / "smoke__Pendulum-v1__ddpgpp__s"
    write_run(Path(f"{d}1"), 2000, 2000)
    write_run(Path(f"{d}2"), 1000, 2000, checkpoint=True)
    write_run(Path(f"{d}3"), 1000, 2000)
    result = run_sh("smoke", "--seeds", 4, "--jobs", 2, "--output-dir", out, script=fake_kit / "run.sh",
                    env={"OUT_ARGS": str(tmp_path / "args")})
    assert "4 runs: 1 finished before, 3 ran, 0 failed or stopped" in result.stdout
    ran = {p.name: p.read_text().split() for p in (tmp_path / "args").iterdir()}
    assert sorted(ran) == [f"smoke__Pendulum-v1__ddpgpp__s{i}" for i in (2, 3, 4)]
    assert ran["smoke__Pendulum-v1__ddpgpp__s2"][-2:] == ["--resume", f"{d}2/model.pt"]
    assert "--resume" not in ran["smoke__Pendulum-v1__ddpgpp__s3"] + ran["smoke__Pendulum-v1__ddpgpp__s4"]
    assert len(list(out.glob("smoke__Pendulum-v1__ddpgpp__s3.stale-*"))) == 1
    assert (Path(f"{d}4") / "run.log").read_text() == "stub ran\n"
    assert ran["smoke__Pendulum-v1__ddpgpp__s4"][0].endswith("kit/ddpgpp.py")


def test_sbatch_script(tmp_path):
    script = run_sh("table1", "--seeds", 2, "--slurm", "--dry-run", "--output-dir", tmp_path, "--partition", "gpu",
                    "--time", "12:00:00", "--mem", "8G", "--account", "rl", "--cpus-per-task", 4).stdout
    lines = script.splitlines()
    assert lines[0] == "#!/usr/bin/env bash"
    for line in ("#SBATCH --array=0-35", "#SBATCH --signal=B:TERM@300", "#SBATCH --requeue", "#SBATCH --partition=gpu",
                 "#SBATCH --time=12:00:00", "#SBATCH --mem=8G", "#SBATCH --account=rl", "#SBATCH --cpus-per-task=4",
                 f"#SBATCH --output={tmp_path}/slurm-%A_%a.out"):
        assert line in lines
    assert 'exec "$@" >> "$dir/run.log" 2>&1' in script
    tasks = [line.strip() for line in lines if line.strip()[:1].isdigit() and ") launch " in line]
    assert [int(t.split(")")[0]) for t in tasks] == list(range(36))
    for t in tasks:
        words = shlex.split(t.split(") ", 1)[1].rstrip(";"))
        assert words[0] == "launch" and words[1] == f"{tmp_path}/{words[words.index('--run-name') + 1]}"
        assert words[2] == words[words.index("--total-timesteps") + 1]
        assert words[3].endswith("python") and words[4].endswith(".py") and words[words.index("--threads") + 1] == "4"
    assert subprocess.run(["bash", "-n"], input=script, text=True).returncode == 0
    bare = run_sh("smoke", "--slurm", "--dry-run").stdout
    assert "#SBATCH --array=0-1" in bare and "--partition" not in bare and "--time" not in bare
    assert "#SBATCH --array=0-1%1" in run_sh("smoke", "--slurm", "--dry-run", "--jobs", 1).stdout


def test_sbatch_task_skips_a_finished_run(tmp_path):
    write_run(tmp_path / "smoke__Pendulum-v1__ddpgpp__s2", 2000, 2000)
    script = tmp_path / "job.sh"
    script.write_text(run_sh("smoke", "--slurm", "--dry-run", "--output-dir", tmp_path).stdout)
    result = subprocess.run(["bash", str(script)], env={**os.environ, "SLURM_ARRAY_TASK_ID": "1"},
                            capture_output=True, text=True, timeout=30)
    assert result.returncode == 0 and "skip" in result.stdout and "finished" in result.stdout


def test_help_test_bench_and_errors(fake_kit, tmp_path):
    text = run_sh("--help").stdout
    for word in ("table1", "delay", "propensity", "adroit", "ablation", "quick", "smoke", "test", "bench", "--seeds",
                 "--steps", "--env", "--env-version", "--jobs", "--output-dir", "--dry-run", "--slurm", "--partition",
                 "--time", "--mem", "--account", "--cpus-per-task", "run.log"):
        assert word in text
    bench = run_sh("bench", "--bogus", check=False)
    assert bench.returncode == 1 and "bench takes" in bench.stderr
    run_sh("test", "-k", "x", script=fake_kit / "run.sh", env={"OUT_ARGS": str(tmp_path / "args")})
    assert (tmp_path / "args" / "test").read_text().split() == ["-m", "pytest", "-n", "2", "-q", "-k", "x"]
    assert run_sh("nosuch", "--dry-run", check=False).returncode == 1
    assert run_sh("quick", "--seeds", 0, "--dry-run", check=False).returncode == 1
    assert run_sh("quick", "--bogus", check=False).returncode == 1


def test_bash_syntax_and_shellcheck():
    assert subprocess.run(["bash", "-n", str(RUN_SH)]).returncode == 0
    if shutil.which("shellcheck"):
        result = subprocess.run(["shellcheck", str(RUN_SH)], capture_output=True, text=True)
        assert result.returncode == 0, result.stdout


def test_bench_prints_every_configuration_and_the_breakdown():
    """A functional check of `run.sh bench` at a tiny budget on Pendulum (its numbers mean nothing here)."""
    result = subprocess.run(["bash", str(RUN_SH), "bench", "--env", "Pendulum-v1", "--runs", "2", "--steps", "40",
                             "--learning-starts", "20"], capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-2000:]
    rows = [line.split("|")[1:-1] for line in result.stdout.splitlines() if line.startswith("| ") and ".py" in line]
    labels = [(cells[0].strip(), cells[1].strip()) for cells in rows]
    expected = [(f"{name}.py{flag}", batch) for batch in ("100", "256") for name, flag in
                (("ddpg", ""), ("td3", ""), ("ddpgpp", ""), ("ddpgpp", " --propensity"))]
    assert labels == expected + [(f"{name}.py --hidden-size 8 (floor)", "1") for name in ("ddpg", "td3", "ddpgpp")]
    for cells in rows[:8]:
        assert float(cells[2]) > 0 and float(cells[4]) > 0  # SPS and MFLOP per step
    assert "fp32 256x256x256 matmul" in result.stdout and "each file's floor" in result.stdout
    for batch in ("100", "256"):
        assert f"batch {batch}: --propensity adds" in result.stdout
    assert result.stdout.count("above its floor") == 6
