"""run.sh's grid planner: each process of a grid sized here (README: Sizing a run), from its flags and its env's
sizes, and what that allows on this machine: how many processes may run at once, or what a run refuses.

    python tools/plan.py OUTPUT_DIR JOBS 'PYTHON FILE.py FLAGS ...' ...     (one shell-quoted command per process)

A process's sizes (needs): at its peak, memory for its seeds' replay buffers (min(--buffer-size, --total-timesteps)
rows of 4 x (2 obs + act + 2) bytes each), one seed's rows more (a checkpoint clones a seed's rows as it writes
them) and 3 x its parameters' bytes (their gradients and Adam's two moments); disk for each seed's model.pt (its
rows and about 4 x its parameters: networks, targets, Adam's moments) twice, as a checkpoint writes every seed's new
file beside the old one before it renames any. What it may take (free_memory): on CUDA the GPU's free memory, else
the least of the host's MemAvailable, each cgroup (v2) limit above the process less its usage (less its inactive file
cache) and SLURM's allocation. It reads a file through its parts (PARTS), or its own plan(argv) where it has one.

Prints one line per process, "MEMORY DISK DEVICE" (peak bytes on its device, cpu or cuda; bytes its checkpoints
keep), then for a run here of at most JOBS processes at once: "jobs N" (as many at once as fit), "note TEXT" for
each thing to say, and "refuse TEXT" where it cannot run at all. Where the grid cannot be planned (a bad flag, a
Python without the kit's packages, a file without the parts) it prints one line, "error REASON", and exits with 1."""
import os
import re
import shlex
import shutil
import sys
from pathlib import Path

import kit

PARTS = ("parse_args", "make_env", "set_up_torch", "make_agent", "run_dirs")
MARGIN = 9  # tenths: a grid may plan to take 90 % of the free memory and disk
PROC, CGROUP = Path("/proc"), Path("/sys/fs/cgroup")  # where free_memory reads (the tests point them elsewhere)


def plan_all(lines):
    """Each command's plan, by its file's plan(argv) (each file imported once). Any failure: SystemExit with
    one line (a bad flag: the file's own), no traceback."""
    modules, plans = {}, []
    for line in lines:
        _, file, *argv = shlex.split(line)
        name = Path(file).name
        try:
            if file not in modules:
                modules[file] = kit.load(file, "plan")
                kit.quiet()  # (after the import: gymnasium sets its own filter on import)
        except Exception as error:  # noqa: BLE001
            raise SystemExit(f"{name} cannot be imported: {type(error).__name__}: {error}")
        module = modules[file]
        if not hasattr(module, "plan") and not all(hasattr(module, part) for part in PARTS):
            raise SystemExit(f"{name} has no plan(argv), nor the parts run.sh sizes a grid with ({', '.join(PARTS)}; "
                             "README: Sizing a run): is it one of the kit's files?")
        try:
            plans.append(module.plan(argv) if hasattr(module, "plan") else plan(module, argv))
        except SystemExit as error:
            raise SystemExit(error.code if isinstance(error.code, str) else f"{name}: bad flags in {line}")
        except Exception as error:  # noqa: BLE001
            raise SystemExit(f"{name}'s plan(argv) failed: {type(error).__name__}: {error}")
    return plans


def plan(module, argv):
    """What the run of `argv` (the file's flags) would need, by the file's parts, with neither a folder made nor a
    step taken: {"memory", "disk": its peaks (needs), "held": bytes its run folders' model.pt files hold now,
    "device": "cpu" or "cuda", "free_memory": bytes it may allocate there now (-1: unreadable)}. A file may define its
    own plan(argv) instead. Bad flags: SystemExit with the file's one-line error."""
    import torch
    args = module.parse_args(argv)
    env, device = module.make_env(args.env), module.set_up_torch(args)
    obs_dim, act_dim, space = env.observation_space.shape[0], env.action_space.shape[0], env.action_space
    agent = module.make_agent(args, obs_dim, act_dim, space.low, space.high, [torch.Generator()] * args.num_seeds)
    memory, disk = needs(args, agent, obs_dim, act_dim)
    held = sum(f.stat().st_size for d in module.run_dirs(args, range(args.seed, args.seed + args.num_seeds))
               for f in [d / "model.pt"] if f.is_file())
    free = free_memory(device) if device.type == "cpu" or torch.cuda.is_available() else {}
    return {"memory": memory, "disk": disk, "held": held, "device": device.type,
            "free_memory": min(free.values(), default=-1)}


def needs(args, agent, obs_dim, act_dim):
    """A run's peak bytes of memory (every seed's buffer rows, one seed's rows more as a checkpoint clones them,
    and the gradients and Adam's two moments of the parameters) and of disk (every seed's model.pt, its rows and
    about 4 x its parameters, twice: the last checkpoint's and the next's, all written before any is renamed)."""
    rows, row = min(args.buffer_size, args.total_timesteps), 4 * (2 * obs_dim + act_dim + 2)
    params = 4 * sum(p.numel() for net in (agent.actor, agent.critic) for p in net.parameters())  # every seed's
    buffers = args.num_seeds * rows * row
    return buffers + rows * row + 3 * params, 2 * (buffers + 4 * params)


