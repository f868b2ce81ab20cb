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


def chunk_rows(folder):
    """The buffer chunk files of a run folder: {name: rows}."""
    return {p.name: len(np.load(p)) for p in sorted((folder / "buffer").glob("*.npy"))}


def test_stop_and_resume_equals_an_uninterrupted_run(algo, tmp_path):
    """Stopped at an episode boundary and resumed with no extra flag: the same metrics.csv and final
    networks as an uninterrupted run. The buffer went to disk in three increments (rolling checkpoints at
    400 and 800, the stop at 1000), each one only the rows added since the previous."""
    run(algo, tmp_path, "whole", "--total-timesteps", 1400)
    run(algo, tmp_path, "split", "--total-timesteps", 1400, "--stop-after-step", 1000, "--checkpoint-every", 400)
    first = torch.load(tmp_path / "split" / "model.pt", weights_only=False)
    assert first["step"] == 1000 and first["episode_boundary"] and first["buffer"]["added"] == 1000
    assert chunk_rows(tmp_path / "split") == {"000000000000-000000000400-of-1000000.npy": 400,
                                              "000000000400-000000000800-of-1000000.npy": 400,
                                              "000000000800-000000001000-of-1000000.npy": 200}
    assert [name for *_, name in first["buffer"]["chunks"]] == list(chunk_rows(tmp_path / "split"))
    assert len(rows(tmp_path / "split" / "metrics.csv")) == 5  # rows at 200, 400, ..., 1000
    train(algo, "--total-timesteps", 1400, "--resume", str(tmp_path / "split" / "model.pt"), "--checkpoint-every", 400)
    assert rows(tmp_path / "split" / "metrics.csv") == rows(tmp_path / "whole" / "metrics.csv")
    whole = torch.load(tmp_path / "whole" / "model.pt", weights_only=False)
    split = torch.load(tmp_path / "split" / "model.pt", weights_only=False)
    for key in ("actor", "critic", "actor_target", "critic_target", "step", "updates"):
        assert same_state(whole[key], split[key]), key


def test_resume_restores_exactly_what_was_saved(ddpgpp, tmp_path):
    """Resuming and saving at once writes back the same networks, optimizers, step, RNGs and buffer."""
    run(ddpgpp, tmp_path, "r", "--total-timesteps", 1400, "--stop-after-step", 700, "--propensity")
    path = tmp_path / "r" / "model.pt"
    saved, chunks = torch.load(path, weights_only=False), chunk_rows(tmp_path / "r")
    loaded = []
    with pytest.MonkeyPatch.context() as mp:  # keep the buffer the resumed run loaded
        real = ddpgpp.load_buffer
        mp.setattr(ddpgpp, "load_buffer", lambda folders, buffer, saved: (loaded.append(buffer), real(folders, buffer, saved))[1])
        train(ddpgpp, "--total-timesteps", 700, "--resume", str(path), "--propensity")
    again = torch.load(path, weights_only=False)
    assert saved["step"] == again["step"] == 700 and saved["updates"] == again["updates"] == 400
    for key in ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt", "rng", "buffer"):
        assert same_state(saved[key], again[key]), key
    assert chunk_rows(tmp_path / "r") == chunks == {"000000000000-000000000700-of-1000000.npy": 700}  # nothing new to write
    buffer = loaded[0]
    assert buffer.added == buffer.size == 700
    assert torch.equal(buffer.data[0, :700], torch.from_numpy(np.load(tmp_path / "r" / "buffer" / next(iter(chunks)))))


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
    monkeypatch.setattr(ddpg, "act", lambda *a, **k: (uniform.append(k.get("noise", a[2] if len(a) > 2 else 0)), real_act(*a, **k))[1])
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


@pytest.mark.parametrize("where", ["chunk-half-written", "chunk-written", "model-half-written", "model-written",
                                   "after-the-rename"])
def test_a_kill_during_a_checkpoint_leaves_a_checkpoint_that_resumes_exactly(td3, tmp_path, monkeypatch, where):
    """Killed at each point of the rolling checkpoint at step 800 (a half-written chunk, the chunk written but
    not named, a half-written model.pt, model.pt written but not renamed, renamed but the old chunks not yet
    cleaned up): the checkpoint on disk loads, and resuming from it gives the uninterrupted run's metrics."""
    run(td3, tmp_path, "whole", "--total-timesteps", 1200, "--checkpoint-every", 400)
    real_replace, real_save, real_np_save, calls = os.replace, torch.save, np.save, {"replace": 0}

    def die_half_way(f):  # once the first checkpoint (step 400) has renamed its chunk and its model.pt
        if calls["replace"] >= 2:
            f.write(b"half")
            raise KeyboardInterrupt

    def np_save(f, rows):
        die_half_way(f)
        real_np_save(f, rows)

    def torch_save(obj, f, *a, **k):
        die_half_way(f)
        real_save(obj, f, *a, **k)

    def replace(src, dst):
        calls["replace"] += 1
        number = {"chunk-written": 3, "model-written": 4}.get(where)
        if calls["replace"] == number:
            raise KeyboardInterrupt
        real_replace(src, dst)
        if where == "after-the-rename" and calls["replace"] == 4:
            raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", replace)
    if where == "chunk-half-written":
        monkeypatch.setattr(np, "save", np_save)
    if where == "model-half-written":
        monkeypatch.setattr(torch, "save", torch_save)
    with pytest.raises(KeyboardInterrupt):
        run(td3, tmp_path, "r", "--total-timesteps", 1200, "--checkpoint-every", 400)
    monkeypatch.undo()
    ckpt = torch.load(tmp_path / "r" / "model.pt", weights_only=False)
    assert ckpt["step"] == (800 if where == "after-the-rename" else 400)
    train(td3, "--total-timesteps", 1200, "--resume", str(tmp_path / "r" / "model.pt"), "--checkpoint-every", 400)
    assert rows(tmp_path / "r" / "metrics.csv") == rows(tmp_path / "whole" / "metrics.csv")
    assert set(chunk_rows(tmp_path / "r")) == {name for *_, name in torch.load(tmp_path / "r" / "model.pt", weights_only=False)["buffer"]["chunks"]}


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


