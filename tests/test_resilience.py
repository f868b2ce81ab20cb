"""Runs survive interruption, resume exactly, and refuse bad input cleanly (on Pendulum-v1)."""
import contextlib
import csv
import dataclasses
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from algo_helpers import (TINY_LIMIT, Child, TinyStepEnv, error_of, load_ckpt, read_metrics, register_tiny_env,
                          run_child, seconds, wait_until)
from conftest import KIT_DIR, load

# A small, fast configuration: 200-step episodes, so steps 600, 1000, ... are episode boundaries
FAST = ["--env", "Pendulum-v1", "--hidden-size", "32", "--batch-size", "32", "--learning-starts", "300",
        "--eval-every", "400", "--eval-episodes", "2", "--log-every", "200", "--threads", "1"]


def train(module, *argv):
    """main() in-process on the fast configuration plus `argv`."""
    return module.main([str(a) for a in FAST + list(argv)])


def resume(module, path, *argv):
    """main(["--resume", path, *argv]) in-process, run to its end: the run's own one-line stop (a SystemExit, say
    on a non-finite loss from rows a broken resume left unset) fails the test as an assertion."""
    try:
        return module.main(["--resume", str(path), *map(str, argv)])
    except SystemExit as stop:
        raise AssertionError(f"the resumed run stopped: {stop}") from None


def run(module, tmp_path, name, *argv):
    """A new run named `name` under tmp_path."""
    return train(module, "--output-dir", tmp_path, "--run-name", name, *argv)


def rows(path):
    """metrics.csv without the wall-clock columns."""
    with open(path) as f:
        return [{k: v for k, v in row.items() if k not in ("time", "sps")} for row in csv.DictReader(f)]


def assert_valid_csv(path, columns):
    lines = path.read_text().splitlines(keepends=True)
    assert lines[0].strip().split(",") == columns
    assert all(line.endswith("\n") and len(line.split(",")) == len(columns) for line in lines), "a broken row"
    return lines


def same_state(a, b):
    """Two nested checkpoint objects hold equal tensors and values."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_state(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same_state(x, y) for x, y in zip(a, b))
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


def resume_and_save(module, *argv):
    """What --resume loads (argv: --resume PATH and any flags), saved again at once by the same plumbing main uses,
    with no step between: restore, then save inside run_folders."""
    args = module.parse_args([str(a) for a in argv])
    seeds = list(range(args.seed, args.seed + args.num_seeds))
    envs = [module.make_env(args.env) for seed in seeds]
    for env, seed in zip(envs, seeds):
        env.reset(seed=seed), env.action_space.seed(seed), env.observation_space.seed(seed)
    obs_dim, act_dim, space = envs[0].observation_space.shape[0], envs[0].action_space.shape[0], envs[0].action_space
    rngs = [torch.Generator().manual_seed(seed) for seed in seeds]
    agent = module.make_agent(args, obs_dim, act_dim, space.low, space.high, rngs)
    buffer = module.ReplayBuffer(len(seeds), min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, "cpu")
    step, updates = module.restore(args, seeds, agent, buffer, rngs, envs)
    ended = [load_ckpt(args.resume.replace("{seed}", str(seed)))["episode_boundary"] for seed in seeds]
    with module.run_folders(args, seeds, torch.device("cpu"), step) as folders:  # (held until the block ends)
        module.save(folders, step, updates, agent, buffer, rngs, envs, ended)
    return buffer


def folder_bytes(folder):
    """Every file below a folder, as bytes: {relative path: content}."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# What a run folder holds: nothing but these (a kill may leave a model.pt.tmp beside them, which the next save replaces)
RUN_FILES = {"config.json", "metrics.csv", "model.pt", ".lock"}
# The flags a resume may change (the decision; the files name them CHANGEABLE)
CHANGEABLE = {"total_timesteps", "stop_after_step", "checkpoint_every", "log_every", "save_model", "tensorboard",
              "track", "wandb_project", "device", "threads", "torch_deterministic", "seed", "num_seeds", "resume"}
# What the checkpoints of two runs must share to be the same run: all but the flags and the CPU's kind
STATE = ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt", "rng", "buffer", "step",
         "updates", "episode_boundary")


def assert_run_files(folder):
    """The run folder holds RUN_FILES and nothing else."""
    assert {p.name for p in Path(folder).iterdir()} == RUN_FILES, folder


def assert_same_runs(folders, others):
    """Each pair of run folders holds the same metrics.csv (but its wall-clock columns) and a model.pt of the same
    state (STATE), and nothing but RUN_FILES."""
    assert len(folders) == len(others)
    for folder, other in zip(map(Path, folders), map(Path, others)):
        assert rows(folder / "metrics.csv") == rows(other / "metrics.csv"), (folder, other)
        ckpt, want = load_ckpt(folder / "model.pt"), load_ckpt(other / "model.pt")
        for key in STATE:
            assert same_state(ckpt[key], want[key]), (folder, key)
        assert_run_files(folder)


def resume_paths(text):
    """The checkpoints that text tells to continue with --resume PATH."""
    return re.findall(r"--resume (\S+)", text)


