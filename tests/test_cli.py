"""The command line of each file: --help, the defaults, the files a run writes (and nothing outside its run folder),
its training-return and statistics' columns, torch's settings it makes, its tensorboard and W&B mirrors, --eval-only,
one-line errors for bad input, a copy of the file running alone on the standard library, numpy, torch and gymnasium,
and CPU determinism."""
import ast
import dataclasses
import hashlib
import importlib.metadata
import importlib.machinery
import importlib.util
import json
import math
import os
import platform
import re
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from algo_helpers import (FAST, PAPER_DEFAULTS, error_of, load_ckpt, read_metrics, register_tiny_env, run_child,
                          run_main)
from conftest import ALGOS, KIT_DIR, ROOT, load

# The flags of each file, read once at collection, so that no case is generated for a flag a file lacks
FIELDS = {name: {f.name: f for f in dataclasses.fields(load(name).Args)} for name in ALGOS}

# The columns of metrics.csv, as documented
COLUMNS = ["step", "time", "sps", "train_return", "train_length", "train_episodes", "eval_return", "eval_std",
           "eval_success", "critic_loss", "actor_loss", "q_mean", "propensity_accuracy", "beta_mean",
           "beta_tilde_mean", "ess"]
# What a run folder holds, and nothing else
RUN_FILES = {"config.json", "metrics.csv", "model.pt", ".lock"}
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


def assert_one_line_error(module, message, *words, paths=()):
    """A one-line '<file>.py: error: ...' message (SystemExit with a string: exit status 1) naming each word outside
    the given paths (a temporary folder's name must not be what matches)."""
    assert isinstance(message, str), f"exit code {message!r}, not an error message"
    assert message.startswith(f"{module.ALGO}.py: error: ") and "\n" not in message.strip(), message
    rest = message
    for path in paths:
        rest = rest.replace(str(path), "<path>")
    for word in words:
        assert word in rest, (word, rest)


def help_entries(module, capsys, monkeypatch):
    """--help's options, each one line: its names, then its help (on the same line or the next); --help exits 0."""
    monkeypatch.setenv("COLUMNS", "1000")  # one line per flag
    with pytest.raises(SystemExit) as exit:
        module.main(["--help"])
    assert exit.value.code == 0
    entries = []
    for line in capsys.readouterr().out.splitlines():
        if line.startswith("  -"):
            entries.append(line)
        elif entries and line.startswith("   "):
            entries[-1] += line
    return [" ".join(entry.split()) for entry in entries]


def test_help_lists_every_flag_with_its_help_default_and_domain(algo, capsys, monkeypatch):
    """--help exits 0 and gives every field of Args as a flag (a boolean with its --no- form too), each with its
    whole help text, its domain where it has one, and its default."""
    entries = help_entries(algo, capsys, monkeypatch)
    for f in dataclasses.fields(algo.Args):
        flag = "--" + f.name.replace("_", "-")
        names = f"{flag}, --no-{flag[2:]}" if f.type is bool else f"{flag} {f.name.upper()}"
        [entry] = [entry for entry in entries if entry.startswith(names + " ") or entry.startswith(names + ",")]
        domain = f" (in {f.metadata['domain']})" if f.metadata["domain"] else ""
        assert entry.endswith(" ".join(f"{f.metadata['help']}{domain} (default: {f.default})".split())), entry


def test_defaults_are_the_papers(algo):
    """Every default of the README's Defaults table, as the command line gives it, is the one its source gives
    for this file (algo_helpers.PAPER_DEFAULTS: Appendix A's exploration noise 0.1 / 0.1 / 0.2 and learning
    rate 1e-3 / 1e-3 / 3e-4 among them); a flag the table marks absent from a file is none of its flags."""
    args = algo.parse_args([])
    for flag, value in ((flag, values[algo.ALGO]) for flag, values in PAPER_DEFAULTS.items()):
        if value is None:
            assert not hasattr(args, flag), flag
        else:
            assert type(getattr(args, flag)) is type(value) and getattr(args, flag) == value, flag


# The packages whose versions config.json records
VERSIONED = ("torch", "gymnasium", "mujoco", "numpy")


def installed_version(package):
    """The version pip has installed of package, or None."""
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def test_short_run_writes_config_metrics_and_model(algo, short_run):
    """A short Pendulum-v1 run writes config.json (flags, file hash, the installed torch, gymnasium, MuJoCo and numpy
    versions, the CPU's kind), metrics.csv (the documented columns, a row per --log-every with the final eval) and
    model.pt (networks, optimizers, step, the run's flags, the replay buffer's filled rows), and nothing else but
    its .lock."""
    result, run_dir = short_run(algo)
    assert result["step"] == STEPS and Path(result["run_dir"]) == run_dir
    config = json.loads((run_dir / "config.json").read_text())
    assert config["algo"] == algo.ALGO and config["args"]["total_timesteps"] == STEPS
    assert config["file_sha256"] == hashlib.sha256(Path(algo.__file__).read_bytes()).hexdigest()
    assert (run_dir / "metrics.csv").read_text().splitlines()[0] == ",".join(COLUMNS)
    rows = read_metrics(run_dir / "metrics.csv")
    assert [int(r["step"]) for r in rows] == list(range(100, STEPS + 1, 100))
    assert rows[-1]["eval_return"] and rows[-1]["critic_loss"] and rows[-1]["actor_loss"]
    assert rows[-1]["eval_success"] == ""  # Pendulum's info has no "success"
    # the installed versions of torch, gymnasium, MuJoCo and numpy, as pip names them (None: not installed)
    assert set(VERSIONED) <= set(config)
    assert {key: config.get(key) for key in VERSIONED} == {key: installed_version(key) for key in VERSIONED}
    assert config["python"] == sys.version.split()[0]
    assert float(rows[-1]["eval_return"]) == pytest.approx(result["eval_return"], rel=1e-5)
    ckpt = load_ckpt(run_dir / "model.pt")
    assert {"actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt"} <= set(ckpt)
    assert (ckpt["algo"], ckpt["env"], ckpt["step"]) == (algo.ALGO, "Pendulum-v1", STEPS)
    assert ckpt["updates"] == STEPS - STARTS
    assert ckpt["args"] == {key: v for key, v in config["args"].items() if key != "group"}
    assert ckpt["buffer"]["added"] == STEPS and ckpt["buffer"]["rows"].shape == (STEPS, 2 * 3 + 1 + 2)  # Pendulum's
    assert {p.name for p in run_dir.iterdir()} == RUN_FILES
    assert config["cpu"] == ckpt["cpu"] == algo.cpu_kind()  # the kind of CPU that ran it, in both records


