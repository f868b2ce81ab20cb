"""run.sh --slurm against a real scheduler: a one-node SLURM on localhost runs the smoke grid.

Opt-in (RUN_SLURM=1, as CI sets) and slow; skipped, with that reason, without it. Needs root and Debian's
slurmctld, slurmd, slurm-client and munge (apt-get install -y slurmctld slurmd slurm-client munge): with
RUN_SLURM=1, a SLURM that is missing or does not start fails the test, as it was asked to run. The daemons
are started with a slurm.conf in tmp_path and stopped by their pids at the end."""
import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from algo_helpers import run_child, seconds

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(os.environ.get("RUN_SLURM") != "1", reason="the SLURM test is opt-in: RUN_SLURM=1")]
SBIN = os.environ.get("PATH", "") + ":/usr/sbin:/sbin"
MUNGE_PID = Path("/run/munge/munged.pid")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def memory_mb():
    """This machine's memory in MB, a little below what slurmd finds (a node configured with more is drained): the
    node's RealMemory, so that run.sh's #SBATCH --mem (each task's peak, plus a margin) can be granted."""
    kb = int(re.search(r"MemTotal:\s*(\d+)", Path("/proc/meminfo").read_text())[1])
    return int(kb / 1024 * 0.95)


def alive(pid_file):
    try:
        os.kill(int(Path(pid_file).read_text()), 0)
        return True
    except (OSError, ValueError):
        return False


def stop(pid_file):
    """SIGTERM the daemon of this pid file and wait (seconds(10) at most) for it to exit; SIGKILL it past that, so
    that no daemon of the test outlives it."""
    try:
        pid = int(Path(pid_file).read_text())
        os.kill(pid, signal.SIGTERM)
    except (OSError, ValueError):
        return
    deadline = time.time() + seconds(10)
    while time.time() < deadline:
        try:
            os.kill(pid, 0)
        except OSError:
            return
        time.sleep(0.1)
    with contextlib.suppress(OSError):
        os.kill(pid, signal.SIGKILL)


def tail(path, n=30):
    if not Path(path).exists():
        return ""
    return f"--- {path}:\n" + "\n".join(Path(path).read_text(errors="replace").splitlines()[-n:])


@pytest.fixture
def slurm(tmp_path):
    """The environment (SLURM_CONF) of a running single-node cluster on this machine."""
    missing = [tool for tool in ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "sinfo")
               if not shutil.which(tool, path=SBIN)]
    if missing:
        pytest.fail(f"RUN_SLURM=1, but SLURM is not installed (no {', '.join(missing)}): "
                    "apt-get install slurmctld slurmd slurm-client munge", pytrace=False)
    if os.geteuid() != 0:
        pytest.fail("RUN_SLURM=1, but the SLURM test starts munged and the slurm daemons, which needs root",
                    pytrace=False)
    if not Path("/etc/munge/munge.key").exists():
        pytest.fail("RUN_SLURM=1, but there is no /etc/munge/munge.key (the munge package creates it)", pytrace=False)
    host = socket.gethostname().split(".")[0]
    conf, pid_files = tmp_path / "slurm.conf", []
    conf.write_text(f"""ClusterName=kit
SlurmctldHost={host}
SlurmUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
MpiDefault=none
StateSaveLocation={tmp_path}/state
SlurmdSpoolDir={tmp_path}/spool
SlurmctldPidFile={tmp_path}/slurmctld.pid
SlurmdPidFile={tmp_path}/slurmd.pid
SlurmctldLogFile={tmp_path}/slurmctld.log
SlurmdLogFile={tmp_path}/slurmd.log
SlurmctldPort={free_port()}
SlurmdPort={free_port()}
NodeName={host} CPUs={max(1, min(2, os.cpu_count()))} RealMemory={memory_mb()} State=UNKNOWN
PartitionName=kit Nodes={host} Default=YES MaxTime=INFINITE State=UP
""")
    (tmp_path / "state").mkdir()
    (tmp_path / "spool").mkdir()
    env = {**os.environ, "SLURM_CONF": str(conf), "PATH": SBIN}
    try:
        if not alive(MUNGE_PID):  # munged runs as the munge user; one already running is used as it is
            MUNGE_PID.parent.mkdir(exist_ok=True)
            shutil.chown(MUNGE_PID.parent, "munge", "munge")
            subprocess.run(["runuser", "-u", "munge", "--", "munged"], check=True, capture_output=True,
                           timeout=seconds(30))
            pid_files.append(MUNGE_PID)
        for daemon in ("slurmctld", "slurmd"):  # (they stay, as daemons: not run_child, which ends what it starts)
            subprocess.run([daemon, "-f", str(conf)], check=True, capture_output=True, timeout=seconds(30), env=env)
            pid_files.insert(0, tmp_path / f"{daemon}.pid")
        deadline = time.time() + seconds(30)
        while (state := run_child(["sinfo", "-h", "-o", "%T"], 30, env=env).stdout.strip()) != "idle":
            if time.time() > deadline:
                raise RuntimeError(f"the node did not come up (sinfo: {state!r})")
            time.sleep(0.5)
    except BaseException as error:
        for pid_file in pid_files:
            stop(pid_file)
        if not isinstance(error, (OSError, subprocess.SubprocessError, RuntimeError)):
            raise
        details = getattr(error, "stderr", b"") or b""
        details = details.decode(errors="replace") if isinstance(details, bytes) else details
        pytest.fail(f"RUN_SLURM=1, but SLURM could not be started: {error} {details}"
                    f"{tail(tmp_path / 'slurmctld.log', 5)}{tail(tmp_path / 'slurmd.log', 5)}", pytrace=False)
    yield env
    for pid_file in pid_files:  # slurmd, slurmctld, then munged if this test started it
        stop(pid_file)


