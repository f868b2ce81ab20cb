"""run.sh --slurm against a real scheduler: a one-node SLURM on localhost runs the smoke grid.

Opt-in (RUN_SLURM=1, as CI sets) and slow. Needs root and Debian's slurmctld, slurmd, slurm-client
and munge (apt-get install -y slurmctld slurmd slurm-client munge); skips with the reason otherwise.
The daemons are started with a slurm.conf in tmp_path and stopped by their pids at the end."""
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(os.environ.get("RUN_SLURM") != "1", reason="the SLURM test is opt-in: RUN_SLURM=1")]
SBIN = os.environ.get("PATH", "") + ":/usr/sbin:/sbin"
MUNGE_PID = Path("/run/munge/munged.pid")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def alive(pid_file):
    try:
        os.kill(int(Path(pid_file).read_text()), 0)
        return True
    except (OSError, ValueError):
        return False


def stop(pid_file):
    """SIGTERM the daemon of this pid file and wait (10 s at most) for it to exit."""
    try:
        pid = int(Path(pid_file).read_text())
        os.kill(pid, 15)
    except (OSError, ValueError):
        return
    for _ in range(100):
        try:
            os.kill(pid, 0)
        except OSError:
            return
        time.sleep(0.1)


def tail(path, n=30):
    return f"--- {path}:\n" + "\n".join(Path(path).read_text(errors="replace").splitlines()[-n:]) if Path(path).exists() else ""


@pytest.fixture
def slurm(tmp_path):
    """The environment (SLURM_CONF) of a running single-node cluster on this machine."""
    missing = [tool for tool in ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "sinfo") if not shutil.which(tool, path=SBIN)]
    if missing:
        pytest.skip(f"SLURM is not installed (no {', '.join(missing)}): apt-get install slurmctld slurmd slurm-client munge")
    if os.geteuid() != 0:
        pytest.skip("the SLURM test starts munged and the slurm daemons, which needs root")
    if not Path("/etc/munge/munge.key").exists():
        pytest.skip("no /etc/munge/munge.key (the munge package creates it)")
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
NodeName={host} CPUs={max(1, min(2, os.cpu_count()))} State=UNKNOWN
PartitionName=kit Nodes={host} Default=YES MaxTime=INFINITE State=UP
""")
    (tmp_path / "state").mkdir()
    (tmp_path / "spool").mkdir()
    env = {**os.environ, "SLURM_CONF": str(conf), "PATH": SBIN}
    try:
        if not alive(MUNGE_PID):  # munged runs as the munge user; one already running is used as it is
            MUNGE_PID.parent.mkdir(exist_ok=True)
            shutil.chown(MUNGE_PID.parent, "munge", "munge")
            subprocess.run(["runuser", "-u", "munge", "--", "munged"], check=True, capture_output=True, timeout=30)
            pid_files.append(MUNGE_PID)
        for daemon in ("slurmctld", "slurmd"):
            subprocess.run([daemon, "-f", str(conf)], check=True, capture_output=True, timeout=30, env=env)
            pid_files.insert(0, tmp_path / f"{daemon}.pid")
        for _ in range(60):
            state = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True, env=env).stdout.strip()
            if state == "idle":
                break
            time.sleep(0.5)
        else:
            raise RuntimeError(f"the node did not come up (sinfo: {state!r})")
    except (OSError, subprocess.SubprocessError, RuntimeError) as error:
        for pid_file in pid_files:
            stop(pid_file)
        details = getattr(error, "stderr", b"") or b""
        pytest.skip(f"SLURM could not be started: {error} {details.decode(errors='replace')}"
                    f"{tail(tmp_path / 'slurmctld.log', 5)}{tail(tmp_path / 'slurmd.log', 5)}")
    yield env
    for pid_file in pid_files:  # slurmd, slurmctld, then munged if this test started it
        stop(pid_file)


def wait_for(job, env, seconds):
    """Wait until the job (all its array tasks) has left the queue; False on the deadline."""
    deadline = time.time() + seconds
    while time.time() < deadline:
        if not subprocess.run(["squeue", "-h", "-j", job], capture_output=True, text=True, env=env).stdout.strip():
            return True
        time.sleep(2)
    return False


def submit(out, env):
    result = subprocess.run(["bash", str(ROOT / "run.sh"), "smoke", "--slurm", "--output-dir", str(out), "--",
                             "--eval-episodes", "2"], capture_output=True, text=True, timeout=60,
                            env={**env, "PYTHON": sys.executable})
    assert result.returncode == 0, result.stdout + result.stderr
    return re.search(r"submitted array job (\d+)", result.stdout).group(1)


def test_slurm_array_runs_and_skips(slurm, tmp_path):
    out = tmp_path / "runs"
    job = submit(out, slurm)
    # the grid's two seeds are one process, one array task; preempt it once it has checkpointed: SLURM
    # sends SIGTERM (the run checkpoints) and requeues the task, which then resumes from the checkpoints
    first = out / "smoke__Pendulum-v1__ddpgpp__s1"
    deadline = time.time() + 120
    while time.time() < deadline and not (first / "model.pt").exists():
        time.sleep(0.5)
    requeue = subprocess.run(["scontrol", "requeue", f"{job}_0"], capture_output=True, text=True, env=slurm)
    for _ in range(120):  # a requeued task may start again only after two minutes; no need for that here
        task = subprocess.run(["squeue", "-h", "-j", f"{job}_0", "-o", "%T"], capture_output=True, text=True, env=slurm)
        if task.stdout.strip() == "PENDING":
            subprocess.run(["scontrol", "update", f"JobId={job}_0", "StartTime=now"], capture_output=True, env=slurm)
            break
        time.sleep(0.5)
    finished = wait_for(job, slurm, 300)
    logs = "".join(tail(p) for p in sorted(out.glob("slurm-*.out")) + sorted(out.glob("*/run.log")))
    assert finished, f"job {job} still queued after 5 minutes\n{logs}{tail(tmp_path / 'slurmctld.log')}"
    for seed in (1, 2):
        rows = (out / f"smoke__Pendulum-v1__ddpgpp__s{seed}" / "metrics.csv").read_text().splitlines()
        header, last = rows[0].split(","), rows[-1].split(",")
        assert last[0] == "2000" and last[header.index("eval_return")] != "", logs
    assert requeue.returncode == 0, requeue.stderr
    for seed in (1, 2):
        assert re.search(r"resumed .* at step [1-9]", (out / f"smoke__Pendulum-v1__ddpgpp__s{seed}" / "run.log").read_text()), logs
    # submitted again, the task finds both seeds finished and skips them
    again = submit(out, slurm)
    assert wait_for(again, slurm, 60)
    assert (out / f"slurm-{again}_0.out").read_text().count("finished") == 2
