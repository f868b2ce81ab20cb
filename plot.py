"""Tables and learning curves of the runs that run.sh (or the files themselves) wrote.

    python plot.py [--runs DIR] [--out results] [EXPERIMENT ...]

Reads DIR/*/config.json and metrics.csv, groups the runs by experiment (--exp-name), env and method
(from the run name <experiment>__<env>__<method...>__s<seed>, else the algorithm), and writes for
each experiment results/<experiment>.md (final deterministic eval return and mean training return
over the last 10 % of steps, mean +- population std over seeds, next to the paper's numbers) and
results/<experiment>.png (eval-return curves, mean +- std over seeds; propensity accuracy and mean
beta where there are propensity runs; success rate where the env reports one). Partial sweeps
work: the tables hold the finished runs and say which runs are unfinished or missing.
Needs numpy; matplotlib only for the PNG.
"""
import argparse
import csv
import json
import math
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

# The paper's numbers: Table 1 and the propensity table (eval return, 10 seeds, 10M steps, Hopper 3M)
# and the ADROIT door success rate (%)
PAPER_RETURN = {
    ("HalfCheetah", "ddpg"): 11262, ("HalfCheetah", "td3"): 12507, ("HalfCheetah", "ddpgpp"): 15342,
    ("Walker2d", "ddpg"): 2538, ("Walker2d", "td3"): 4753, ("Walker2d", "ddpgpp"): 5701,
    ("Hopper", "ddpg"): 1501, ("Hopper", "td3"): 2752, ("Hopper", "ddpgpp"): 2832,
    ("Humanoid", "ddpg"): 1898, ("Humanoid", "td3"): 5384, ("Humanoid", "ddpgpp"): 4331,
    ("Ant", "ddpg"): 758, ("Ant", "td3"): 5185, ("Ant", "ddpgpp"): 4404,
    ("Swimmer", "ddpg"): 141, ("Swimmer", "td3"): 107, ("Swimmer", "ddpgpp"): 134,
    ("Humanoid", "ddpgpp propensity"): 6384,
}
PAPER_SUCCESS = {("AdroitHandDoor", "td3"): 0, ("AdroitHandDoor", "ddpgpp"): 34}
ENV_ORDER = ["HalfCheetah", "Walker2d", "Hopper", "Humanoid", "Ant", "Swimmer"]
ALGO_ORDER = ["ddpg", "td3", "ddpgpp"]


def base(env):
    return env.split("-v")[0]


def natural(text):
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


def env_key(env):
    return (ENV_ORDER.index(base(env)) if base(env) in ENV_ORDER else len(ENV_ORDER), natural(env))


def label_key(label):
    algo = label.split()[0]
    return (ALGO_ORDER.index(algo) if algo in ALGO_ORDER else len(ALGO_ORDER), label != algo, natural(label))


# ---------------------------------------------------------------------------------------------
# Reading the runs
# ---------------------------------------------------------------------------------------------
def read_metrics(path):
    """metrics.csv as a dict of column -> float array (nan for empty cells); a partly written last
    line (of a run still going) is left out."""
    lines = Path(path).read_text().splitlines(keepends=True)
    rows = [row for row in csv.DictReader(line for line in lines if line.endswith("\n")) if row.get("step")]
    columns = rows[0].keys() if rows else ["step"]
    return {c: np.array([float(r[c]) if r.get(c) not in (None, "") else math.nan for r in rows]) for c in columns}


def load_runs(runs_dir):
    """One dict per run folder; the folders run.sh moved aside (.stale-*) are left out."""
    runs, problems = [], []
    for config_path in sorted(Path(runs_dir).glob("*/config.json")):
        folder = config_path.parent
        if ".stale-" in folder.name:
            continue
        try:
            config = json.loads(config_path.read_text())
            metrics = read_metrics(folder / "metrics.csv")
        except (OSError, ValueError) as error:
            problems.append(f"{folder.name}: unreadable ({error})")
            continue
        args = config.get("resumes", [config])[-1]["args"]  # a resumed run: its latest flags (and budget)
        exp = args.get("exp_name") or config["algo"]
        parts = folder.name.split("__")
        matches = len(parts) >= 4 and parts[0] == exp and parts[1] == args["env"] and parts[-1] == f"s{args['seed']}"
        label = " ".join(parts[2:-1]) if matches else config["algo"]
        steps, evals = metrics["step"], metrics.get("eval_return", np.array([]))
        finished = len(steps) > 0 and steps[-1] == args["total_timesteps"] and not math.isnan(evals[-1])
        runs.append({"name": folder.name, "exp": exp, "env": args["env"], "label": label, "seed": args["seed"],
                     "total": args["total_timesteps"], "metrics": metrics, "finished": finished,
                     "step": int(steps[-1]) if len(steps) else 0})
    return runs, problems


