"""Sizing runs before they start, and writes that fail. run.sh's planner (tools/plan.py) sizes each process of a grid
(memory, GPU memory, disk) against what is free here; a file run alone refuses only a replay buffer over 90 % of the
memory available (check_memory); a failed write stops a run in one line, its last checkpoint whole. Each case ends
in one line, at its start or at the failure, with nothing lost (on Pendulum-v1: 3 obs, 1 action)."""
import collections
import csv
import errno
import math
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from algo_helpers import FAST, error_of, generators, run_child
from conftest import ALGOS, KIT_DIR
from test_runsh import RUN_SH, tool

OBS, ACT, ROW = 3, 1, 4 * (2 * 3 + 1 + 2)  # Pendulum's sizes, and the bytes of a buffer row (x, u, r, d, x')
PARAMS = {1: 1217 + 1249, 2: 1217 + 2 * 1249}  # hidden 32: actor 3-32-32-1, each critic 4-32-32-1 (weights + biases)
CRITICS = {"ddpg": 1, "td3": 2, "ddpgpp": 2}
GB = 10**9
# A short run: 200-step episodes, a row every 200 steps, evaluations (2 episodes) every 400
RUN = [*FAST, "--learning-starts", "300", "--eval-every", "400", "--eval-episodes", "2", "--log-every", "200"]


def train(module, *argv):
    """main() in-process on RUN plus `argv`."""
    return module.main([str(a) for a in RUN + list(argv)])


def run(module, tmp_path, name, *argv):
    """A new run named `name` under tmp_path."""
    return train(module, "--output-dir", tmp_path, "--run-name", name, *argv)


def rows(path):
    """metrics.csv without the wall-clock columns."""
    with open(path) as f:
        return [{k: v for k, v in row.items() if k not in ("time", "sps")} for row in csv.DictReader(f)]


def ckpt(folder):
    return torch.load(folder / "model.pt", weights_only=False)


@pytest.fixture
def plan(monkeypatch):
    return tool("plan", monkeypatch)


def agent_of(module, argv):
    args = module.parse_args([*FAST, *map(str, argv)])
    return args, module.make_agent(args, OBS, ACT, np.array([-2.0]), np.array([2.0]), generators(args.num_seeds))


# ---------------------------------------------------------------------------------------------
# run.sh's planner
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("argv, kept", [
    (["--total-timesteps", 5000], 5000),  # the ring holds every step: capped at the budget, never wraps
    (["--total-timesteps", 5000, "--buffer-size", 2000], 2000)])  # wraps
def test_the_planner_counts_the_capped_buffers_one_seeds_clone_the_networks_and_the_checkpoints(algo, plan, argv,
                                                                                               kept):
    """Memory: 3 seeds' rows x 36 bytes, one seed's rows more (a checkpoint clones them as it writes) and 3 x the
    parameters' bytes (gradients, two Adam moments); disk: each seed's model.pt (its rows, 4 x its parameters'
    bytes: networks, targets, moments) twice, as all are written before any is renamed; by hand."""
    args, agent = agent_of(algo, [*argv, "--num-seeds", 3])
    params = 4 * 3 * PARAMS[CRITICS[algo.ALGO]]  # bytes: every seed's actor and critics
    memory, disk = plan.needs(args, agent, OBS, ACT)
    assert memory == 3 * kept * ROW + kept * ROW + 3 * params
    assert disk == 2 * (3 * kept * ROW + 4 * params)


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


def machine(plan, monkeypatch, proc, cgroup):
    """plan's free_memory reading proc and cgroup, without SLURM's variables."""
    monkeypatch.setattr(plan, "PROC", proc)
    monkeypatch.setattr(plan, "CGROUP", cgroup)
    for name in ("SLURM_MEM_PER_NODE", "SLURM_MEM_PER_CPU", "SLURM_CPUS_ON_NODE"):
        monkeypatch.delenv(name, raising=False)