def test_stop_and_resume_equals_an_uninterrupted_run(algo, tmp_path):
    """Stopped at an episode boundary by --stop-after-step and resumed by --resume PATH alone (the run's flags from
    its checkpoint, but the stop, which is not carried over): the same metrics.csv and final checkpoint (networks,
    Adam's state, random streams, buffer) as an uninterrupted run. model.pt holds
    the run's flags and its buffer's filled rows (the rolling checkpoints at 400 and 800 and the stop's at 1000 each
    replacing the last), and the run folder nothing but its files."""
    run(algo, tmp_path, "whole", "--total-timesteps", 1400)
    run(algo, tmp_path, "split", "--total-timesteps", 1400, "--stop-after-step", 1000, "--checkpoint-every", 400)
    first, obs_dim, act_dim = load_ckpt(tmp_path / "split" / "model.pt"), 3, 1  # (Pendulum's)
    assert first["step"] == 1000 and first["episode_boundary"] and first["buffer"]["added"] == 1000
    assert first["buffer"]["rows"].shape == (1000, 2 * obs_dim + act_dim + 2)  # a ring of --total-timesteps rows
    assert first["args"]["stop_after_step"] == 1000 and first["args"]["checkpoint_every"] == 400
    assert_run_files(tmp_path / "split")
    assert len(rows(tmp_path / "split" / "metrics.csv")) == 5  # rows at 200, 400, ..., 1000
    resume(algo, tmp_path / "split" / "model.pt")
    assert_same_runs([tmp_path / "split"], [tmp_path / "whole"])


def test_resume_restores_exactly_what_was_saved(ddpgpp, tmp_path):
    """Resuming (--resume PATH alone) and saving at once writes back the same networks, optimizers, step, RNGs and
    buffer rows, and the run's flags but the stop."""
    run(ddpgpp, tmp_path, "r", "--total-timesteps", 1400, "--stop-after-step", 700, "--propensity")
    path = tmp_path / "r" / "model.pt"
    saved = load_ckpt(path)
    buffer = resume_and_save(ddpgpp, "--resume", path)
    again = load_ckpt(path)
    assert saved["step"] == again["step"] == 700 and saved["updates"] == again["updates"] == 400
    for key in STATE:
        assert same_state(saved[key], again[key]), key
    assert again["args"] == {**saved["args"], "stop_after_step": 0, "resume": str(path)}
    assert buffer.added == buffer.size == 700 and torch.equal(buffer.data[0, :700], saved["buffer"]["rows"])
    assert_run_files(tmp_path / "r")


def test_resume_drops_rows_past_the_checkpoint_and_a_partial_line(td3, tmp_path):
    run(td3, tmp_path, "r", "--total-timesteps", 1000, "--stop-after-step", 600)
    metrics = tmp_path / "r" / "metrics.csv"
    with open(metrics, "a") as f:  # what a run killed after its last checkpoint leaves
        f.write("800" + ",1" * (len(td3.COLUMNS) - 1) + "\n" + "1000,3.2,1")
    train(td3, "--total-timesteps", 1000, "--resume", str(tmp_path / "r" / "model.pt"))
    lines = assert_valid_csv(metrics, td3.COLUMNS)
    steps = [int(line.split(",")[0]) for line in lines[1:]]
    assert steps == [200, 400, 600, 800, 1000]


def test_resume_with_more_steps_extends_a_finished_run(ddpg, tmp_path):
    """--resume PATH --total-timesteps 1000 (a flag a resume may change) of a finished 600-step run: it goes on to
    step 1000 as the same run unbroken to 1000 would (the same rows and checkpoint, but the evaluation at 600, the
    first run's end, which draws nothing of training's random streams)."""
    run(ddpg, tmp_path, "whole", "--total-timesteps", 1000)
    run(ddpg, tmp_path, "r", "--total-timesteps", 600)
    result = resume(ddpg, tmp_path / "r" / "model.pt", "--total-timesteps", 1000)
    assert result["step"] == 1000
    extended, whole = rows(tmp_path / "r" / "metrics.csv"), rows(tmp_path / "whole" / "metrics.csv")
    assert [int(r["step"]) for r in extended] == [200, 400, 600, 800, 1000]
    assert extended[2]["eval_return"] and not whole[2]["eval_return"]
    evaluation = ("eval_return", "eval_std", "eval_success")
    extended[2], whole[2] = ({k: v for k, v in row.items() if k not in evaluation} for row in (extended[2], whole[2]))
    assert extended == whole
    ckpt, want = load_ckpt(tmp_path / "r" / "model.pt"), load_ckpt(tmp_path / "whole" / "model.pt")
    assert all(same_state(ckpt[key], want[key]) for key in STATE) and ckpt["args"]["total_timesteps"] == 1000


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_leaves_a_checkpoint_and_a_valid_csv(ddpgpp, tmp_path, sig):
    """SIGINT/SIGTERM mid-training: the run finishes its step, flushes, checkpoints and exits non-zero."""
    cmd = [sys.executable, str(KIT_DIR / "ddpgpp.py"), *FAST, "--total-timesteps", "100000",
           "--output-dir", str(tmp_path), "--run-name", "r"]
    metrics = tmp_path / "r" / "metrics.csv"
    with Child(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) as proc:  # (gone after the block)
        wait_until(lambda: metrics.exists() and len(metrics.read_text().splitlines()) >= 4, 60,
                   "rows past learning-starts in metrics.csv", proc)
        proc.send_signal(sig)
        out, _ = proc.collect(60)
    assert proc.returncode != 0 and f"stopped by {sig.name}" in out
    assert f"continue with --resume {tmp_path / 'r' / 'model.pt'}" in out
    lines = assert_valid_csv(metrics, ddpgpp.COLUMNS)
    ckpt = torch.load(tmp_path / "r" / "model.pt", weights_only=False)
    assert ckpt["step"] >= int(lines[-1].split(",")[0]) > 300
    assert_run_files(tmp_path / "r")


