"""./run.sh publish RUN_DIR ... RESULTS_DIR: each finished run as the repository keeps it.

RESULTS_DIR/runs/<run>/ gets its metrics.csv and its config.json with every path in it named relative to the
repository (RESULTS_DIR's parent): the run's own folder as RESULTS_DIR/runs, the algorithm file by its name, so that
the record means the same on any machine, and "git_commit": the kit's commit that started the run, from run.sh's
"# kit commit SHA" lines in its run.log (with "git_commits", every one in order, where its resumes ran another; left
out where run.log names none). RESULTS_DIR/policies/<run>.pt gets its final policy: what --eval-only needs
(the actor and its metadata; no buffer, critics or optimizer state), small enough to commit, with the kind of CPU that
made its final evaluation ("cpu") and a probe: the first PROBE observations of that evaluation's first episode, run
here, and the actions the policy takes at them, which any CPU reproduces to float tolerance; RESULTS_DIR/policies/
portable.json gets the return of its first evaluation episode in the portable mode (tools/portable.py), which every
CPU kind computes to the digit."""
import json
import os
import re
import shutil
import sys
from pathlib import Path

import kit
import portable

kit.require()
import numpy as np  # noqa: E402
import torch  # noqa: E402

KEEP = ("algo", "env", "hidden_size", "seed", "obs_dim", "act_dim", "step", "args", "actor")
PROBE = 50


def relative(value, prefixes):
    """value (a config: dicts, lists, strings) with each path under one of `prefixes` (absolute folder -> its name in
    the repository, "" for the repository itself) renamed, as a whole string or as a flag's "--name=PATH"."""
    if isinstance(value, dict):
        return {key: relative(v, prefixes) for key, v in value.items()}
    if isinstance(value, list):
        return [relative(v, prefixes) for v in value]
    if not isinstance(value, str):
        return value
    head, eq, path = value.partition("=") if value.startswith("--") else ("", "", value)
    for folder, name in prefixes:
        if path == folder or path.startswith(folder + "/"):
            return head + eq + (os.path.join(name, path[len(folder) + 1:]).rstrip("/") or ".")
    return value


def absolute_paths(value):
    """The strings in a config that name an absolute path (whole, or after a flag's "=")."""
    if isinstance(value, dict):
        return [p for v in value.values() for p in absolute_paths(v)]
    if isinstance(value, list):
        return [p for v in value for p in absolute_paths(v)]
    return [value] if isinstance(value, str) and re.search(r"(^|=)/", value) else []


def relative_config(config, runs, where=None):
    """A run's config (and each of its resumes') with its paths relative to the repository: the folder that held the
    run folder (`where`, and each segment's --output-dir) as `runs`, the algorithm file's folder (argv[0]'s) as the
    repository's root."""
    def segment(part):
        folders = [where, part["args"]["output_dir"], Path(part["args"]["output_dir"]).resolve()]
        prefixes = [(str(folder), runs) for folder in folders if folder and os.path.isabs(folder)]
        if part["argv"] and os.path.isabs(part["argv"][0]):
            prefixes.append((str(Path(part["argv"][0]).parent), ""))
        return relative({k: v for k, v in part.items() if k != "resumes"}, prefixes)
    return {**segment(config), **({"resumes": [segment(r) for r in config["resumes"]]} if "resumes" in config else {})}


def commits(run):
    """{"git_commit": the commit run.sh's first "# kit commit SHA" line in run/run.log names, and "git_commits": each
    one in order where a resume ran another}; {} where it names none (no run.log, a kit that was no git checkout)."""
    text = (run / "run.log").read_text(errors="replace") if (run / "run.log").is_file() else ""
    found = re.findall(r"^# kit commit ([0-9a-f]{7,64})$", text, re.M)  # ("unknown": no commit to name)
    return {} if not found else {"git_commit": found[0], **({"git_commits": list(dict.fromkeys(found))}
                                                            if len(set(found)) > 1 else {})}


def probe(ckpt):
    """The first PROBE observations of the final evaluation's first episode (seeded seed + 100), run here with the
    policy, and its actions at them: {"obs", "actions"} as float32 arrays."""
    module = kit.load(ckpt["algo"])
    env = module.make_env(ckpt["env"])
    actor = kit.actor(module, ckpt, env.action_space)
    obs, observations, actions = env.reset(seed=ckpt["seed"] + 100)[0], [], []
    while len(observations) < PROBE:
        action = module.act(actor, obs[None])[0]
        observations.append(obs), actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return {"obs": np.array(observations, np.float32), "actions": np.array(actions, np.float32)}


def publish(run, results):
    """One run folder into results/runs/<name> and results/policies/<name>.pt; a one-line refusal where it is not
    a finished run or its record would still name a path of this machine."""
    if not all((run / name).is_file() for name in ("config.json", "metrics.csv", "model.pt")):
        raise SystemExit(f"run.sh: error: {run} is not a run folder with config.json, metrics.csv and model.pt")
    config = relative_config(json.loads((run / "config.json").read_text()), f"{results.name}/runs",
                             str(run.resolve().parent))
    config = {**config, **commits(run)}
    left = absolute_paths(config)
    if left:
        raise SystemExit(f"run.sh: error: {run}/config.json names {left[0]}, outside its run's folder and the kit")
    (results / "runs" / run.name).mkdir(parents=True, exist_ok=True)
    (results / "runs" / run.name / "config.json").write_text(json.dumps(config, indent=2))
    shutil.copyfile(run / "metrics.csv", results / "runs" / run.name / "metrics.csv")
    ckpt = torch.load(run / "model.pt", map_location="cpu", weights_only=False)
    (results / "policies").mkdir(exist_ok=True)
    policy = results / "policies" / f"{run.name}.pt"
    torch.save({**{k: ckpt[k] for k in KEEP}, "cpu": ckpt.get("cpu"), "probe": probe(ckpt)}, policy)
    found = portable.record([policy], results)["returns"][policy.stem]
    print(f"{policy}: {ckpt['algo']}, {ckpt['env']}, seed {ckpt['seed']}, step {ckpt['step']}; "
          f"{results / 'runs' / run.name}; portable return {found:.2f} (policies/portable.json)")


if __name__ == "__main__":
    if len(sys.argv) < 3:
        raise SystemExit("run.sh: error: publish takes RUN_DIR ... RESULTS_DIR")
    *runs, out = map(Path, sys.argv[1:])
    for run in runs:
        publish(run, out)
