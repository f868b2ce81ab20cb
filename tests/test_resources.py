"""Sizing a run before it starts (memory, GPU memory, disk), holding its buffer, and writes that fail: each
case ends in one line, at its start or at the failure, with nothing lost (on Pendulum-v1: 3 obs, 1 action)."""
import collections
import errno
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from algo_helpers import error_of, generators, run_child
from conftest import KIT_DIR
from test_resilience import FAST, buffer_rows, rows, run, train

OBS, ACT, ROW = 3, 1, 4 * (2 * 3 + 1 + 2)  # Pendulum's sizes, and the bytes of a buffer row (x, u, r, d, x')
PARAMS = {1: 1217 + 1249, 2: 1217 + 2 * 1249}  # hidden 32: actor 3-32-32-1, each critic 4-32-32-1 (weights + biases)
CRITICS = {"ddpg": 1, "td3": 2, "ddpgpp": 2}
GB = 10**9


def agent_of(module, argv):
    args = module.parse_args([*FAST, *map(str, argv)])
    return args, module.make_agent(args, OBS, ACT, np.array([-2.0]), np.array([2.0]), generators(args.num_seeds))


@pytest.mark.parametrize("argv, rows_kept, saved", [
    (["--total-timesteps", 5000], 5000, True),  # the ring holds every step: capped at the budget, never wraps
    (["--total-timesteps", 5000, "--buffer-size", 2000, "--checkpoint-every", 1000], 2000, True),  # wraps
    (["--total-timesteps", 5000, "--no-save-buffer"], 5000, False)])
def test_needs_counts_the_capped_buffer_the_networks_and_the_checkpoints(algo, argv, rows_kept, saved):
    """Memory: 3 seeds' rows x 36 bytes and 3 x the parameters (gradients, two Adam moments); disk: 8 x the
    parameters (model.pt's networks, targets and moments, twice) and the buffer's rows twice (the last checkpoint's
    file and the next's), by hand."""
    args, agent = agent_of(algo, [*argv, "--num-seeds", 3])
    params = 4 * 3 * PARAMS[CRITICS[algo.ALGO]]
    memory, disk = algo.needs(args, agent, OBS, ACT)
    assert memory == 3 * rows_kept * ROW + 3 * params
    assert disk == 8 * params + saved * 2 * 3 * rows_kept * ROW


def fake_machine(root, available_kb=8_000_000):
    """A /proc and a cgroup (v2) tree whose tightest memory limit is 1.5 GB, on the process's parent cgroup: limit
    3 GB, usage 2 GB of which 0.5 GB inactive file cache (the process's own cgroup has no limit)."""
    proc, cgroup = root / "proc", root / "cgroup"
    (proc / "self").mkdir(parents=True)
    (proc / "meminfo").write_text(f"MemTotal: 99999999 kB\nMemAvailable:   {available_kb} kB\nCached: 5 kB\n")
    own = (cgroup / "kit" / "run").resolve()
    own.mkdir(parents=True)
    (proc / "self" / "cgroup").write_text("0::/kit/run\n")
    (cgroup / "cgroup.controllers").write_text("cpu memory\n")
    files = {own: ("max", 10**9, "anon 5\ninactive_file 0\n"),
             own.parent: (3 * GB, 2 * GB, "active_file 9\ninactive_file 500000000\n")}
    for folder, (limit, usage, stat) in files.items():
        (folder / "memory.max").write_text(f"{limit}\n")
        (folder / "memory.current").write_text(f"{usage}\n")
        (folder / "memory.stat").write_text(stat)
    return proc, cgroup


