"""The command line of each file: --help, the files a run writes, --eval-only, one-line errors for
bad input, a copy of the file running alone, and CPU determinism."""
import dataclasses
import hashlib
import importlib.util
import json
import math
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
# Bad input: every flag outside its domain, every combination that cannot work, every path the run
# would write or read: a one-line error (exit status 1), before any folder is made
# ---------------------------------------------------------------------------------------------
# The domain of each numeric flag, as specified (the files declare the same in Args)
DOMAINS = {
    "seed": "[0, inf)", "num_seeds": "[1, inf)", "total_timesteps": "[1, inf)",
    "learning_starts": "[0, --total-timesteps)", "batch_size": "[1, --buffer-size]", "buffer_size": "[1, inf)",
    "learning_rate": "(0, inf)", "gamma": "[0, 1)", "tau": "(0, 1]", "hidden_size": "[1, inf)",
    "exploration_noise": "[0, inf)", "policy_frequency": "[1, inf)", "policy_noise": "[0, inf)", "noise_clip": "[0, inf)",
    "propensity_l2": "(0, inf)", "propensity_steps": "[1, inf)", "eval_every": "[1, inf)", "eval_episodes": "[1, inf)",
    "log_every": "[1, inf)", "threads": "[0, 1024]", "checkpoint_every": "[0, inf)", "stop_after_step": "[0, --total-timesteps]",
}
# Flags any value of which is valid (free text), and the booleans (only a malformed flag is bad)
ANY_VALUE = {"exp_name", "wandb_project"}


def tiny(tmp_path):
    """A valid run of 2 steps: a check that lets bad input through fails the test cheaply."""
    return ["--env", "Pendulum-v1", "--total-timesteps", "2", "--learning-starts", "1", "--batch-size", "1",
            "--hidden-size", "8", "--eval-episodes", "1", "--threads", "1", "--no-save-model",
            "--output-dir", str(tmp_path / "out")]


def outside(domain, kind, base):
    """Values just outside an interval like "[0, 1)" (ends: numbers, inf, or flags of the base run): below
    the low end or at it if excluded, above the high end or at it if excluded, and for floats nan and inf."""
    low, high = (float(base[end[2:].replace("-", "_")] if end.startswith("--") else end) for end in domain[1:-1].split(", "))
    values = [low if domain[0] == "(" else low - (1 if kind is int else 0.5)]
    if math.isfinite(high):
        values.append(high if domain[-1] == ")" else high + (1 if kind is int else 0.5))
    if kind is float:
        values += [math.nan, math.inf]
    return [str(int(v)) if kind is int else str(v) for v in values]


TINY_BASE = {"total_timesteps": 2, "buffer_size": 1_000_000}


def domain_cases():
    for flag_name, domain in DOMAINS.items():
        kind = float if any(c in domain for c in "(") or flag_name in ("gamma", "tau", "exploration_noise", "policy_noise",
                                                                           "noise_clip", "learning_rate", "propensity_l2") else int
        for value in outside(domain, kind, TINY_BASE):
            yield f"{flag_name}={value}", flag_name, ["--" + flag_name.replace("_", "-"), value], ["--" + flag_name.replace("_", "-"), "must be in"]


def write_corrupt(tmp_path):
    path = tmp_path / "corrupt.pt"
    path.write_bytes(b"not a checkpoint")
    return str(path)


def write_file(tmp_path):
    path = tmp_path / "a-file"
    path.write_text("x")
    return str(path)