def sigterm_at_the_first_evaluation(monkeypatch, module, times=1):
    """module.evaluate sends this process SIGTERM `times` times after its first evaluation (step 400 in FAST, an
    episode's end), as a scheduler would; the later ones evaluate as usual."""
    real_evaluate, calls = module.evaluate, []

    def evaluate(*args):
        result = real_evaluate(*args)
        calls.append(1)
        for _ in range(times * (len(calls) == 1)):
            os.kill(os.getpid(), signal.SIGTERM)
        return result
    monkeypatch.setattr(module, "evaluate", evaluate)


def test_a_run_whose_folder_is_removed_stops_in_one_line_saying_why(td3, tmp_path, monkeypatch):
    """The run folder removed under a running run (after its first evaluation, before that row is written): the
    next write fails, and the run stops with one line naming the file and the OS's reason, not a traceback."""
    real_evaluate = td3.evaluate

    def evaluate(*args):
        shutil.rmtree(tmp_path / "r")
        return real_evaluate(*args)
    monkeypatch.setattr(td3, "evaluate", evaluate)
    with pytest.raises(SystemExit) as stop:
        run(td3, tmp_path, "r", "--total-timesteps", 600)
    message = stop.value.code
    assert isinstance(message, str) and "\n" not in message
    assert message.startswith(f"td3.py: error: cannot write {tmp_path / 'r' / 'metrics.csv'} (No such file or "
                              "directory) at step 400: the run stops; it has no checkpoint yet"), message


def test_a_repeated_sigterm_still_stops_cleanly(td3, tmp_path, monkeypatch):
    """SIGTERM twice (a scheduler's signal to the process and to its group): the same clean stop, with its
    final rows and checkpoint."""
    sigterm_at_the_first_evaluation(monkeypatch, td3, times=2)
    with pytest.raises(SystemExit) as exit:
        run(td3, tmp_path, "r", "--total-timesteps", 2000)
    assert "stopped by SIGTERM at step 400" in exit.value.code
    assert torch.load(tmp_path / "r" / "model.pt", weights_only=False)["step"] == 400


# The resume the files print, as printed: a run stopped at step 400 (an episode's end) by SIGTERM or by
# --stop-after-step, then the one --resume PATH its output names, alone, against the same run unbroken; a run alone,
# a group of 3 in one process named by default (the name holds {seed}) and one whose --run-name has no {seed} (its
# folders get __s<seed>)
LAYOUTS = {"alone": ["--run-name", "r"], "group": ["--num-seeds", 3],  # (a group from seed 4: found by its path)
           "group-named": ["--seed", 4, "--num-seeds", 3, "--run-name", "r"]}
STOPS = {"sigterm": [], "stop-after-step": ["--stop-after-step", 400]}


@pytest.fixture(scope="module")
def unbroken(tmp_path_factory, td3):
    """unbroken(layout): the run folders of an uninterrupted 600-step td3 run of that layout, made once."""
    cache = {}

    def get(layout):
        if layout not in cache:
            out = tmp_path_factory.mktemp(f"unbroken-{layout}")
            cache[layout] = train(td3, "--total-timesteps", 600, "--output-dir", out, *LAYOUTS[layout])
        return cache[layout]["run_dirs"]
    return get


@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("stop", list(STOPS))
def test_the_printed_resume_alone_continues_the_run_as_unbroken(td3, unbroken, tmp_path, capsys, monkeypatch,
                                                                 stop, layout):
    """After a stop at step 400 (a SIGTERM, or --stop-after-step), the output names one --resume PATH (a group's with
    {seed}), and `--resume PATH` alone continues the run to the same rows and checkpoints as the run unbroken (each
    seed's its own): the stop is not carried over."""
    if stop == "sigterm":
        sigterm_at_the_first_evaluation(monkeypatch, td3)
    with pytest.raises(SystemExit) if stop == "sigterm" else contextlib.nullcontext() as exit:
        train(td3, "--total-timesteps", 600, "--output-dir", tmp_path, *LAYOUTS[layout], *STOPS[stop])
    output = capsys.readouterr()
    printed = resume_paths(" ".join([output.out, output.err, exit.value.code if exit else ""]))
    assert len(set(printed)) == 1, f"the stop's output names {printed or 'no'} --resume path: {output.out[-500:]}"
    assert ("{seed}" in printed[0]) == (layout != "alone"), printed
    monkeypatch.undo()
    resumed = resume(td3, printed[0])
    assert resumed["step"] == 600 and len(resumed["run_dirs"]) == len(unbroken(layout))
    assert_same_runs(resumed["run_dirs"], unbroken(layout))


def test_a_second_ctrl_c_exits_at_once(ddpgpp, tmp_path, monkeypatch):
    """Ctrl-C twice: the second one does not wait for the clean stop (no final checkpoint), the csv stays valid."""
    real_evaluate = ddpgpp.evaluate

    def evaluate_then_two_ctrl_c(*args):
        result = real_evaluate(*args)
        os.kill(os.getpid(), signal.SIGINT)  # handled at once: asks for a clean stop
        os.kill(os.getpid(), signal.SIGINT)  # the second: exit now
        return result

    monkeypatch.setattr(ddpgpp, "evaluate", evaluate_then_two_ctrl_c)
    handler_before = signal.getsignal(signal.SIGINT)  # Python's default, or SIG_IGN in a background job
    with pytest.raises(KeyboardInterrupt):
        run(ddpgpp, tmp_path, "r", "--total-timesteps", 2000)
    assert not (tmp_path / "r" / "model.pt").exists()
    assert_valid_csv(tmp_path / "r" / "metrics.csv", ddpgpp.COLUMNS)
    assert signal.getsignal(signal.SIGINT) == handler_before  # the run restored the caller's handler


