"""Tables and learning curves of the runs that run.sh (or the files themselves) wrote.

    python plot.py [--runs DIR] [--out results] [EXPERIMENT ...]

Reads DIR/*/config.json and metrics.csv, groups the runs by experiment (--exp-name), env and method
(from the run name <experiment>__<env>__<method...>__s<seed>, else the algorithm), and writes for
each experiment results/<experiment>.md (final deterministic eval return and mean training return
over the last 10 % of steps, mean +- population std over seeds and each seed's value, next to the
paper's numbers; the training wall time; for the methods with propensity columns, the classifier's
accuracy, mean raw beta, mean beta~ and ESS over the last 10 % of steps and the coefficient of
variation of mean beta after the first 10 %, as the same summaries) and results/<experiment>.png
(eval-return curves, mean +- std over seeds; those four propensity quantities where there are
propensity runs; success rate where the env reports one). Partial sweeps work: the tables hold the
finished runs and say which runs are unfinished or missing.
Budgets: where an env has runs of several budgets (--total-timesteps), there is one table set (and
one eval-return panel per env) per budget B, largest first: the envs with runs of B, and every
method with runs of at least B there; a longer run counts as its first B steps (its rows up to
step B), marked with a dagger. Otherwise one table set, the steps column giving each env's budget.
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
# ddpgpp.py --propensity's columns of metrics.csv, each row the mean over the updates of its log interval:
# column, table title, what it is, panel title
PROPENSITY = [
    ("propensity_accuracy", "Propensity classifier accuracy", "Accuracy of the logistic classifier that tells the "
     "batch's buffer actions from the actor's actions at the same states (0.5: it cannot tell them apart, the "
     "paper's ideal)", "propensity classifier accuracy"),
    ("beta_mean", "Mean β (raw)", "Mean over the batch of the raw propensity β = exp(−(w·u + b)) at the buffer "
     "actions (the β of the paper's text on Fig. 4b)", r"mean $\beta$ (raw)"),
    ("beta_tilde_mean", "Mean β̃", "Mean over the batch of β̃, β min-max normalised over the batch to [0, 1]: the "
     "weights of the actor's update", r"mean $\tilde{\beta}$ (actor weights)"),
    ("ess", "Effective sample size (fraction of the batch)", "Kish effective sample size of the β̃ weights over the "
     "batch size n, (Σ β̃)² / (n Σ β̃²)", "ESS / batch size"),
]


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


def reached(metrics, total):
    """Whether metrics.csv ends at step `total` with an eval return there."""
    steps, evals = metrics["step"], metrics.get("eval_return", np.array([]))
    return len(steps) > 0 and steps[-1] == total and not math.isnan(evals[-1])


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
        steps = metrics["step"]
        runs.append({"name": folder.name, "exp": exp, "env": args["env"], "label": label, "seed": args["seed"],
                     "total": args["total_timesteps"], "metrics": metrics, "cut": False,
                     "finished": reached(metrics, args["total_timesteps"]),
                     "step": int(steps[-1]) if len(steps) else 0})
    return runs, problems


def at_budget(run, budget):
    """The run as a run of `budget` steps: a longer run cut to its rows up to step `budget` (the same
    computation as a run of that budget), finished if it has an eval at that step; cut: True."""
    if run["total"] == budget:
        return run
    keep = run["metrics"]["step"] <= budget
    metrics = {column: values[keep] for column, values in run["metrics"].items()}
    return {**run, "metrics": metrics, "total": budget, "cut": True, "finished": reached(metrics, budget)}


def table_sets(runs):
    """The budgets of the tables: a list of {env: budget} (the rows of one table set). One set when
    every env has a single budget; else one per budget, largest first, of the envs with runs of it."""
    budgets = defaultdict(set)
    for r in runs:
        budgets[r["env"]].add(r["total"])
    envs = sorted(budgets, key=env_key)
    if all(len(b) == 1 for b in budgets.values()):
        return [{env: max(budgets[env]) for env in envs}]
    return [{env: b for env in envs if b in budgets[env]} for b in sorted(set().union(*budgets.values()), reverse=True)]


# ---------------------------------------------------------------------------------------------
# Per-run numbers and their mean +- std over seeds
# ---------------------------------------------------------------------------------------------
def final(run, column):
    """The value of `column` at the last row of metrics.csv."""
    values = run["metrics"].get(column)
    return float(values[-1]) if values is not None and len(values) else math.nan


def has_propensity(run):
    """Whether metrics.csv has a propensity accuracy (a ddpgpp.py --propensity run past learning starts)."""
    return bool(np.isfinite(run["metrics"].get("propensity_accuracy", [np.nan])).any())


def after(run, share):
    """Which rows of metrics.csv lie after `share` of the run's steps (0.9: in its last 10 %)."""
    return run["metrics"]["step"] > share * run["total"]


