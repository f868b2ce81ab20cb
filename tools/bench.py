"""The speed benchmark (./run.sh bench): seed-steps per second after learning starts of each file (and ddpgpp.py
--propensity) for K seeds in one process, median of --rounds short in-process runs taken round-robin, and the
costs beside it: the matmul FLOPs of a seed-step, --propensity's share at each K, the per-seed random streams,
torch.set_flush_denormal on and off, and the kit's files of another checkout (--against DIR: a worktree of an
earlier commit, say) in the same rounds, each configuration's ratio to it. docs/speed.md reads one run.

--cleanrl DIR instead times each of --files (default td3) against its CleanRL counterpart (DIR: a CleanRL checkout
with its own .venv; ddpg.py against ddpg_continuous_action.py, td3.py and ddpgpp.py against td3_continuous_action.py)
as their users would run them: whole processes, each in its own Python and an environment without the variables the
kit sets, the update phase's rate from two budgets of one command (start-up, the random phase and the end cancel),
rounds interleaved; one seed at each --batches, and --num-seeds K at the largest of --ks; and CleanRL's files at
OMP_NUM_THREADS=1 too (one core, as one seed of the kit).
--profile instead says where a step's time goes: each phase of a step in ms, and the update's matmul and Adam shares.

    ./run.sh bench [--env E] [--rounds N] [--steps N] [--learning-starts N] [--ks 'K ...'] [--batches 'B ...']
                   [--cleanrl DIR [--files 'ddpg td3 ddpgpp'] | --profile] [--against DIR] [-- flags ...]

It runs the files through their main(argv) alone (but --cleanrl's processes)."""
import argparse
import contextlib
import csv
import io
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import kit

kit.require()
KIT_VARIABLES = ("OMP_", "KMP_", "GOMP_", "MKL_", "ATEN_", "TORCH", "PYTORCH_")  # threads, waits, kernels, caches
USER_ENV = {k: v for k, v in os.environ.items() if not k.startswith(KIT_VARIABLES)}  # as a program's user has it
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the files set it, before torch starts its threads
import torch  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

warnings.simplefilter("ignore")  # gymnasium's "v4 is out of date", once per env made
FILES = [("ddpg", [], "ddpg.py"), ("td3", [], "td3.py"), ("ddpgpp", [], "ddpgpp.py"),
         ("ddpgpp", ["--propensity"], "ddpgpp.py --propensity")]
modules = {}


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, as run.sh's other refusals
        raise SystemExit(f"run.sh: error: bench takes --env ENV --rounds N --steps N --learning-starts N --ks 'K ...' "
                         f"--batches 'B ...' --cleanrl DIR --files F --profile --against DIR [-- flags], got {message}")


def parse(argv):
    parser = Parser(prog="run.sh bench")
    for flag, default in (("--env", "Hopper-v4"), ("--ks", "1 2 4 8 16"), ("--batches", "100 256"),
                          ("--cleanrl", ""), ("--against", ""), ("--files", "td3")):
        parser.add_argument(flag, default=default)
    parser.add_argument("--profile", action="store_true")
    for flag, default in (("--rounds", 3), ("--steps", 1200), ("--learning-starts", 300)):
        parser.add_argument(flag, type=int, default=default)
    ours, extra = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    args = parser.parse_args(ours)
    if not all(k.isdigit() and int(k) > 0 for k in args.ks.split()) or not args.ks.split() or not args.batches.split():
        parser.error(f"--ks {args.ks!r} --batches {args.batches!r}")
    if args.against and not all((Path(args.against) / f"{name}.py").is_file() for name, _, _ in FILES):
        parser.error(f"--against {args.against!r}, a folder without the kit's ddpg.py, td3.py and ddpgpp.py")
    if not args.files.split() or set(args.files.split()) - set(CLEANRL_FILE):
        parser.error(f"--files {args.files!r}: some of ddpg td3 ddpgpp")
    args.extra, args.ks, args.batches = extra, [int(k) for k in args.ks.split()], args.batches.split()
    args.files = args.files.split()
    return args


def load(name):
    """An algorithm file by its name (the kit's) or its path (--against's), imported once."""
    if name not in modules:
        modules[name] = kit.load(name, "against" if name.endswith(".py") else "bench")
        warnings.simplefilter("ignore")  # (again: gymnasium sets its own filter on import)
    return modules[name]