def test_cpu_kind_names_the_cpus_make_model_and_torchs_instruction_set(algo, tmp_path, monkeypatch):
    """cpu_kind: the first processor's vendor, family, model, stepping and name from /proc/cpuinfo, and the instruction
    set torch's kernels use; without a readable cpuinfo, the platform's processor name."""
    block = ("processor\t: {}\nvendor_id\t: GenuineIntel\ncpu family\t: 6\nmodel\t\t: 143\n"
             "model name\t: Intel(R) Xeon(R)\nstepping\t: 8\nflags\t\t: fpu avx512f amx_tile\n")
    (tmp_path / "cpuinfo").write_text(block.format(0) + "\n" + block.format(1).replace("143", "85"))
    capability = torch.backends.cpu.get_cpu_capability()
    for cpuinfo, kind in ((tmp_path / "cpuinfo", "GenuineIntel family 6 model 143 stepping 8 (Intel(R) Xeon(R))"),
                          (tmp_path / "absent", platform.processor())):  # (the file's Path, for /proc/cpuinfo)
        monkeypatch.setattr(algo, "Path", lambda path, *more, info=cpuinfo: info if path == "/proc/cpuinfo"
                            else Path(path, *more))
        assert algo.cpu_kind() == f"{kind}, torch {capability}"


def test_eval_only_reproduces_the_final_eval_return(algo, short_run):
    """--eval-only --checkpoint model.pt gives exactly the run's final deterministic eval return."""
    result, run_dir = short_run(algo)
    again = algo.main([*FAST, "--eval-only", "--checkpoint", str(run_dir / "model.pt"),
                       "--eval-episodes", str(EPISODES)])
    assert again["eval_return"] == result["eval_return"]


def test_eval_only_takes_the_env_network_and_seed_from_its_checkpoint(algo, short_run):
    """--eval-only --checkpoint PATH alone (no --env, --hidden-size or --seed, each at another default) evaluates
    the checkpoint's env with its network on its run's episodes: the run's final eval return."""
    result, run_dir = short_run(algo)
    again = algo.main(["--threads", "1", "--eval-only", "--checkpoint", str(run_dir / "model.pt"),
                       "--eval-episodes", str(EPISODES)])
    assert again["eval_return"] == result["eval_return"]


# ---------------------------------------------------------------------------------------------
# What a run sets and writes besides its files: the training-return columns, torch's process-wide settings,
# the tensorboard and Weights & Biases mirrors of the rows
# ---------------------------------------------------------------------------------------------
def tiny_env_run(tmp_path, steps, *flags):
    """Flags of a cheap run of `steps` steps on the tiny env (algo_helpers.TinyStepEnv), without a checkpoint."""
    return ["--env", register_tiny_env(), "--total-timesteps", str(steps), "--learning-starts", "10", "--batch-size",
            "8", "--hidden-size", "8", "--eval-episodes", "1", "--no-save-model", "--output-dir", str(tmp_path), *flags]


# The tiny env's training episodes, worked by hand: main's seeding reset is the env's episode 0, never stepped, so
# training starts at episode 1, and odd episodes run to the TimeLimit (5 steps, rewards t = 1..5: return 15), even
# ones terminate at t = 3 (return 6); they end at steps 5, 8, 13, 16, 21, 24, 29, ... With --log-every 4 and
# --eval-every 14 the rows fall at steps 4, 8, 12, 14, 16, 20, 24, 28 and 30 (the last): each row's (train_return,
# train_length, train_episodes) are the means and count of the episodes that ended in its steps, None where none did
TRAIN_COLUMNS = ("train_return", "train_length", "train_episodes")
TRAIN_ROWS = {4: None, 8: ((15 + 6) / 2, (5 + 3) / 2, 2), 12: None, 14: (15, 5, 1), 16: (6, 3, 1), 20: None,
              24: ((15 + 6) / 2, (5 + 3) / 2, 2), 28: None, 30: (15, 5, 1)}


def test_train_columns_are_the_mean_return_and_length_and_count_of_the_episodes_ended_in_the_row(algo, tmp_path):
    """metrics.csv's train_return, train_length and train_episodes of each row, of each seed: the mean return and
    mean length of the training episodes that ended within the row's steps (since the previous row), and their count;
    all three empty in a row where none ended (TRAIN_ROWS, worked by hand from the tiny env)."""
    result = algo.main(tiny_env_run(tmp_path, 30, "--num-seeds", "2", "--log-every", "4", "--eval-every", "14",
                                    "--threads", "1", "--run-name", "run"))
    assert len(result["run_dirs"]) == 2
    for run_dir in map(Path, result["run_dirs"]):
        rows = {int(row["step"]): row for row in read_metrics(run_dir / "metrics.csv")}
        assert list(rows) == list(TRAIN_ROWS), run_dir
        for step, want in TRAIN_ROWS.items():
            got = [rows[step][column] for column in TRAIN_COLUMNS]
            if want is None:
                assert got == ["", "", ""], (run_dir, step)
            else:
                assert [float(v) for v in got] == pytest.approx(want, rel=1e-6), (run_dir, step)
                assert got[2] == str(want[2]), (run_dir, step)  # a count, written as an integer


def assert_torch_set(threads, deterministic):
    """torch's process-wide settings after a set-up: threads, deterministic algorithms, denormals flushed to zero."""
    assert torch.get_num_threads() == threads
    assert torch.are_deterministic_algorithms_enabled() == deterministic
    assert float(torch.tensor(1e-30) * torch.tensor(1e-10)) == 0  # 1e-40, a float32 denormal: flushed to zero


def test_main_sets_torchs_threads_determinism_and_flushes_denormals_as_flagged(algo, tmp_path):
    """main() leaves torch at --threads N threads, with deterministic algorithms exactly when --torch-deterministic is
    given (off, as the process started, without it), and denormals flushed to zero (a product that lands on a float32
    denormal gives 0, which it does not before); config.json records the threads."""
    assert float(torch.tensor(1e-30) * torch.tensor(1e-10)) != 0  # (not flushed as the test starts: conftest)
    assert not torch.are_deterministic_algorithms_enabled()
    for threads, deterministic in ((1, False), (3, True)):
        torch.set_flush_denormal(False)
        result = algo.main(tiny_env_run(tmp_path, 12, "--threads", str(threads), "--run-name", f"run{threads}",
                                        *["--torch-deterministic"] * deterministic))
        assert_torch_set(threads, deterministic)
        assert json.loads((Path(result["run_dir"]) / "config.json").read_text())["threads"] == threads


