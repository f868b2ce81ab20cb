"""run.sh's grid planner: each process of a grid sized by its algorithm file's parts (plan below: the planning API,
README: Sizing a run), and what that allows here: how many processes may run at once, or what a run refuses.

    python tools/plan.py OUTPUT_DIR JOBS 'PYTHON FILE.py FLAGS ...' ...     (one shell-quoted command per process)

Prints one line per process, "MEMORY DISK DEVICE" (peak bytes on its device, cpu or cuda; bytes its checkpoints
keep), then for a run here of at most JOBS processes at once: "jobs N" (as many at once as fit), "note TEXT" for
each thing to say, and "refuse TEXT" where it cannot run at all. Where the grid cannot be planned (a bad flag, a
Python without the kit's packages, a file without plan) it prints one line, "error REASON", and exits with 1."""
import shlex
import shutil
import sys
import warnings
from pathlib import Path

import kit

PARTS = ("parse_args", "make_env", "set_up_torch", "make_agent", "needs", "run_dirs", "free_memory")
MARGIN = 9  # tenths: a grid may plan to take 90 % of the free memory and disk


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
                warnings.simplefilter("ignore")  # (gymnasium sets its own filter on import)
        except Exception as error:  # noqa: BLE001
            raise SystemExit(f"{name} cannot be imported: {type(error).__name__}: {error}")
        module = modules[file]
        if not hasattr(module, "plan") and not all(hasattr(module, part) for part in PARTS):
            raise SystemExit(f"{name} has no plan(argv), nor the parts run.sh sizes a grid with ({', '.join(PARTS)}; "
                             "README: Sizing a run): is it an older copy?")
        try:
            plans.append(module.plan(argv) if hasattr(module, "plan") else plan(module, argv))
        except SystemExit as error:
            raise SystemExit(error.code if isinstance(error.code, str) else f"{name}: bad flags in {line}")
        except Exception as error:  # noqa: BLE001
            raise SystemExit(f"{name}'s plan(argv) failed: {type(error).__name__}: {error}")
    return plans


def plan(module, argv):
    """What the run of `argv` (the file's flags) would need, by the file's own parts, with neither a folder made nor a
    step taken: {"memory", "disk": its needs' peaks, "held": bytes its run folders' checkpoints hold now, "device":
    "cpu" or "cuda", "free_memory": bytes it may allocate there now (-1: unreadable)}. A file may define its own
    plan(argv) instead. Bad flags: SystemExit with the file's one-line error."""
    import torch
    args = module.parse_args(argv)
    env, device = module.make_env(args.env), module.set_up_torch(args)
    obs_dim, act_dim, space = env.observation_space.shape[0], env.action_space.shape[0], env.action_space
    agent = module.make_agent(args, obs_dim, act_dim, space.low, space.high, [torch.Generator()] * args.num_seeds)
    memory, disk = module.needs(args, agent, obs_dim, act_dim)
    held = sum(f.stat().st_size for d in module.run_dirs(args, range(args.seed, args.seed + args.num_seeds))
               for f in [*d.glob("buffer-*.npy"), d / "model.pt"] if f.is_file())
    free = module.free_memory(device) if device.type == "cpu" or torch.cuda.is_available() else {}
    return {"memory": memory, "disk": disk, "held": held, "device": device.type,
            "free_memory": min(free.values(), default=-1)}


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
        return jobs, notes, (f"the grid's checkpoints need {gb(need)} more disk (model.pt and replay buffer chunks of "
                             f"{len(plans)} processes, finished ones included), over 90 % of the {gb(free_disk)} free "
                             f"under {out}: use --output-dir on a larger disk, fewer --seeds, or -- --no-save-buffer")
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
