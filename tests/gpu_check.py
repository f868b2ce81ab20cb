"""The GPU check: correctness and speed of ddpg.py, td3.py and ddpgpp.py on a CUDA device, in one short run.

    ./run.sh gpu-check [--budget SECONDS] [--parts NAME,...] [--out DIR]     (or python tests/gpu_check.py ...)

With CUDA (the GPU half, about 6 minutes in all, each part under its own time budget):
  correctness  each file trains Hopper-v4 with --num-seeds 3 on the device, is stopped by SIGTERM, resumes from
               its checkpoint (the replay buffer inside) to the end, and --eval-only of its last seed reproduces its
               logged final evaluation; beside it, tests/test_seeds.py's stacked-update test (on the device where
               it runs)
  sync         no host sync inside update (nor in the minibatch sample), under torch.cuda.set_sync_debug_mode
  speed-cpu    seed-steps per second after learning starts of td3.py and ddpgpp.py --propensity, batch 100, on
               this machine's CPU at K = 1 and 8 seeds in one process
  speed-cuda   the same on the GPU at K = 1, 8 and 32, eager
  grid         ./run.sh table1 --env Hopper (the paper's 10 seeds x 3 methods) packed K seeds to a process, all
               processes at once on the one GPU: the seed-steps per second of the whole grid, for several K
Without CUDA (the CPU half, what tests/test_gpu_check.py runs): correctness, sync (the harness only), speed-cpu
and grid on the CPU, at tiny sizes (about 2 minutes on two busy cores), each of its time budgets, windows and
limits scaled as every limit of the tests is (tests/algo_helpers.py's seconds: times this machine's slowness on a
fixed workload and KIT_TIMEOUT_SCALE). Each check prints one line (what, result, numbers) as it ends; a part that
fails or runs out of time says so in one line and the next part runs. The lines and a JSON of every number go to DIR
(default $OUT, else runs/gpu-check): gpu_check.txt, gpu_check.json, and gpu_check.log (the subprocesses' own
output); the exit status is 1 if a check failed."""
import argparse
import contextlib
import csv
import io
import json
import os
import queue
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

SELF = Path(__file__).resolve()
ROOT = SELF.parents[1]
ENV, OBS, ACT = "Hopper-v4", 11, 3
SPEED_FILES = [("td3", []), ("ddpgpp", ["--propensity"])]  # what the speed parts time
CORRECT_FILES = [("ddpg", []), ("td3", []), ("ddpgpp", ["--propensity"])]
# The two scales: the GPU half's, and the CPU half's tiny one (seconds on two busy cores). run: flags of every run;
# batch: of the correctness and grid runs (the speed runs take the paper's batch 100)
SIZES = {
    "full": {"run": [], "batch": [], "total": 3000, "starts": 1000, "log": 250, "eval_every": 1000, "episodes": 3,
             "checkpoint": 1000, "stop_at": 2000, "speed": (300, 400, 50), "ks": (1, 8, 32), "cpu_ks": (1, 8),
             "grid": [5, 10, 2], "grid_seeds": 10, "grid_log": 200, "window": 15, "sync_k": 8, "slack": 1},
    "tiny": {"run": ["--hidden-size", "32", "--threads", "1"], "batch": ["--batch-size", "32"], "total": 400,
             "starts": 100, "log": 50, "eval_every": 200, "episodes": 2, "checkpoint": 100, "stop_at": 200,
             "speed": (100, 100, 10), "ks": (1, 2), "cpu_ks": (1, 2), "grid": [2], "grid_seeds": 2, "grid_log": 50,
             "window": 3, "sync_k": 2, "slack": 4},
}


def time_scale():
    """What every time limit of the tests is scaled by, and its parts in words: tests/algo_helpers.py's seconds(1),
    this machine's slowness on a fixed workload (measured once, here) times KIT_TIMEOUT_SCALE. (This file runs as
    `python tests/gpu_check.py` too: tests/, its folder, is then the first entry of sys.path.)"""
    from algo_helpers import TIMEOUT_SCALE, seconds, slowness
    return seconds(1), f"this machine's slowness {slowness():.2f} x KIT_TIMEOUT_SCALE={TIMEOUT_SCALE:g}"