@pytest.mark.parametrize("where", ["model-half-written", "model-written", "after-the-rename"])
def test_a_kill_during_a_checkpoint_leaves_a_checkpoint_that_resumes_exactly(td3, tmp_path, monkeypatch, where):
    """Killed at each point of the rolling checkpoint at step 800 (a half-written model.pt.tmp, that file written but
    not renamed, renamed into model.pt): model.pt loads, of step 400 or (renamed) 800, and --resume of it alone gives
    the uninterrupted run's metrics and checkpoint, leaving no model.pt.tmp. The kill is made where model.pt.tmp is
    renamed into place (os.replace), the file written so far cut to half of it for a half-written one: what a kill
    leaves on disk, whatever writes the file."""
    run(td3, tmp_path, "whole", "--total-timesteps", 1200, "--checkpoint-every", 400)
    real_replace, models = os.replace, []

    def replace(src, dst):
        renamed = os.path.basename(dst) == "model.pt"
        if renamed and len(models) == 1 and where != "after-the-rename":  # (models: the renames into model.pt before)
            if where == "model-half-written":
                os.truncate(src, os.path.getsize(src) // 2)
            raise KeyboardInterrupt
        real_replace(src, dst)
        models.extend([dst] * renamed)
        if renamed and len(models) == 2 and where == "after-the-rename":
            raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        run(td3, tmp_path, "r", "--total-timesteps", 1200, "--checkpoint-every", 400)
    monkeypatch.undo()
    assert load_ckpt(tmp_path / "r" / "model.pt")["step"] == (800 if where == "after-the-rename" else 400)
    assert (tmp_path / "r" / "model.pt.tmp").exists() == (where != "after-the-rename")
    resume(td3, tmp_path / "r" / "model.pt")
    assert_same_runs([tmp_path / "r"], [tmp_path / "whole"])


def test_a_kill_while_a_group_writes_its_checkpoints_leaves_every_seed_at_the_last_step(td3, tmp_path, monkeypatch):
    """A group of 2 killed as its rolling checkpoint at step 800 writes seed 2's model.pt.tmp, seed 1's written: no
    seed's model.pt has moved on from step 400 (every seed's is written before any is renamed; a seed at 800 beside one
    at 400 could not resume together), and --resume of the group's {seed} path alone resumes both to the end."""
    real_save = torch.save

    def save(state, *args, **kwargs):
        if isinstance(state, dict) and (state.get("step"), state.get("seed")) == (800, 2):
            raise KeyboardInterrupt
        return real_save(state, *args, **kwargs)

    monkeypatch.setattr(torch, "save", save)
    with pytest.raises(KeyboardInterrupt):
        run(td3, tmp_path, "r{seed}", "--total-timesteps", 1200, "--checkpoint-every", 400, "--num-seeds", 2)
    monkeypatch.undo()
    assert load_ckpt(tmp_path / "r1" / "model.pt.tmp")["step"] == 800  # (written before the kill)
    assert [load_ckpt(tmp_path / f"r{seed}" / "model.pt")["step"] for seed in (1, 2)] == [400, 400]
    result = resume(td3, tmp_path / "r{seed}" / "model.pt")
    assert result["run_dirs"] == [str(tmp_path / f"r{seed}") for seed in (1, 2)]
    for folder in map(Path, result["run_dirs"]):
        assert [int(r["step"]) for r in rows(folder / "metrics.csv")] == list(range(200, 1201, 200)), folder
        assert load_ckpt(folder / "model.pt")["step"] == 1200
        assert_run_files(folder)


@pytest.fixture
def nan_target_after_300_updates(monkeypatch):
    """patch(module, seeds): the Bellman target NaN from the 301st update on (step 601 with learning-starts 300) for
    the seeds at those indices of the group (all by default); the NaN actions that follow made 0, so that the envs
    keep stepping."""
    def patch(module, seeds=slice(None)):
        real, calls, real_act = module.td_target, [], module.act

        def td_target(batch, *args):
            calls.append(1)
            y = real(batch, *args).clone()
            y[seeds] *= float("nan") if len(calls) > 300 else 1.0
            return y

        monkeypatch.setattr(module, "td_target", td_target)
        monkeypatch.setattr(module, "act", lambda *a, **k: np.nan_to_num(real_act(*a, **k)))
    return patch


def test_non_finite_loss_stops_naming_steps_and_quantity(ddpg, tmp_path, nan_target_after_300_updates):
    """A NaN loss ends the run at the next log row with a one-line error naming the seed, the quantity and steps, the
    logs and the --resume path of the last good checkpoint, which stays as it was."""
    nan_target_after_300_updates(ddpg)
    with pytest.raises(SystemExit) as error:
        run(ddpg, tmp_path, "r", "--total-timesteps", 2000, "--checkpoint-every", 400)
    message = str(error.value.code)
    assert "seed 1: non-finite critic_loss in steps 601-800" in message and "\n" not in message
    assert f"logs in {tmp_path / 'r'}" in message and resume_paths(message) == [str(tmp_path / "r" / "model.pt")]
    assert [int(r["step"]) for r in rows(tmp_path / "r" / "metrics.csv")] == [200, 400, 600, 800]
    ckpt = torch.load(tmp_path / "r" / "model.pt", weights_only=False)
    assert ckpt["step"] == 400 and all(torch.isfinite(v).all() for v in ckpt["critic"].values())


@pytest.mark.parametrize("run_name", ["r{seed}", "r"])
def test_a_seed_gone_non_finite_stops_the_whole_group_naming_it(td3, tmp_path, nan_target_after_300_updates,
                                                                 run_name):
    """In a group of 2, seed 2's target NaN from step 601: the whole run stops at the next row (each seed's
    metrics.csv ends at step 800) in one line naming seed 2 and the steps, and the group's --resume path, with {seed},
    of its last checkpoints (step 400, each seed's); no seed ends alone, and no error.txt or other file is left (the
    run folders named with {seed}, and by __s<seed> added to a --run-name without it)."""
    nan_target_after_300_updates(td3, seeds=[1])
    with pytest.raises(SystemExit) as error:
        run(td3, tmp_path, run_name, "--total-timesteps", 2000, "--checkpoint-every", 400, "--num-seeds", 2)
    message = str(error.value.code)
    assert message.startswith("td3.py: error: seed 2: non-finite critic_loss in steps 601-800") and "\n" not in message
    [path] = resume_paths(message)
    for seed, folder in ((seed, Path(path.replace("{seed}", str(seed))).parent) for seed in (1, 2)):
        assert folder.parent == tmp_path and folder.name in (f"r{seed}", f"r__s{seed}"), path
        assert [int(r["step"]) for r in rows(folder / "metrics.csv")] == [200, 400, 600, 800]
        assert load_ckpt(folder / "model.pt")["step"] == 400
        assert_run_files(folder)


def test_refuses_to_overwrite_another_run(algo, tmp_path):
    """A new run into a folder that holds one is refused in one line that suggests --resume of its model.pt."""
    run(algo, tmp_path, "r", "--total-timesteps", 400)
    with pytest.raises(SystemExit) as error:
        run(algo, tmp_path, "r", "--total-timesteps", 400)
    assert error.value.code == (f"{algo.ALGO}.py: error: {tmp_path / 'r'} already holds a run: pass a new --run-name, "
                                f"or --resume {tmp_path / 'r' / 'model.pt'}")


class StepFailsEnv(TinyStepEnv):
    """The tiny env, whose 30th step raises (an env's own bug, say)."""
    steps = 0

    def step(self, action):
        self.steps += 1
        if self.steps == 30:
            raise RuntimeError("the env failed")
        return super().step(action)


def nan_critic_loss(module):
    """module.update's critic_loss made NaN, from the first update on."""
    real = module.update
    return lambda *args: {**real(*args), "critic_loss": real(*args)["critic_loss"] * float("nan")}


# How a run fails: its env raising at step 30 (before its first checkpoint, or after one at step 20), a NaN loss
# from the first update on (before any checkpoint); the flags, and whether it leaves a model.pt
FAILURES = {"env-raises-before-a-checkpoint": (["--env", "KitStepFails-v0"], False),
            "env-raises-after-a-checkpoint": (["--env", "KitStepFails-v0", "--checkpoint-every", "20"], True),
            "non-finite-before-a-checkpoint": (["--env", "KitTinyStep-v0"], False)}


@pytest.mark.parametrize("failure", list(FAILURES))
def test_a_failed_run_suggests_no_resume_path_that_does_not_exist(td3, tmp_path, monkeypatch, failure):
    """A run that fails (an env that raises in its step, a NaN loss), and then the same command again, which its
    folder refuses: neither names a --resume path that does not exist, and the refusal suggests --resume of the
    folder's model.pt where the run left one."""
    flags, checkpointed = FAILURES[failure]
    register_tiny_env()
    gym.register(id="KitStepFails-v0", entry_point=StepFailsEnv, max_episode_steps=TINY_LIMIT)
    if failure.startswith("non-finite"):
        monkeypatch.setattr(td3, "update", nan_critic_loss(td3))
    argv = [*flags, "--total-timesteps", "60", "--learning-starts", "10", "--batch-size", "8", "--hidden-size", "8",
            "--log-every", "10", "--eval-every", "100", "--eval-episodes", "1", "--threads", "1",
            "--output-dir", str(tmp_path), "--run-name", "r"]
    with pytest.raises((RuntimeError, SystemExit)) as failed:
        td3.main(argv)
    assert failure.startswith("non-finite") == (failed.type is SystemExit), failed.value
    refused = error_of(td3, argv)
    assert refused.startswith(f"td3.py: error: {tmp_path / 'r'} already holds a run: pass a new --run-name")
    suggested = resume_paths(f"{failed.value.code if failed.type is SystemExit else failed.value} {refused}")
    assert [path for path in suggested if not Path(path).is_file()] == [], (failed.value, refused)
    assert (tmp_path / "r" / "model.pt").is_file() == checkpointed == bool(resume_paths(refused)), refused


# ---------------------------------------------------------------------------------------------
# Resume refusals: a flag the resume may not change, a checkpoint of another seed or step, or without the buffer's
# rows; each a one line error before anything changes. A td3 run stopped at step 700, mid-episode (Pendulum's
# episodes are 200 steps)
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def stopped(tmp_path_factory):
    """The model.pt of a td3 run with rolling checkpoints every 400 steps, stopped at step 700 of 1000."""
    from conftest import load
    tmp = tmp_path_factory.mktemp("stopped")
    run(load("td3"), tmp, "r", "--total-timesteps", 1000, "--checkpoint-every", 400, "--stop-after-step", 700)
    return tmp / "r" / "model.pt"


def files(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def refusal(module, path, *argv):
    """The one-line error of resuming `path` with argv, the path taken out of it; the run's folder unchanged."""
    before = files(path.parent)
    with pytest.raises(SystemExit) as error:
        module.main(["--resume", str(path), *map(str, argv)])
    message = error.value.code
    assert isinstance(message, str) and "\n" not in message and message.startswith(f"{module.ALGO}.py: error: ")
    assert files(path.parent) == before
    return message.replace(str(path.parent), "<run>")


def test_the_flags_a_resume_may_change_are_the_decided_ones(algo):
    assert algo.CHANGEABLE == CHANGEABLE


def other_value(value):
    """A value of value's type other than value."""
    return not value if isinstance(value, bool) else value + 1 if isinstance(value, (int, float)) else value + "x"


def flag_words(name, value):
    """The command-line words that give flag `name` the value."""
    flag = "--" + name.replace("_", "-")
    return [flag if value else "--no-" + flag[2:]] if isinstance(value, bool) else [flag, str(value)]


@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(load("td3").Args) if f.name not in CHANGEABLE])
def test_a_flag_beside_resume_that_it_may_not_change_is_refused_naming_the_checkpoints_value(td3, stopped, name):
    """Each flag outside CHANGEABLE, given beside --resume PATH with another value than its checkpoint's, is refused
    in one line naming the flag, the value given and the checkpoint's, before anything changes; given its
    checkpoint's value, it is accepted (the resume goes on to refuse the --total-timesteps below its step)."""
    saved = load_ckpt(stopped)["args"][name]
    given = other_value(saved)
    message = refusal(td3, stopped, *flag_words(name, given))
    assert message.startswith(f"td3.py: error: --{name.replace('_', '-')} {given!r} is not its checkpoint's "
                              f"{saved!r}: a checkpoint keeps its run's flags"), message
    assert "--total-timesteps" in refusal(td3, stopped, *flag_words(name, saved), "--total-timesteps", 600)