def test_the_free_memory_is_the_lowest_of_the_host_every_cgroup_limit_above_the_process_slurm_and_the_gpu(
        plan, tmp_path, monkeypatch):
    """The host's MemAvailable, the tightest of the cgroup limits above the process (limit less usage plus inactive
    file cache), SLURM's allocation per node, else per CPU x CPUs (MB); the GPU's free memory on CUDA; nothing where
    none can be read."""
    machine(plan, monkeypatch, *fake_machine(tmp_path))
    cpu = torch.device("cpu")
    assert plan.free_memory(cpu) == {"host": 8_192_000_000, "cgroup": 1_500_000_000}
    monkeypatch.setenv("SLURM_MEM_PER_CPU", "1000")
    monkeypatch.setenv("SLURM_CPUS_ON_NODE", "3")
    assert plan.free_memory(cpu)["SLURM"] == 3000 * 2**20
    monkeypatch.setenv("SLURM_MEM_PER_NODE", "700")
    assert plan.free_memory(cpu)["SLURM"] == 700 * 2**20
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device=None: (100 * 10**6, 80 * GB))
    assert plan.free_memory(torch.device("cuda")) == {"GPU": 100 * 10**6}
    machine(plan, monkeypatch, tmp_path / "no-proc", tmp_path / "no-cgroup")
    assert plan.free_memory(cpu) == {}


def test_plan_sizes_a_run_by_its_files_flags_and_env_and_counts_the_checkpoints_it_holds(td3, plan, tmp_path,
                                                                                       monkeypatch):
    """plan(module, argv) of a 2-seed Pendulum run at hidden 256 (its env made by the file): needs' numbers by hand,
    the free memory's least (here the fake cgroup's 1.5 GB), nothing held; once the run has its checkpoints, their
    bytes held, each model.pt what needs says of it (its rows and 4 x its parameters) to within 5 %."""
    machine(plan, monkeypatch, *fake_machine(tmp_path))
    argv = ["--env", "Pendulum-v1", "--hidden-size", "256", "--batch-size", "32", "--threads", "1", "--num-seeds",
            "2", "--total-timesteps", "400", "--learning-starts", "300", "--eval-every", "400", "--eval-episodes",
            "1", "--output-dir", str(tmp_path / "runs"), "--run-name", "r__s{seed}"]
    params = 4 * 2 * (67073 + 2 * 67329)  # bytes: each seed's actor 3-256-256-1 and twin critics 4-256-256-1
    sized = {"memory": 2 * 400 * ROW + 400 * ROW + 3 * params, "disk": 2 * (2 * 400 * ROW + 4 * params),
             "device": "cpu", "free_memory": 1_500_000_000}
    assert plan.plan(td3, argv) == {**sized, "held": 0}
    td3.main(argv)
    files = [tmp_path / "runs" / f"r__s{seed}" / "model.pt" for seed in (1, 2)]
    assert plan.plan(td3, argv) == {**sized, "held": sum(f.stat().st_size for f in files)}
    for f in files:
        assert f.stat().st_size == pytest.approx(sized["disk"] / 4, rel=0.05)


def flags_advised(text):
    """The flags a planner's message advises: (the files' ones, after "-- "; run.sh's own)."""
    files = set(re.findall(r"-- (--[a-z-]+)", text))
    return files, set(re.findall(r"--[a-z][a-z-]*", text)) - files