def wait_for(job, env, idle_seconds):
    """Wait until the job (all its array tasks) has left the queue; False past seconds(idle_seconds)."""
    deadline = time.time() + seconds(idle_seconds)
    while time.time() < deadline:
        if not run_child(["squeue", "-h", "-j", job], 30, env=env).stdout.strip():
            return True
        time.sleep(2)
    return False


def kit_commit():
    """What run.sh logs as the kit's commit: HEAD where ROOT is a git checkout of its own, else unknown."""
    top = run_child(["git", "-C", str(ROOT), "rev-parse", "--show-toplevel"], 30)
    if top.returncode or Path(top.stdout.strip()).resolve() != ROOT.resolve():
        return "unknown"
    return run_child(["git", "-C", str(ROOT), "rev-parse", "HEAD"], 30).stdout.strip()


def submit(out, env):
    result = run_child(["bash", str(ROOT / "run.sh"), "smoke", "--slurm", "--output-dir", str(out), "--",
                        "--eval-episodes", "2"], 60, env={**env, "PYTHON": sys.executable})
    assert result.returncode == 0, result.stdout + result.stderr
    return re.search(r"submitted array job (\d+)", result.stdout).group(1)


def test_slurm_array_runs_and_skips(slurm, tmp_path):
    out = tmp_path / "runs"
    job = submit(out, slurm)
    # the grid's two seeds are one process, one array task; preempt it once it has checkpointed: SLURM
    # sends SIGTERM (the run checkpoints) and requeues the task, which then resumes from the checkpoints
    checkpoints = [out / f"smoke__Pendulum-v1__ddpgpp__s{seed}" / "model.pt" for seed in (1, 2)]
    deadline = time.time() + seconds(120)
    while time.time() < deadline and not all(path.exists() for path in checkpoints):
        time.sleep(0.5)
    logs = lambda: "".join(tail(p) for p in sorted(out.glob("slurm-*.out")) + sorted(out.glob("*/run.log")))
    assert all(path.exists() for path in checkpoints), f"no checkpoint of both seeds to preempt from\n{logs()}"
    requeue = run_child(["scontrol", "requeue", f"{job}_0"], 30, env=slurm)
    deadline = time.time() + seconds(60)
    while time.time() < deadline:  # a requeued task may start again only after two minutes; no need for that here
        if run_child(["squeue", "-h", "-j", f"{job}_0", "-o", "%T"], 30, env=slurm).stdout.strip() == "PENDING":
            run_child(["scontrol", "update", f"JobId={job}_0", "StartTime=now"], 30, env=slurm)
            break
        time.sleep(0.5)
    finished = wait_for(job, slurm, 300)
    logs = logs()
    assert finished, f"job {job} still queued after 5 minutes\n{logs}{tail(tmp_path / 'slurmctld.log')}"
    for seed in (1, 2):
        rows = (out / f"smoke__Pendulum-v1__ddpgpp__s{seed}" / "metrics.csv").read_text().splitlines()
        header, last = rows[0].split(","), rows[-1].split(",")
        assert last[0] == "2000" and last[header.index("eval_return")] != "", logs
    assert requeue.returncode == 0, requeue.stderr
    for seed in (1, 2):  # each process of the task (its start, its requeued resume) logged the kit's commit first
        log = (out / f"smoke__Pendulum-v1__ddpgpp__s{seed}" / "run.log").read_text()
        assert re.search(r"resumed .* at step [1-9]", log), logs
        assert log.startswith("# kit commit ") and re.findall(r"^# kit commit (.*)$", log, re.M) == [kit_commit()] * 2
    # submitted again, the task finds both seeds finished and skips them
    again = submit(out, slurm)
    assert wait_for(again, slurm, 60)
    assert (out / f"slurm-{again}_0.out").read_text().count("finished") == 2