def test_resume_refuses_a_checkpoint_of_another_seed(td3, stopped):
    """--seed beside a path without {seed}: the checkpoint must be that seed's."""
    assert "is for seed 1, this run has 2" in refusal(td3, stopped, "--seed", 2)


BUDGET = ("it is at step 700; --total-timesteps ({}) and --stop-after-step ({}, 0: none) must lie past it (a larger "
          "--total-timesteps extends a finished run)")


@pytest.mark.parametrize("flags, words", [(["--total-timesteps", 600], [BUDGET.format(600, 0)]),
                                          (["--stop-after-step", 700], [BUDGET.format(1000, 700)])],
                         ids=["total-below-the-step", "stop-at-the-step"])
def test_resume_refuses_a_budget_that_ends_at_or_before_the_checkpoints_step(td3, stopped, flags, words):
    message = refusal(td3, stopped, *flags)
    assert all(word in message for word in words), message


# A checkpoint without the buffer's rows: a published policy (tools/publish.py keeps these keys and the CPU's kind),
# and one of the older files, whose buffer lay in a buffer-STEP.npy beside it
WITHOUT_ROWS = {"published-policy": lambda ckpt: {key: ckpt[key] for key in ("algo", "env", "hidden_size", "seed",
                                                                             "obs_dim", "act_dim", "step", "args",
                                                                             "actor", "cpu")},
                "older-file": lambda ckpt: {**ckpt, "buffer": {"file": "buffer-700.npy", "added": 700,
                                                               "capacity": 1000}}}