# ---------------------------------------------------------------------------------------------
# Per-run numbers and their mean +- std over seeds
# ---------------------------------------------------------------------------------------------
def final(run, column):
    """The value of `column` at the last row of metrics.csv."""
    values = run["metrics"].get(column)
    return float(values[-1]) if values is not None and len(values) else math.nan


def late_train_return(run):
    """Mean training return over the last 10 % of steps, each row weighted by its train_episodes."""
    m = run["metrics"]
    late = (m["step"] > 0.9 * run["total"]) & ~np.isnan(m["train_return"]) & (m["train_episodes"] > 0)
    weights = m["train_episodes"][late]
    return float(np.sum(m["train_return"][late] * weights) / np.sum(weights)) if weights.sum() else math.nan


def summary(values, scale=1.0):
    """'mean ± std (n=k)' of the finite values, population std; '–' when there are none."""
    values = np.array([v * scale for v in values if not math.isnan(v)])
    return f"{values.mean():.1f} ± {values.std():.1f} (n={len(values)})" if len(values) else "–"


def table(title, text, envs, labels, cells, paper=None):
    """A markdown table: one row per env, one column per method, the paper's number next to it."""
    paper = paper or {}
    columns = []
    for label in labels:
        columns.append(label)
        if any((base(env), label) in paper for env in envs):
            columns.append(f"paper ({label})")
    lines = [f"## {title}", "", text, "", "| env | steps | " + " | ".join(columns) + " |",
             "|" + "---|" * (len(columns) + 2)]
    for env, steps in envs.items():
        row = []
        for label in labels:
            row.append(cells(env, label))
            if f"paper ({label})" in columns:
                row.append(str(paper.get((base(env), label), "")))
        lines.append(f"| {env} | {steps} | " + " | ".join(row) + " |")
    return lines + [""]


def report(exp, runs, runs_dir):
    """The .md text of one experiment, and its notes on unfinished and missing runs."""
    envs = {env: max(r["total"] for r in runs if r["env"] == env) for env in sorted({r["env"] for r in runs}, key=env_key)}
    labels = sorted({r["label"] for r in runs}, key=label_key)
    done = defaultdict(list)
    for r in runs:
        if r["finished"]:
            done[r["env"], r["label"]].append(r)
    seeds = sorted({r["seed"] for r in runs})
    notes = [f"unfinished: {r['name']} at step {r['step']} of {r['total']}" for r in runs if not r["finished"]]
    for env in envs:
        for label in labels:
            have = {r["seed"] for r in runs if r["env"] == env and r["label"] == label}
            if have and set(seeds) - have:
                notes.append(f"missing: {env} {label} seeds {', '.join(map(str, sorted(set(seeds) - have)))}")

    def cells(column, scale=1.0):
        return lambda env, label: summary([final(r, column) for r in done[env, label]], scale)

    finished = sum(r["finished"] for r in runs)
    lines = [f"# {exp}", "", f"{len(runs)} runs in `{runs_dir}` ({finished} finished), seeds {', '.join(map(str, seeds))}; "
             "budget: the steps column. Cells are mean ± population std over the finished seeds, n = seeds.", ""]
    lines += table("Final evaluation return",
                   "Deterministic evaluation return at the end of training (eval_return of the last row of "
                   "metrics.csv). Paper: Table 1 (10 seeds, 10M steps, Hopper 3M; Humanoid with propensity: its propensity table), "
                   "comparable only at that budget.",
                   envs, labels, cells("eval_return"), PAPER_RETURN)
    lines += table("Training return, last 10 % of steps",
                   "Mean return of the training episodes (with exploration noise) that ended in the last 10 % of "
                   "steps, rows weighted by train_episodes: what CleanRL reports.",
                   envs, labels, lambda env, label: summary([late_train_return(r) for r in done[env, label]]))
    if any(not math.isnan(final(r, "eval_success")) for r in runs):
        lines += table("Final success rate (%)", "Share of the final evaluation episodes that succeeded. "
                       "Paper: ADROIT door success rate.", envs, labels, cells("eval_success", 100.0), PAPER_SUCCESS)
    lines += ["## Unfinished and missing runs", ""] + ([f"- {note}" for note in notes] or ["none"]) + [""]
    return "\n".join(lines), notes