def add_row(buffer, i):
    """Transition i of both seeds (seed k's observation i + 100 k)."""
    buffer.add(np.array([[i], [i + 100]]), np.zeros((2, 1)), np.array([i, i]), np.zeros(2), np.array([[i + 1], [i + 101]]))


@pytest.mark.parametrize("capacity", [3, 5, 10])
def test_buffer_chunks_restore_under_any_capacity(algo, capacity, tmp_path):
    """A wrapped buffer written in two chunks restores as it was, or under another capacity as its newest
    rows, each transition t in row t % capacity, for each seed; the next transition replaces the oldest."""
    buffer, folders, chunks = algo.ReplayBuffer(2, 5, 1, 1, "cpu"), [tmp_path / "s0", tmp_path / "s1"], [[], []]
    for folder in folders:  # each seed's run folder
        folder.mkdir()
    for i in range(7):  # transitions 2..6 remain in the ring
        add_row(buffer, i)
        if i in (3, 6):
            chunks = [algo.save_chunk(folders[k], buffer, k, chunks[k], 0 if i == 3 else 4) for k in (0, 1)]
    assert [c[:2] for c in chunks[0]] == [[0, 4], [4, 7]]
    restored = algo.ReplayBuffer(2, capacity, 1, 1, "cpu")
    kept_layout = algo.load_buffer(folders, restored, [{"chunks": c, "added": 7, "capacity": 5} for c in chunks])
    kept = list(range(7))[-min(capacity, 5):]  # what the ring held, or its newest that fit
    assert kept_layout == (capacity == 5) and restored.size == len(kept)
    if capacity == 5:
        assert torch.equal(restored.data, buffer.data) and restored.added == 7
    for k in (0, 1):
        rows = restored.data[k, [t % capacity for t in kept] if capacity == 5 else range(len(kept)), 0].tolist()
        assert rows == [t + 100 * k for t in kept]
    add_row(restored, 7)
    assert sorted(restored.data[0, :restored.size, 0].tolist()) == sorted(kept + [7])[-capacity:]


def test_soft_update_records_no_autograd_history(algo):
    """Polyak steps on the targets must not build a graph (it grew by about 7 KB a step, without end)."""
    online, target = (algo.Critic(3, 1, 8, 2, [torch.Generator().manual_seed(s)]) for s in (0, 1))
    target.requires_grad_(False)
    for _ in range(3):
        algo.soft_update(target, online, 0.5)
    assert all(p.grad_fn is None and not p.requires_grad for p in target.parameters())


def test_resume_under_another_buffer_size_keeps_the_newest_rows(td3, tmp_path, monkeypatch):
    """A run whose ring (600 rows) has wrapped, resumed with --buffer-size 300: the buffer holds the newest
    300 of the saved rows, oldest first; its next checkpoint writes them anew under the new capacity's
    chunk names and only then deletes the old chunks."""
    run(td3, tmp_path, "r", "--total-timesteps", 1400, "--stop-after-step", 1000, "--buffer-size", 600)
    old = {name: np.load(tmp_path / "r" / "buffer" / name) for name in chunk_rows(tmp_path / "r")}
    assert set(old) == {"000000000400-000000001000-of-600.npy"}
    newest = next(iter(old.values()))[-300:]
    loaded, real = [], td3.load_buffer

    def load_and_keep(folders, buffer, saved):  # the buffer as the resume loaded it, before training adds rows
        result = real(folders, buffer, saved)
        loaded.append(buffer.data[0].clone())
        return result
    monkeypatch.setattr(td3, "load_buffer", load_and_keep)
    train(td3, "--total-timesteps", 1400, "--resume", str(tmp_path / "r" / "model.pt"), "--buffer-size", 300,
          "--stop-after-step", 1200)
    assert torch.equal(loaded[0], torch.from_numpy(newest))
    ckpt = torch.load(tmp_path / "r" / "model.pt", weights_only=False)
    assert ckpt["buffer"]["added"] == 500 and [c[:2] for c in ckpt["buffer"]["chunks"]] == [[200, 500]]
    assert chunk_rows(tmp_path / "r") == {"000000000200-000000000500-of-300.npy": 300}
    train(td3, "--total-timesteps", 1400, "--resume", str(tmp_path / "r" / "model.pt"), "--buffer-size", 300)
    assert int(rows(tmp_path / "r" / "metrics.csv")[-1]["step"]) == 1400