@pytest.mark.parametrize("kind", list(WITHOUT_ROWS))
def test_resume_refuses_a_checkpoint_without_the_buffers_rows_in_one_line(td3, stopped, tmp_path, kind, capsys):
    """--resume of a checkpoint that holds no buffer rows is refused in one line, its folder untouched, naming
    --eval-only, which reads it (and gives the run's evaluation of its step)."""
    shutil.copytree(stopped.parent, tmp_path / "r")
    torch.save(WITHOUT_ROWS[kind](load_ckpt(stopped)), tmp_path / "r" / "model.pt")
    message = refusal(td3, tmp_path / "r" / "model.pt")
    assert message == ("td3.py: error: <run>/model.pt cannot be resumed: it holds no replay buffer (a published "
                       "policy, or a checkpoint of an older file); --eval-only reads it")
    capsys.readouterr()
    td3.main([*map(str, FAST), "--eval-only", "--checkpoint", str(tmp_path / "r" / "model.pt")])
    assert "(step 700, episodes of seed 1)" in capsys.readouterr().out


def test_a_mid_episode_resume_starts_a_new_episode(td3, stopped, tmp_path):
    """Resumed from step 700 (an episode had run 100 of its 200 steps; the checkpoint records that it fell
    mid-episode): the first episode after the resume runs steps 701-900, so the row at step 800 has no finished
    episode and the row at 1000 one of 200 steps (had it gone on with the old one, that would end at 800)."""
    assert not torch.load(stopped, weights_only=False)["episode_boundary"]
    shutil.copytree(stopped.parent, tmp_path / "r")
    train(td3, "--total-timesteps", 1000, "--resume", tmp_path / "r" / "model.pt")
    after = {int(r["step"]): r for r in read_metrics(tmp_path / "r" / "metrics.csv") if int(r["step"]) > 700}
    assert sorted(after) == [800, 1000] and after[800]["train_episodes"] == ""
    assert (after[1000]["train_episodes"], float(after[1000]["train_length"])) == ("1", 200)


def test_resume_refuses_a_checkpoint_of_another_file(ddpg, td3, tmp_path):
    run(ddpg, tmp_path, "r", "--total-timesteps", 400)
    with pytest.raises(SystemExit) as error:
        train(td3, "--total-timesteps", "800", "--resume", str(tmp_path / "r" / "model.pt"))
    assert "algo 'ddpg'" in str(error.value.code) and "'td3'" in str(error.value.code)