def test_the_free_memory_is_the_lowest_of_the_host_and_every_cgroup_limit_above_the_process(td3, tmp_path,
                                                                                             monkeypatch):
    """The host's MemAvailable and the tightest of the cgroup limits above the process; a run over 0.9 of it is
    refused in one line, nothing made, and --no-check-resources lets it start."""
    proc, cgroup = fake_machine(tmp_path)
    monkeypatch.setattr(td3, "PROC", proc)
    monkeypatch.setattr(td3, "CGROUP", cgroup)
    monkeypatch.delenv("SLURM_MEM_PER_NODE", raising=False)
    monkeypatch.delenv("SLURM_MEM_PER_CPU", raising=False)
    assert td3.free_memory(torch.device("cpu")) == {"host": 8_192_000_000, "cgroup": 1_500_000_000}
    monkeypatch.setenv("SLURM_MEM_PER_CPU", "1000")
    monkeypatch.setenv("SLURM_CPUS_ON_NODE", "3")
    assert td3.free_memory(torch.device("cpu"))["SLURM"] == 3000 * 2**20
    monkeypatch.setenv("SLURM_MEM_PER_NODE", "700")
    assert td3.free_memory(torch.device("cpu"))["SLURM"] == 700 * 2**20
    monkeypatch.delenv("SLURM_MEM_PER_NODE")
    monkeypatch.delenv("SLURM_MEM_PER_CPU")
    # A 1.44 GB buffer (40M rows of 36 bytes): over 0.9 of the cgroup's 1.5 GB, refused in one line, nothing made
    argv = [*FAST, "--total-timesteps", "40000000", "--buffer-size", "40000000", "--output-dir", str(tmp_path / "runs"),
            "--run-name", "r", "--stop-after-step", "350"]  # (a check that lets it through: 350 steps, not 40M)
    message = error_of(td3, argv)
    assert "\n" not in message and "the run needs 1.44 GB of memory at its peak" in message, message
    assert "cgroup 1.50 GB" in message and "host 8.19 GB" in message and "--num-seeds" in message, message
    assert not (tmp_path / "runs").exists()
    td3.main([*argv, "--no-check-resources"])
    assert int(rows(tmp_path / "runs" / "r" / "metrics.csv")[-1]["step"]) == 350


def test_without_a_readable_limit_the_run_says_so_and_goes_on(ddpg, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(ddpg, "PROC", tmp_path / "no-proc")
    monkeypatch.setattr(ddpg, "CGROUP", tmp_path / "no-cgroup")
    run(ddpg, tmp_path, "r", "--total-timesteps", 400)
    assert "cannot read the free memory of this machine" in capsys.readouterr().out
    assert int(rows(tmp_path / "r" / "metrics.csv")[-1]["step"]) == 400


def test_a_run_over_slurms_allocation_is_refused(ddpgpp, tmp_path, monkeypatch):
    monkeypatch.setenv("SLURM_MEM_PER_NODE", "1024")  # 1 GiB; the run's buffer alone is 1.8 GB
    argv = ["--total-timesteps", 50_000_000, "--buffer-size", 50_000_000, "--output-dir", tmp_path, "--run-name", "r"]
    message = error_of(ddpgpp, [str(a) for a in FAST + argv])
    assert "the run needs 1.80 GB of memory" in message and "SLURM 1.07 GB" in message, message
    assert not (tmp_path / "r").exists()


def test_the_gpu_memory_is_checked_on_cuda(td3, tmp_path, monkeypatch):
    """Without a GPU: torch.cuda.mem_get_info faked to 100 MB free; a run of 144 MB of buffer rows on --device cuda
    is refused before any allocation, naming the GPU's memory."""
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device=None: (100 * 10**6, 80 * GB))
    assert td3.free_memory(torch.device("cuda")) == {"GPU": 100 * 10**6}
    args, agent = agent_of(td3, ["--total-timesteps", 4_000_000, "--buffer-size", 4_000_000, "--output-dir", tmp_path])
    with pytest.raises(SystemExit) as refused:
        td3.check_fits(args, torch.device("cuda"), agent, [tmp_path / "r"], OBS, ACT)
    assert "0.14 GB of GPU memory" in refused.value.code and "GPU 0.10 GB" in refused.value.code, refused.value.code


def test_a_run_whose_checkpoints_do_not_fit_on_the_disk_is_refused(ddpg, tmp_path, monkeypatch):
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(ddpg.shutil, "disk_usage", lambda path: usage(10**9, 10**9 - 10**6, 10**6))
    message = error_of(ddpg, [*FAST, "--total-timesteps", "100000", "--stop-after-step", "300", "--output-dir",
                              str(tmp_path), "--run-name", "r"])
    assert "checkpoints need" in message and "0.00 GB free under" in message and "--no-save-buffer" in message, message
    assert not (tmp_path / "r").exists()
    train(ddpg, "--total-timesteps", 400, "--output-dir", tmp_path, "--run-name", "r", "--no-save-buffer")  # fits


