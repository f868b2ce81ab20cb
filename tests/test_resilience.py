"""Runs survive interruption, resume exactly, and refuse bad input cleanly (on Pendulum-v1)."""
import csv
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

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


def test_stop_and_resume_equals_an_uninterrupted_run(algo, tmp_path):
    """Stopped at an episode boundary with the buffer saved, then resumed: the same metrics.csv."""
    run(algo, tmp_path, "whole", "--total-timesteps", 1400)
    run(algo, tmp_path, "split", "--total-timesteps", 1400, "--stop-after-step", 1000, "--save-buffer")
    first = torch.load(tmp_path / "split" / "model.pt", weights_only=False)
    assert first["step"] == 1000 and first["episode_boundary"] and len(first["buffer"]["data"]) == 1000
    assert len(rows(tmp_path / "split" / "metrics.csv")) == 5  # rows at 200, 400, ..., 1000
    train(algo, "--total-timesteps", 1400, "--resume", str(tmp_path / "split" / "model.pt"), "--save-buffer")
    assert rows(tmp_path / "split" / "metrics.csv") == rows(tmp_path / "whole" / "metrics.csv")
    whole = torch.load(tmp_path / "whole" / "model.pt", weights_only=False)
    split = torch.load(tmp_path / "split" / "model.pt", weights_only=False)
    for key in ("actor", "critic", "actor_target", "critic_target", "step", "updates"):
        assert same_state(whole[key], split[key]), key


def test_resume_restores_exactly_what_was_saved(ddpgpp, tmp_path):
    """Resuming and saving at once writes back the same networks, optimizers, step, RNGs and buffer."""
    run(ddpgpp, tmp_path, "r", "--total-timesteps", 1400, "--stop-after-step", 700, "--save-buffer", "--propensity")
    path = tmp_path / "r" / "model.pt"
    saved = torch.load(path, weights_only=False)
    train(ddpgpp, "--total-timesteps", 700, "--resume", str(path), "--save-buffer", "--propensity")
    again = torch.load(path, weights_only=False)
    assert saved["step"] == again["step"] == 700 and saved["updates"] == again["updates"] == 400
    for key in ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt", "rng", "buffer"):
        assert same_state(saved[key], again[key]), key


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


def test_resume_without_buffer_says_learning_restarts(ddpg, tmp_path, capsys):
    run(ddpg, tmp_path, "r", "--total-timesteps", 1000, "--stop-after-step", 600)
    train(ddpg, "--total-timesteps", 800, "--resume", str(tmp_path / "r" / "model.pt"))
    assert "empty buffer" in capsys.readouterr().out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_leaves_a_checkpoint_and_a_valid_csv(ddpgpp, tmp_path, sig):
    """SIGINT/SIGTERM mid-training: the run finishes its step, flushes, checkpoints and exits non-zero."""
    cmd = [sys.executable, str(KIT_DIR / "ddpgpp.py"), *FAST, "--total-timesteps", "100000",
           "--output-dir", str(tmp_path), "--run-name", "r"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    metrics = tmp_path / "r" / "metrics.csv"
    deadline = time.time() + 60
    while time.time() < deadline and (not metrics.exists() or len(metrics.read_text().splitlines()) < 4):
        time.sleep(0.1)  # until a few rows past learning-starts exist
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode != 0 and f"stopped by {sig.name}" in out
    lines = assert_valid_csv(metrics, ddpgpp.COLUMNS)
    ckpt = torch.load(tmp_path / "r" / "model.pt", weights_only=False)
    assert ckpt["step"] >= int(lines[-1].split(",")[0]) > 300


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


def test_rolling_checkpoint_is_atomic(td3, tmp_path, monkeypatch):
    """A kill while a checkpoint is written leaves the previous one whole and loadable."""
    real_save, calls = torch.save, []

    def save_then_die(obj, path, *args, **kwargs):
        calls.append(path)
        if len(calls) == 2:
            with open(path, "wb") as f:
                f.write(b"half a checkpoint")
            raise KeyboardInterrupt  # killed mid-write
        real_save(obj, path, *args, **kwargs)

    monkeypatch.setattr(torch, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        run(td3, tmp_path, "r", "--total-timesteps", 1000, "--checkpoint-every", 400)
    monkeypatch.undo()
    assert torch.load(tmp_path / "r" / "model.pt", weights_only=False)["step"] == 400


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
    assert "non-finite actor output at step" in str(error.value.code)
    assert [int(r["step"]) for r in rows(tmp_path / "r" / "metrics.csv")] == [200, 400, 600]
    assert torch.load(tmp_path / "r" / "model.pt", weights_only=False)["step"] == 400


def test_refuses_to_overwrite_another_run(algo, tmp_path):
    run(algo, tmp_path, "r", "--total-timesteps", 400)
    with pytest.raises(SystemExit) as error:
        run(algo, tmp_path, "r", "--total-timesteps", 400)
    assert "already holds a run" in str(error.value.code)


@pytest.mark.parametrize("change", [("--env", "MountainCarContinuous-v0"), ("--hidden-size", "16")])
def test_resume_refuses_a_mismatched_checkpoint(td3, tmp_path, change):
    run(td3, tmp_path, "r", "--total-timesteps", 400)
    argv = [str(a) for a in FAST + ["--total-timesteps", 800, "--resume", tmp_path / "r" / "model.pt"]]
    argv[argv.index(change[0]) + 1] = change[1]
    with pytest.raises(SystemExit) as error:
        td3.main(argv)
    assert "checkpoint" in str(error.value.code) and change[1] in str(error.value.code)


def test_resume_refuses_a_checkpoint_of_another_file(ddpg, td3, tmp_path):
    run(ddpg, tmp_path, "r", "--total-timesteps", 400)
    with pytest.raises(SystemExit) as error:
        train(td3, "--total-timesteps", "800", "--resume", str(tmp_path / "r" / "model.pt"))
    assert "algo 'ddpg'" in str(error.value.code) and "'td3'" in str(error.value.code)


@pytest.mark.parametrize("capacity", [3, 5, 10])
def test_buffer_state_survives_a_change_of_capacity(algo, capacity):
    """A saved, wrapped buffer restores as it was, or under another capacity as its newest rows in order."""
    buffer = algo.ReplayBuffer(5, 1, 1, "cpu")
    for i in range(7):  # rows 2..6 remain, the write position at 2
        buffer.add(np.array([i]), np.array([0.0]), float(i), False, np.array([i + 1]))
    restored = algo.ReplayBuffer(capacity, 1, 1, "cpu")
    restored.load_state_dict(buffer.state_dict())
    kept = [2.0, 3.0, 4.0, 5.0, 6.0][-capacity:]
    if capacity == 5:
        assert torch.equal(restored.data, buffer.data) and restored.ptr == buffer.ptr
    else:
        assert restored.data[:restored.size, 0].tolist() == kept and restored.ptr == len(kept) % capacity
    restored.add(np.array([7]), np.array([0.0]), 7.0, False, np.array([8]))  # replaces the oldest row, if full
    values = sorted(restored.data[:restored.size, 0].tolist())
    assert values == sorted(kept + [7.0])[-capacity:]


def test_soft_update_records_no_autograd_history(algo):
    """Polyak steps on the targets must not build a graph (it grew by about 7 KB a step, without end)."""
    online, target = algo.Critic(3, 1, 8, 2), algo.Critic(3, 1, 8, 2)
    target.requires_grad_(False)
    for _ in range(3):
        algo.soft_update(target, online, 0.5)
    assert all(p.grad_fn is None and not p.requires_grad for p in target.parameters())