# (--num-seeds, the cores the process may use) -> the default --threads 0's threads: min(seeds, cores)
DEFAULT_THREADS = {"1-seed-4-cores": (1, 4, 1), "3-seeds-1-core": (3, 1, 1), "3-seeds-4-cores": (3, 4, 3),
                   "6-seeds-4-cores": (6, 4, 4)}


@pytest.mark.parametrize("case", list(DEFAULT_THREADS))
def test_the_default_threads_are_one_a_seed_and_at_most_the_cores_the_process_may_use(algo, case, monkeypatch):
    """--threads 0 (the default): set_up_torch gives torch one thread a seed, at most one a core of the process's CPU
    affinity (os.sched_getaffinity, here faked), not of the machine (os.cpu_count, faked to 16)."""
    seeds, cores, threads = DEFAULT_THREADS[case]
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(cores)))
    monkeypatch.setattr(os, "cpu_count", lambda: 16)
    args = algo.parse_args(["--num-seeds", str(seeds)])
    assert args.threads == 0 and not args.torch_deterministic
    algo.set_up_torch(args)
    assert_torch_set(threads, False)


class FakeSummaryWriter:
    """torch.utils.tensorboard.SummaryWriter's calls that the files make, recorded in order into .calls."""
    made = []

    def __init__(self, log_dir):
        self.log_dir, self.calls = log_dir, []
        self.made.append(self)

    def add_scalar(self, tag, value, step):
        self.calls.append(("add_scalar", tag, value, step))

    def flush(self):
        self.calls.append(("flush",))

    def close(self):
        self.calls.append(("close",))


class FakeWandbRun:
    """What wandb.init returns, its calls recorded in order into .calls."""

    def __init__(self, made, **kwargs):
        self.kwargs, self.calls = kwargs, []
        made.append(self)

    def log(self, data, step=None, **kwargs):
        self.calls.append(("log", dict(data), step))

    def finish(self, *args, **kwargs):
        self.calls.append(("finish",))


def finite_scalars(rows):
    """Each metrics.csv row's finite values: {step: {column: value}} (an empty column is a nan not written)."""
    return {int(row["step"]): {key: float(v) for key, v in row.items() if v != "" and math.isfinite(float(v))}
            for row in rows}


def test_tensorboard_and_track_mirror_every_finite_scalar_of_each_row_into_each_seeds_run(algo, tmp_path,
                                                                                          monkeypatch):
    """With --tensorboard and --track (their packages faked: neither need be installed), each seed gets its own
    SummaryWriter on its run folder and its own wandb run (dir its run folder, named after it, its seed in the
    config); each gets every finite value of each of that seed's metrics.csv rows at the row's step (tensorboard: one
    add_scalar a value; wandb: one log of them all a row), nothing else, and is closed (finished) once, at the end."""
    real_find_spec, runs = importlib.util.find_spec, []
    fakes = {"tensorboard": importlib.machinery.ModuleSpec("tensorboard", None),
             "wandb": importlib.machinery.ModuleSpec("wandb", None)}
    monkeypatch.setattr(algo.importlib.util, "find_spec", lambda name, *a, **k: fakes.get(name) or real_find_spec(
        name, *a, **k))  # parse_args's check that the packages are installed
    monkeypatch.setattr(FakeSummaryWriter, "made", [])
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", types.SimpleNamespace(SummaryWriter=FakeSummaryWriter))
    monkeypatch.setitem(sys.modules, "wandb", types.SimpleNamespace(init=lambda **kw: FakeWandbRun(runs, **kw)))
    result = algo.main(tiny_env_run(tmp_path, 20, "--num-seeds", "2", "--log-every", "5", "--eval-every", "10",
                                    "--threads", "1", "--run-name", "run__{seed}", "--tensorboard", "--track",
                                    "--wandb-project", "kit-test"))
    folders = [Path(d) for d in result["run_dirs"]]
    assert [Path(w.log_dir) for w in FakeSummaryWriter.made] == folders
    assert [(Path(r.kwargs["dir"]), r.kwargs["name"], r.kwargs["project"], r.kwargs["config"]["seed"])
            for r in runs] == [(folder, folder.name, "kit-test", seed) for folder, seed in zip(folders, (1, 2))]
    for folder, writer, run in zip(folders, FakeSummaryWriter.made, runs):
        rows = finite_scalars(read_metrics(folder / "metrics.csv"))
        assert list(rows) == [5, 10, 15, 20] and all("critic_loss" in rows[step] for step in (15, 20))
        assert all("eval_return" in rows[step] for step in (10, 20)), folder
        assert writer.calls[-1] == ("close",) and writer.calls.count(("close",)) == 1, folder
        written = {}
        for _, tag, value, step in (call for call in writer.calls if call[0] == "add_scalar"):
            assert (step, tag) not in written, (folder, step, tag)
            written[step, tag] = value
        assert written == {(step, key): pytest.approx(v, rel=1e-5) for step, row in rows.items()
                           for key, v in row.items()}, folder
        assert run.calls[-1] == ("finish",) and run.calls.count(("finish",)) == 1, folder
        assert [(step, data) for _, data, step in run.calls[:-1]] == [
            (step, pytest.approx(row, rel=1e-5)) for step, row in rows.items()], folder


# ---------------------------------------------------------------------------------------------
# Bad input: every flag outside its domain, every combination that cannot work, every path the run
# would write or read: a one-line error (exit status 1), before any folder is made
# ---------------------------------------------------------------------------------------------
# The domain of each numeric flag, as specified (the files declare the same in Args)
DOMAINS = {
    "seed": "[0, 2e9]", "num_seeds": "[1, 1e6]", "total_timesteps": "[1, inf)",
    "learning_starts": "[0, --total-timesteps)", "batch_size": "[1, --buffer-size]", "buffer_size": "[1, inf)",
    "learning_rate": "(0, inf)", "gamma": "[0, 1)", "tau": "(0, 1]", "hidden_size": "[1, inf)",
    "exploration_noise": "[0, inf)", "policy_frequency": "[1, inf)", "policy_noise": "[0, inf)",
    "noise_clip": "[0, inf)", "propensity_l2": "(0, inf)", "propensity_steps": "[1, inf)", "eval_every": "[1, inf)",
    "eval_episodes": "[1, 1e6]", "log_every": "[1, inf)", "threads": "[0, 1024]", "checkpoint_every": "[0, inf)",
    "stop_after_step": "[0, --total-timesteps]",
}
# Flags any value of which is valid (free text), and the booleans (only a malformed flag is bad)
ANY_VALUE = {"exp_name", "wandb_project"}