def test_the_grid_runs_no_more_at_once_than_fit_and_is_refused_where_none_fits(plan, td3, tmp_path, monkeypatch):
    """verdict: the grid's checkpoints (less what its folders hold already) in 90 % of the free disk under the
    output folder, else refused; as many processes at once as their largest peak fits in 90 % of the free memory
    of their device (fewer than --jobs said in a note, none refused); unreadable free memory said, not checked. Each
    refusal advises flags that exist: the files' after --, run.sh's own."""
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(plan.shutil, "disk_usage", lambda path: usage(100 * GB, 90 * GB, 10 * GB))
    process = {"memory": 10**8, "disk": 6 * GB, "held": 0, "device": "cpu", "free_memory": 35 * 10**7}
    jobs, notes, refusal = plan.verdict([process, process], tmp_path, 4)
    assert refusal == (f"the grid's checkpoints need 12.00 GB more disk (each seed's model.pt, its replay buffer's "
                       f"rows inside, twice as it is replaced; 2 processes, finished ones included), over 90 % of the "
                       f"10.00 GB free under {tmp_path}: use --output-dir on a larger disk, fewer --seeds, or -- "
                       "--buffer-size N")
    refusals = [refusal]
    resumed = {**process, "held": 2 * GB}  # (its checkpoints on the disk already: 8 GB more fit)
    assert plan.verdict([resumed, resumed], tmp_path, 4) == (3, ["running 3 processes at once, not 4: each needs up "
                                                                 "to 0.10 GB of memory, 0.35 GB free"], None)
    gpu = {**resumed, "device": "cuda", "free_memory": 5 * 10**7}
    jobs, notes, refusal = plan.verdict([resumed, gpu], tmp_path, 2)
    assert refusal == ("a process of this grid needs 0.10 GB of GPU memory at its peak, over 90 % of the 0.05 GB "
                       "free: use fewer --seeds-per-process, or -- --buffer-size N")
    refusals.append(refusal)
    unread = {**resumed, "free_memory": -1}
    assert plan.verdict([unread], tmp_path, 2) == (2, ["cannot read the free memory here: the grid's is not checked"],
                                                   None)
    usage_text = "".join(line for line in RUN_SH.read_text().splitlines(True) if line.startswith("#:"))
    for text in refusals:
        files, own = flags_advised(text)
        assert files <= {f"--{name.replace('_', '-')}" for name in td3.Args.__dataclass_fields__}, text
        assert own and all(f"{flag} " in usage_text for flag in own), text


# ---------------------------------------------------------------------------------------------
# A file run alone: check_memory
# ---------------------------------------------------------------------------------------------
def available():
    """This machine's MemAvailable in bytes."""
    return 1024 * int(re.search(r"^MemAvailable:\s*(\d+)", Path("/proc/meminfo").read_text(), re.M)[1])


@pytest.mark.skipif(not Path("/proc/meminfo").is_file(), reason="reads MemAvailable in /proc/meminfo")
@pytest.mark.parametrize("name", ALGOS)
def test_a_file_refuses_a_replay_buffer_over_the_memory_available_in_one_line(name, tmp_path):
    """Two seeds' buffers of twice this machine's MemAvailable in all: the file exits with status 1 and one line
    giving their size (by hand) and what is available, and how to fit, before any folder is made."""
    rows = math.ceil(available() / ROW)  # each seed's: 2 x rows x 36 bytes is about twice what is available
    result = run_child([sys.executable, str(KIT_DIR / f"{name}.py"), *FAST, "--num-seeds", "2", "--buffer-size",
                        str(rows), "--total-timesteps", str(rows), "--output-dir", str(tmp_path / "runs")], 120)
    [line] = result.stderr.splitlines()
    found = re.fullmatch(rf"{name}\.py: error: the replay buffer needs {2 * rows * ROW / 1e9:.2f} GB, over 90 % of "
                         r"the (\d+\.\d\d) GB available: use fewer --num-seeds or a smaller --buffer-size \(tools/plan"
                         r"\.py sizes a run with cgroups and SLURM\)", line)
    assert result.returncode == 1 and found, line
    assert float(found[1]) == pytest.approx(available() / 1e9, rel=0.25)  # (it drifts, as other processes run)
    assert not (tmp_path / "runs").exists()