def past(run, column, share):
    """The finite values of `column` in the rows after `share` of the run's steps."""
    values = run["metrics"].get(column, np.full(len(run["metrics"]["step"]), np.nan))[after(run, share)]
    return values[np.isfinite(values)]


def late_mean(run, column):
    """Mean of `column` over the rows in the last 10 % of steps that have a value."""
    values = past(run, column, 0.9)
    return float(values.mean()) if len(values) else math.nan


def variation(run, column="beta_mean"):
    """Coefficient of variation (%) of `column` over the rows after the first 10 % of steps: population std /
    mean."""
    values = past(run, column, 0.1)
    return float(values.std() / values.mean() * 100) if len(values) else math.nan


def late_train_return(run):
    """Mean training return over the last 10 % of steps, each row weighted by its train_episodes."""
    m = run["metrics"]
    late = after(run, 0.9) & ~np.isnan(m["train_return"]) & (m["train_episodes"] > 0)
    weights = m["train_episodes"][late]
    return float(np.sum(m["train_return"][late] * weights) / np.sum(weights)) if weights.sum() else math.nan


def wall_minutes(run):
    """Training wall time in minutes: the time column (seconds since the run's process started; a
    resume starts a new process and its clock at 0) summed over the processes, each up to its last row."""
    times = run["metrics"].get("time", np.array([]))
    times = times[~np.isnan(times)]
    if not len(times):
        return math.nan
    ends = times[:-1][np.diff(times) < 0]  # the last row of each process that a resume followed
    return float((ends.sum() + times[-1]) / 60)


def summary(values, scale=1.0, decimals=None):
    """'mean ± std (n=k): v1, v2, ...' of the finite values (given in seed order), population std
    (ddof=0); the values as integers, or with 1 decimal where all are below 100 in size, and mean and
    std with 1 decimal; all with `decimals` where given; '–' when there are none."""
    values = np.array([v * scale for v in values if not math.isnan(v)])
    if not len(values):
        return "–"
    places, mean_places = (decimals, decimals) if decimals is not None else (int(np.abs(values).max() < 100), 1)
    each = ", ".join(f"{v:.{places}f}" for v in values)
    return f"{values.mean():.{mean_places}f} ± {values.std():.{mean_places}f} (n={len(values)}): {each}"


def table(title, text, envs, labels, cells, paper=None, footnote=None):
    """A markdown table: one row per env, one column per method, the paper's number next to it;
    `footnote` under it where a cell has a dagger."""
    paper = paper or {}
    columns = []
    for label in labels:
        columns.append(label)
        if any((base(env), label) in paper for env in envs):
            columns.append(f"paper ({label})")
    rows = []
    for env, steps in envs.items():
        row = []
        for label in labels:
            row.append(cells(env, label))
            if f"paper ({label})" in columns:
                row.append(str(paper.get((base(env), label), "")))
        rows.append(f"| {env} | {steps} | " + " | ".join(row) + " |")
    lines = [f"## {title}", "", text, "", "| env | steps | " + " | ".join(columns) + " |",
             "|" + "---|" * (len(columns) + 2)] + rows
    if footnote and any("†" in row for row in rows):
        lines += ["", footnote]
    return lines + [""]