def tiny(tmp_path):
    """A valid run of 2 steps: a check that lets bad input through fails the test cheaply."""
    return ["--env", "Pendulum-v1", "--total-timesteps", "2", "--learning-starts", "1", "--batch-size", "1",
            "--hidden-size", "8", "--eval-episodes", "1", "--threads", "1", "--no-save-model",
            "--output-dir", str(tmp_path / "out")]


def assert_ran_with(module, argv):
    """main(argv) runs to its last step, and its config.json records every flag of argv with the value given last (a
    bare flag True, --no-X as X False): a flag taken but ignored or changed on the way fails here."""
    given = {}
    for i, word in enumerate(argv):
        if word.startswith("--no-"):
            given[word[5:].replace("-", "_")] = False
        elif word.startswith("--"):
            given[word[2:].replace("-", "_")] = argv[i + 1] if i + 1 < len(argv) and argv[i + 1][:2] != "--" else True
    result = module.main(argv)
    recorded = json.loads((Path(result["run_dir"]) / "config.json").read_text())["args"]
    assert result["step"] == int(given["total_timesteps"])
    for name, value in given.items():
        assert recorded[name] == (value if isinstance(value, bool) else type(recorded[name])(value)), name


def outside(domain, kind, base):
    """Values just outside an interval like "[0, 1)" (ends: numbers, inf, or flags of the base run): below
    the low end or at it if excluded, above the high end or at it if excluded, and for floats nan and inf."""
    low, high = (float(base[end[2:].replace("-", "_")] if end.startswith("--") else end)
                 for end in domain[1:-1].split(", "))
    values = [low if domain[0] == "(" else low - (1 if kind is int else 0.5)]
    if math.isfinite(high):
        values.append(high if domain[-1] == ")" else high + (1 if kind is int else 0.5))
    if kind is float:
        values += [math.nan, math.inf]
    return [str(int(v)) if kind is int else str(v) for v in values]


TINY_BASE = {"total_timesteps": 2, "buffer_size": 1_000_000}


def domain_cases():
    for flag_name, domain in DOMAINS.items():
        kind = next(FIELDS[name][flag_name].type for name in ALGOS if flag_name in FIELDS[name])  # int or float
        flag = "--" + flag_name.replace("_", "-")
        for value in outside(domain, kind, TINY_BASE):
            yield f"{flag_name}={value}", flag_name, [flag, value], [flag, "must be in"]


def write_corrupt(tmp_path):
    path = tmp_path / "corrupt.pt"
    path.write_bytes(b"not a checkpoint")
    return str(path)


def write_file(tmp_path):
    path = tmp_path / "a-file"
    path.write_text("x")
    return str(path)


def write_checkpoint(tmp_path):
    """A checkpoint as much as parse_args reads of one (its flags, none, and seed): a case refused by the flags'
    combination, not by an unreadable file."""
    path = tmp_path / "model.pt"
    torch.save({"args": {}, "seed": 1}, path)
    return str(path)


OTHER_CASES = [  # case, the flag it is about, flags (callables get tmp_path), words the message must contain
    ("env-unknown", "env", ["--env", "NoSuchEnv-v0"], ["unknown env", "NoSuchEnv-v0"]),
    ("env-discrete", "env", ["--env", "CartPole-v1"], ["CartPole-v1", "Discrete", "Box"]),
    ("env-empty", "env", ["--env", ""], ["unknown env"]),
    ("env-namespace", "env", ["--env", "nosuchpackage/Thing-v0"], ["unknown env", "nosuchpackage/Thing-v0"]),
    ("device-unknown", "device", ["--device", "gpu"], ["--device", "'gpu'"]),
    ("device-index", "device", ["--device", "cuda:x"], ["--device", "'cuda:x'"]),
    ("run-name-path", "run_name", ["--run-name", "a/b"], ["--run-name", "without /"]),
    ("run-name-dots", "run_name", ["--run-name", ".."], ["--run-name"]),
    ("output-dir-file", "output_dir", ["--output-dir", write_file], ["a-file", "Not a directory"]),
    ("output-dir-below-file", "output_dir", ["--output-dir", lambda t: write_file(t) + "/runs"],
     ["a-file", "Not a directory"]),
    ("resume-missing", "resume", ["--resume", "/nonexistent/model.pt"], ["/nonexistent/model.pt", "No such file"]),
    ("resume-folder", "resume", ["--resume", lambda t: str(t)], ["cannot read checkpoint", "Is a directory"]),
    ("resume-corrupt", "resume", ["--resume", write_corrupt], ["cannot read checkpoint", "corrupt.pt"]),
    ("resume-group-missing", "resume", ["--resume", lambda t: str(t / "r{seed}" / "model.pt")],
     ["cannot read checkpoint", "r{seed}", "No such file"]),
    ("resume-with-eval-only", "resume", ["--resume", write_checkpoint, "--eval-only", "--checkpoint", write_corrupt],
     ["--eval-only", "--resume"]),
    ("resume-seeds-without-template", "resume", ["--resume", write_checkpoint, "--num-seeds", "2"], ["{seed}"]),
    ("checkpoint-without-eval-only", "checkpoint", ["--checkpoint", write_corrupt], ["--checkpoint", "--eval-only"]),
    ("checkpoint-missing", "checkpoint", ["--eval-only", "--checkpoint", "/nonexistent/model.pt"],
     ["/nonexistent/model.pt"]),
    ("checkpoint-corrupt", "checkpoint", ["--eval-only", "--checkpoint", write_corrupt], ["cannot read checkpoint"]),
    ("eval-only-without-checkpoint", "eval_only", ["--eval-only"], ["--eval-only", "--checkpoint"]),
    ("eval-only-several-seeds", "eval_only", ["--eval-only", "--checkpoint", write_checkpoint, "--num-seeds", "2"],
     ["--eval-only", "--num-seeds"]),
    ("tensorboard-missing", "tensorboard", ["--tensorboard"], ["tensorboard", "pip install"]),
    ("track-missing", "track", ["--track"], ["wandb", "pip install"]),
]
# The optional packages of these flags, hidden from the file in their cases
PACKAGES = {"tensorboard": {"tensorboard"}, "track": {"wandb"}}
CASES = {case: (flag_name, flags, words) for case, flag_name, flags, words in [*domain_cases(), *OTHER_CASES]}