def test_check_memory_refuses_just_over_90_percent_of_the_host_or_the_gpu_memory(algo, tmp_path, monkeypatch):
    """check_memory(need, device): 89 % of MemAvailable passes, 91 % is refused naming both; without a readable
    /proc/meminfo nothing is refused; on CUDA the GPU's free memory is the limit."""
    meminfo, real = tmp_path / "meminfo", algo.Path
    monkeypatch.setattr(algo, "Path", lambda p, *more: real(meminfo) if str(p) == "/proc/meminfo" else real(p, *more))
    meminfo.write_text("MemTotal: 9999999 kB\nMemAvailable:   2000000 kB\n")  # 2.048 GB
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    says = f"{algo.ALGO}.py: error: the replay buffer needs {{}} GB, over 90 % of the {{}} GB available: use fewer " \
           "--num-seeds or a smaller --buffer-size (tools/plan.py sizes a run with cgroups and SLURM)"
    assert algo.check_memory(int(0.89 * 2.048e9), cpu) is None
    with pytest.raises(SystemExit) as refused:
        algo.check_memory(int(0.91 * 2.048e9), cpu)
    assert refused.value.code == says.format("1.86", "2.05")
    meminfo.unlink()
    assert algo.check_memory(10**15, cpu) is None
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device=None: (3 * GB, 80 * GB))
    assert algo.check_memory(int(0.89 * 3 * GB), cuda) is None
    with pytest.raises(SystemExit) as refused:
        algo.check_memory(int(0.91 * 3 * GB), cuda)
    assert refused.value.code == says.format("2.73", "3.00")


# ---------------------------------------------------------------------------------------------
# The buffer's cap, and its rows in model.pt
# ---------------------------------------------------------------------------------------------
def test_the_capped_buffer_gives_the_metrics_of_the_uncapped_one(td3, tmp_path, monkeypatch):
    """A 1000-step run's ring is 1000 rows (min(--buffer-size, --total-timesteps)), not 10^6: its metrics are
    those of the uncapped ring, and its checkpoint holds the same 1000 filled rows."""
    capacities, real = [], td3.ReplayBuffer

    def buffer(seeds, capacity, *a, capped=True, **k):
        capacities.append(capacity)
        return real(seeds, capacity if capped else 10**6, *a, **k)
    monkeypatch.setattr(td3, "ReplayBuffer", buffer)
    run(td3, tmp_path, "capped", "--total-timesteps", 1000)
    monkeypatch.setattr(td3, "ReplayBuffer", lambda *a, **k: buffer(*a, capped=False, **k))
    run(td3, tmp_path, "uncapped", "--total-timesteps", 1000)
    assert capacities == [1000, 1000]
    assert rows(tmp_path / "capped" / "metrics.csv") == rows(tmp_path / "uncapped" / "metrics.csv")
    saved = [ckpt(tmp_path / name)["buffer"] for name in ("capped", "uncapped")]
    assert [s["added"] for s in saved] == [1000, 1000] and torch.equal(saved[0]["rows"], saved[1]["rows"])
    assert saved[0]["rows"].shape == (1000, 2 * OBS + ACT + 2)
    assert '"buffer_size": 1000000' in (tmp_path / "capped" / "config.json").read_text()  # (as given)


def test_an_extended_run_keeps_its_rows_and_continues_exactly(ddpgpp, tmp_path):
    """1200 steps (a ring of 1200 rows, all in model.pt), then extended to 1600 (1600 rows): the rows keep their
    numbering, and the metrics are those of one 1600-step run."""
    run(ddpgpp, tmp_path, "whole", "--total-timesteps", 1600, "--checkpoint-every", 400)
    run(ddpgpp, tmp_path, "r", "--total-timesteps", 1200, "--checkpoint-every", 400)
    before = ckpt(tmp_path / "r")["buffer"]
    assert before["added"] == 1200 and len(before["rows"]) == 1200
    train(ddpgpp, "--total-timesteps", 1600, "--resume", tmp_path / "r" / "model.pt")
    after = ckpt(tmp_path / "r")["buffer"]
    assert after["added"] == 1600 and torch.equal(after["rows"][:1200], before["rows"])
    assert torch.equal(after["rows"], ckpt(tmp_path / "whole")["buffer"]["rows"])
    assert rows(tmp_path / "r" / "metrics.csv") == rows(tmp_path / "whole" / "metrics.csv")