def grid(runs, envs):
    """The runs of one table set (envs: {env: budget}) per (env, label), in seed order: each env's
    runs of at least its budget, cut at it; and the labels that have runs there."""
    cells = defaultdict(list)
    for r in sorted(runs, key=lambda r: r["seed"]):
        if r["env"] in envs and r["total"] >= envs[r["env"]]:
            cells[r["env"], r["label"]].append(at_budget(r, envs[r["env"]]))
    return cells, sorted({label for _, label in cells}, key=label_key)


def missing(runs, envs, cells, labels, suffix):
    """Notes on the seeds that a (env, label) of the table set lacks: the seeds of the set's own runs
    (those of exactly an env's budget) that have no run folder of at least that budget; and on the
    longer runs that went past the budget without an eval at it."""
    seeds = {r["seed"] for r in runs if envs.get(r["env"]) == r["total"]}
    notes = [f"no eval at step {r['total']}: {r['name']}" for here in cells.values() for r in here
             if r["cut"] and r["step"] >= r["total"] and not r["finished"]]
    for env in envs:
        for label in labels:
            have = {r["seed"] for r in cells.get((env, label), [])}
            if have and seeds - have:
                notes.append(f"missing: {env} {label} seeds {', '.join(map(str, sorted(seeds - have)))}{suffix}")
    return notes


def tables(runs, envs, budget=None):
    """The tables of one table set (envs: {env: budget}); `budget`: the set's, for the titles and
    footnotes, None where there is a single set."""
    cells, labels = grid(runs, envs)
    done = {key: [r for r in here if r["finished"]] for key, here in cells.items()}
    at = f", {budget} steps" if budget else ""

    footnote = (f"† the first {budget} steps of the longer runs: their rows of metrics.csv up to step {budget} (same "
                f"flags and code as a run of {budget} steps, and the same computation where no resume fell mid-episode "
                "before it; one that did starts a new episode there)." if budget else None)

    def cell(value, scale=1.0, decimals=None):
        """A cell: the summary of value(run) over the finished runs, a dagger if a longer run is cut."""
        def text(env, label):
            here = done.get((env, label), [])
            values = summary([value(r) for r in here], scale, decimals)
            return values + " †" if values != "–" and any(r["cut"] for r in here) else values
        return text

    lines = table(f"Final evaluation return{at}",
                  "Deterministic evaluation return at the end of training (eval_return of the last row of "
                  "metrics.csv). Paper: Table 1 (10 seeds, 10M steps, Hopper 3M; Humanoid with propensity: its "
                  "propensity table), comparable only at that budget.",
                  envs, labels, cell(lambda r: final(r, "eval_return")), PAPER_RETURN, footnote)
    lines += table(f"Training return, last 10 % of steps{at}",
                   "Mean return of the training episodes (with exploration noise) that ended in the last 10 % of "
                   "steps, rows weighted by train_episodes: what CleanRL reports.",
                   envs, labels, cell(late_train_return), footnote=footnote)
    if any(not math.isnan(wall_minutes(r)) for here in cells.values() for r in here):
        lines += table(f"Training wall time (minutes){at}",
                       "The time column of metrics.csv (seconds since the run's process started) summed over the "
                       "processes of a resumed run, each to its last row (a stop loses at most one log interval): "
                       "training, evaluation and checkpoints, under whatever else ran on the machine. Seeds packed "
                       "in one process (--num-seeds) share it.", envs, labels, cell(wall_minutes), footnote=footnote)
    if any(not math.isnan(final(r, "eval_success")) for here in cells.values() for r in here):
        lines += table(f"Final success rate (%){at}", "Share of the final evaluation episodes that succeeded. "
                       "Paper: ADROIT door success rate.", envs, labels,
                       cell(lambda r: final(r, "eval_success"), 100.0), PAPER_SUCCESS, footnote)
    lines += propensity_tables(cells, envs, labels, cell, at, footnote)
    return lines, missing(runs, envs, cells, labels, f" ({budget} steps)" if budget else "")