def uncapped(module, monkeypatch):
    """Make the buffer as before its cap: --buffer-size rows whatever --total-timesteps."""
    real = module.ReplayBuffer
    monkeypatch.setattr(module, "ReplayBuffer", lambda seeds, capacity, *a, **k: real(seeds, 10**6, *a, **k))


def test_the_capped_buffer_gives_the_metrics_of_the_uncapped_one(td3, tmp_path, monkeypatch):
    run(td3, tmp_path, "capped", "--total-timesteps", 1000)
    assert load_ckpt_buffer(tmp_path / "capped")["capacity"] == 1000
    uncapped(td3, monkeypatch)
    run(td3, tmp_path, "uncapped", "--total-timesteps", 1000)
    assert load_ckpt_buffer(tmp_path / "uncapped")["capacity"] == 10**6
    assert rows(tmp_path / "capped" / "metrics.csv") == rows(tmp_path / "uncapped" / "metrics.csv")
    assert '"buffer_size": 1000000' in (tmp_path / "capped" / "config.json").read_text()  # as given


def load_ckpt_buffer(folder):
    return torch.load(folder / "model.pt", weights_only=False)["buffer"]


def test_an_extended_run_keeps_its_rows_and_continues_exactly(ddpgpp, tmp_path):
    """1200 steps (a ring of 1200 rows), then extended to 1600 (1600 rows): the rows keep their numbering, and the
    metrics are those of one 1600-step run."""
    run(ddpgpp, tmp_path, "whole", "--total-timesteps", 1600, "--checkpoint-every", 400)
    run(ddpgpp, tmp_path, "r", "--total-timesteps", 1200, "--checkpoint-every", 400)
    assert buffer_rows(tmp_path / "r") == {"buffer-1200.npy": 1200}
    train(ddpgpp, "--total-timesteps", 1600, "--resume", tmp_path / "r" / "model.pt", "--checkpoint-every", 400)
    assert buffer_rows(tmp_path / "r") == {"buffer-1600.npy": 1600}
    assert load_ckpt_buffer(tmp_path / "r") == {"file": "buffer-1600.npy", "added": 1600, "capacity": 1600}
    assert rows(tmp_path / "r" / "metrics.csv") == rows(tmp_path / "whole" / "metrics.csv")


def test_a_checkpoint_written_before_the_cap_resumes_exactly(ddpg, tmp_path, monkeypatch):
    run(ddpg, tmp_path, "whole", "--total-timesteps", 1400)
    with monkeypatch.context() as m:
        uncapped(ddpg, m)
        run(ddpg, tmp_path, "r", "--total-timesteps", 1400, "--stop-after-step", 1000)
    assert buffer_rows(tmp_path / "r") == {"buffer-1000.npy": 1000}
    assert load_ckpt_buffer(tmp_path / "r")["capacity"] == 10**6
    train(ddpg, "--total-timesteps", 1400, "--resume", tmp_path / "r" / "model.pt")
    assert rows(tmp_path / "r" / "metrics.csv") == rows(tmp_path / "whole" / "metrics.csv")


def test_eval_only_holds_no_buffer_and_seeds_its_episodes_from_the_checkpoint(td3, tmp_path, monkeypatch):
    train(td3, "--total-timesteps", 600, "--output-dir", tmp_path, "--run-name", "r", "--seed", 5)
    logged = float(rows(tmp_path / "r" / "metrics.csv")[-1]["eval_return"])
    monkeypatch.setattr(td3, "ReplayBuffer", None)  # --eval-only must not make one
    evaluate = ["--eval-only", "--checkpoint", str(tmp_path / "r" / "model.pt")]
    assert train(td3, *evaluate)["eval_return"] == pytest.approx(logged, abs=5e-3)  # (the csv's 6 digits)
    other = train(td3, *evaluate, "--seed", 4)["eval_return"]  # seed 5's actor on seed 4's episodes
    assert other != pytest.approx(logged, abs=5e-3)