def per_file(cases, flags_of):
    """pytest params (file, case) for each file that has every flag the case is about; none for the others."""
    return [pytest.param(name, case, id=f"{name}-{case}") for name in ALGOS for case, value in cases.items()
            if set(flags_of(value)) <= set(FIELDS[name])]


def test_every_numeric_flag_declares_the_specified_domain(algo):
    """The domains in Args are the specified ones (the cases below are built from the specification)."""
    declared = {f.name: f.metadata["domain"] for f in dataclasses.fields(algo.Args) if f.metadata["domain"]}
    assert declared == {name: d for name, d in DOMAINS.items() if name in FIELDS[algo.ALGO]}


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


@pytest.mark.parametrize("name, case", per_file(CASES, lambda case: [case[0]]))
def test_bad_input_gives_a_one_line_error_before_anything_is_made(name, case, request, tmp_path, monkeypatch):
    module, (flag_name, flags, words) = request.getfixturevalue(name), CASES[case]
    if flag_name in PACKAGES:  # as where the package is not installed
        find_spec, hidden = importlib.util.find_spec, PACKAGES[flag_name]
        monkeypatch.setattr(importlib.util, "find_spec",
                            lambda package, *a: None if package in hidden else find_spec(package, *a))
    assert_refused_before_anything(module, tiny(tmp_path) + resolve(flags, tmp_path), tmp_path, *words)


# Each file's numeric flags given text, and two booleans given a value
MALFORMED = {f"--{flag.replace('_', '-')}": flag for name in ALGOS for flag, f in FIELDS[name].items()
             if f.type in (int, float) or flag in ("propensity", "save_model")}


@pytest.mark.parametrize("name, flag", per_file(MALFORMED, lambda flag_name: [flag_name]))
def test_a_malformed_flag_gives_one_line_with_a_short_usage(name, flag, request, tmp_path):
    """A number flag given text, or a boolean flag given a value: one line with a short usage, not argparse's
    whole usage block."""
    module = request.getfixturevalue(name)
    bad = [f"{flag}=yes"] if FIELDS[name][MALFORMED[flag]].type is bool else [flag, "abc"]
    assert_refused_before_anything(module, tiny(tmp_path) + bad, tmp_path, flag,
                                   f"usage: {name}.py [flags]; see --help")


def test_unknown_flags_and_free_text_flags(algo, tmp_path):
    assert_refused_before_anything(algo, tiny(tmp_path) + ["--no-such-flag", "1"], tmp_path, "--no-such-flag", "usage:")
    assert_ran_with(algo, tiny(tmp_path) + ["--exp-name", "any text, even {braces}", "--wandb-project", "x y"])


@pytest.mark.parametrize("flags, words", [(["--learning-rate", "abc"], ["--learning-rate", "usage:"]),
                                          (["--tau", "-1"], ["--tau", "(0, 1]"]),
                                          (["--output-dir", "FILE"], ["Not a directory"]),
                                          (["--eval-only", "--checkpoint", "/nonexistent/model.pt"],
                                           ["/nonexistent/model.pt", "No such file"])],
                         ids=["malformed", "domain", "path", "checkpoint"])
def test_a_refusal_is_one_line_on_stderr_and_exit_status_1(algo, flags, words, tmp_path):
    """In a real process: exit status 1, exactly one line on stderr, no traceback, nothing made."""
    flags = [write_file(tmp_path) if f == "FILE" else f for f in flags]
    proc = run_child([sys.executable, algo.__file__, *tiny(tmp_path), *flags], 120)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{algo.ALGO}.py: error: "), proc.stderr
    assert all(word in lines[0] for word in words), lines[0]
    assert not (tmp_path / "out").exists()


# The ends of the numeric domains that carry meaning, written from what each flag does (not from Args, nor
# from DOMAINS above): a value past an end is refused naming its flag, and the values at or near the ends
# that still make sense are accepted, in two valid runs on the tiny base (with it: the base is valid, so each
# bad-input case above fails for its own flag)
MEANINGFUL_ENDS = {  # case: (flags, the flag the refusal names, why it cannot work)
    "gamma-1": (["--gamma", "1"], "--gamma", "the discounted return converges only for gamma < 1"),
    "tau-0": (["--tau", "0"], "--tau", "Polyak steps of tau = 0 never move the targets"),
    "tau-above-1": (["--tau", "1.01"], "--tau", "tau > 1 moves the targets past the online networks"),
    "learning-rate-0": (["--learning-rate", "0"], "--learning-rate", "Adam with step size 0 never moves"),
    "batch-above-buffer": (["--buffer-size", "4", "--batch-size", "5"], "--batch-size", "more than the buffer holds"),
    "learning-starts-at-total": (["--learning-starts", "2"], "--learning-starts", "no update would ever be made"),
    "stop-past-total": (["--stop-after-step", "3"], "--stop-after-step", "the run ends at its total (2) first"),
    "negative-exploration-noise": (["--exploration-noise", "-0.1"], "--exploration-noise", "a std is not negative"),
    "negative-policy-noise": (["--policy-noise", "-0.1"], "--policy-noise", "a std is not negative"),
    "negative-noise-clip": (["--noise-clip", "-0.1"], "--noise-clip", "a clip's bound is not negative"),
    "policy-frequency-0": (["--policy-frequency", "0"], "--policy-frequency", "every 0th update is no update"),
    "negative-seed": (["--seed", "-1"], "--seed", "numpy and gymnasium take seeds from 0"),
    "no-seeds": (["--num-seeds", "0"], "--num-seeds", "nothing to train"),
    "no-eval-episodes": (["--eval-episodes", "0"], "--eval-episodes", "an evaluation of no episode has no return"),
    "negative-threads": (["--threads", "-1"], "--threads", "0 is torch's default, below it nothing"),
    "propensity-l2-0": (["--propensity-l2", "0"], "--propensity-l2", "separable actions have no unpenalised fit"),
    "propensity-steps-0": (["--propensity-steps", "0"], "--propensity-steps", "no Newton step is no fit"),
}
ACCEPTED_ENDS = {  # case: flags (each a value at a meaningful end, or just inside an open one), appended to tiny
    "closed-ends": ["--gamma", "0", "--tau", "1", "--exploration-noise", "0", "--policy-noise", "0",
                    "--noise-clip", "0", "--seed", "0", "--threads", "0", "--buffer-size", "4", "--batch-size", "4",
                    "--learning-starts", "1", "--stop-after-step", "2", "--checkpoint-every", "0",
                    "--policy-frequency", "1"],
    "open-ends": ["--gamma", "0.999", "--tau", "1e-6", "--learning-rate", "1e-9", "--learning-starts", "0",
                  "--propensity", "--propensity-l2", "1e-9", "--propensity-steps", "1"],
}