def train(name, flags, total, out, log_every):
    """One quiet in-process run; returns its first seed's metrics rows."""
    argv = ["--env", A.env, "--total-timesteps", str(total), "--learning-starts", str(A.learning_starts),
            "--eval-every", str(10**9), "--eval-episodes", "1", "--log-every", str(log_every), "--no-save-model",
            "--output-dir", out, "--run-name", f"r{time.time_ns()}__s{{seed}}", *flags, *A.extra]
    with contextlib.redirect_stdout(io.StringIO()):
        run_dir = Path(load(name).main(argv)["run_dir"])
    with open(run_dir / "metrics.csv") as f:
        return list(csv.DictReader(f))


def seed_sps(name, flags, k, out):
    """Seed-steps per second after learning starts: K times the median step rate of the rows past the burn-in
    in a run of steps/K steps (at least 100), the first row and the last (which holds the final evaluation)
    left out."""
    n = max(100, A.steps // k)
    rows = train(name, flags + ["--num-seeds", str(k)], A.learning_starts + n, out, max(n // 6, 1))
    rows = [r for r in rows if int(r["step"]) > A.learning_starts]
    return k * statistics.median(float(r["sps"]) for r in rows[1:-1] or rows)


CLEANRL_FILE = {"ddpg": "ddpg", "td3": "td3", "ddpgpp": "td3"}  # each kit file's CleanRL counterpart (DDPG++: twin Q)


def cleanrl_command(batch, algo="td3", one_thread=False):
    """CleanRL's file of algo (ddpg, td3) as its README runs it (from its checkout, its own venv and packages), at the
    kit's env, batch and learning starts; and the environment its process gets: the user's, none of the kit's (with
    one_thread, OMP_NUM_THREADS=1: torch's threads one, as a user sets it to run several side by side)."""
    root, name = Path(A.cleanrl), f"{algo}_continuous_action.py"
    script = next(p for p in (root / "cleanrl" / name, root / name) if p.is_file())
    return ([str(root / ".venv" / "bin" / "python"), str(script), "--env-id", A.env, "--learning-starts",
             str(A.learning_starts), "--batch-size", batch, "--no-cuda"],
            {**USER_ENV, "PYTHONPATH": str(root), **({"OMP_NUM_THREADS": "1"} if one_thread else {})})


def kit_command(batch, k, name="td3"):
    """A kit file as its user runs it (this Python, the user's environment: the file sets its own), K seeds, the
    same env, batch and learning starts; no evaluation but the final one (of one episode) and no model.pt, as
    CleanRL's."""
    return ([sys.executable, str(kit.ROOT / f"{name}.py"), "--env", A.env, "--learning-starts", str(A.learning_starts),
             "--batch-size", batch, "--num-seeds", str(k), "--eval-every", str(10**9), "--eval-episodes", "1",
             "--no-save-model", "--output-dir", "runs"], USER_ENV)


def process_rate(command, seeds, steps):
    """Seed-steps per second of a whole program as its user times it: the wall times of two runs of one command
    that differ only in --total-timesteps (learning starts + 300, and `steps` more)."""
    cmd, env = command
    times = []
    for total in (A.learning_starts + 300, A.learning_starts + 300 + steps):
        with tempfile.TemporaryDirectory() as cwd:
            t = time.perf_counter()
            done = subprocess.run([*cmd, "--total-timesteps", str(total)], cwd=cwd, env=env, capture_output=True)
            if done.returncode:
                sys.exit(f"bench: {' '.join(cmd)} failed: {done.stderr.decode()[-2000:]}")
            times.append(time.perf_counter() - t)
    return seeds * steps / (times[1] - times[0])


def compare_with_cleanrl():
    """--cleanrl: CleanRL's files (as run, and at one thread) and each of --files one seed at each batch, then each at
    K = max(--ks) at the first batch, round-robin; each rate, and each over its CleanRL counterpart's (as run, and at
    one thread) at the same batch within each round."""
    k, clean = max(A.ks), "CleanRL {}_continuous_action.py".format
    cleanrls = sorted({CLEANRL_FILE[f] for f in A.files})
    runs = [run for b in A.batches for run in [  # at each batch CleanRL's files, then the kit's, in turn
        *[(f"{clean(algo)}, batch {b}", cleanrl_command(b, algo), 1, 2 * A.steps, b, algo) for algo in cleanrls],
        *[(f"{clean(algo)} at OMP_NUM_THREADS=1, batch {b}", cleanrl_command(b, algo, one_thread=True), 1,
           2 * A.steps, b, algo) for algo in cleanrls],
        *[(f"{f}.py, batch {b}", kit_command(b, 1, f), 1, 2 * A.steps, b, CLEANRL_FILE[f]) for f in A.files]]]
    b = A.batches[0]
    runs += [(f"{f}.py --num-seeds {k}, batch {b}", kit_command(b, k, f), k, max(2 * A.steps // k, 100), b,
              CLEANRL_FILE[f]) for f in A.files] * (k > 1)
    rates = {label: [] for label, *_ in runs}
    for i in range(A.rounds):
        for label, command, seeds, steps, *_ in runs:
            rates[label].append(process_rate(command, seeds, steps))
            print(f"round {i + 1}/{A.rounds}: {label}: {rates[label][-1]:.0f} seed-steps/s", file=sys.stderr)
    print(f"\n{A.env}, whole processes, each in its own Python and environment: seed-steps per second of the update "
          f"phase (two budgets, learning starts {A.learning_starts}), {A.rounds} rounds, median (min-max); over "
          "its CleanRL counterpart at the same batch, as run and at one thread, the median (min-max) of the rounds' "
          "ratios:\n")
    print("| program | seed-steps/s | over CleanRL's | over CleanRL's at one thread |\n| --- | ---: | ---: | ---: |")
    for label, _, _, _, b, algo in runs:
        values, cells = rates[label], []
        for base in (f"{clean(algo)}, batch {b}", f"{clean(algo)} at OMP_NUM_THREADS=1, batch {b}"):
            ratios = sorted(x / y for x, y in zip(values, rates[base]))
            cells.append(f"{statistics.median(ratios):.2f}x ({ratios[0]:.2f}-{ratios[-1]:.2f})")
        print(f"| {label} | {statistics.median(values):.0f} ({min(values):.0f}-{max(values):.0f}) | "
              + " | ".join(cells) + " |")


def profile_step():
    """--profile: where a step's time goes, per file, batch and K, at the file's threads for K seeds: the env steps,
    acting, storing and sampling, and the update (the mean of a critic-only one and one with the actor, as at policy
    frequency 2), in ms per step; and the update's shares by torch.profiler's self time: matmuls, Adam, the rest."""
    print(f"\n{A.env}: ms per step of K seeds (the env steps, acting, storing, sampling, the update) and the update's "
          "shares of torch.profiler's self CPU time\n")
    print("| file | batch | K | threads | env steps | act | store + sample | update | matmul | Adam | rest |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for b, (name, flags, label), k in ((b, f, k) for b in A.batches for f in FILES for k in A.ks):
        print(f"| {label} | {b} | {k} | " + " | ".join(profile_row(load(name), flags, int(b), k)) + " |", flush=True)


def ms(f, n=200):
    """f's mean wall time in ms over n calls, after 20 unmeasured."""
    for _ in range(20):
        f()
    t = time.perf_counter()
    for _ in range(n):
        f()
    return 1e3 * (time.perf_counter() - t) / n


def profile_row(m, flags, batch_size, k):
    """--profile's cells for file m: threads, the phases' ms, the update's shares."""
    import numpy as np
    from torch.profiler import profile
    groups = {"matmul": ("aten::bmm", "aten::baddbmm", "aten::mm", "aten::addmm"),
              "Adam": ("Optimizer.step#Adam.step", "aten::_fused_adam_", "Optimizer.zero_grad#Adam.zero_grad")}
    args = m.parse_args(["--env", A.env, "--batch-size", str(batch_size), "--num-seeds", str(k), *flags, *A.extra])
    m.set_up_torch(args)
    envs = [m.make_env(A.env) for _ in range(k)]
    for i, env in enumerate(envs):
        env.reset(seed=i), env.action_space.seed(i)
    space, obs_dim = envs[0].action_space, envs[0].observation_space.shape[0]
    rngs = [torch.Generator().manual_seed(i) for i in range(k)]
    agent = m.make_agent(args, obs_dim, space.shape[0], space.low, space.high, rngs)
    buffer = m.ReplayBuffer(k, 10_000, obs_dim, space.shape[0], torch.device("cpu"))
    obs, zeros = np.stack([env.reset()[0] for env in envs]), np.zeros(k)

    def env_steps():
        for env in envs:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()

    def store():
        buffer.add(obs, np.zeros((k, space.shape[0])), zeros, zeros, obs)
    for _ in range(2000):
        store()
    batch = buffer.sample(batch_size, rngs)
    update = ms(lambda: [m.update(agent, batch, actor, args, rngs) for actor in (False, True)], 100) / 2
    with profile() as prof:
        for i in range(50):
            m.update(agent, batch, i % 2 == 1, args, rngs)
    self_time = {e.key: e.self_cpu_time_total for e in prof.key_averages()}
    shares = {g: sum(self_time.get(key, 0) for key in keys) / sum(self_time.values()) for g, keys in groups.items()}
    act = ms(lambda: m.act(agent.actor, obs, 0.1, rngs))
    return [str(torch.get_num_threads()), f"{ms(env_steps):.3f}", f"{act:.3f}",
            f"{ms(lambda: (store(), buffer.sample(batch_size, rngs))):.3f}", f"{update:.3f}",
            f"{shares['matmul']:.0%}", f"{shares['Adam']:.0%}", f"{1 - sum(shares.values()):.0%}"]


def flush_ab(on, out):
    """td3.py, batch 100, one seed: the step rate of its second --steps after the burn-in (when Adam's moments of
    dead units have had time to decay), with denormals flushed (as the files do) or not."""
    real = torch.set_flush_denormal
    torch.set_flush_denormal = lambda flag: real(on)
    try:
        rows = train("td3", ["--batch-size", "100"], A.learning_starts + 2 * A.steps, out, max(A.steps // 4, 1))
    finally:
        torch.set_flush_denormal = real
    return statistics.median(float(r["sps"]) for r in rows[:-1] if int(r["step"]) > A.learning_starts + A.steps)


def measure(configs):
    """Every configuration's seed-steps per second in each round, the denormal A/B, and the matmul FLOPs of a
    seed-step (two short single-seed runs, per extra step)."""
    sps, denormal = {(label, b, k): [] for _, _, label, b, k in configs}, {True: [], False: []}
    flops = {}
    swapped = [c for pair in zip(configs[1::2], configs[::2]) for c in pair]  # (--against: theirs first)
    with tempfile.TemporaryDirectory() as out:
        for i in range(A.rounds):  # round-robin, so that the machine's drift reaches every configuration alike
            for name, flags, label, b, k in swapped if A.against and i % 2 else configs:
                sps[label, b, k].append(seed_sps(name, flags, k, out))
                print(f"round {i + 1}/{A.rounds}: {label} batch {b} K={k}: {sps[label, b, k][-1]:.0f} seed-steps/s",
                      file=sys.stderr)
            for on in (True, False):
                denormal[on].append(flush_ab(on, out))
        for name, flags, label, b, _ in configs:
            if (label, b) not in flops and not label.startswith("against "):  # (the same FLOPs as this checkout's)
                counts = []
                for total in (A.learning_starts + 10, A.learning_starts + 30):
                    with FlopCounterMode(display=False) as counter:
                        train(name, flags, total, out, 10)
                    counts.append(counter.get_total_flops())
                flops[label, b] = (counts[1] - counts[0]) / 20
    return sps, denormal, flops


def print_against(sps):
    """Each configuration's seed-steps per second over that of --against's files, the median of the ratios within
    a round (the drift cancels), and the range of those ratios."""
    print(f"\nthis checkout over --against {A.against}: seed-steps per second, median (min-max) of the ratios within "
          "each round:\n")
    print("| file | batch | " + " | ".join(f"K={k}" for k in A.ks) + " |")
    print("| --- | ---: | " + " | ".join("---:" for _ in A.ks) + " |")
    for b in A.batches:
        for _, _, label in FILES:
            ratios = [sorted(x / y for x, y in zip(sps[label, b, k], sps["against " + label, b, k])) for k in A.ks]
            print(f"| {label} | {b} | " + " | ".join(f"{statistics.median(r):.3f} ({r[0]:.3f}-{r[-1]:.3f})"
                                                    for r in ratios) + " |")


def print_table(sps, flops):
    med = {key: statistics.median(v) for key, v in sps.items()}
    print(f"\n{A.env}, {A.rounds} rounds, each run {A.steps}/K steps (at least 100) after {A.learning_starts} random "
          f"ones; torch {torch.__version__}, {torch.get_num_threads()} threads. Seed-steps per second (K x steps per "
          "second), median (min-max) of the rounds:\n")
    print("| file | batch | MFLOP / seed-step | " + " | ".join(f"K={k}" for k in A.ks) + " | best / K=1 |")
    print("| --- | ---: | ---: | " + " | ".join("---:" for _ in A.ks) + " | ---: |")
    for b in A.batches:
        for _, _, label in FILES:
            cells = [f"{med[label, b, k]:.0f} ({min(sps[label, b, k]):.0f}-{max(sps[label, b, k]):.0f})" for k in A.ks]
            best = max(A.ks, key=lambda k: med[label, b, k])
            print(f"| {label} | {b} | {flops[label, b] / 1e6:.0f} | " + " | ".join(cells)
                  + f" | {med[label, b, best] / med[label, b, A.ks[0]]:.2f} (K={best}) |")
    print()
    for b in A.batches:  # the classifier's cost: the ratio within each round, so that drift cancels
        costs = []
        for k in A.ks:
            paired = sorted(a / p - 1 for a, p in zip(sps["ddpgpp.py", b, k], sps["ddpgpp.py --propensity", b, k]))
            costs.append(f"K={k} {100 * statistics.median(paired):.0f} %")
        print(f"batch {b}: --propensity adds to ddpgpp.py's step: " + ", ".join(costs)
              + " (median of the paired rounds)")
    return med


def per_seed_streams(med):
    """A step's draws with one generator per seed (minibatch indices, exploration noise, target noise; the
    files' per-seed draw, torch.randn of each seed's generator stacked) timed alone, against one generator
    drawing the same numbers for the whole stack."""
    line = []
    for k in A.ks:
        rngs, shared = [torch.Generator().manual_seed(s) for s in range(k)], torch.Generator().manual_seed(0)

        def per_seed(rngs=rngs):
            torch.stack([torch.randint(1000, (100,), generator=g) for g in rngs])
            torch.stack([torch.randn((3,), generator=g) for g in rngs])
            torch.stack([torch.randn((100, 3), generator=g) for g in rngs])

        def one_stream(k=k, shared=shared):
            torch.randint(1000, (k, 100), generator=shared)
            torch.randn(k, 3, generator=shared)
            torch.randn(k, 100, 3, generator=shared)

        times = [ms(f, 500) / 1e3 for f in (per_seed, one_stream)]
        step = k / med["td3.py", A.batches[0], k]
        line.append(f"K={k} {1e6 * times[0]:.0f} us ({1e6 * (times[0] - times[1]):+.0f} us against one stream, "
                    f"{100 * times[0] / step:.1f} % of td3.py's step)")
    print("per-seed random streams, a step's draws (indices, exploration and target noise, batch 100): "
          + "; ".join(line))


def main():
    if A.cleanrl:
        return compare_with_cleanrl()
    if A.profile:
        return profile_step()
    configs = [(name, flags + ["--batch-size", b], label, b, k)
               for b in A.batches for name, flags, label in FILES for k in A.ks]
    if A.against:  # each configuration beside the same one of --against's files, which goes first in odd rounds
        configs = [c for name, flags, label, b, k in configs
                   for c in [(name, flags, label, b, k), (f"{A.against}/{name}.py", flags, "against " + label, b, k)]]
    sps, denormal, flops = measure(configs)
    med = print_table(sps, flops)
    if A.against:
        print_against(sps)
    per_seed_streams(med)
    on, off = statistics.median(denormal[True]), statistics.median(denormal[False])
    by_round = ", ".join(f"{a / b:.2f}" for a, b in zip(denormal[True], denormal[False]))
    print(f"torch.set_flush_denormal(True): td3.py batch 100, one seed, steps {A.learning_starts + A.steps}-"
          f"{A.learning_starts + 2 * A.steps}: {on:.0f} SPS against {off:.0f} without ({on / off:.2f}x; by round: "
          f"{by_round})")


if __name__ == "__main__":
    A = parse(sys.argv[1:])
    main()