def test_a_wrapped_buffer_resumes_exactly_under_its_own_buffer_size_alone(td3, tmp_path):
    """A run whose ring (600 rows) has wrapped, stopped at step 1000: model.pt holds its 600 rows as the ring holds
    them; --resume PATH alone (the checkpoint's --buffer-size) gives the unbroken run's rows and checkpoint, and
    --buffer-size 300 beside it is refused in one line that names the checkpoint's 600, the folder untouched."""
    run(td3, tmp_path, "whole", "--total-timesteps", 1400, "--buffer-size", 600)
    run(td3, tmp_path, "r", "--total-timesteps", 1400, "--stop-after-step", 1000, "--buffer-size", 600)
    path = tmp_path / "r" / "model.pt"
    assert load_ckpt(path)["buffer"]["rows"].shape[0] == 600 and load_ckpt(path)["buffer"]["added"] == 1000
    assert refusal(td3, path, "--buffer-size", 300).startswith(
        "td3.py: error: --buffer-size 300 is not its checkpoint's 600: a checkpoint keeps its run's flags")
    resume(td3, path)
    assert_same_runs([tmp_path / "r"], [tmp_path / "whole"])


def test_a_resume_at_its_total_step_is_refused_in_one_line_and_changes_nothing(td3, tmp_path):
    """--resume PATH alone of a finished run (its --total-timesteps the checkpoint's step): refused in one line that
    gives the step and the budget, not a byte of its folder changed (before: it printed "eval return nan" and
    rewrote the folder)."""
    run(td3, tmp_path, "r", "--total-timesteps", 600)
    path, before = tmp_path / "r" / "model.pt", folder_bytes(tmp_path / "r")
    assert refusal(td3, path) == ("td3.py: error: <run>/model.pt cannot be resumed: "
                                  + BUDGET.replace("700", "600").format(600, 0))
    assert folder_bytes(tmp_path / "r") == before


def lock_message(module, folder, holder):
    return f"{module.ALGO}.py: error: {folder} is in use by process {holder}: one writer a run folder"


def test_a_run_folder_has_one_writer_at_a_time(td3, tmp_path):
    """td3.py started twice on one run folder: the second, as a new run or as a --resume of its checkpoint, is
    refused in one line naming the folder and the first's process, and the first's files stay its own, each step
    once in metrics.csv (before: both exited 0 and metrics.csv held every row twice)."""
    folder = tmp_path / "r"
    cmd = [sys.executable, str(KIT_DIR / "td3.py"), *FAST, "--total-timesteps", "100000", "--checkpoint-every",
           "200", "--output-dir", str(tmp_path), "--run-name", "r"]
    # (the first stopped by SIGTERM as the block ends, however it ends: killed with its group 60 s later)
    with Child(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stop=signal.SIGTERM, grace=60) as first:
        wait_until((folder / "model.pt").exists, 60, "checkpoint of the first run", first)
        config = (folder / "config.json").read_bytes()
        for again in (cmd, [*cmd[:-4], "--resume", str(folder / "model.pt")]):
            second = run_child(again, 60)
            assert (second.returncode, second.stderr) == (1, lock_message(td3, folder, f"{first.pid} "
                                                                                     f"{os.uname().nodename}") + "\n")
        assert (folder / "config.json").read_bytes() == config
    steps = [int(row["step"]) for row in rows(folder / "metrics.csv")]
    assert len(steps) > 1 and steps == sorted(set(steps))


def test_an_error_inside_the_loop_lets_go_of_the_run_folders(ddpgpp, tmp_path, monkeypatch):
    """An exception that is not a refusal (here from the update) ends an in-process main() with it, and its run
    folders are let go: another holder can take their .lock at once (before: held until the process exited)."""
    import fcntl

    def update(*args):
        raise RuntimeError("an update that fails")
    monkeypatch.setattr(ddpgpp, "update", update)
    with pytest.raises(RuntimeError, match="an update that fails"):
        train(ddpgpp, "--total-timesteps", 600, "--num-seeds", 2, "--output-dir", tmp_path, "--run-name", "r{seed}")
    assert ddpgpp.HELD == []
    for seed in (1, 2):
        with open(tmp_path / f"r{seed}" / ".lock", "a+") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # raises BlockingIOError where still held


def test_a_folder_another_process_holds_is_refused_untouched(ddpg, tmp_path):
    """A finished run's folder whose .lock another process holds (here the test): a --resume that extends it is
    refused in one line that names the holder, before it changes a byte there."""
    import fcntl
    run(ddpg, tmp_path, "r", "--total-timesteps", 400)
    with open(tmp_path / "r" / ".lock", "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        lock.truncate(0)
        lock.write("4242 elsewhere\n")
        lock.flush()
        before = folder_bytes(tmp_path / "r")
        message = error_of(ddpg, [*FAST, "--total-timesteps", "800", "--resume", str(tmp_path / "r" / "model.pt")])
        assert message == lock_message(ddpg, tmp_path / "r", "4242 elsewhere")
        assert folder_bytes(tmp_path / "r") == before
    train(ddpg, "--total-timesteps", 800, "--resume", tmp_path / "r" / "model.pt")  # once it is let go


# ---------------------------------------------------------------------------------------------
# The tests' own child processes (algo_helpers.Child, run_child, wait_until): none outlives its test
# ---------------------------------------------------------------------------------------------
def gone(pid):
    """The process has exited (no such process, or a zombie that its new parent has yet to reap), within seconds(5):
    a SIGKILL takes effect a moment after kill() returns."""
    deadline = time.time() + seconds(5)
    while time.time() < deadline:
        try:
            if Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] in ("Z", "X"):
                return True
        except (FileNotFoundError, ProcessLookupError):
            return True
        time.sleep(0.05)
    return False