# ---------------------------------------------------------------------------------------------
# Reporting: one line per check, kept in gpu_check.txt and gpu_check.json as they come
# ---------------------------------------------------------------------------------------------
class Report:
    def __init__(self, out):
        self.out, self.start, self.lines, self.data, self.failed = Path(out), time.time(), [], {}, 0
        self.out.mkdir(parents=True, exist_ok=True)
        self.log = open(self.out / "gpu_check.log", "a")

    def line(self, part, text, **data):
        text = f"[{time.time() - self.start:4.0f}s] {part}: {' '.join(str(text).split())}"
        print(text, flush=True)
        self.lines.append(text)
        self.failed += data.get("ok") is False
        self.data.setdefault(part, []).append({"line": text, **data})
        (self.out / "gpu_check.txt").write_text("\n".join(self.lines) + "\n")
        (self.out / "gpu_check.json").write_text(json.dumps(self.data, indent=1, default=str))

    def keep(self, what, text):
        """A subprocess's own output, into gpu_check.log (its last 200 lines)."""
        self.log.write(f"===== {what}\n" + "\n".join(text.splitlines()[-200:]) + "\n")
        self.log.flush()


def last_line(text, default="no output"):
    """The last informative line of a subprocess's output (its error, mostly), shortened."""
    lines = [line.strip() for line in text.splitlines()
             if line.strip() and not line.startswith(" ") and "Warning:" not in line]
    return (lines[-1] if lines else default)[:200]


# ---------------------------------------------------------------------------------------------
# Subprocesses under a deadline: each in a process group of its own, killed with it at the deadline, and when
# the check itself ends or is stopped (SIGTERM, Ctrl-C), so that none outlives it
# ---------------------------------------------------------------------------------------------
LIVE = set()
SCRATCH = {"cwd": ROOT}  # the subprocesses' working folder, where MuJoCo writes its MUJOCO_LOG.TXT


class Proc:
    def __init__(self, cmd, env=None, cwd=None):
        self.cmd, self.lines, self.queue = [str(c) for c in cmd], [], queue.Queue()
        self.p = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                  cwd=cwd or SCRATCH["cwd"],
                                  env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}, start_new_session=True)
        LIVE.add(self)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.append(line)
            self.queue.put(line)
        self.queue.put(None)

    def next_line(self, deadline):
        """The next line of output; None at its end; TimeoutError at the deadline."""
        try:
            return self.queue.get(timeout=max(deadline - time.time(), 0.01))
        except queue.Empty:
            raise TimeoutError from None

    def wait(self, deadline):
        """Its exit status, or None if it was killed at the deadline."""
        try:
            return self.p.wait(timeout=max(deadline - time.time(), 0.01))
        except subprocess.TimeoutExpired:
            self.kill()
            return None

    def kill(self, sig=signal.SIGKILL):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.p.pid, sig)
        if sig == signal.SIGKILL:
            self.p.wait()
            LIVE.discard(self)

    @property
    def output(self):
        return "".join(self.lines)


def kill_all(*_):
    """Every subprocess group still alive, then (as a signal handler) exit."""
    for proc in list(LIVE):
        proc.kill()
    if _:
        raise SystemExit(128 + _[0])


def rows_of(path):
    try:
        with open(path) as f:
            return list(csv.DictReader(f))
    except FileNotFoundError:
        return []


def run_workers(report, part, jobs, deadline, grace=5):
    """Run `jobs` in one worker process, one result line each as it comes; the jobs the deadline cuts off are
    reported as such (the worker gets `grace` seconds past it to exit after its last job). Returns the results."""
    proc, results, rc = Proc([sys.executable, SELF, "--worker", json.dumps(jobs)]), [], None
    try:
        while len(results) < len(jobs):
            line = proc.next_line(deadline)
            if line is None:
                break
            if line.startswith("RESULT "):
                results.append(json.loads(line[7:]))
                report.line(part, results[-1].pop("line"), **results[-1])
        rc = proc.wait(deadline + grace)
    except TimeoutError:
        proc.kill()
    report.keep(f"{part} worker", proc.output)
    for i, job in enumerate(jobs[len(results):]):
        if rc is None:
            why = "not run: the part's time was spent" if i else "timed out: the part's time was spent"
        else:
            why = f"the worker failed (exit {rc}): {last_line(proc.output)}"
            why = "not run: the worker failed before it" if i else why
        report.line(part, f"{describe(job)}: {why}", job=job, ok=None if rc is None else False)  # None: not measured
    return results


