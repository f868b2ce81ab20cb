"""The command line of each file: --help, the files a run writes, --eval-only, one-line errors for
bad input, a copy of the file running alone, and CPU determinism."""
import dataclasses
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from algo_helpers import FAST, error_of, load_ckpt, read_metrics, run_main

# The columns of metrics.csv, as documented
COLUMNS = ["step", "time", "sps", "train_return", "train_length", "train_episodes", "eval_return", "eval_std",
           "eval_success", "critic_loss", "actor_loss", "q_mean", "propensity_accuracy", "beta_mean",
           "beta_tilde_mean", "ess"]
STEPS, STARTS, EPISODES = 300, 100, 2
SHORT = [*FAST, "--total-timesteps", str(STEPS), "--learning-starts", str(STARTS), "--eval-every", str(STEPS),
         "--eval-episodes", str(EPISODES), "--log-every", "100"]


@pytest.fixture(scope="session")
def short_run(tmp_path_factory):
    """short_run(module): (main's result, run folder) of one short Pendulum-v1 run per file, made once."""
    cache = {}

    def get(module):
        if module.ALGO not in cache:
            cache[module.ALGO] = run_main(module, tmp_path_factory.mktemp(f"short-{module.ALGO}"), *SHORT)
        return cache[module.ALGO]
    return get


def assert_one_line_error(module, message, *words):
    """A one-line '<file>.py: error: ...' message (SystemExit with a string: exit status 1) naming each word."""
    assert isinstance(message, str), f"exit code {message!r}, not an error message"
    assert message.startswith(f"{module.ALGO}.py: error: ") and "\n" not in message.strip(), message
    for word in words:
        assert word in message, (word, message)


def test_help_lists_every_flag(algo, capsys):
    """--help exits 0 and documents every field of Args as a flag (booleans with their --no- form)."""
    with pytest.raises(SystemExit) as exit:
        algo.main(["--help"])
    assert exit.value.code == 0
    out = capsys.readouterr().out
    for f in dataclasses.fields(algo.Args):
        flag = "--" + f.name.replace("_", "-")
        assert flag in out, flag
        if f.type is bool:
            assert "--no-" + f.name.replace("_", "-") in out
        assert f.metadata["help"].split()[0] in out


def test_short_run_writes_config_metrics_and_model(algo, short_run):
    """A short Pendulum-v1 run writes config.json (flags, file hash), metrics.csv (the documented
    columns, a row per --log-every with the final eval) and model.pt (networks, optimizers, step)."""
    result, run_dir = short_run(algo)
    assert result["step"] == STEPS and Path(result["run_dir"]) == run_dir
    config = json.loads((run_dir / "config.json").read_text())
    assert config["algo"] == algo.ALGO and config["args"]["total_timesteps"] == STEPS
    assert config["file_sha256"] == hashlib.sha256(Path(algo.__file__).read_bytes()).hexdigest()
    assert (run_dir / "metrics.csv").read_text().splitlines()[0] == ",".join(COLUMNS)
    rows = read_metrics(run_dir / "metrics.csv")
    assert [int(r["step"]) for r in rows] == list(range(100, STEPS + 1, 100))
    assert rows[-1]["eval_return"] and rows[-1]["critic_loss"] and rows[-1]["actor_loss"]
    assert float(rows[-1]["eval_return"]) == pytest.approx(result["eval_return"], rel=1e-5)
    ckpt = load_ckpt(run_dir / "model.pt")
    assert {"actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt"} <= set(ckpt)
    assert (ckpt["algo"], ckpt["env"], ckpt["step"], ckpt["updates"]) == (algo.ALGO, "Pendulum-v1", STEPS, STEPS - STARTS)


def test_eval_only_reproduces_the_final_eval_return(algo, short_run):
    """--eval-only --checkpoint model.pt gives exactly the run's final deterministic eval return."""
    result, run_dir = short_run(algo)
    again = algo.main([*FAST, "--eval-only", "--checkpoint", str(run_dir / "model.pt"), "--eval-episodes", str(EPISODES)])
    assert again["eval_return"] == result["eval_return"]


# ---------------------------------------------------------------------------------------------
# Bad input: every case a one-line error naming the problem, in-process through main(argv)
# ---------------------------------------------------------------------------------------------
BAD = {  # case: (flags overriding a tiny valid run, words the message must contain)
    "unknown-env": (["--env", "NoSuchEnv-v0"], ["unknown env", "NoSuchEnv-v0"]),
    "discrete-actions": (["--env", "CartPole-v1"], ["CartPole-v1", "Discrete", "Box"]),
    "total-timesteps-0": (["--total-timesteps", "0"], ["--total-timesteps"]),
    "total-timesteps-negative": (["--total-timesteps", "-5"], ["--total-timesteps"]),
    "batch-size-0": (["--batch-size", "0"], ["--batch-size"]),
    "batch-size-negative": (["--batch-size", "-1"], ["--batch-size"]),
    "buffer-size-0": (["--buffer-size", "0"], ["--buffer-size"]),
    "buffer-size-negative": (["--buffer-size", "-10"], ["--buffer-size"]),
    "tau-0": (["--tau", "0"], ["--tau"]),
    "tau-negative": (["--tau", "-0.1"], ["--tau"]),
    "tau-above-1": (["--tau", "1.5"], ["--tau"]),
    "gamma-1": (["--gamma", "1"], ["--gamma"]),
    "gamma-above-1": (["--gamma", "1.5"], ["--gamma"]),
    "gamma-negative": (["--gamma", "-0.1"], ["--gamma"]),
    "missing-checkpoint": (["--eval-only", "--checkpoint", "/nonexistent/model.pt"], ["/nonexistent/model.pt"]),
    "missing-resume": (["--resume", "/nonexistent/model.pt"], ["/nonexistent/model.pt"]),
    "learning-starts-equal": (["--learning-starts", "2"], ["--learning-starts", "--total-timesteps"]),
    "learning-starts-above": (["--learning-starts", "50"], ["--learning-starts", "--total-timesteps"]),
}