def free_memory(device):
    """Bytes this process may still allocate, by what limits it: on CUDA {"GPU": the GPU's free memory}; else
    {"host": MemAvailable, "cgroup": the tightest limit less usage (less inactive file cache, which the kernel
    reclaims) of its cgroup (v2) and ancestors, "SLURM": SLURM's allocation (SLURM_MEM_PER_NODE, else per CPU x CPUs,
    in MB)}, each where it can be read."""
    if device.type == "cuda":
        import torch
        return {"GPU": torch.cuda.mem_get_info(device)[0]}

    def read(path, key=""):  # the number after `key` in a file, or None
        match = re.search(f"^{key}\\s*(\\d+)\\s", path.read_text() + " ", re.M) if path.is_file() else None
        return int(match[1]) if match else None
    cgroups = (PROC / "self/cgroup").read_text() if (PROC / "self/cgroup").is_file() else ""
    own = re.findall(r"^0::/(.*)$", cgroups, re.M)
    kb = read(PROC / "meminfo", "MemAvailable:")
    free = {} if kb is None else {"host": 1024 * kb}
    for folder in (CGROUP / up for up in ([Path(own[0]), *Path(own[0]).parents] if own else [])):
        limit, usage = read(folder / "memory.max"), read(folder / "memory.current")
        if limit is not None and usage is not None:
            spare = limit - usage + (read(folder / "memory.stat", "inactive_file") or 0)
            free["cgroup"] = min(free.get("cgroup", spare), spare)
    env = os.environ
    slurm = int(env.get("SLURM_MEM_PER_NODE", 0)) or int(env.get("SLURM_MEM_PER_CPU", 0)) * int(env.get(
        "SLURM_CPUS_ON_NODE", 1))
    return {**free, "SLURM": 2**20 * slurm} if slurm else free


def gb(n):
    return f"{n / 1e9:.2f} GB"


def verdict(plans, out, jobs):
    """The run's limits here: each process may need the grid's largest peak, and all those at once must fit in
    MARGIN of the free memory of their device; the grid's disk, finished runs included, in MARGIN of the free disk
    under `out`. Returns the processes at once, the notes, and the refusal (None: it may run)."""
    there = next(p for p in (Path(out), *Path(out).parents) if p.exists())
    free_disk, notes = shutil.disk_usage(there).free, []
    need = sum(p["disk"] for p in plans) - sum(p["held"] for p in plans)
    if need > free_disk * MARGIN // 10:
        return jobs, notes, (f"the grid's checkpoints need {gb(need)} more disk (each seed's model.pt, its replay "
                             f"buffer's rows inside, twice as it is replaced; {len(plans)} processes, finished ones "
                             f"included), over 90 % of the {gb(free_disk)} free under {out}: use --output-dir on a "
                             "larger disk, fewer --seeds, or -- --buffer-size N")
    for device, name in (("cpu", "memory"), ("cuda", "GPU memory")):
        on = [p for p in plans if p["device"] == device]
        if not on:
            continue
        largest, free = max(p["memory"] for p in on), min(p["free_memory"] for p in on)  # (-1: unreadable)
        if free < 0:
            notes.append(f"cannot read the free {name} here: the grid's is not checked")
            continue
        fits = free * MARGIN // 10 // largest
        if fits == 0:
            return jobs, notes, (f"a process of this grid needs {gb(largest)} of {name} at its peak, over 90 % of the "
                                 f"{gb(free)} free: use fewer --seeds-per-process, or -- --buffer-size N")
        if fits < jobs:
            notes.append(f"running {fits} processes at once, not {jobs}: each needs up to {gb(largest)} of {name}, "
                         f"{gb(free)} free")
            jobs = fits
    return jobs, notes, None


def main(out, jobs, lines):
    reason = kit.missing_packages()
    if reason:
        raise SystemExit(reason)
    plans = plan_all(lines)
    jobs, notes, refusal = verdict(plans, out, jobs)
    for p in plans:
        print(p["memory"], p["disk"], p["device"])
    print("jobs", jobs)
    for note in notes:
        print("note", note)
    if refusal:
        print("refuse", refusal)


if __name__ == "__main__":
    try:
        main(sys.argv[1], int(sys.argv[2]), sys.argv[3:])
    except SystemExit as error:
        if error.code:
            print("error", " ".join(str(error.code).split()))
        sys.exit(1 if error.code else 0)
    except Exception as error:  # noqa: BLE001 (any other failure of planning: one line, no traceback)
        print("error", f"the planner failed: {type(error).__name__}: {' '.join(str(error).split())}")
        sys.exit(1)