OTHER_CASES = [  # case, the flag it is about, flags (callables get tmp_path), words the message must contain
    ("env-unknown", "env", ["--env", "NoSuchEnv-v0"], ["unknown env", "NoSuchEnv-v0"]),
    ("env-discrete", "env", ["--env", "CartPole-v1"], ["CartPole-v1", "Discrete", "Box"]),
    ("env-empty", "env", ["--env", ""], ["unknown env"]),
    ("env-namespace", "env", ["--env", "nosuchpackage/Thing-v0"], ["unknown env", "nosuchpackage/Thing-v0"]),
    ("seed-derived-overflow", "seed", ["--seed", str(2**32 - 100)], ["--seed", "2^32"]),
    ("device-unknown", "device", ["--device", "gpu"], ["--device", "'gpu'"]),
    ("device-index", "device", ["--device", "cuda:x"], ["--device", "'cuda:x'"]),
    ("run-name-path", "run_name", ["--run-name", "a/b"], ["--run-name", "without /"]),
    ("run-name-dots", "run_name", ["--run-name", ".."], ["--run-name"]),
    ("output-dir-file", "output_dir", ["--output-dir", write_file], ["a-file", "is a file"]),
    ("output-dir-below-file", "output_dir", ["--output-dir", lambda t: write_file(t) + "/runs"], ["a-file", "is a file"]),
    ("resume-missing", "resume", ["--resume", "/nonexistent/model.pt"], ["/nonexistent/model.pt", "does not exist"]),
    ("resume-folder", "resume", ["--resume", lambda t: str(t)], ["is not a file"]),
    ("resume-corrupt", "resume", ["--resume", write_corrupt], ["cannot read checkpoint", "corrupt.pt"]),
    ("resume-with-eval-only", "resume", ["--resume", write_corrupt, "--eval-only", "--checkpoint", write_corrupt],
     ["--eval-only", "--resume"]),
    ("resume-seeds-without-template", "resume", ["--resume", write_corrupt, "--num-seeds", "2"], ["{seed}"]),
    ("checkpoint-without-eval-only", "checkpoint", ["--checkpoint", write_corrupt], ["--checkpoint", "--eval-only"]),
    ("checkpoint-missing", "checkpoint", ["--eval-only", "--checkpoint", "/nonexistent/model.pt"], ["/nonexistent/model.pt"]),
    ("checkpoint-corrupt", "checkpoint", ["--eval-only", "--checkpoint", write_corrupt], ["cannot read checkpoint"]),
    ("eval-only-without-checkpoint", "eval_only", ["--eval-only"], ["--eval-only", "--checkpoint"]),
    ("eval-only-several-seeds", "eval_only", ["--eval-only", "--checkpoint", write_corrupt, "--num-seeds", "2"], ["--num-seeds 1"]),
    ("cudagraphs-without-compile", "cudagraphs", ["--cudagraphs"], ["--cudagraphs", "--compile"]),
    ("tensorboard-missing", "tensorboard", ["--tensorboard"], ["tensorboard", "pip install"]),
    ("track-missing", "track", ["--track"], ["wandb", "pip install"]),
    ("capture-video-missing", "capture_video", ["--capture-video"], ["moviepy", "pip install"]),
]
PACKAGES = {"tensorboard": "tensorboard", "track": "wandb", "capture_video": "moviepy"}
CASES = {case: (flag_name, flags, words) for case, flag_name, flags, words in [*domain_cases(), *OTHER_CASES]}


def test_every_numeric_flag_declares_the_specified_domain(algo):
    """The domains in Args are the specified ones (the cases below are built from the specification)."""
    declared = {f.name: f.metadata["domain"] for f in dataclasses.fields(algo.Args) if f.metadata["domain"]}
    assert declared == {name: d for name, d in DOMAINS.items() if name in {f.name for f in dataclasses.fields(algo.Args)}}


def test_every_flag_has_a_bad_input_case_or_takes_any_value(algo):
    """Each flag of each file is covered below: an out-of-domain value or a combination case, the malformed
    case (every flag), or it is free text."""
    covered = {flag_name for flag_name, _, _ in CASES.values()} | ANY_VALUE
    booleans = {f.name for f in dataclasses.fields(algo.Args) if f.type is bool}
    assert {f.name for f in dataclasses.fields(algo.Args)} - covered - booleans == set()


def resolve(flags, tmp_path):
    return [f(tmp_path) if callable(f) else f for f in flags]