def tiny(tmp_path):
    """A valid run of 2 steps: a check that lets bad input through fails the test cheaply."""
    return ["--env", "Pendulum-v1", "--total-timesteps", "2", "--learning-starts", "1", "--batch-size", "1",
            "--hidden-size", "8", "--eval-episodes", "1", "--threads", "1", "--no-save-model",
            "--output-dir", str(tmp_path)]


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_gives_a_one_line_error(algo, case, tmp_path):
    """Each bad flag value ends main with one '<file>.py: error:' line naming it (exit status 1)."""
    flags, words = BAD[case]
    assert_one_line_error(algo, error_of(algo, tiny(tmp_path) + flags), *words)


def test_tiny_valid_run_is_accepted(algo, tmp_path):
    """The base of the bad-input cases is itself valid (so each case fails for its own flag), with the
    interval ends --tau 1 and --gamma 0 allowed."""
    assert algo.main(tiny(tmp_path) + ["--tau", "1", "--gamma", "0"])["step"] == 2


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_cuda_without_cuda_is_refused(algo, tmp_path):
    """--device cuda on a machine without CUDA is a one-line error, not a traceback."""
    assert_one_line_error(algo, error_of(algo, tiny(tmp_path) + ["--device", "cuda"]), "--device cuda", "CUDA")


def foreign(algo, ddpg, td3):
    """Another algorithm's module."""
    return td3 if algo.ALGO != "td3" else ddpg


def test_checkpoint_of_another_algorithm_is_refused(algo, ddpg, td3, short_run):
    """--eval-only with another algorithm's checkpoint is refused with one line naming both algorithms."""
    other = foreign(algo, ddpg, td3)
    argv = [*SHORT, "--eval-only", "--checkpoint", str(short_run(other)[1] / "model.pt")]
    assert_one_line_error(algo, error_of(algo, argv), "algo", repr(other.ALGO), repr(algo.ALGO))


@pytest.mark.parametrize("flags, words", [(["--env", "MountainCarContinuous-v0"], ["env", "'Pendulum-v1'"]),
                                          (["--hidden-size", "64"], ["hidden_size", "32", "64"])],
                         ids=["other-env", "other-hidden-size"])
def test_checkpoint_for_another_env_or_network_is_refused(algo, short_run, flags, words):
    """A checkpoint of another env or hidden size is refused with one line naming the mismatch."""
    path = str(short_run(algo)[1] / "model.pt")
    argv = [*FAST, "--eval-only", "--checkpoint", path, "--eval-episodes", "1", *flags]
    assert_one_line_error(algo, error_of(algo, argv), *words)


def test_refused_resume_leaves_the_run_untouched(algo, ddpg, td3, short_run, tmp_path):
    """--resume of another algorithm's run is refused with one line, before anything in that run's
    folder changes (a copy of the run, so the shared one stays as it was)."""
    other = foreign(algo, ddpg, td3)
    run_dir = tmp_path / "other"
    shutil.copytree(short_run(other)[1], run_dir)
    before = {p.name: p.read_bytes() for p in run_dir.iterdir()}
    message = error_of(algo, [*SHORT, "--resume", str(run_dir / "model.pt")])
    assert_one_line_error(algo, message, "algo", repr(other.ALGO), repr(algo.ALGO))
    assert {p.name: p.read_bytes() for p in run_dir.iterdir()} == before


# ---------------------------------------------------------------------------------------------
# A copy of the file alone; determinism
# ---------------------------------------------------------------------------------------------
def test_a_copy_of_the_file_runs_alone_in_an_empty_folder(algo, tmp_path):
    """python <file>.py, copied alone into an empty folder, trains 300 steps and writes its run."""
    script = shutil.copy(algo.__file__, tmp_path)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "KIT_DIR")}
    proc = subprocess.run([sys.executable, Path(script).name, *FAST, "--total-timesteps", "300", "--learning-starts", "100",
                           "--eval-every", "300", "--eval-episodes", "1", "--run-name", "alone"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run_dir = tmp_path / "runs" / "alone"
    assert {"config.json", "metrics.csv", "model.pt"} <= {p.name for p in run_dir.iterdir()}
    assert int(read_metrics(run_dir / "metrics.csv")[-1]["step"]) == 300


DETERMINISM = {"ddpg": ("ddpg", []), "td3": ("td3", []), "ddpgpp": ("ddpgpp", []),
               "ddpgpp-propensity": ("ddpgpp", ["--propensity"])}


@pytest.mark.parametrize("case", list(DETERMINISM))
def test_the_same_seed_gives_identical_metrics(case, request, tmp_path):
    """Two CPU runs with the same seed write the same metrics.csv, the time columns (time, sps) aside."""
    name, extra = DETERMINISM[case]
    module = request.getfixturevalue(name)
    argv = [*FAST, *extra, "--total-timesteps", "200", "--learning-starts", "100", "--log-every", "25",
            "--eval-every", "200", "--eval-episodes", "1", "--no-save-model"]
    runs = [read_metrics(run_main(module, tmp_path, *argv, name=f"run{i}")[1] / "metrics.csv") for i in range(2)]
    strip = lambda rows: [{k: v for k, v in r.items() if k not in ("time", "sps")} for r in rows]
    assert strip(runs[0]) == strip(runs[1])
    assert len(runs[0]) == 8 and runs[0][-1]["critic_loss"] and runs[0][-1]["eval_return"]
    assert bool(runs[0][-1]["propensity_accuracy"]) == ("--propensity" in extra)