FAMILY = 'sleep 300 & echo ready; echo "$$ $!" > "$1.new" && mv "$1.new" "$1"; wait'  # $1: the shell's pid, its child's


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process states in /proc")
def test_a_child_past_its_limit_is_killed_and_reaped_with_its_group(tmp_path):
    """A shell whose own child sleeps 300 s, under a limit it outlives: the test fails saying so with the output so
    far, and afterwards the shell is reaped (killed by SIGKILL) and its child gone too."""
    pids = tmp_path / "pids"
    with pytest.raises(pytest.fail.Exception, match=r"(?s)ran past its \d+ s limit \(0.2 s x .*--- stdout:\nready"):
        with Child(["bash", "-c", FAMILY, "-", str(pids)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                   text=True) as child:
            wait_until(pids.exists, 30, "pid file of the shell", child)
            child.collect(0.2)
    assert child.returncode == -signal.SIGKILL
    assert all(gone(pid) for pid in map(int, pids.read_text().split()))


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process states in /proc")
def test_a_child_is_stopped_and_its_group_killed_however_its_block_ends(tmp_path):
    """A block left by an error while its child runs: the child gets its stop signal (SIGTERM, which it traps to
    exit 3) and exits within its grace; the child it left behind in its group is killed; wait_until fails at once
    for a child that exits without what it waits for; run_child ends what a child that exits left running."""
    pids = tmp_path / "pids"
    family = "trap 'exit 3' TERM; " + FAMILY
    with pytest.raises(RuntimeError, match="the block fails"):
        with Child(["bash", "-c", family, "-", str(pids)], stop=signal.SIGTERM, grace=30) as child:
            wait_until(pids.exists, 30, "pid file of the shell", child)
            raise RuntimeError("the block fails")
    assert child.returncode == 3
    assert all(gone(pid) for pid in map(int, pids.read_text().split()))
    with pytest.raises(pytest.fail.Exception, match="exited before a file that never comes"):
        with Child(["bash", "-c", "exit 4"]) as child:
            wait_until((tmp_path / "never").exists, 30, "a file that never comes", child)
    assert child.returncode == 4
    script = 'sleep 300 >/dev/null 2>&1 & echo "$!"'  # (its output elsewhere: the shell's pipes close as it exits)
    left = run_child(["bash", "-c", script], 30)
    assert left.returncode == 0 and gone(int(left.stdout))


# ---------------------------------------------------------------------------------------------
# The tests' own isolation (conftest's fresh_process_state): what a test registers, imports or holds goes with it
# ---------------------------------------------------------------------------------------------
INNER = '''
import json
import sys
import types

import gymnasium as gym


class Still(gym.Env):
    observation_space = action_space = gym.spaces.Box(-1.0, 1.0, (1,))


LEFT = []


def test_1_registers_imports_and_replaces(tmp_path, monkeypatch):
    gym.register("KitInner-v0", entry_point=Still)
    (tmp_path / "inner_env.py").write_text("import gymnasium as gym\\n"
                                           "gym.register('KitInnerModule-v0', entry_point='inner_env:Still')\\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import inner_env  # noqa: F401
    import colorsys  # noqa: F401  (of Python's library)
    sys.modules["inner_fake"] = types.ModuleType("inner_fake")
    sys.modules["json"] = types.ModuleType("json")
    del gym.registry["Pendulum-v1"]


def test_2_finds_all_as_before_test_1_but_the_installed_module():
    assert "KitInner-v0" not in gym.registry and "KitInnerModule-v0" not in gym.registry
    assert "Pendulum-v1" in gym.registry
    assert "inner_env" not in sys.modules and "inner_fake" not in sys.modules and sys.modules["json"] is json
    assert "colorsys" in sys.modules


def test_3_leaves_a_run_folder_held(ddpg, tmp_path):
    args = ddpg.parse_args(["--output-dir", str(tmp_path), "--run-name", "r"])
    LEFT.append(ddpg.run_folders(args, [1], ddpg.torch.device("cpu"), 0))
    LEFT[-1].__enter__()  # (a block never left: the module keeps it, so that no collection ends it)
    assert ddpg.HELD


def test_4_finds_none_held(ddpg):
    assert ddpg.HELD == []


def test_5_registers_the_tiny_env():
    from algo_helpers import register_tiny_env
    assert register_tiny_env() in gym.registry


def test_6_finds_it_gone():
    assert "KitTinyStep-v0" not in gym.registry
'''


def test_what_a_test_registers_imports_or_holds_is_gone_for_the_next(tmp_path):
    """Tests in a pytest of their own, in order, under this conftest: an env a test registers (directly, or by
    importing a module of its own from its tmp_path), a module object it puts into sys.modules, one it replaces and
    an env it removes are as before it for the next test; a module of Python's library it imported stays imported;
    a run folder it leaves held is let go of, and that test fails at its teardown, naming it; the tiny env that
    algo_helpers registers is gone after its test."""
    (tmp_path / "test_inner.py").write_text(INNER)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent), "KIT_DIR": str(KIT_DIR), "KIT_TEST_ORDER": "",
           "COLUMNS": "1000"}  # (the summary's lines whole)
    inner = run_child([sys.executable, "-m", "pytest", "-q", "-rE", "-p", "no:cacheprovider", "-p", "no:xdist", "-p",
                       "conftest", "test_inner.py"], 120, cwd=tmp_path, env=env)
    assert inner.stdout.splitlines()[-1].startswith("6 passed, 1 error"), inner.stdout + inner.stderr
    [error] = [line for line in inner.stdout.splitlines() if line.startswith("ERROR ")]
    assert error.startswith("ERROR test_inner.py::test_3_leaves_a_run_folder_held - Failed: the test left run "
                            "folders held, their .lock open (now let go of): {'kit_ddpg': ["), error