def test_eval_only_holds_no_buffer_and_seeds_its_episodes_from_the_checkpoint(td3, tmp_path, monkeypatch):
    train(td3, "--total-timesteps", 600, "--output-dir", tmp_path, "--run-name", "r", "--seed", 5)
    logged = float(rows(tmp_path / "r" / "metrics.csv")[-1]["eval_return"])
    monkeypatch.setattr(td3, "ReplayBuffer", None)  # --eval-only must not make one
    evaluate = ["--eval-only", "--checkpoint", str(tmp_path / "r" / "model.pt")]
    assert train(td3, *evaluate)["eval_return"] == pytest.approx(logged, abs=5e-3)  # (the csv's 6 digits)
    other = train(td3, *evaluate, "--seed", 4)["eval_return"]  # seed 5's actor on seed 4's episodes
    assert other != pytest.approx(logged, abs=5e-3)


# ---------------------------------------------------------------------------------------------
# Writes that fail: write(path, data, run, step, rename) stops the run in one line
# ---------------------------------------------------------------------------------------------
def full_disk(module, monkeypatch, window):
    """Every file the module opens for writing fails with ENOSPC while window() is true (its reads go on)."""
    def failing_open(path, mode="r", *args, **kwargs):
        if window() and ("w" in mode or "a" in mode):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return open(path, mode, *args, **kwargs)
    monkeypatch.setattr(module, "open", failing_open, raising=False)  # found before the builtin


def disk_left(module, monkeypatch, free):
    """The disk under every path has `free` bytes left, as the module's write reads it."""
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(module.shutil, "disk_usage", lambda path: usage(GB, GB - free, free))


def fail_checkpoint_of(monkeypatch, step, seed=None, code=errno.ENOSPC):
    """model.pt of `step` (of seed `seed`, else of every seed) cannot be written: torch.save raises OSError(code), as
    a full disk (or another failure of the device) makes it fail."""
    real = torch.save

    def save(state, f):
        if state["step"] == step and seed in (None, state["seed"]):
            raise OSError(code, os.strerror(code))
        real(state, f)
    monkeypatch.setattr(torch, "save", save)


def temporary_files(folder):
    """The files a write left aside: *.tmp."""
    return sorted(p.name for p in folder.rglob("*.tmp"))


def stopped_at(module, tmp_path, total, *argv):
    """The one line that a run under tmp_path/r, checkpoints every 400 steps, ends with."""
    return error_of(module, [*RUN, "--total-timesteps", str(total), "--checkpoint-every", "400", "--output-dir",
                             str(tmp_path), "--run-name", "r", *argv])


@pytest.mark.parametrize("total", [1200, 800])  # step 800's checkpoint: a rolling one, the final one
def test_a_failed_checkpoint_stops_the_run_at_once_leaving_no_file_that_no_checkpoint_names(ddpgpp, total, tmp_path,
                                                                                            monkeypatch):
    """The checkpoint of step 800 cannot be written, the disk full: the run stops there with one line naming the
    file, the full disk, the step, the last whole checkpoint (step 400) and how to resume; its model.pt.tmp is
    removed; the resume ends as the uninterrupted run."""
    run(ddpgpp, tmp_path, "whole", "--total-timesteps", total, "--checkpoint-every", 400)
    fail_checkpoint_of(monkeypatch, 800)
    disk_left(ddpgpp, monkeypatch, 4096)
    path = tmp_path / "r" / "model.pt"
    assert stopped_at(ddpgpp, tmp_path, total) == (
        f"ddpgpp.py: error: cannot write {path} (the disk is full) at step 800: the run stops; its checkpoints of step "
        f"400 are whole: continue with --resume {path}")
    assert ckpt(tmp_path / "r")["step"] == 400 and temporary_files(tmp_path / "r") == []
    monkeypatch.undo()
    train(ddpgpp, "--total-timesteps", total, "--resume", path)
    assert rows(tmp_path / "r" / "metrics.csv") == rows(tmp_path / "whole" / "metrics.csv")