def assert_refused_before_anything(module, argv, tmp_path, *words):
    """main(argv) ends with one '<file>.py: error:' line naming each word, and no run folder was made."""
    assert_one_line_error(module, error_of(module, argv), *words)
    assert not (tmp_path / "out").exists(), "a run folder was made before the refusal"


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_gives_a_one_line_error_before_anything_is_made(algo, case, tmp_path):
    flag_name, flags, words = CASES[case]
    if flag_name not in {f.name for f in dataclasses.fields(algo.Args)}:
        pytest.skip(f"{algo.ALGO}.py has no --{flag_name.replace('_', '-')}")
    if flag_name in PACKAGES and importlib.util.find_spec(PACKAGES[flag_name]) is not None:
        pytest.skip(f"{PACKAGES[flag_name]} is installed here")
    assert_refused_before_anything(algo, tiny(tmp_path) + resolve(flags, tmp_path), tmp_path, *words)


NUMERIC = [f.name for f in dataclasses.fields(__import__("conftest").load("ddpgpp").Args) if f.type in (int, float)]


@pytest.mark.parametrize("flag_name", NUMERIC + ["propensity", "save_model"])
def test_a_malformed_flag_gives_one_line_with_a_short_usage(algo, flag_name, tmp_path):
    """A number flag given text, or a boolean flag given a value: one line with a short usage, not argparse's
    whole usage block."""
    if flag_name not in {f.name for f in dataclasses.fields(algo.Args)}:
        pytest.skip(f"{algo.ALGO}.py has no --{flag_name.replace('_', '-')}")
    flag = "--" + flag_name.replace("_", "-")
    bad = [flag, "abc"] if flag_name in NUMERIC else [f"{flag}=yes"]
    assert_refused_before_anything(algo, tiny(tmp_path) + bad, tmp_path, flag, f"usage: {algo.ALGO}.py [flags]; see --help")


def test_unknown_flags_and_free_text_flags(algo, tmp_path):
    assert_refused_before_anything(algo, tiny(tmp_path) + ["--no-such-flag", "1"], tmp_path, "--no-such-flag", "usage:")
    assert algo.main(tiny(tmp_path) + ["--exp-name", "any text, even {braces}", "--wandb-project", "x y"])["step"] == 2


@pytest.mark.parametrize("flags, words", [(["--learning-rate", "abc"], ["--learning-rate", "usage:"]),
                                          (["--tau", "-1"], ["--tau", "(0, 1]"]),
                                          (["--output-dir", "FILE"], ["is a file"]),
                                          (["--eval-only", "--checkpoint", "/nonexistent/model.pt"], ["does not exist"])],
                         ids=["malformed", "domain", "path", "checkpoint"])
def test_a_refusal_is_one_line_on_stderr_and_exit_status_1(algo, flags, words, tmp_path):
    """In a real process: exit status 1, exactly one line on stderr, no traceback, nothing made."""
    flags = [write_file(tmp_path) if f == "FILE" else f for f in flags]
    proc = subprocess.run([sys.executable, algo.__file__, *tiny(tmp_path), *flags], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{algo.ALGO}.py: error: "), proc.stderr
    assert all(word in lines[0] for word in words), lines[0]
    assert not (tmp_path / "out").exists()


def test_tiny_valid_run_is_accepted(algo, tmp_path):
    """The base of the bad-input cases is itself valid (so each case fails for its own flag), with the
    interval ends --tau 1, --gamma 0, --learning-starts 0, --stop-after-step = total and --threads 0 allowed."""
    result = algo.main(tiny(tmp_path) + ["--tau", "1", "--gamma", "0", "--learning-starts", "0", "--stop-after-step", "2",
                                         "--threads", "0"])
    assert result["step"] == 2


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_cuda_without_cuda_is_refused(algo, tmp_path):
    """--device cuda on a machine without CUDA is a one-line error, not a traceback."""
    assert_refused_before_anything(algo, tiny(tmp_path) + ["--device", "cuda"], tmp_path, "--device cuda", "CUDA")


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
    files = lambda: {str(p.relative_to(run_dir)): p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    before = files()
    message = error_of(algo, [*SHORT, "--resume", str(run_dir / "model.pt")])
    assert_one_line_error(algo, message, "algo", repr(other.ALGO), repr(algo.ALGO))
    assert files() == before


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