def describe(job):
    flags = " ".join(job.get("flags", []))
    return f"{job['file']}.py{' ' + flags if flags else ''} {job.get('mode', '')} K={job.get('k')}".replace("  ", " ")


# ---------------------------------------------------------------------------------------------
# The worker: jobs that need torch in-process (run by the parts above, one process per part)
# ---------------------------------------------------------------------------------------------
def load(name):
    import importlib.util
    spec = importlib.util.spec_from_file_location(f"gpu_check_{name}", ROOT / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def speed_job(job):
    """Seed-steps per second after learning starts: K times the median step rate of the rows after the first
    update row (which holds the first allocations) and before the last (which holds the final evaluation)."""
    starts, steps, log_every = job["speed"]
    with tempfile.TemporaryDirectory() as out:
        argv = ["--env", ENV, "--num-seeds", job["k"], "--batch-size", job["batch"],
                "--total-timesteps", starts + steps, "--learning-starts", starts, "--eval-every", 10**9,
                "--eval-episodes", 1, "--log-every", log_every,
                "--no-save-model", "--device", job["device"], "--output-dir", out, "--run-name", "r__s{seed}",
                *job["run"], *job["flags"]]
        with contextlib.redirect_stdout(io.StringIO()):
            load(job["file"]).main([str(a) for a in argv])
        rows = rows_of(Path(out) / "r__s1" / "metrics.csv")
    burn_in = [float(r["time"]) for r in rows if int(r["step"]) == starts]
    rows = [r for r in rows if int(r["step"]) > starts]
    steady = [float(r["sps"]) for r in rows[1:-1]] or [float(r["sps"]) for r in rows]
    sps = job["k"] * statistics.median(steady)
    first = float(rows[0]["time"]) - burn_in[0] if burn_in else float("nan")  # the first interval of updates
    return {"sps": sps, "rows": steady, "first_interval_s": first,
            "line": f"{describe(job)}: {sps:.0f} seed-steps/s ({len(steady)} rows, {min(steady) * job['k']:.0f}-"
                    f"{max(steady) * job['k']:.0f})"}


def agent_and_buffer(module, args, k, device, seed=0):
    """An agent of K seeds on the device and a buffer of 2000 random transitions of each, all from fixed seeds."""
    import numpy as np
    import torch
    rngs = [torch.Generator(device).manual_seed(seed + s) for s in range(k)]
    agent = module.make_agent(args, OBS, ACT, -np.ones(ACT), np.ones(ACT), rngs)
    buffer = module.ReplayBuffer(k, 2000, OBS, ACT, device)
    data = torch.randn(buffer.data.shape, generator=torch.Generator().manual_seed(seed))
    data = data.clamp(-1, 1)
    data[..., OBS + ACT + 1] = (data[..., OBS + ACT + 1] > 0.5).float()  # terminations in {0, 1}
    buffer.data.copy_(data)
    buffer.added = buffer.capacity
    return agent, buffer, rngs


def sync_job(job):
    """No host sync in update, nor in sampling its minibatch: both under set_sync_debug_mode("error"), after two
    warm-up updates (the first allocates Adam's state and the BLAS handles)."""
    import torch
    module, device = load(job["file"]), torch.device(job["device"])
    args = module.parse_args(job["flags"] + job["run"])
    if args.threads:
        torch.set_num_threads(args.threads)
    agent, buffer, rngs = agent_and_buffer(module, args, job["k"], device)
    for i in range(2):
        module.update(agent, buffer.sample(args.batch_size, rngs), True, args, rngs)
    cuda, where = device.type == "cuda", "sample"
    try:
        if cuda:
            torch.cuda.synchronize()
            torch.cuda.set_sync_debug_mode("error")
        for i in range(6):
            where = "sample"
            batch = buffer.sample(args.batch_size, rngs)
            where = "update"
            module.update(agent, batch, i % 2 == 1, args, rngs)
        where = ""
    except RuntimeError as error:
        where = f"{where}: {' '.join(str(error).split())[:120]}"
    finally:
        if cuda:
            torch.cuda.set_sync_debug_mode(0)
            torch.cuda.synchronize()
    result = ("not checked on the CPU (set_sync_debug_mode watches CUDA only); 6 updates ran" if not cuda
              else "ok: 6 samples and updates (critic-only and actor steps), no host sync" if not where
              else f"FAILED: a host sync in {where}")
    return {"ok": not where, "checked": cuda, "line": f"{describe(job)}: no host sync in update: {result}"}


def worker(jobs):
    import gymnasium  # noqa: F401  (first: it adds a filter of its own at import)
    warnings.simplefilter("ignore")  # gymnasium's "v4 is out of date", once per env made
    for job in jobs:
        try:
            result = {"speed": speed_job, "sync": sync_job}[job["kind"]](job)
        except BaseException as error:  # noqa: BLE001  (a SystemExit of main() among them): one line, next job
            result = {"ok": False, "line": f"{describe(job)}: FAILED: {type(error).__name__}: "
                                           f"{' '.join(str(error).split())[:160]}"}
        print("RESULT " + json.dumps({"job": job, "ok": True, **result}, default=str), flush=True)


# ---------------------------------------------------------------------------------------------
# The parts
# ---------------------------------------------------------------------------------------------
def setup(report, deadline):
    proc = Proc([sys.executable, "-c", "import json, os, platform, torch\n"
                 "info = {'torch': torch.__version__, 'cuda': torch.version.cuda, 'cpus': os.cpu_count(),\n"
                 "        'python': platform.python_version(), 'threads': torch.get_num_threads()}\n"
                 "if torch.cuda.is_available(): info['gpu'] = torch.cuda.get_device_name()\n"
                 "for name in ('numpy', 'gymnasium', 'mujoco'):\n"
                 "    try: info[name] = __import__(name).__version__\n"
                 "    except ImportError: info[name] = None\n"
                 "print(json.dumps(info))"])
    rc = proc.wait(deadline)
    info = json.loads(proc.output.strip().splitlines()[-1]) if rc == 0 else {}
    missing = [n for n in ("numpy", "gymnasium", "mujoco") if not info.get(n)]
    report.line("setup", f"{info.get('gpu', 'no CUDA device')}; torch {info.get('torch')} (CUDA {info.get('cuda')}), "
                f"{info.get('cpus')} CPU cores, {info.get('threads')} torch threads, python {info.get('python')}, "
                f"numpy {info.get('numpy')}, gymnasium {info.get('gymnasium')}, mujoco {info.get('mujoco')}"
                + (f"; MISSING {', '.join(missing)}: the runs below will fail" if missing else ""),
                ok=not missing, **info)
    return info


def correctness(ctx, deadline):
    """The three files at once, each: train, SIGTERM, resume, --eval-only; beside them the stacked-update test."""
    stacked = "tests/test_seeds.py::test_a_stacked_update_equals_single_seed_updates"
    side = Proc([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", stacked], cwd=ROOT)
    with tempfile.TemporaryDirectory() as tmp:
        checks = [Sequence(ctx, name, flags, Path(tmp)) for name, flags in CORRECT_FILES]
        while any(not c.done for c in checks) and time.time() < deadline:
            for c in checks:
                c.advance()
            time.sleep(0.05)
        for c in checks:
            if not c.done:
                c.fail(f"timed out at stage {c.stage}")
            ctx.report.line("correctness", c.summary, ok=c.ok, **c.data)
    rc = side.wait(deadline + ctx.seconds(20))
    ctx.report.keep("stacked update", side.output)
    counts = last_line(side.output)
    ctx.report.line("correctness", f"stacked update = K single-seed updates (tests/test_seeds.py, cpu float64 to 1e-6"
                    f"{'; cuda float64 to 1e-6 and float32 to ' + TOL32 + ' of each norm' if ctx.cuda else ''}): "
                    + ("ok" if rc == 0 else "timed out" if rc is None else "FAILED") + f": {counts}", ok=rc == 0)


TOL32 = "1e-4"  # the float32 tolerance of the stacked-update test on CUDA (tests/test_seeds.py)


class Sequence:
    """One file's correctness sequence, advanced a stage at a time: train (SIGTERM once a row at step stop_at is
    logged), resume to the end, --eval-only of the last seed against its logged final evaluation."""

    def __init__(self, ctx, name, flags, tmp):
        self.ctx, self.name, self.flags, s = ctx, name, flags, ctx.size
        self.label = f"{name}.py{' ' + ' '.join(flags) if flags else ''}"
        self.folder = tmp / name
        self.seeds = [1, 2, 3]
        self.base = [sys.executable, ROOT / f"{name}.py", "--env", ENV, "--device", ctx.device, *s["run"], *flags]
        self.train = [*self.base, "--num-seeds", 3, "--total-timesteps", s["total"], "--learning-starts", s["starts"],
                      "--eval-every", s["eval_every"], "--eval-episodes", s["episodes"], "--log-every", s["log"],
                      "--checkpoint-every", s["checkpoint"], "--output-dir", self.folder, "--run-name", "r__s{seed}",
                      *s["batch"]]
        self.stage, self.done, self.ok, self.data = "train", False, False, {}
        self.proc, self.t0 = Proc(self.train), time.time()

    def fail(self, why):
        if self.proc:
            self.proc.kill()
            self.ctx.report.keep(f"correctness {self.label} {self.stage}", self.proc.output)
        self.done, self.ok, self.summary = True, False, f"{self.label}: FAILED at {self.stage}: {why}"

    def metrics(self, seed):
        return rows_of(self.folder / f"r__s{seed}" / "metrics.csv")

    def advance(self):
        if self.done:
            return
        s, p = self.ctx.size, self.proc
        if self.stage == "train":
            if p.p.poll() is not None:
                return self.fail(f"ended before the SIGTERM (exit {p.p.returncode}): {last_line(p.output)}")
            if any(int(r["step"]) >= s["stop_at"] for r in self.metrics(1)):
                p.p.send_signal(signal.SIGTERM)
                self.stage = "stop"
        elif self.stage == "stop":
            if p.p.poll() is None:
                return
            import torch
            self.ctx.report.keep(f"correctness {self.label} train", p.output)
            ckpts = [self.folder / f"r__s{seed}" / "model.pt" for seed in self.seeds]
            if p.p.returncode == 0 or "stopped by SIGTERM" not in p.output or not all(c.exists() for c in ckpts):
                return self.fail(f"no clean stop (exit {p.p.returncode}): {last_line(p.output)}")
            steps = {torch.load(c, map_location="cpu", weights_only=False)["step"] for c in ckpts}
            self.data["stopped_at"] = steps.pop() if len(steps) == 1 else sorted(steps)
            self.stage, self.proc = "resume", Proc([*self.train, "--resume", self.folder / "r__s{seed}" / "model.pt"])
        elif self.stage == "resume":
            if p.p.poll() is None:
                return
            self.ctx.report.keep(f"correctness {self.label} resume", p.output)
            if p.p.returncode != 0 or "resumed" not in p.output:
                return self.fail(f"exit {p.p.returncode}: {last_line(p.output)}")
            for seed in self.seeds:
                steps = [int(r["step"]) for r in self.metrics(seed)]
                if steps != sorted(set(steps)) or steps[-1] != s["total"] or not self.metrics(seed)[-1]["eval_return"]:
                    return self.fail(f"seed {seed}'s metrics.csv steps {steps[:3]}...{steps[-3:]}")
            last = self.seeds[-1]
            self.stage, self.proc = "eval-only", Proc([*self.base, "--eval-only", "--eval-episodes", s["episodes"],
                                                       "--checkpoint", self.folder / f"r__s{last}" / "model.pt"])
        elif self.stage == "eval-only":
            if p.p.poll() is None:
                return
            self.ctx.report.keep(f"correctness {self.label} eval-only", p.output)
            found = re.search(r"eval return (\S+) \+- ", p.output)
            if p.p.returncode != 0 or not found:
                return self.fail(f"exit {p.p.returncode}: {last_line(p.output)}")
            logged, again = float(self.metrics(self.seeds[-1])[-1]["eval_return"]), float(found[1])
            self.data.update(logged=logged, eval_only=again, seconds=round(time.time() - self.t0, 1))
            self.ok, self.done = abs(again - logged) <= 0.005 + 1e-5 * abs(logged), True
            self.summary = (f"{self.label}: {'ok' if self.ok else 'FAILED'}: K=3, SIGTERM at step "
                            f"{self.data['stopped_at']}, resumed from its checkpoint to {s['total']}; "
                            f"--eval-only of seed {self.seeds[-1]}: {again:.2f} against {logged:.2f} logged "
                            f"({s['episodes']} episodes); {self.data['seconds']:.0f} s")


def sync(ctx, deadline):
    k = ctx.size["sync_k"]
    jobs = [{"kind": "sync", "file": name, "flags": flags, "k": k, "device": ctx.device, "run": ctx.size["run"]}
            for name, flags in [("ddpg", []), ("td3", []), ("ddpgpp", []), ("ddpgpp", ["--propensity"])]]
    run_workers(ctx.report, "sync", jobs, deadline, ctx.seconds(5))


def speed(ctx, deadline, device, ks):
    part = f"speed-{device}"
    results = run_workers(ctx.report, part, ctx.jobs(device, ks), deadline, ctx.seconds(5))
    ctx.speeds[part] = {f"{describe(r['job'])}": r.get("sps") for r in results if r["job"]["kind"] == "speed"}


def grid(ctx, deadline):
    """./run.sh table1 --env Hopper: the paper's seeds x 3 methods, K seeds to a process, every process at once;
    the seed-steps per second of the whole grid over a window in which every process is updating."""
    s, starts = ctx.size, 1000  # run.sh's learning starts for Hopper at --steps 10**6: min(1000, steps / 10)
    for k in s["grid"]:
        if time.time() > deadline - ctx.seconds(20):
            ctx.report.line("grid", f"K={k}: not run: the part's time was spent", k=k, ok=None)
            continue
        processes = 3 * -(-s["grid_seeds"] // k)
        with tempfile.TemporaryDirectory() as tmp:
            cmd = ["bash", ROOT / "run.sh", "table1", "--env", "Hopper", "--seeds", s["grid_seeds"], "--steps", 10**6,
                   "--seeds-per-process", k, "--jobs", processes, "--output-dir", tmp, "--", "--device", ctx.device,
                   "--eval-every", 10**7, "--log-every", s["grid_log"], "--checkpoint-every", 0, "--no-save-model",
                   *s["run"], *s["batch"]]
            proc, t = Proc(cmd, env={"PYTHON": sys.executable}), time.time()
            folders = lambda: sorted(Path(tmp).glob("table1__*__s*"))  # noqa: E731
            updating = lambda f: [r for r in rows_of(f / "metrics.csv") if int(r["step"]) > starts + s["grid_log"]]
            window_end = deadline - ctx.seconds(8)
            while time.time() < window_end and proc.p.poll() is None:  # until every seed is past its first update row
                if len(folders()) == 3 * s["grid_seeds"] and all(updating(f) for f in folders()):
                    break
                time.sleep(0.2)
            ready = time.time()
            before = {f: len(updating(f)) for f in folders()}
            while time.time() < min(ready + ctx.seconds(s["window"]), window_end) and proc.p.poll() is None:
                time.sleep(0.2)
            window, after = time.time() - ready, {f: len(updating(f)) for f in folders()}
            proc.kill(signal.SIGTERM)  # as a scheduler stops a job: every process of the group
            if proc.wait(time.time() + ctx.seconds(20)) is None:
                ctx.report.line("grid", f"K={k}: run.sh did not stop within {ctx.seconds(20):.0f} s of SIGTERM "
                                "(killed)", ok=False)
            ctx.report.keep(f"grid K={k}", proc.output)
            per_seed = {f.name: [float(r["sps"]) for r in updating(f)[before.get(f, 0):after.get(f, 0)]]
                        for f in folders()}
            missing = [name for name, v in per_seed.items() if not v]
            if len(per_seed) < 3 * s["grid_seeds"] or missing:
                ctx.report.line("grid", f"K={k} x {processes} processes: FAILED: {len(per_seed)} of "
                                f"{3 * s['grid_seeds']} seeds started, {len(missing)} without a row in the "
                                f"{window:.0f} s window: {last_line(proc.output)}", k=k, ok=False)
                continue
            total = sum(statistics.median(v) for v in per_seed.values())
            rates = [statistics.median(v) for v in per_seed.values()]
            ctx.grids[k] = total
            ctx.report.line("grid", f"K={k} x {processes} processes ({3 * s['grid_seeds']} seeds, "
                            f"--threads {ctx.cpus // processes or 1} each), all at once on {ctx.device}: "
                            f"{total:.0f} seed-steps/s (each process "
                            f"{min(rates):.0f}-{max(rates):.0f} steps/s; {window:.0f} s window after "
                            f"{ready - t:.0f} s of start-up)", k=k, processes=processes, sps=total, ok=True,
                            per_seed=per_seed)


class Context:
    def __init__(self, report, cuda, size, cpus, scale=1.0):
        self.report, self.cuda, self.size, self.cpus = report, cuda, SIZES[size], cpus
        self.device = "cuda" if cuda else "cpu"
        self.scale = scale  # of every time budget, window and limit: time_scale()'s in the CPU half, else 1
        self.speeds, self.grids = {}, {}

    def seconds(self, idle):
        """A time budget, window or limit of `idle` seconds, scaled."""
        return idle * self.scale

    def jobs(self, device, ks):
        """A speed part's jobs, eager: K = 1, then the largest, then the rest, each for both files."""
        order = [ks[0], *sorted(ks[1:], reverse=True)]
        job = {"device": device, "mode": "eager", "batch": 100, "speed": self.size["speed"], "run": self.size["run"]}
        return [{**job, "kind": "speed", "file": name, "flags": flags, "k": k}
                for k in order for name, flags in SPEED_FILES]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--budget", type=float, help="seconds for the whole check (default 480; in the CPU half x "
                        "slack x the tests' scale of a time limit)")
    parser.add_argument("--parts", default=",".join(PARTS), help="comma-separated parts (default: all of them)")
    parser.add_argument("--out", default=os.environ.get("OUT") or "runs/gpu-check", help="folder of the results")
    parser.add_argument("--size", choices=list(SIZES), help="full on CUDA, tiny without (default)")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        return worker(json.loads(args.worker))
    report = Report(args.out)
    previous = {sig: signal.signal(sig, kill_all) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        with tempfile.TemporaryDirectory() as scratch:
            SCRATCH["cwd"] = scratch
            return check(args, report)
    finally:
        kill_all()
        SCRATCH["cwd"] = ROOT
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def check(args, report):
    scale, why = time_scale()
    info = setup(report, time.time() + 30 * scale)  # (a limit that only catches a hang: scaled on either half)
    cuda = bool(info.get("gpu"))
    ctx = Context(report, cuda, args.size or ("full" if cuda else "tiny"), info.get("cpus") or 1,
                  1.0 if cuda else scale)
    if not cuda:
        report.line("limits", f"the CPU half's time budgets, windows and limits x {scale:.2f} ({why}), as the "
                    "tests' are", scale=scale)
    end = report.start + (args.budget or ctx.seconds(480 * ctx.size["slack"]))
    for part in [p for p in args.parts.split(",") if p]:
        if part not in PARTS:
            report.line(part, f"unknown part (parts: {', '.join(PARTS)})", ok=False)
            continue
        budget, needs_cuda, run = PARTS[part]
        if needs_cuda and not cuda:
            report.line(part, "skipped: no CUDA device here", ok=None)
            continue
        # a share of what is left, or seconds
        budget = budget * (end - time.time()) if budget <= 1 else ctx.seconds(budget * ctx.size["slack"])
        deadline, t = min(time.time() + budget, end), time.time()
        if deadline - t < ctx.seconds(5):
            report.line(part, "skipped: the check's time budget is spent", ok=None)
            continue
        try:
            run(ctx, deadline)
        except Exception as error:  # noqa: BLE001 (one line, and the next part runs)
            report.line(part, f"FAILED: {type(error).__name__}: {' '.join(str(error).split())[:200]}", ok=False)
        report.line(part, f"part done in {time.time() - t:.0f} s (budget {deadline - t:.0f} s)")
    best = {part: max(v.items(), key=lambda kv: kv[1] or 0) for part, v in ctx.speeds.items() if v}
    k = max(ctx.grids, key=ctx.grids.get, default=None)
    said = [f"best grid {ctx.grids[k]:.0f} seed-steps/s at K={k} on {ctx.device}" if k else "no grid measured"]
    said += [f"{part} best {sps:.0f} ({what})" for part, (what, sps) in best.items() if sps]
    report.line("summary", "; ".join(said) + f"; {report.failed} checks failed", grids=ctx.grids, speeds=ctx.speeds)
    report.log.close()
    return 1 if report.failed else 0


# The parts in their order: (time budget in seconds on the GPU machine, or a share of the time left then; whether
# it needs CUDA; what it runs). The tiny CPU half's budgets are `slack` times these, scaled (Context.seconds): there
# they only catch a hang.
PARTS = {
    "correctness": (120, False, correctness),
    "sync": (40, False, sync),
    "speed-cpu": (45, False, lambda ctx, deadline: speed(ctx, deadline, "cpu", ctx.size["cpu_ks"])),
    "speed-cuda": (50, True, lambda ctx, deadline: speed(ctx, deadline, "cuda", ctx.size["ks"])),
    "grid": (110, False, grid),
}


if __name__ == "__main__":
    sys.exit(main())