def flags_in(flags):
    return [flag[2:].replace("-", "_") for flag in flags if flag.startswith("--")]


@pytest.mark.parametrize("name, case", per_file(MEANINGFUL_ENDS, lambda case: flags_in(case[0])))
def test_a_value_past_a_meaningful_end_is_refused(name, case, request, tmp_path):
    flags, flag, why = MEANINGFUL_ENDS[case]
    module = request.getfixturevalue(name)
    assert_refused_before_anything(module, tiny(tmp_path) + flags, tmp_path, flag, "must be in")


@pytest.mark.parametrize("name, case", [pytest.param(name, case, id=f"{name}-{case}") for name in ALGOS
                                        for case in ACCEPTED_ENDS])
def test_the_values_at_the_meaningful_ends_are_accepted(name, case, request, tmp_path):
    """The tiny base with every value of the case (those of flags the file lacks left out) runs to its end with
    those values."""
    module, flags, kept = request.getfixturevalue(name), ACCEPTED_ENDS[case], []
    for i, flag in enumerate(flags):  # each flag with its value, if any, where the file has the flag
        if flag.startswith("--") and flag[2:].replace("-", "_") in FIELDS[name]:
            kept += [flag] + ([flags[i + 1]] if i + 1 < len(flags) and not flags[i + 1].startswith("--") else [])
    assert_ran_with(module, tiny(tmp_path) + kept)


def test_cuda_without_cuda_is_refused(algo, tmp_path, monkeypatch):
    """--device cuda where CUDA is not available is a one-line error, not a traceback."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert_refused_before_anything(algo, tiny(tmp_path) + ["--device", "cuda"], tmp_path, "--device cuda", "CUDA")


def foreign(algo, ddpg, td3):
    """Another algorithm's module."""
    return td3 if algo.ALGO != "td3" else ddpg


def test_checkpoint_of_another_algorithm_is_refused(algo, ddpg, td3, short_run):
    """--eval-only with another algorithm's checkpoint is refused with one line naming both algorithms."""
    other = foreign(algo, ddpg, td3)
    path = short_run(other)[1] / "model.pt"
    argv = [*SHORT, "--eval-only", "--checkpoint", str(path)]
    assert_one_line_error(algo, error_of(algo, argv), f"algo {other.ALGO!r}", repr(algo.ALGO), paths=[path])


@pytest.mark.parametrize("flags, words", [(["--env", "MountainCarContinuous-v0"],
                                           ["--env 'MountainCar", "checkpoint's 'Pendulum-v1'"]),
                                          (["--hidden-size", "64"], ["--hidden-size 64", "checkpoint's 32"])],
                         ids=["other-env", "other-hidden-size"])
def test_checkpoint_for_another_env_or_network_is_refused(algo, short_run, flags, words):
    """A checkpoint of another env or hidden size is refused with one line naming the mismatch (both values)."""
    path = short_run(algo)[1] / "model.pt"
    argv = [*FAST, "--eval-only", "--checkpoint", str(path), "--eval-episodes", "1", *flags]
    assert_one_line_error(algo, error_of(algo, argv), *words, paths=[path])


@pytest.mark.parametrize("mode", ["eval-only", "resume"])
@pytest.mark.parametrize("key", ["obs_dim", "act_dim"])
def test_a_checkpoint_of_other_space_sizes_than_its_envs_is_refused(algo, short_run, tmp_path, mode, key):
    """A checkpoint whose observation or action size is not its env's (an env of that id changed since its run) is
    refused in one line naming both sizes, by --eval-only and by --resume."""
    ckpt = torch.load(short_run(algo)[1] / "model.pt", weights_only=False)
    here = ckpt[key]  # (Pendulum-v1's: 3 observations, 1 action)
    path = tmp_path / "r" / "model.pt"
    path.parent.mkdir()
    torch.save({**ckpt, key: 99}, path)
    argv = ["--eval-only", "--checkpoint", str(path)] if mode == "eval-only" else ["--resume", str(path)]
    assert_one_line_error(algo, error_of(algo, ["--threads", "1", *argv]), f"{key} 99", f"has {here}",
                          paths=[path])


