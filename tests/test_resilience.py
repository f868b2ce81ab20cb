"""Runs survive interruption, resume exactly, and refuse bad input cleanly (on Pendulum-v1)."""
import csv
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from algo_helpers import Child, error_of, read_metrics, run_child, seconds, wait_until
from conftest import KIT_DIR

# A small, fast configuration: 200-step episodes, so steps 600, 1000, ... are episode boundaries
FAST = ["--env", "Pendulum-v1", "--hidden-size", "32", "--batch-size", "32", "--learning-starts", "300",
        "--eval-every", "400", "--eval-episodes", "2", "--log-every", "200", "--threads", "1"]


def train(module, *argv):
    """main() in-process on the fast configuration plus `argv`."""
    return module.main([str(a) for a in FAST + list(argv)])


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
    """What --resume loads (argv: the run's flags and --resume), saved again at once by the same plumbing main uses,
    with no step between: Run, restore and save."""
    args = module.parse_args([str(a) for a in FAST + list(argv)])
    seeds = list(range(args.seed, args.seed + args.num_seeds))
    envs = [module.make_env(args.env) for seed in seeds]
    for env, seed in zip(envs, seeds):
        env.reset(seed=seed), env.action_space.seed(seed), env.observation_space.seed(seed)
    obs_dim, act_dim, space = envs[0].observation_space.shape[0], envs[0].action_space.shape[0], envs[0].action_space
    rngs = [torch.Generator().manual_seed(seed) for seed in seeds]
    agent = module.make_agent(args, obs_dim, act_dim, space.low, space.high, rngs)
    run = module.Run(args, seeds, torch.device("cpu"), agent, obs_dim, act_dim)  # (holds the run's folders)
    try:
        ended = [ckpt["episode_boundary"] for ckpt in run.loaded]
        buffer = module.ReplayBuffer(len(seeds), run.capacity, obs_dim, act_dim, "cpu")
        step, updates = run.restore(agent, buffer, rngs, envs)
        run.save(step, updates, agent, buffer, rngs, envs, ended, np.ones(len(seeds), dtype=bool))
    finally:  # (else a failure here would leave them held for the next test)
        module.release()
    return buffer