def full_disk(module, monkeypatch, window):
    """Every file the module opens for writing fails with ENOSPC while window() is true (its reads go on)."""
    def failing_open(path, mode="r", *args, **kwargs):
        if window() and ("w" in mode or "a" in mode):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return open(path, mode, *args, **kwargs)
    monkeypatch.setattr(module, "open", failing_open, raising=False)  # found before the builtin


def unnamed_files(folder):
    """The files of a run folder that its model.pt does not name: buffer files, and .tmp or .new files."""
    named = torch.load(folder / "model.pt", weights_only=False)["buffer"]["file"]
    return sorted(p.name for p in folder.rglob("*") if p.is_file() and (p.suffix in (".tmp", ".new")
                                                                         or p.name.startswith("buffer-")
                                                                         and p.name != named))


def fail_checkpoint_of(module, monkeypatch, step, seed=None):
    """model.pt of `step` (of seed `seed`, else of every seed) cannot be written: ENOSPC, after its buffer file was
    (torch.save fails as a full disk makes it fail)."""
    real = torch.save

    def save(state, f):
        if state["step"] == step and seed in (None, state["seed"]):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(state, f)
    monkeypatch.setattr(module.torch, "save", save)


def stopped_at(module, tmp_path, total):
    """The one line that a run under tmp_path/r, checkpoints every 400 steps, ends with."""
    return error_of(module, [*FAST, "--total-timesteps", str(total), "--checkpoint-every", "400", "--output-dir",
                             str(tmp_path), "--run-name", "r"])


@pytest.mark.parametrize("total", [1200, 800])  # step 800's checkpoint: a rolling one, the final one
def test_a_failed_checkpoint_stops_the_run_at_once_leaving_no_file_that_no_checkpoint_names(ddpgpp, total, tmp_path,
                                                                                            monkeypatch):
    """The checkpoint of step 800 fails after its buffer file was written (a full disk): the run stops there with
    one line naming the last whole checkpoint (step 400) and how to resume; the buffer file is removed (else each
    failed checkpoint would leave one that no checkpoint names); the resume ends as the uninterrupted run."""
    run(ddpgpp, tmp_path, "whole", "--total-timesteps", total, "--checkpoint-every", 400)
    fail_checkpoint_of(ddpgpp, monkeypatch, 800)
    path = tmp_path / "r" / "model.pt"
    assert stopped_at(ddpgpp, tmp_path, total) == (
        f"ddpgpp.py: error: cannot write {path}.new (No space left on device) at step 800: the run stops; its "
        f"checkpoints of step 400 are whole: continue with --resume {path}")
    assert torch.load(path, weights_only=False)["step"] == 400 and unnamed_files(tmp_path / "r") == []
    monkeypatch.undo()
    train(ddpgpp, "--total-timesteps", total, "--resume", path, "--checkpoint-every", 400)
    assert rows(tmp_path / "r" / "metrics.csv") == rows(tmp_path / "whole" / "metrics.csv")


def test_a_log_row_that_cannot_be_written_stops_the_run_at_once(td3, tmp_path, monkeypatch):
    """The disk is full from the first evaluation (step 400) on: metrics.csv's row of 400 cannot be written, and the
    run stops there in one line (it has no checkpoint yet), its rows of 200 whole."""
    real_evaluate, calls = td3.evaluate, {"n": 0}

    def evaluate(*a, **k):
        calls["n"] += 1
        return real_evaluate(*a, **k)
    monkeypatch.setattr(td3, "evaluate", evaluate)
    full_disk(td3, monkeypatch, lambda: calls["n"] >= 1)
    assert stopped_at(td3, tmp_path, 1200) == (f"td3.py: error: cannot write {tmp_path / 'r' / 'metrics.csv'} (No "
                                               "space left on device) at step 400: the run stops; it has no "
                                               "checkpoint yet")
    assert [int(r["step"]) for r in rows(tmp_path / "r" / "metrics.csv")] == [200]
    assert not (tmp_path / "r" / "model.pt").exists()