def test_refused_resume_leaves_the_run_untouched(algo, ddpg, td3, short_run, tmp_path):
    """--resume of another algorithm's run is refused with one line, before anything in that run's
    folder changes (a copy of the run, so the shared one stays as it was)."""
    other = foreign(algo, ddpg, td3)
    run_dir = tmp_path / "other"
    shutil.copytree(short_run(other)[1], run_dir)
    files = lambda: {str(p.relative_to(run_dir)): p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    before = files()
    message = error_of(algo, [*SHORT, "--resume", str(run_dir / "model.pt")])
    assert_one_line_error(algo, message, f"algo {other.ALGO!r}", repr(algo.ALGO), paths=[run_dir])
    assert files() == before


# ---------------------------------------------------------------------------------------------
# A copy of the file alone, on the standard library, numpy, torch and gymnasium; determinism
# ---------------------------------------------------------------------------------------------
ALLOWED = set(sys.stdlib_module_names) | {"numpy", "torch", "gymnasium"}
# Imported only inside a function, behind a flag or a fallback (README: optional): ADROIT's envs, W&B, and mujoco
# (where installed, its warnings made Python's)
OPTIONAL = {"gymnasium_robotics", "wandb", "mujoco"}
# A sitecustomize for the copy's interpreter: any import the file itself makes of anything else fails, and is
# named on stderr (imports made by numpy, torch and gymnasium themselves are theirs and go through); the file's
# importlib.util.find_spec of such a package finds none, as where it is not installed
GUARD = """import importlib.abc, importlib.util, os, sys
SCRIPT, ALLOWED = {script!r}, {allowed!r}
def blocked(name, frame):
    while frame is not None and ("importlib" in frame.f_code.co_filename or frame.f_code.co_filename[0] == "<"):
        frame = frame.f_back
    mine = frame is not None and os.path.abspath(frame.f_code.co_filename) == SCRIPT
    if mine and name.split(".")[0] not in ALLOWED:
        print("kit-guard: blocked " + name, file=sys.stderr)
        return True
    return False
class Guard(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if blocked(name, sys._getframe(1)):
            raise ModuleNotFoundError("the kit's file may not import " + name)
real_find_spec = importlib.util.find_spec
def find_spec(name, package=None):
    return None if blocked(name, sys._getframe(1)) else real_find_spec(name, package)
importlib.util.find_spec = find_spec
sys.meta_path.insert(0, Guard())
"""


def test_the_file_imports_only_the_standard_library_numpy_torch_and_gymnasium(algo):
    """Every import statement of the file: at its top, only the standard library, numpy, torch and gymnasium;
    inside a function, those or one of the optional packages."""
    tree = ast.parse(Path(algo.__file__).read_text())
    top = {id(node) for node in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            roots = {alias.name.split(".")[0] for alias in node.names} if isinstance(node, ast.Import) else {
                node.module.split(".")[0]}
            assert roots <= (ALLOWED if id(node) in top else ALLOWED | OPTIONAL), (node.lineno, roots)


def test_a_copy_of_the_file_runs_alone_in_an_empty_folder(algo, tmp_path):
    """python <file>.py, copied alone into an empty folder, with every import the file makes of anything but the
    standard library, numpy, torch and gymnasium failing (a guard in sitecustomize), trains 300 steps and writes
    its run; the imports it tried and was refused are only optional ones, which it goes on without."""
    (tmp_path / "alone").mkdir()
    (tmp_path / "guard").mkdir()
    script = Path(shutil.copy(algo.__file__, tmp_path / "alone")).resolve()
    (tmp_path / "guard" / "sitecustomize.py").write_text(GUARD.format(script=str(script), allowed=sorted(ALLOWED)))
    env = {**{k: v for k, v in os.environ.items() if k != "KIT_DIR"}, "PYTHONPATH": str(tmp_path / "guard")}
    proc = run_child([sys.executable, script.name, *FAST, "--total-timesteps", "300", "--learning-starts", "100",
                      "--eval-every", "300", "--eval-episodes", "1", "--run-name", "alone"], 300,
                     cwd=tmp_path / "alone", env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    blocked = {line.split()[-1] for line in proc.stderr.splitlines() if line.startswith("kit-guard: blocked ")}
    assert {name.split(".")[0] for name in blocked} <= OPTIONAL, blocked
    run_dir = tmp_path / "alone" / "runs" / "alone"
    assert {"config.json", "metrics.csv", "model.pt"} <= {p.name for p in run_dir.iterdir()}
    assert int(read_metrics(run_dir / "metrics.csv")[-1]["step"]) == 300


def made(folder):
    """Every file and folder below `folder`, as relative paths."""
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


def test_a_run_writes_nothing_outside_its_run_folder(algo, tmp_path):
    """python <file>.py --env HalfCheetah-v4 in an empty working folder, TMPDIR an empty folder too: once it is done
    the working folder holds its run folder, runs/r, and that its config.json, metrics.csv, model.pt and .lock, and
    nothing else is made there or in TMPDIR (MuJoCo writes the deprecation warning of HalfCheetah's model to
    MUJOCO_LOG.TXT in the working folder unless told otherwise, and torch's compiler stack, which Adam's first step
    imports, makes a torchinductor_<user> folder in the temporary folder)."""
    work, temp = tmp_path / "work", tmp_path / "temp"
    work.mkdir(), temp.mkdir()
    proc = run_child([sys.executable, algo.__file__, "--env", "HalfCheetah-v4", "--total-timesteps", "30",
                      "--learning-starts", "10", "--batch-size", "8", "--hidden-size", "8", "--eval-episodes", "1",
                      "--threads", "1", "--run-name", "r"], 300, cwd=work, env={**os.environ, "TMPDIR": str(temp)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert {"working folder": made(work), "TMPDIR": made(temp)} == {
        "working folder": {"runs", "runs/r", *(f"runs/r/{name}" for name in RUN_FILES)}, "TMPDIR": set()}


def test_the_files_differ_only_in_their_algorithm_by_the_readmes_count():
    """The three files share their Plumbing letter for letter (all from its header on), and `diff ddpg.py td3.py`
    and `diff td3.py ddpgpp.py` change as many lines as the README says."""
    plumbing = {name: text[text.index("\n# Plumbing"):] for name in ALGOS
                for text in [(KIT_DIR / f"{name}.py").read_text()]}
    assert plumbing["ddpg"] == plumbing["td3"] == plumbing["ddpgpp"]
    readme = " ".join((ROOT / "README.md").read_text().split())
    counts = re.findall(r"`diff (\w+\.py) (\w+\.py)` \((\d+)(?: changed lines)?\)", readme)
    assert {(a, b) for a, b, _ in counts} == {("ddpg.py", "td3.py"), ("td3.py", "ddpgpp.py")}, counts
    for a, b, count in counts:
        out = run_child(["diff", str(KIT_DIR / a), str(KIT_DIR / b)], 30).stdout
        assert sum(line[:2] in ("< ", "> ") or line in ("<", ">") for line in out.splitlines()) == int(count), (a, b)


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


# The columns of metrics.csv that hold update's statistics, as documented
STAT_COLUMNS = ["critic_loss", "actor_loss", "q_mean", "propensity_accuracy", "beta_mean", "beta_tilde_mean", "ess"]


def recorded_update(monkeypatch, module, extra):
    """module.update, each call's statistics (numpy, a value per seed) recorded into the list returned, and those of
    extra added to them: {name: f(call's index) -> each seed's value}."""
    real, calls = module.update, []

    def update(*args):
        stats = {**real(*args), **{key: torch.tensor(f(len(calls))) for key, f in extra.items()}}
        calls.append({key: value.detach().cpu().numpy().copy() for key, value in stats.items()})
        return stats
    monkeypatch.setattr(module, "update", update)
    return calls


@pytest.mark.parametrize("case", list(DETERMINISM))
def test_each_statistic_update_returns_is_the_mean_of_its_values_in_its_own_column(case, request, tmp_path,
                                                                                   monkeypatch):
    """Every statistic update returns (the file's own, and ess added where the file returns none, different for each
    seed and call), in each seed's metrics.csv under its own column: the mean of that seed's values in the row's
    steps (an update a step after the burn-in of 10; actor_loss only where the actor was updated), empty in the rows
    before the first update; the columns of statistics update did not return are empty."""
    name, extra = DETERMINISM[case]
    module = request.getfixturevalue(name)
    added = {} if extra else {"ess": lambda i: [i + 0.25, 100.0 * i]}
    calls = recorded_update(monkeypatch, module, added)
    result = module.main(tiny_env_run(tmp_path, 30, *extra, "--num-seeds", "2", "--log-every", "5", "--threads", "1",
                                      "--run-name", "run"))
    returned = {key for call in calls for key in call}
    assert len(calls) == 20 and returned <= set(STAT_COLUMNS) and set(added) <= returned
    for k, folder in enumerate(map(Path, result["run_dirs"])):
        previous = 0
        for row in read_metrics(folder / "metrics.csv"):
            step = int(row["step"])
            mine = calls[max(0, previous - 10):max(0, step - 10)]  # (call i at step 11 + i)
            for key in STAT_COLUMNS:
                values = [call[key][k] for call in mine if key in call]
                want = pytest.approx(float(np.mean(values)), rel=1e-5, abs=1e-9) if values else ""
                assert (float(row[key]) if row[key] else "") == want, (folder.name, step, key)
            previous = step
        assert previous == 30


def test_a_statistic_without_a_column_stops_the_run_in_one_line_naming_it(algo, tmp_path, monkeypatch):
    """update returning a statistic that COLUMNS has no column for: the run stops at its first row, in one line
    naming the statistic (before any row of it is written)."""
    real = algo.update
    monkeypatch.setattr(algo, "update", lambda *args: {**real(*args), "grad_norm": torch.ones(1)})
    message = error_of(algo, tiny_env_run(tmp_path, 30, "--log-every", "15", "--run-name", "run"))
    assert_one_line_error(algo, message, "update returns grad_norm", "COLUMNS", paths=[tmp_path])
    assert [row["step"] for row in read_metrics(tmp_path / "run" / "metrics.csv")] == []


REACH = '''"""A minimal gymnasium.Env, registered on import: its constructor takes no render_mode."""
import gymnasium as gym
import numpy as np


class Reach(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (2,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.goal = 0, self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self.goal, {}

    def step(self, action):
        self.t += 1
        return self.goal.copy(), -abs(float(action[0]) - float(self.goal[0])), False, self.t >= 20, {}


gym.register("Reach-v0", entry_point=Reach)
'''
REACH_RUN = ["--env", "reach_env:Reach-v0", "--total-timesteps", "200", "--learning-starts", "50", "--batch-size",
             "16", "--hidden-size", "16", "--eval-every", "100", "--eval-episodes", "2", "--log-every", "100",
             "--threads", "1", "--run-name", "reach"]


def test_a_minimal_env_of_ones_own_trains_through_main(algo, tmp_path, monkeypatch):
    """A minimal registered gymnasium.Env whose constructor takes no render_mode, named `module:Env-v0`: main([...])
    trains on it (before: TypeError: Reach() takes no arguments ... with kwargs ({'render_mode': None}))."""
    (tmp_path / "reach_env.py").write_text(REACH)
    monkeypatch.syspath_prepend(str(tmp_path))
    result = algo.main([*REACH_RUN, "--output-dir", str(tmp_path / "runs")])
    assert result["step"] == 200 and math.isfinite(result["eval_return"])


def test_default_run_folder_names_have_no_colon_for_an_env_of_a_module(algo, tmp_path, monkeypatch):
    """Without --run-name each seed's folder is <env>__<algo>__<seed>__<start>, the env id's characters outside
    [A-Za-z0-9_.-] each made a -: no colon from module:Env-v0 (a colon is no folder name's on Windows, and splits a
    PATH-like list); the run of reach_env:Reach-v0 through main writes into such a folder."""
    args = algo.parse_args(["--env", "my.pkg:Sub/Env v0-v1", "--num-seeds", "2"])
    assert [folder.name for folder in algo.run_dirs(args, [1, 2])] == [
        f"my.pkg-Sub-Env-v0-v1__{algo.ALGO}__{seed}__{algo.START}" for seed in (1, 2)]
    (tmp_path / "reach_env.py").write_text(REACH)
    monkeypatch.syspath_prepend(str(tmp_path))
    argv = [*REACH_RUN[:REACH_RUN.index("--run-name")], "--total-timesteps", "60", "--learning-starts", "20",
            "--eval-every", "60", "--log-every", "60", "--output-dir", str(tmp_path / "runs")]
    result = algo.main(argv)
    assert Path(result["run_dir"]) == tmp_path / "runs" / f"reach_env-Reach-v0__{algo.ALGO}__1__{algo.START}"
    assert {p.name for p in Path(result["run_dir"]).iterdir()} == RUN_FILES


def test_help_of_env_names_the_module_env_form(algo, capsys, monkeypatch):
    """--help's --env entry tells of module:Env-v0, an env that importing the module registers."""
    [entry] = [entry for entry in help_entries(algo, capsys, monkeypatch) if entry.startswith("--env ENV, ")]
    assert "module:Env-v0" in entry and "register" in entry, entry


def test_a_minimal_env_copied_in_beside_the_file_trains_from_the_command_line(tmp_path):
    """The same env in a module copied beside ddpgpp.py into an empty folder: `python ddpgpp.py --env
    reach_env:Reach-v0` trains, and its checkpoint evaluates with --eval-only."""
    shutil.copy(KIT_DIR / "ddpgpp.py", tmp_path / "ddpgpp.py")
    (tmp_path / "reach_env.py").write_text(REACH)
    trained = run_child([sys.executable, "ddpgpp.py", *REACH_RUN], 120, cwd=tmp_path)
    assert trained.returncode == 0, trained.stderr
    assert [row["step"] for row in read_metrics(tmp_path / "runs" / "reach" / "metrics.csv")] == ["100", "200"]
    evaluated = run_child([sys.executable, "ddpgpp.py", "--env", "reach_env:Reach-v0", "--hidden-size", "16",
                           "--eval-only", "--checkpoint", "runs/reach/model.pt"], 120, cwd=tmp_path)
    assert evaluated.returncode == 0 and "eval return" in evaluated.stdout, evaluated.stderr