def folder_bytes(folder):
    """Every file below a folder, as bytes: {relative path: content}."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def buffer_rows(folder):
    """The replay buffer files of a run folder: {name: rows}."""
    return {p.name: len(np.load(p)) for p in sorted(folder.glob("buffer-*.npy"))}


def test_stop_and_resume_equals_an_uninterrupted_run(algo, tmp_path, capsys):
    """Stopped at an episode boundary and resumed with no extra flag: the same metrics.csv and final
    networks as an uninterrupted run (and no word of a mid-episode resume). The buffer went to disk with each
    checkpoint (rolling ones at 400 and 800, the stop at 1000), each file replacing the last."""
    run(algo, tmp_path, "whole", "--total-timesteps", 1400)
    run(algo, tmp_path, "split", "--total-timesteps", 1400, "--stop-after-step", 1000, "--checkpoint-every", 400)
    first = torch.load(tmp_path / "split" / "model.pt", weights_only=False)
    assert first["step"] == 1000 and first["episode_boundary"] and first["buffer"]["added"] == 1000
    assert buffer_rows(tmp_path / "split") == {"buffer-1000.npy": 1000}  # (a ring of --total-timesteps rows)
    assert first["buffer"] == {"file": "buffer-1000.npy", "added": 1000, "capacity": 1400}
    assert len(rows(tmp_path / "split" / "metrics.csv")) == 5  # rows at 200, 400, ..., 1000
    capsys.readouterr()
    train(algo, "--total-timesteps", 1400, "--resume", str(tmp_path / "split" / "model.pt"), "--checkpoint-every", 400)
    assert "mid-episode" not in capsys.readouterr().out
    assert rows(tmp_path / "split" / "metrics.csv") == rows(tmp_path / "whole" / "metrics.csv")
    whole = torch.load(tmp_path / "whole" / "model.pt", weights_only=False)
    split = torch.load(tmp_path / "split" / "model.pt", weights_only=False)
    for key in ("actor", "critic", "actor_target", "critic_target", "step", "updates"):
        assert same_state(whole[key], split[key]), key


def test_resume_restores_exactly_what_was_saved(ddpgpp, tmp_path):
    """Resuming and saving at once writes back the same networks, optimizers, step, RNGs and buffer."""
    run(ddpgpp, tmp_path, "r", "--total-timesteps", 1400, "--stop-after-step", 700, "--propensity")
    path = tmp_path / "r" / "model.pt"
    saved, files = torch.load(path, weights_only=False), buffer_rows(tmp_path / "r")
    buffer = resume_and_save(ddpgpp, "--total-timesteps", 1400, "--resume", path, "--propensity")
    again = torch.load(path, weights_only=False)
    assert saved["step"] == again["step"] == 700 and saved["updates"] == again["updates"] == 400
    for key in ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt", "rng", "buffer"):
        assert same_state(saved[key], again[key]), key
    assert buffer_rows(tmp_path / "r") == files == {"buffer-700.npy": 700}
    assert buffer.added == buffer.size == 700
    assert torch.equal(buffer.data[0, :700], torch.from_numpy(np.load(tmp_path / "r" / "buffer-700.npy")))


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
    run(ddpg, tmp_path, "r", "--total-timesteps", 600)
    result = train(ddpg, "--total-timesteps", 1000, "--resume", str(tmp_path / "r" / "model.pt"))
    assert result["step"] == 1000
    assert [int(r["step"]) for r in rows(tmp_path / "r" / "metrics.csv")] == [200, 400, 600, 800, 1000]


def test_resume_without_a_buffer_refills_it_before_the_next_update(ddpg, tmp_path, capsys, monkeypatch):
    """A checkpoint made with --no-save-buffer: the resumed run says so in one line, then acts with the
    resumed policy and its exploration noise for --learning-starts steps before the next update."""
    run(ddpg, tmp_path, "r", "--total-timesteps", 1400, "--stop-after-step", 600, "--no-save-buffer")
    assert torch.load(tmp_path / "r" / "model.pt", weights_only=False)["buffer"] is None
    assert not (tmp_path / "r" / "buffer").exists()
    sizes, uniform = [], []
    sample = ddpg.ReplayBuffer.sample
    monkeypatch.setattr(ddpg.ReplayBuffer, "sample", lambda self, *a: (sizes.append(self.size), sample(self, *a))[1])
    real_act = ddpg.act
    noise_of = lambda *a, **k: k.get("noise", a[2] if len(a) > 2 else 0)
    monkeypatch.setattr(ddpg, "act", lambda *a, **k: (uniform.append(noise_of(*a, **k)), real_act(*a, **k))[1])
    capsys.readouterr()
    train(ddpg, "--total-timesteps", 1400, "--resume", str(tmp_path / "r" / "model.pt"))
    out = capsys.readouterr().out
    assert "refilling it with 300 steps of the resumed policy" in out
    assert len(sizes) == 1400 - 600 - 300 and min(sizes) == 301  # the first update after 300 refill steps
    assert len([n for n in uniform if n > 0]) == 800  # every step after the resume acted with the policy and its noise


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


def test_a_repeated_sigterm_still_stops_cleanly(td3, tmp_path, monkeypatch):
    """SIGTERM twice (a scheduler's signal to the process and to its group): the same clean stop, with its
    final rows and checkpoint."""
    real_evaluate = td3.evaluate

    def evaluate_then_two_sigterms(*args):
        result = real_evaluate(*args)
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)
        return result

    monkeypatch.setattr(td3, "evaluate", evaluate_then_two_sigterms)
    with pytest.raises(SystemExit) as exit:
        run(td3, tmp_path, "r", "--total-timesteps", 2000)
    assert "stopped by SIGTERM at step 400" in exit.value.code
    assert torch.load(tmp_path / "r" / "model.pt", weights_only=False)["step"] == 400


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


@pytest.mark.parametrize("where", ["buffer-half-written", "buffer-written", "model-half-written", "model-written",
                                   "after-the-rename"])
def test_a_kill_during_a_checkpoint_leaves_a_checkpoint_that_resumes_exactly(td3, tmp_path, monkeypatch, where):
    """Killed at each point of the rolling checkpoint at step 800 (a half-written buffer-800.npy, that file written
    but no model.pt naming it, a half-written model.pt.new, that file written but not renamed, renamed but the old
    buffer file not yet removed): the checkpoint on disk loads, and resuming from it gives the uninterrupted run's
    metrics. The kill is made where a file is renamed into place (os.replace), the file written so far cut to half
    of it for a half-written one: what a kill leaves on disk, whatever writes the file."""
    run(td3, tmp_path, "whole", "--total-timesteps", 1200, "--checkpoint-every", 400)
    real_replace, models = os.replace, []

    def replace(src, dst):
        name = os.path.basename(dst)
        at = {"buffer-half-written": name == "buffer-800.npy",  # (models: the renames into model.pt before)
              "model-half-written": name == "model.pt.new" and len(models) == 1,
              "model-written": name == "model.pt" and len(models) == 1}.get(where)
        if at:
            if where.endswith("half-written"):
                os.truncate(src, os.path.getsize(src) // 2)
            raise KeyboardInterrupt
        real_replace(src, dst)
        if name == "model.pt":
            models.append(dst)
        if (where == "after-the-rename" and name == "model.pt" and len(models) == 2
                or where == "buffer-written" and name == "buffer-800.npy"):
            raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        run(td3, tmp_path, "r", "--total-timesteps", 1200, "--checkpoint-every", 400)
    monkeypatch.undo()
    ckpt = torch.load(tmp_path / "r" / "model.pt", weights_only=False)
    assert ckpt["step"] == (800 if where == "after-the-rename" else 400)
    train(td3, "--total-timesteps", 1200, "--resume", str(tmp_path / "r" / "model.pt"), "--checkpoint-every", 400)
    assert rows(tmp_path / "r" / "metrics.csv") == rows(tmp_path / "whole" / "metrics.csv")
    named = torch.load(tmp_path / "r" / "model.pt", weights_only=False)["buffer"]["file"]
    assert set(buffer_rows(tmp_path / "r")) == {named} == {"buffer-1200.npy"}


@pytest.fixture
def nan_target_after_300_updates(monkeypatch):
    """Make the Bellman target NaN from the 301st update on (step 601 with learning-starts 300)."""
    def patch(module):
        real, calls = module.td_target, []

        def td_target(batch, *args):
            calls.append(1)
            y = real(batch, *args)
            return y * float("nan") if len(calls) > 300 else y

        monkeypatch.setattr(module, "td_target", td_target)
    return patch


def test_non_finite_loss_stops_naming_steps_and_quantity(ddpg, tmp_path, monkeypatch, nan_target_after_300_updates):
    """A NaN loss ends the run at the next log row with a one-line error; logs and last good checkpoint stay."""
    nan_target_after_300_updates(ddpg)
    real_act = ddpg.act
    monkeypatch.setattr(ddpg, "act", lambda *a, **k: np.nan_to_num(real_act(*a, **k)))  # keep acting
    with pytest.raises(SystemExit) as error:
        run(ddpg, tmp_path, "r", "--total-timesteps", 2000, "--checkpoint-every", 400)
    message = str(error.value.code)
    assert "non-finite critic_loss in steps 601-800" in message and "\n" not in message
    assert [int(r["step"]) for r in rows(tmp_path / "r" / "metrics.csv")] == [200, 400, 600, 800]
    ckpt = torch.load(tmp_path / "r" / "model.pt", weights_only=False)
    assert ckpt["step"] == 400 and all(torch.isfinite(v).all() for v in ckpt["critic"].values())


def test_non_finite_actor_output_stops_naming_the_step(td3, tmp_path, nan_target_after_300_updates):
    nan_target_after_300_updates(td3)
    with pytest.raises(SystemExit) as error:
        run(td3, tmp_path, "r", "--total-timesteps", 2000, "--checkpoint-every", 400)
    assert "non-finite actor output in steps 601-800" in str(error.value.code)
    assert [int(r["step"]) for r in rows(tmp_path / "r" / "metrics.csv")] == [200, 400, 600]
    assert torch.load(tmp_path / "r" / "model.pt", weights_only=False)["step"] == 400


def test_refuses_to_overwrite_another_run(algo, tmp_path):
    run(algo, tmp_path, "r", "--total-timesteps", 400)
    with pytest.raises(SystemExit) as error:
        run(algo, tmp_path, "r", "--total-timesteps", 400)
    assert "already holds a run" in str(error.value.code)


# ---------------------------------------------------------------------------------------------
# Resume refusals: a checkpoint of another env, network, seed or step, or with its buffer file missing; each a
# one line error before anything changes. A td3 run stopped at step 700, mid-episode (Pendulum's episodes are
# 200 steps), its buffer in buffer-700.npy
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
        train(module, "--resume", path, *argv)
    message = error.value.code
    assert isinstance(message, str) and "\n" not in message and message.startswith(f"{module.ALGO}.py: error: ")
    assert files(path.parent) == before
    return message.replace(str(path.parent), "<run>")


@pytest.mark.parametrize("flags, words", [(["--env", "MountainCarContinuous-v0"],
                                           "is for env 'Pendulum-v1', this run has 'MountainCarContinuous-v0'"),
                                          (["--hidden-size", "16"], "is for hidden_size 32, this run has 16"),
                                          (["--seed", "2"], "is for seed 1, this run has 2")],
                         ids=["other-env", "other-hidden-size", "other-seed"])
def test_resume_refuses_a_checkpoint_of_another_env_network_or_seed(td3, stopped, flags, words):
    assert words in refusal(td3, stopped, "--total-timesteps", 1000, *flags)


@pytest.mark.parametrize("flags, words", [(["--total-timesteps", 600],
                                           "--total-timesteps (600) is below the checkpoint's step (700)"),
                                          (["--total-timesteps", 1000, "--stop-after-step", 700],
                                           "--stop-after-step (700) must be after the checkpoint's step (700)")],
                         ids=["total-below-the-step", "stop-at-the-step"])
def test_resume_refuses_a_budget_that_ends_at_or_before_the_checkpoints_step(td3, stopped, flags, words):
    assert words in refusal(td3, stopped, *flags)


def test_resume_refuses_a_checkpoint_whose_buffer_file_is_missing(td3, stopped, tmp_path):
    """The buffer file model.pt names deleted: refused, naming it."""
    shutil.copytree(stopped.parent, tmp_path / "r")
    name = torch.load(stopped, weights_only=False)["buffer"]["file"]
    (tmp_path / "r" / name).unlink()
    message = refusal(td3, tmp_path / "r" / "model.pt", "--total-timesteps", 1000)
    assert f"names the buffer {name}: missing" in message


def test_a_mid_episode_resume_says_so_and_starts_a_new_episode(td3, stopped, tmp_path, capsys):
    """Resumed from step 700 (an episode had run 100 of its 200 steps): the resume says it starts a new episode,
    and it does: the first episode after the resume runs steps 701-900, so the row at step 800 has no finished
    episode and the row at 1000 one of 200 steps (had it gone on with the old one, that would end at 800)."""
    assert not torch.load(stopped, weights_only=False)["episode_boundary"]
    shutil.copytree(stopped.parent, tmp_path / "r")
    capsys.readouterr()
    train(td3, "--total-timesteps", 1000, "--resume", tmp_path / "r" / "model.pt")
    assert "the checkpoint fell mid-episode: the resumed run starts a new episode" in capsys.readouterr().out
    after = {int(r["step"]): r for r in read_metrics(tmp_path / "r" / "metrics.csv") if int(r["step"]) > 700}
    assert sorted(after) == [800, 1000] and after[800]["train_episodes"] == ""
    assert (after[1000]["train_episodes"], float(after[1000]["train_length"])) == ("1", 200)


def test_resume_refuses_a_checkpoint_of_another_file(ddpg, td3, tmp_path):
    run(ddpg, tmp_path, "r", "--total-timesteps", 400)
    with pytest.raises(SystemExit) as error:
        train(td3, "--total-timesteps", "800", "--resume", str(tmp_path / "r" / "model.pt"))
    assert "algo 'ddpg'" in str(error.value.code) and "'td3'" in str(error.value.code)


def add_row(buffer, i):
    """Transition i of both seeds (seed k's observation i + 100 k)."""
    buffer.add(np.array([[i], [i + 100]]), np.zeros((2, 1)), np.array([i, i]), np.zeros(2),
               np.array([[i + 1], [i + 101]]))


@pytest.mark.parametrize("capacity, added", [(5, 7), (10, 4)])
def test_buffer_files_restore_in_ring_order(algo, capacity, added, tmp_path):
    """Each seed's rows saved from a ring of 5 (save_rows) restore each transition t in row t % capacity (load_rows):
    a wrapped ring under its own capacity exactly as it was, one that has not wrapped under a larger one (a run
    extended by --total-timesteps) as its rows; the next transition replaces the oldest."""
    buffer, paths = algo.ReplayBuffer(2, 5, 1, 1, "cpu"), [tmp_path / "s0.npy", tmp_path / "s1.npy"]
    for i in range(added):
        add_row(buffer, i)
    for k, path in enumerate(paths):
        algo.save_rows(path, buffer, k)
    restored = algo.ReplayBuffer(2, capacity, 1, 1, "cpu")
    for k, path in enumerate(paths):
        algo.load_rows(path, restored, k, added)
    kept = list(range(added))[-5:]  # what the ring held
    assert restored.added == added and restored.size == len(kept)
    if capacity == 5:
        assert torch.equal(restored.data, buffer.data)
    for k in (0, 1):
        assert restored.data[k, [t % capacity for t in kept], 0].tolist() == [t + 100 * k for t in kept]
    add_row(restored, added)
    assert sorted(restored.data[0, :restored.size, 0].tolist()) == sorted(kept + [added])[-capacity:]


def test_resume_under_a_buffer_size_that_would_reorder_the_ring_is_refused(td3, tmp_path):
    """A run whose ring (600 rows) has wrapped, resumed with --buffer-size 300: refused in one line that names the
    checkpoint's own --buffer-size, its folder untouched; with that size it resumes to its end."""
    run(td3, tmp_path, "r", "--total-timesteps", 1400, "--stop-after-step", 1000, "--buffer-size", 600)
    path, before = tmp_path / "r" / "model.pt", folder_bytes(tmp_path / "r")
    message = error_of(td3, [*map(str, FAST), "--total-timesteps", "1400", "--resume", str(path),
                             "--buffer-size", "300"])
    assert message == (f"td3.py: error: checkpoint {path} holds a replay buffer of 600 rows that this run's 300 "
                       "would reorder: resume with its --buffer-size, 600")
    assert folder_bytes(tmp_path / "r") == before
    train(td3, "--total-timesteps", 1400, "--resume", path, "--buffer-size", 600)
    assert int(rows(tmp_path / "r" / "metrics.csv")[-1]["step"]) == 1400


def test_a_resume_at_its_total_step_says_the_run_is_complete_and_changes_nothing(td3, tmp_path, capsys):
    """--resume with --total-timesteps equal to the checkpoint's step: one line saying the run is complete, exit
    status 0, not a byte of its folder changed (before: it printed "eval return nan" and rewrote the folder)."""
    run(td3, tmp_path, "r", "--total-timesteps", 600)
    path, before = tmp_path / "r" / "model.pt", folder_bytes(tmp_path / "r")
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit:
        train(td3, "--total-timesteps", 600, "--resume", path)
    assert exit.value.code == 0
    assert capsys.readouterr().out == (f"{path}: the run is complete at step 600, its --total-timesteps; nothing to "
                                       "do (a larger --total-timesteps extends it)\n")
    assert folder_bytes(tmp_path / "r") == before


def lock_message(module, folder, holder):
    return f"{module.ALGO}.py: error: {folder} is in use by process {holder}: one process at a time writes a run folder"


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
    ddpg.hold([tmp_path])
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