@pytest.mark.skipif(os.geteuid() != 0 or sys.platform != "linux", reason="mounting a tmpfs needs root on Linux")
def test_a_real_full_disk_is_said_in_one_line_and_nothing_is_lost(ddpg, tmp_path, monkeypatch):
    """On a 4 MB tmpfs: a file fills it at the evaluation of step 800, after the checkpoint of 400: the run stops in
    one line, its checkpoint of 400 whole and no file left that it does not name; once freed, the resume ends as
    the uninterrupted run."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if run_child(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(disk)], 30).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        run(ddpg, tmp_path, "whole", "--total-timesteps", 1200, "--checkpoint-every", 400)
        real_evaluate, calls = ddpg.evaluate, {"n": 0}

        def evaluate(*a, **k):
            calls["n"] += 1
            if calls["n"] == 2:  # step 800
                with open(disk / "filler", "wb", buffering=0) as f:  # fill the disk to its last page
                    while True:
                        try:
                            f.write(b"\0" * 4096)
                        except OSError:
                            break
            return real_evaluate(*a, **k)
        monkeypatch.setattr(ddpg, "evaluate", evaluate)
        message = error_of(ddpg, [*FAST, "--total-timesteps", "1200", "--checkpoint-every", "400", "--output-dir",
                                  str(disk), "--run-name", "r", "--no-check-resources"])
        assert "No space left on device) at step 800: the run stops; its checkpoints of step 400 are whole" in message
        assert "\n" not in message and unnamed_files(disk / "r") == []
        assert torch.load(disk / "r" / "model.pt", weights_only=False)["step"] == 400
        (disk / "filler").unlink()
        monkeypatch.undo()
        train(ddpg, "--total-timesteps", 1200, "--resume", disk / "r" / "model.pt", "--checkpoint-every", 400,
              "--no-check-resources")
        assert rows(disk / "r" / "metrics.csv") == rows(tmp_path / "whole" / "metrics.csv")
        assert torch.load(disk / "r" / "model.pt", weights_only=False)["step"] == 1200
    finally:
        run_child(["umount", str(disk)], 30)


@pytest.mark.skipif(sys.platform != "linux", reason="reads the resident size in /proc")
def test_a_held_buffer_has_its_pages_written_at_once(ddpg):
    def resident():
        return int(Path("/proc/self/status").read_text().split("VmRSS:")[1].split()[0]) * 1024
    before = resident()
    lazy = ddpg.ReplayBuffer(1, 5_000_000, OBS, ACT, "cpu")  # 180 MB, pages touched only as it fills
    assert resident() - before < 20 * 10**6
    held = ddpg.ReplayBuffer(1, 5_000_000, OBS, ACT, "cpu", hold=True)
    assert resident() - before > 170 * 10**6
    del lazy, held


def test_a_groups_checkpoint_is_all_or_nothing(ddpgpp, tmp_path, monkeypatch):
    """Two seeds; seed 2's model.pt of step 800 cannot be written: the run exits 1 naming the group's checkpoints of
    step 400 and the --resume path of both; seed 1's checkpoint of 800 is not renamed into place either, so both
    seeds stay at one step and resume as a group, with no file left that their checkpoints do not name."""
    fail_checkpoint_of(ddpgpp, monkeypatch, 800, seed=2)
    message = error_of(ddpgpp, [*FAST, "--total-timesteps", "800", "--checkpoint-every", "400", "--num-seeds", "2",
                                "--output-dir", str(tmp_path), "--run-name", "r__s{seed}"])
    assert message == (f"ddpgpp.py: error: cannot write {tmp_path / 'r__s2' / 'model.pt.new'} (No space left on "
                       f"device) at step 800: the run stops; its checkpoints of step 400 are whole: continue with "
                       f"--resume {tmp_path / 'r__s{seed}' / 'model.pt'}")
    assert [unnamed_files(tmp_path / f"r__s{s}") for s in (1, 2)] == [[], []]
    steps = [torch.load(tmp_path / f"r__s{s}" / "model.pt", weights_only=False)["step"] for s in (1, 2)]
    assert steps == [400, 400]