def propensity_tables(cells, envs, labels, cell, at, footnote):
    """The tables of the propensity columns, for the envs and labels with propensity runs (none without):
    each quantity over the last 10 % of steps, and the variation of mean beta after the first 10 %."""
    keys = [key for key, here in cells.items() if any(map(has_propensity, here))]
    if not keys:
        return []
    envs = {env: steps for env, steps in envs.items() if env in {e for e, _ in keys}}
    labels = [label for label in labels if label in {l for _, l in keys}]
    lines = []
    for column, title, what, _ in PROPENSITY:
        lines += table(f"{title}, last 10 % of steps{at}", f"{what}. Mean of the run's rows of metrics.csv in the last "
                       "10 % of steps (each row a mean over its log interval); 3 decimals.",
                       envs, labels, cell(lambda r, column=column: late_mean(r, column), decimals=3), footnote=footnote)
    return lines + table(
        f"Variation of mean β after the first 10 % of steps (%){at}",
        "Is β roughly constant during training, as in the paper's Fig. 4b (Humanoid)? The coefficient of variation "
        "of beta_mean over the run's rows of metrics.csv after the first 10 % of steps: their population std over "
        "their mean, in % (0: constant). It leaves out the start, where the classifier and the actor begin (the "
        "PNG's mean-β panel shows it), and, each row being a mean over its log interval, measures the drift between "
        "intervals, not the spread within a batch.", envs, labels, cell(variation), footnote=footnote)


def report(exp, runs, runs_dir):
    """The .md text of one experiment, and its notes on unfinished and missing runs."""
    sets = table_sets(runs)
    seeds = sorted({r["seed"] for r in runs})
    finished = sum(r["finished"] for r in runs)
    lines = [f"# {exp}", "", f"{len(runs)} runs in `{runs_dir}` ({finished} finished), seeds "
             f"{', '.join(map(str, seeds))}; budget: the steps column. Cells are mean ± population std (numpy's "
             "default, ddof=0) over the finished seeds, n = seeds, then each finished seed's value in seed order "
             "(integers; 1 decimal where all are below 100 in size).", ""]
    if len(sets) > 1:
        lines[-2] += (" One table set per budget, largest first; a run of a larger budget that has reached a "
                      "table's budget counts there with its values at that step (†).")
    notes = [f"unfinished: {r['name']} at step {r['step']} of {r['total']}" for r in runs if not r["finished"]]
    # one table set per budget (or a single one), each with its notes on missing seeds
    for envs in sets:
        more, missing_notes = tables(runs, envs, max(envs.values()) if len(sets) > 1 else None)
        lines += more
        notes += missing_notes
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


def panels_of(runs, sets):
    """The panels of the PNG, (env, title, column, scale, runs) each: eval return per env (per budget
    where there are several table sets), success rate and the propensity columns where there are data."""
    panels = []
    for env in sorted({r["env"] for r in runs}, key=env_key):
        here = [r for r in runs if r["env"] == env]
        # eval return: one panel per budget of the env (one per table set), the longer runs cut at it
        for envs in sets:
            if env in envs:
                cut = [at_budget(r, envs[env]) for r in here if r["total"] >= envs[env]]
                name = f"{env}, {envs[env]} steps" if len(sets) > 1 else env
                panels.append((name, "eval return", "eval_return", 1.0, cut))
        if any(np.isfinite(r["metrics"].get("eval_success", [np.nan])).any() for r in here):
            panels.append((env, "eval success rate (%)", "eval_success", 100.0, here))
        with_propensity = [r for r in here if has_propensity(r)]
        panels += [(env, title, column, 1.0, with_propensity) for column, _, _, title in PROPENSITY if with_propensity]
    return panels


def plot(exp, runs, path):
    """One panel of eval return per env; success rate and propensity panels where there are data."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print(f"plot.py: matplotlib is not installed, so no {path} (pip install matplotlib)", file=sys.stderr)
        return False
    sets = table_sets(runs)
    panels = panels_of(runs, sets)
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
    fig.suptitle(f"{exp}: mean ± std over seeds" + ("; longer runs cut at a panel's budget" if len(sets) > 1 else ""))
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