def test_a_log_row_that_cannot_be_written_stops_the_run_at_once(td3, tmp_path, monkeypatch):
    """From the first evaluation (step 400) on, no file can be opened for writing (ENOSPC, on a disk with room: the
    error's own words): metrics.csv's row of 400 is not written, and the run stops there in one line (it has no
    checkpoint yet), its rows of 200 whole."""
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
    assert not (tmp_path / "r" / "model.pt").exists() and temporary_files(tmp_path / "r") == []


@pytest.mark.skipif(os.geteuid() != 0 or sys.platform != "linux", reason="mounting a tmpfs needs root on Linux")
def test_a_real_full_disk_is_said_in_one_line_and_nothing_is_lost(ddpg, tmp_path, monkeypatch):
    """On a 4 MB tmpfs: a file fills it at the evaluation of step 800, after the checkpoint of 400: the run stops in
    one line saying the disk is full, its checkpoint of 400 whole and no file left aside; once freed, the resume ends
    as the uninterrupted run."""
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
        message = stopped_at(ddpg, disk, 1200)
        assert message == (f"ddpg.py: error: cannot write {disk / 'r' / 'metrics.csv'} (the disk is full) at step "
                           f"800: the run stops; its checkpoints of step 400 are whole: continue with --resume "
                           f"{disk / 'r' / 'model.pt'}")
        assert ckpt(disk / "r")["step"] == 400 and temporary_files(disk / "r") == []
        (disk / "filler").unlink()
        monkeypatch.undo()
        train(ddpg, "--total-timesteps", 1200, "--resume", disk / "r" / "model.pt")
        assert rows(disk / "r" / "metrics.csv") == rows(tmp_path / "whole" / "metrics.csv")
        assert ckpt(disk / "r")["step"] == 1200
    finally:
        run_child(["umount", str(disk)], 30)


def test_a_groups_checkpoint_is_all_or_nothing(ddpgpp, tmp_path, monkeypatch):
    """Two seeds: each checkpoint writes both seeds' model.pt.tmp before it renames either into place. Seed 2's
    model.pt of step 800 cannot be written (an I/O error, the disk not full: the error's words): the run exits 1
    naming that file and the --resume path of the group at step 400; seed 1's file of 800 is not renamed into place
    either, no .tmp is left, and the group resumes from 400 to the uninterrupted run's end."""
    group = ["--total-timesteps", "800", "--checkpoint-every", "400", "--num-seeds", "2"]
    run(ddpgpp, tmp_path, "whole__s{seed}", *group)
    events, save, replace = [], torch.save, os.replace
    monkeypatch.setattr(torch, "save", lambda state, f: (events.append(("write", state["seed"])), save(state, f)))
    monkeypatch.setattr(os, "replace", lambda a, b: (events.append(("rename", Path(b).parent.name)), replace(a, b))
                        if Path(b).name == "model.pt" else replace(a, b))
    fail_checkpoint_of(monkeypatch, 800, seed=2, code=errno.EIO)
    message = error_of(ddpgpp, [*RUN, *group, "--output-dir", str(tmp_path), "--run-name", "r__s{seed}"])
    assert message == (f"ddpgpp.py: error: cannot write {tmp_path / 'r__s2' / 'model.pt'} (Input/output error) at "
                       f"step 800: the run stops; its checkpoints of step 400 are whole: continue with --resume "
                       f"{tmp_path / 'r__s{seed}' / 'model.pt'}")
    assert events == [("write", 1), ("write", 2), ("rename", "r__s1"), ("rename", "r__s2"), ("write", 1)]
    assert [ckpt(tmp_path / f"r__s{s}")["step"] for s in (1, 2)] == [400, 400]
    assert [temporary_files(tmp_path / f"r__s{s}") for s in (1, 2)] == [[], []]
    monkeypatch.undo()
    train(ddpgpp, "--total-timesteps", 800, "--resume", tmp_path / "r__s{seed}" / "model.pt")
    for s in (1, 2):
        assert rows(tmp_path / f"r__s{s}" / "metrics.csv") == rows(tmp_path / f"whole__s{s}" / "metrics.csv")