# ---------------------------------------------------------------------------------------------
# Curves
# ---------------------------------------------------------------------------------------------
def curve(runs, column):
    """Steps, mean and std over the runs of `column`, at each step where at least one run has a value."""
    by_step = defaultdict(list)
    for r in runs:
        for step, value in zip(r["metrics"]["step"], r["metrics"].get(column, [])):
            if not math.isnan(value):
                by_step[step].append(value)
    steps = np.array(sorted(by_step))
    return steps, np.array([np.mean(by_step[s]) for s in steps]), np.array([np.std(by_step[s]) for s in steps])


def plot(exp, runs, path):
    """One panel of eval return per env; success rate and propensity panels where there are data."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print(f"plot.py: matplotlib is not installed, so no {path} (pip install matplotlib)", file=sys.stderr)
        return False
    panels = []
    for env in sorted({r["env"] for r in runs}, key=env_key):
        here = [r for r in runs if r["env"] == env]
        panels.append((env, "eval return", "eval_return", 1.0, here))
        if any(np.isfinite(r["metrics"].get("eval_success", [np.nan])).any() for r in here):
            panels.append((env, "eval success rate (%)", "eval_success", 100.0, here))
        with_propensity = [r for r in here if np.isfinite(r["metrics"].get("propensity_accuracy", [np.nan])).any()]
        if with_propensity:
            panels.append((env, "propensity classifier accuracy", "propensity_accuracy", 1.0, with_propensity))
            panels.append((env, "mean beta", "beta_mean", 1.0, with_propensity))
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.6 * rows), squeeze=False)
    labels = sorted({r["label"] for r in runs}, key=label_key)
    colors = {label: f"C{i}" for i, label in enumerate(labels)}
    for ax, (env, title, column, scale, here) in zip(axes.flat, panels):
        for label in labels:
            steps, mean, std = curve([r for r in here if r["label"] == label], column)
            if len(steps):
                n = len({r["seed"] for r in here if r["label"] == label})
                ax.plot(steps, mean * scale, color=colors[label], label=f"{label} (n={n})")
                ax.fill_between(steps, (mean - std) * scale, (mean + std) * scale, color=colors[label], alpha=0.2)
        if column == "propensity_accuracy":
            ax.axhline(0.5, color="gray", linestyle="--", linewidth=0.8)  # the ideal accuracy (the paper)
        ax.set_title(f"{env}: {title}", fontsize=10)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    fig.suptitle(f"{exp}: mean ± std over seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("experiments", nargs="*", help="experiments to report (default: every one found)")
    parser.add_argument("--runs", default="runs", help="folder of the run folders")
    parser.add_argument("--out", default="results", help="folder for <experiment>.md and .png")
    args = parser.parse_args(argv)
    runs, problems = load_runs(args.runs)
    for problem in problems:
        print(f"skipped {problem}")
    experiments = args.experiments or sorted({r["exp"] for r in runs})
    if not runs:
        raise SystemExit(f"plot.py: no runs (*/config.json) in {args.runs}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for exp in experiments:
        these = [r for r in runs if r["exp"] == exp]
        if not these:
            print(f"{exp}: no runs in {args.runs}")
            continue
        text, notes = report(exp, these, args.runs)
        (out / f"{exp}.md").write_text(text)
        wrote = [str(out / f"{exp}.md")] + ([str(out / f"{exp}.png")] if plot(exp, these, out / f"{exp}.png") else [])
        print(f"{exp}: {len(these)} runs, {sum(r['finished'] for r in these)} finished; wrote {', '.join(wrote)}")
        for note in notes:
            print(f"  {note}")


if __name__ == "__main__":
    main()
