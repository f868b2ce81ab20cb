"""Tables and learning curves of the runs that run.sh (or the files themselves) wrote.

    python plot.py [--runs DIR] [--out results] [EXPERIMENT ...]

Reads DIR/*/config.json and metrics.csv, groups the runs by experiment (--exp-name), env and method
(from the flags the run was made with, whatever its folder is named: the algorithm, then each flag that differs
from its file's default or from run.sh's per-env setting, as run.sh names its method folders: "ddpgpp propensity",
"ddpgpp learning-rate-1e-3"; see method), and writes for each experiment results/<experiment>.md (final
deterministic eval return, mean training return over the last 10 % of steps and the highest eval return, mean +-
population std over seeds and each seed's value, next to the paper's and the anchors' numbers; the training wall
time; for the methods with propensity columns, the classifier's accuracy, mean raw beta, mean beta~ and ESS over the
last 10 % of steps and the coefficient of variation of mean beta after the first 10 %, as the same summaries) and
results/<experiment>.png (eval-return curves, mean +- std over seeds; those four propensity quantities where there
are propensity runs; success rate where the env reports one). Partial sweeps work: the tables hold the
finished runs and say which runs are unfinished or missing.
Budgets: where an env has runs of several budgets (--total-timesteps), there is one table set (and
one eval-return panel per env) per budget B, largest first: the envs with runs of B, and every
method with runs of at least B there; a longer run counts as its first B steps (its rows up to
step B), marked with a dagger. Otherwise one table set, the steps column giving each env's budget.
Ranking (scipy only): under each score table (returns, success rate; each cell also gives the 95 %
bootstrap interval of its mean), each pair of methods on an env with P(X > Y) over seeds (ties count
half; Agarwal et al., "Deep RL at the Edge of the Statistical Precipice", NeurIPS 2021), the difference
of the means, both with 95 % bootstrap intervals, and the seeds per method that a two-sided Welch t-test
at 5 % with 80 % power would need at the observed difference and spreads (Colas, Sigaud, Oudeyer, "How
Many Random Seeds?", 2018); with several envs, the IQM of the scores normalised by TD3's mean per env
with its stratified-bootstrap interval. Percentile intervals (as rliable), always finite, from a seeded
generator: the pages are byte-identical when regenerated.
A page can take in another experiment's runs (COVERS): mujoco1m's has hopper's 1M runs of Hopper.
Needs numpy; matplotlib only for the PNG; scipy only for the ranking (without it the tables are written
and the page says what it left out). scipy.stats (bootstrap, whose samples resample independently: the
stratified bootstrap; t quantiles) rather than rliable: rliable 1.2.0 installs beside numpy 2.4 but its
`import rliable.library` fails inside arch 7.2 against pandas 3, and works only with pandas < 3 pinned.
"""
import argparse
import ast
import csv
import json
import math
import re
import sys
from collections import defaultdict
from decimal import Decimal
from functools import lru_cache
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
# The anchors' numbers at 1M steps, beside ours on the rows of that budget only: CleanRL's published TD3 and DDPG
# (training return) and the TD3 paper's Table 1 (highest evaluation over training)
ANCHOR_BUDGET = 1000000
CLEANRL = "its published TD3 and DDPG (3 seeds, training return, mean ± std; lr 3e-4, batch 256, 25k random steps)"
CLEANRL_TRAIN = {("Hopper", "td3"): "3135 ± 360", ("HalfCheetah", "td3"): "9583 ± 126",
                 ("Walker2d", "td3"): "4058 ± 659", ("Humanoid", "td3"): "5035 ± 22",
                 ("HalfCheetah", "ddpg"): "10374 ± 157", ("Hopper", "ddpg"): "1577 ± 819",
                 ("Walker2d", "ddpg"): "1240 ± 390", ("Humanoid", "ddpg"): "1700 ± 694"}
# The TD3 paper (Fujimoto, van Hoof, Meger, 2018, arXiv 1802.09477), Table 1: TD3 and its DDPG ("Our DDPG")
TD3_PAPER = ("its Table 1 (10 seeds, the max average return over 1M steps, ± one std over seeds; gym v1 tasks, "
             "lr 1e-3, batch 100; its own DDPG without a std)")
TD3_PAPER_MAX = {("HalfCheetah", "td3"): "9637 ± 859", ("Hopper", "td3"): "3564 ± 115",
                 ("Walker2d", "td3"): "4683 ± 540", ("Ant", "td3"): "4372 ± 1000", ("HalfCheetah", "ddpg"): "8577",
                 ("Hopper", "ddpg"): "1860", ("Walker2d", "ddpg"): "3098", ("Ant", "ddpg"): "889"}
# run.sh's td3 at CleanRL's settings on HalfCheetah (mujoco1m's diagnostic arm): CleanRL's number beside it too
CLEANRL_TRAIN["HalfCheetah", "td3 learning-rate-3e-4 batch-size-256 learning-starts-25000"] = CLEANRL_TRAIN[
    "HalfCheetah", "td3"]
# Pages that take in other experiments' runs: experiment -> the budget, envs and methods of its page, and
# the envs some of whose methods' runs come from another experiment (env -> that experiment and those methods);
# its own runs all count
COVERS = {"mujoco1m": {"budget": 1000000, "envs": ("HalfCheetah-v4", "Walker2d-v4", "Hopper-v4", "Humanoid-v4",
                                                    "Ant-v4"),
                       "methods": ("ddpg", "td3", "ddpgpp", "ddpgpp propensity"),
                       "from": {"Hopper-v4": ("hopper", ("td3", "ddpgpp", "ddpgpp propensity"))}}}
# The methods' names in the README's table
NAMES = {"ddpg": "DDPG", "td3": "TD3", "ddpgpp": "DDPG++", "ddpgpp propensity": "DDPG++ `--propensity`"}
# The bootstrap: percentile intervals (BCa can fail or degenerate with 3 seeds), a fixed seed per interval
BOOTSTRAP = {"n_resamples": 9999, "confidence_level": 0.95, "method": "percentile"}
BOOTSTRAP_SEED = 0
ENV_ORDER = ["HalfCheetah", "Walker2d", "Hopper", "Humanoid", "Ant", "Swimmer"]
# The paper's budget per task (Appendix A: 10M steps, Hopper 3M), named beside a page's own
PAPER_STEPS = {env: 3000000 if env == "Hopper" else 10000000 for env in ENV_ORDER}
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


def budgets(runs):
    """Each env's budgets on a page and, for the paper's tasks, the paper's: "Humanoid-v4 300000 steps of the
    paper's 10000000"."""
    steps = defaultdict(set)
    for r in runs:
        steps[r["env"]].add(r["total"])
    return "; ".join(f"{env} {' and '.join(map(str, sorted(steps[env], reverse=True)))} steps"
                     + (f" of the paper's {PAPER_STEPS[base(env)]}" if base(env) in PAPER_STEPS else "")
                     for env in sorted(steps, key=env_key))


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


# The flags that never make another method: the run's seeds, env, budget, paths, resume, logging, evaluation cadence,
# checkpoints, device and speed
NOT_METHOD = {"seed", "num_seeds", "env", "total_timesteps", "output_dir", "run_name", "exp_name", "resume",
              "checkpoint", "eval_only", "stop_after_step", "log_every", "device", "threads", "check_resources",
              "save_model", "checkpoint_every", "save_buffer", "capture_video", "tensorboard", "track", "wandb_project",
              "compile", "cudagraphs", "torch_deterministic", "eval_every", "eval_episodes", "seed_given", "group"}


def run_sh_settings(env, total):
    """The flags that run.sh gives every run of `env` at budget `total` besides its method's (paper_settings: the
    paper's Appendix A), as flag -> (the values that name no method, whether the file's default is one of them): the
    burn-in, min(paper's learning starts, total / 10), that a run's budget sets (beside the file's default: a run made
    by hand with the file's is the same method), and Humanoid's learning rate 1e-4 (in place of the file's: a
    Humanoid run at another rate is a learning-rate arm, as mid's learning-rate-1e-3)."""
    paper_starts = 10000 if env.startswith(("HalfCheetah-", "Ant-")) else 1000
    settings = {"learning_starts": ((min(max(total // 10, 1), paper_starts),), True)}
    if env.startswith("Humanoid-"):
        settings["learning_rate"] = ((1e-4,), False)
    return settings


@lru_cache(maxsize=None)
def defaults(algo):
    """The flags of <algo>.py next to plot.py, in their order, with their defaults: read from its source text (the
    `name: type = flag(DEFAULT, ...)` lines of its dataclasses), nothing imported; {} without such a file."""
    try:
        tree = ast.parse((Path(__file__).resolve().parent / f"{algo}.py").read_text())
    except (OSError, SyntaxError, ValueError):
        return {}
    found = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef):
            for item in node.body:
                if (isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name)
                        and isinstance(item.value, ast.Call) and getattr(item.value.func, "id", None) == "flag"
                        and item.value.args):
                    try:
                        found.setdefault(item.target.id, ast.literal_eval(item.value.args[0]))
                    except ValueError:
                        pass
    return found


def number(value):
    """A flag's value as run.sh's run names write it: a float in the shorter of its plain and its exponent form (1e-3,
    3e-4, 0.2, 0.1), an integer as it is."""
    if not isinstance(value, float) or not math.isfinite(value):
        return str(value)
    d = Decimal(repr(value)).normalize()
    sign, digits, exponent = d.as_tuple()
    mantissa = str(digits[0]) + ("." + "".join(map(str, digits[1:])) if len(digits) > 1 else "")
    scientific = f"{'-' if sign else ''}{mantissa}e{exponent + len(digits) - 1}"
    return min(format(d, "f"), scientific, key=len)


def given_at(argv, names):
    """Flag name (of `names`, a file's flags) -> the index in argv of the last option that sets it (--name, --name=V,
    --no-name, or an abbreviation argparse takes): the order of a label's flags."""
    options = {"--" + name.replace("_", "-"): name for name in names}
    options.update({"--no-" + name.replace("_", "-"): name for name in names})
    at = {}
    for i, word in enumerate(argv):
        if not isinstance(word, str) or not word.startswith("--"):
            continue
        option = word.split("=", 1)[0]
        matched = [options[option]] if option in options else {n for o, n in options.items() if o.startswith(option)}
        if len(matched) == 1:
            at[next(iter(matched))] = i
    return at


def method(algo, args, argv=()):
    """A run's method (args and argv: its config's): the algorithm, then each flag but those of NOT_METHOD whose value
    differs from the file's default (and from what run.sh gives every run of that env and budget: run_sh_settings),
    as run.sh names its method folders (--propensity: propensity, --no-actor-min-q: no-actor-min-q, --learning-rate
    1e-3: learning-rate-1e-3), in the order the command line gave them (as run.sh gives a method's flags), the others
    after in the file's order. A flag the config lacks, or the file no longer has, names nothing."""
    baseline = {name: (default,) for name, default in defaults(algo).items() if name not in NOT_METHOD}
    if isinstance(args.get("env"), str) and isinstance(args.get("total_timesteps"), int):
        for name, (values, and_default) in run_sh_settings(args["env"], args["total_timesteps"]).items():
            if name in baseline:
                baseline[name] = values + (baseline[name] if and_default else ())
    same = lambda value, base: value == base and isinstance(value, bool) == isinstance(base, bool)
    differ = [name for name, values in baseline.items()
              if name in args and not any(same(args[name], value) for value in values)]
    at, order = given_at(argv, defaults(algo)), list(baseline)
    differ.sort(key=lambda name: (name not in at, at.get(name, 0), order.index(name)))
    tags = [("" if args[name] else "no-") + name.replace("_", "-") if isinstance(args[name], bool)
            else f"{name.replace('_', '-')}-{number(args[name])}" for name in differ]
    return " ".join([algo] + tags)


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
        argv = config.get("resumes", [config])[-1].get("argv") or []
        label = method(config["algo"], args, argv)
        steps = metrics["step"]
        pieces = [config, *config.get("resumes", [])]  # where and from what each process of the run came
        runs.append({"name": folder.name, "exp": exp, "env": args["env"], "label": label, "seed": args["seed"],
                     "total": args["total_timesteps"], "metrics": metrics, "cut": False,
                     "finished": reached(metrics, args["total_timesteps"]),
                     "step": int(steps[-1]) if len(steps) else 0, "resumes": len(pieces) - 1,
                     "commits": config.get("git_commits") or [c for c in [config.get("git_commit")] if c],
                     "cpus": list(dict.fromkeys(piece["cpu"] for piece in pieces if piece.get("cpu")))})
    # the same flags given in another order on the command line: the same method, the first run's label
    first = {}
    for r in runs:
        r["label"] = first.setdefault((r["label"].split()[0], frozenset(r["label"].split()[1:])), r["label"])
    return runs, problems


def source(exp, env, label):
    """The experiment whose runs of (env, method) experiment `exp`'s page shows: another one named in COVERS, else
    `exp` itself."""
    name, labels = COVERS.get(exp, {"from": {}})["from"].get(env, (exp, ()))
    return name if label in labels else exp


def runs_of(exp, runs):
    """The runs of experiment `exp`'s page: its own, and for a page of COVERS the other experiments' runs
    it takes in (those of its budget and methods on the envs it names)."""
    return [r for r in runs if r["exp"] == exp or (source(exp, r["env"], r["label"]) == r["exp"]
                                                   and r["total"] == COVERS[exp]["budget"])]


def not_begun(exp, runs):
    """Notes on the (env, method) pairs of a page of COVERS that have no runs yet."""
    if exp not in COVERS:
        return []
    have = {(r["env"], r["label"]) for r in runs}
    return [f"missing: {env} {label}: no runs yet ({source(exp, env, label)}__{env}__{label.replace(' ', '__')}__s*)"
            for env in COVERS[exp]["envs"] for label in COVERS[exp]["methods"] if (env, label) not in have]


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


def highest(run):
    """The highest eval_return of the run's rows (of a longer run cut to a budget: up to it)."""
    values = run["metrics"].get("eval_return", np.array([]))
    values = values[np.isfinite(values)]
    return float(values.max()) if len(values) else math.nan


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


# ---------------------------------------------------------------------------------------------
# Ranking: bootstrap intervals, probability of improvement, IQM, seeds needed (scipy.stats)
# ---------------------------------------------------------------------------------------------
def have_scipy():
    """Whether scipy.stats can be imported."""
    try:
        from scipy import stats  # noqa: F401
    except ImportError:
        return False
    return True


def versions():
    """The versions that make the page's numbers: 'scipy X, numpy Y'."""
    import scipy
    return f"scipy {scipy.__version__}, numpy {np.__version__}"


def mean(x, axis=-1):
    return np.mean(x, axis=axis)


def difference(x, y, axis=-1):
    """Mean of x minus mean of y."""
    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


def improvement(x, y, axis=-1):
    """P(X > Y): the mean over all pairs of a value of x and one of y of [x > y] + 1/2 [x = y]."""
    x, y = np.moveaxis(x, axis, -1)[..., :, None], np.moveaxis(y, axis, -1)[..., None, :]
    return np.mean((x > y) + 0.5 * (x == y), axis=(-2, -1))


def iqm(*samples, axis=-1):
    """Interquartile mean of all the samples' values together: scipy's trim_mean cutting 25 % at each end
    (int(n / 4) values; rliable's IQM)."""
    from scipy import stats
    return stats.trim_mean(np.concatenate(samples, axis=axis), 0.25, axis=axis)


def interval(samples, statistic):
    """The 95 % percentile bootstrap interval (lo, hi) of statistic(*samples), each sample resampled on its
    own (for several samples, the stratified bootstrap), from a generator of a fixed seed; None where a
    sample has fewer than two values. A percentile interval is always finite; where every resample gives
    the same value (identical values, every x above every y) it collapses to that point."""
    if any(len(sample) < 2 for sample in samples):
        return None
    from scipy import stats
    result = stats.bootstrap([np.asarray(sample, dtype=float) for sample in samples], statistic, vectorized=True,
                             rng=np.random.default_rng(BOOTSTRAP_SEED), **BOOTSTRAP)
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def seeds_needed(x, y, alpha=0.05, power=0.8):
    """Seeds per method that a two-sided Welch t-test at level `alpha` would need to tell x from y with
    probability `power`, were the true difference and spreads the observed ones (sample stds, ddof=1):
    Colas et al.'s N = (s_x² + s_y²) (t_{1-alpha/2} + t_power)² / difference², the t quantiles at the
    Welch-Satterthwaite degrees of freedom of N seeds each (2N - 2 where the stds are equal), iterated:
    the smallest N >= 2 that satisfies it, counting up from the normal quantiles' N (a lower bound).
    inf where the means are equal; 2 where both spreads are 0."""
    from scipy import stats
    delta = abs(np.mean(x) - np.mean(y))
    vx, vy = np.var(x, ddof=1), np.var(y, ddof=1)
    if delta == 0:
        return math.inf
    if vx + vy == 0:
        return 2

    def required(df):
        return (vx + vy) * (stats.t.ppf(1 - alpha / 2, df) + stats.t.ppf(power, df)) ** 2 / delta ** 2

    n = max(2, math.ceil((vx + vy) * (stats.norm.ppf(1 - alpha / 2) + stats.norm.ppf(power)) ** 2 / delta ** 2))
    while required((n - 1) * (vx + vy) ** 2 / (vx ** 2 + vy ** 2)) > n:
        n += 1
    return n


def bracket(bounds, places):
    """' [lo, hi]' with `places` decimals, '' for no interval."""
    return f" [{bounds[0]:.{places}f}, {bounds[1]:.{places}f}]" if bounds else ""


def places_of(values, decimals=None):
    """Decimals of a score: `decimals` where given, else 0, or 1 where all values are below 100 in size."""
    return decimals if decimals is not None else int(np.abs(values).max() < 100)


def summary(values, scale=1.0, decimals=None, ci=False):
    """'mean ± std (n=k): v1, v2, ...' of the finite values (given in seed order), population std
    (ddof=0); the values as integers, or with 1 decimal where all are below 100 in size, and mean and
    std with 1 decimal; all with `decimals` where given; '–' when there are none. With `ci`, the 95 %
    bootstrap interval of the mean after the std, '[lo, hi]' with the values' decimals (from 2 values)."""
    values = np.array([v * scale for v in values if not math.isnan(v)])
    if not len(values):
        return "–"
    places = places_of(values, decimals)
    mean_places = 1 if decimals is None else decimals
    each = ", ".join(f"{v:.{places}f}" for v in values)
    bounds = bracket(interval([values], mean), places) if ci else ""
    return f"{values.mean():.{mean_places}f} ± {values.std():.{mean_places}f}{bounds} (n={len(values)}): {each}"


def table(title, text, envs, labels, cells, paper=None, footnote=None, source="paper", budget=None):
    """A markdown table: one row per env, one column per method, the number of `source` (the paper's, by
    default) next to it, on the rows of `budget` steps only where one is given; `footnote` under it where a cell
    has a dagger."""
    paper = paper or {}
    quoted = lambda env, label: (base(env), label) in paper and budget in (None, envs[env])
    columns = []
    for label in labels:
        columns.append(label)
        if any(quoted(env, label) for env in envs):
            columns.append(f"{source} ({label})")
    rows = []
    for env, steps in envs.items():
        row = []
        for label in labels:
            row.append(cells(env, label))
            if f"{source} ({label})" in columns:
                row.append(str(paper[base(env), label]) if quoted(env, label) else "")
        rows.append(f"| {env} | {steps} | " + " | ".join(row) + " |")
    lines = section(title, text, ["env", "steps"] + columns, rows)
    if footnote and any("†" in row for row in rows):
        lines += [footnote, ""]
    return lines


def readme_table(exp, runs):
    """The table a COVERS page gives the README: a row per env, a column per method, each cell the final deterministic
    eval's mean over the finished seeds in integers and, with scipy, its 95 % bootstrap interval (from 2 seeds); the
    highest mean of the row in bold; '–' where a method has no finished run; a cell of fewer seeds than the table's
    most says how many."""
    cover = COVERS[exp]
    cells, _ = grid(runs, {env: cover["budget"] for env in cover["envs"]})
    scores = {env: {label: np.array([v for v in (final(r, "eval_return") for r in cells.get((env, label), [])
                                                 if r["finished"]) if not math.isnan(v)]) for label in cover["methods"]}
              for env in cover["envs"]}
    most = max(len(v) for row in scores.values() for v in row.values())
    rows = []
    for env, row in scores.items():
        best = max((v.mean() for v in row.values() if len(v)), default=None)
        texts = [("–" if not len(v) else (f"**{v.mean():.0f}**" if v.mean() == best else f"{v.mean():.0f}")
                  + (bracket(interval([v], mean), 0) if have_scipy() else "")
                  + (f" ({len(v)} of {most} seeds)" if 0 < len(v) < most else "")) for v in row.values()]
        rows.append(f"| {base(env)} | " + " | ".join(texts) + " |")
    return section(f"Summary, {cover['budget']} steps (the README's table)",
                   "Final deterministic evaluation return per task (rows) and method (columns): the mean over the "
                   "finished seeds and its 95 % bootstrap interval [lo, hi]; the best mean of each task in bold; "
                   "a cell of fewer seeds than the others says how many. "
                   "Seeds, spreads and each seed's value: the tables below.",
                   ["task", *(NAMES.get(label, label) for label in cover["methods"])], rows)


def section(title, text, columns, rows):
    """A titled markdown table: its title, text, header and rows."""
    return [f"## {title}", "", text, "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)] + rows + [""]


def provenance(runs):
    """Each run's kit commits, CPU kinds and resumes, as its config.json records them."""
    text = ("Each run's kit commit (several where a resume ran another; `run.sh publish` reads them from its run.log), "
            "the kind of CPU of each of its processes (config.json records it since commit e08e78c; for runs "
            "before it, the page's notes name the machine), and how often it was resumed from a checkpoint (one at "
            "an episode's end continues exactly; one mid-episode starts a new episode there).")
    rows = [f"| {r['name']} | {', '.join(c[:7] for c in r['commits']) or 'not recorded'} | "
            f"{'; '.join(r['cpus']) or 'not recorded'} | {r['resumes']} |"
            for r in sorted(runs, key=lambda r: natural(r["name"]))]
    return section("Provenance", text, ["run", "kit commit", "CPU kind", "resumes"], rows)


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


def pairs(title, envs, labels, values, decimals=None):
    """The pairs table of a score (values: {(env, label): the finished seeds' values}): on each env, each
    pair of its methods, X the later column (each variant of ddpgpp against plain ddpgpp)."""
    rows = []
    for env, steps in envs.items():
        here = [label for label in labels if len(values.get((env, label), []))]
        for i, y_label in enumerate(here):
            for x_label in here[i + 1:]:
                x, y = np.array(values[env, x_label]), np.array(values[env, y_label])
                places = places_of(np.concatenate([x, y]), decimals)
                need = seeds_needed(x, y) if min(len(x), len(y)) > 1 else None
                rows.append(f"| {env} | {steps} | {x_label} | {y_label} | {improvement(x, y):.2f}"
                            f"{bracket(interval([x, y], improvement), 2)} | {difference(x, y):.{places}f}"
                            f"{bracket(interval([x, y], difference), places)} | "
                            f"{'–' if need is None else '∞' if need == math.inf else need} |")
    text = ("Each pair of methods X, Y on an env. P(X > Y): the probability that a run of X ends above a run of Y, "
            "the mean over the pairs of a seed of X and a seed of Y of [x > y] + ½ [x = y] (Agarwal et al., 2021); "
            "X − Y: the difference of their means; each with its 95 % bootstrap interval (the seeds of X and of Y "
            "resampled independently; none from a single seed). Seeds: how many seeds per method a two-sided Welch "
            "t-test at 5 % with 80 % power would need to tell them apart, were the true difference and spreads the "
            "observed ones (sample stds; Colas et al., 2018; ∞: equal means): an estimate from these few seeds "
            "itself, but a number to set against the seeds here.")
    return section(f"{title}: pairs of methods", text, ["env", "steps", "X", "Y", "P(X > Y)", "X − Y",
                                                        "seeds needed"], rows) if rows else []


def aggregate(title, envs, labels, values):
    """The across-envs table of a score: per method with runs on every env of the table set where TD3 has a
    positive mean and every method with runs on several envs has run (the others named), the IQM of its runs'
    scores over those envs, each divided by TD3's mean on its env, with a stratified-bootstrap interval."""
    if len(envs) < 2:
        return []
    title = f"{title}: across envs"
    lacking = [env for env in envs if not len(values.get((env, "td3"), [])) or np.mean(values[env, "td3"]) <= 0]
    without = (f" Left out: {', '.join(lacking)}, where TD3, the normaliser, has no finished run or a mean not "
               "above 0." if lacking else "")
    envs = {env: steps for env, steps in envs.items() if env not in lacking}
    ran = {label: {env for env in envs if len(values.get((env, label), []))} for label in labels}
    partial = [env for env in envs if any(len(ran[label]) > 1 and env not in ran[label] for label in labels)]
    without += (f" Left out: {', '.join(partial)}, where a method with runs on other envs has no finished run yet, "
                "so that every method is averaged over the same envs." if partial else "")
    envs = {env: steps for env, steps in envs.items() if env not in partial}
    if len(envs) < 2:
        return [f"## {title}", "", f"No aggregate: fewer than two envs.{without}", ""]
    reference = {env: np.mean(values[env, "td3"]) for env in envs}
    rows, left_out = [], []
    for label in labels:
        samples = [np.array(values.get((env, label), [])) / reference[env] for env in envs]
        if not all(map(len, samples)):
            left_out.append(label)
            continue
        rows.append(f"| {label} | {iqm(*samples):.2f}{bracket(interval(samples, iqm), 2)} | "
                    f"{sum(map(len, samples))} |")
    text = (f"Over {', '.join(envs)} ({'/'.join(sorted({str(b) for b in envs.values()}))} steps): the IQM "
            "(interquartile mean, the mean of the middle half of the runs: scipy's trim_mean cutting 25 % at each "
            "end, as rliable) of all the method's runs, each run's score divided by TD3's mean on its env at this "
            "budget, so that TD3's mean is 1 on each env; its 95 % stratified-bootstrap interval (the runs resampled "
            "within each env independently, TD3's means held fixed). Only the methods with runs on every env"
            + (f"; left out: {', '.join(left_out)}." if left_out else ".") + without)
    return section(title, text, ["method", "IQM of score / TD3's mean", "runs"], rows)


def tables(runs, envs, budget=None, ranked=False):
    """The tables of one table set (envs: {env: budget}); `budget`: the set's, for the titles and
    footnotes, None where there is a single set; `ranked`: with the bootstrap intervals and, under each
    score table, its pairs of methods and its aggregate across envs."""
    cells, labels = grid(runs, envs)
    done = {key: [r for r in here if r["finished"]] for key, here in cells.items()}
    at = f", {budget} steps" if budget else ""
    anchored = ANCHOR_BUDGET in envs.values()  # rows at the anchors' budget: their numbers beside ours

    footnote = (f"† the first {budget} steps of the longer runs: their rows of metrics.csv up to step {budget} (same "
                f"flags and code as a run of {budget} steps, and the same computation where no resume fell mid-episode "
                "before it; one that did starts a new episode there)." if budget else None)

    def cell(value, scale=1.0, decimals=None, ci=False):
        """A cell: the summary of value(run) over the finished runs, a dagger if a longer run is cut."""
        def text(env, label):
            here = done.get((env, label), [])
            values = summary([value(r) for r in here], scale, decimals, ci)
            return values + " †" if values != "–" and any(r["cut"] for r in here) else values
        return text

    def scored(title, text, value, scale=1.0, paper=None, **source):
        """A score's table, cells with their bootstrap intervals where ranked, then its pairs and aggregate."""
        lines = table(title, text, envs, labels, cell(value, scale, ci=ranked), paper, footnote, **source)
        if not ranked:
            return lines
        values = {key: [v * scale for v in map(value, here) if not math.isnan(v)] for key, here in done.items()}
        return lines + pairs(title, envs, labels, values) + aggregate(title, envs, labels, values)

    lines = scored(f"Final evaluation return{at}",
                   "Deterministic evaluation return at the end of training (eval_return of the last row of "
                   "metrics.csv). Paper: Table 1 (10 seeds, 10M steps, Hopper 3M; Humanoid with propensity: its "
                   "propensity table), comparable only at that budget.",
                   lambda r: final(r, "eval_return"), paper=PAPER_RETURN)
    lines += scored(f"Training return, last 10 % of steps{at}",
                    "Mean return of the training episodes (with exploration noise) that ended in the last 10 % of "
                    "steps, rows weighted by train_episodes: what CleanRL reports."
                    + (f" CleanRL: {CLEANRL}, at {ANCHOR_BUDGET} steps." if anchored else ""),
                    late_train_return, paper=CLEANRL_TRAIN, source="CleanRL", budget=ANCHOR_BUDGET)
    lines += table(f"Highest evaluation return over training{at}",
                   "The highest deterministic evaluation return of the run's rows of metrics.csv (one every "
                   "--eval-every steps): the measure of the anchors that report a maximum over training."
                   + (f" TD3 paper: {TD3_PAPER}, at {ANCHOR_BUDGET} steps; a maximum of the seeds' mean curve is at "
                      "most the mean of the seeds' maxima given here." if anchored else ""),
                   envs, labels, cell(highest), TD3_PAPER_MAX, footnote, "TD3 paper", ANCHOR_BUDGET)
    if any(not math.isnan(wall_minutes(r)) for here in cells.values() for r in here):
        lines += table(f"Training wall time (minutes){at}",
                       "The time column of metrics.csv (seconds since the run's process started) summed over the "
                       "processes of a resumed run, each to its last row (a stop loses at most one log interval): "
                       "training, evaluation and checkpoints, under whatever else ran on the machine. Seeds packed "
                       "in one process (--num-seeds) share it.", envs, labels, cell(wall_minutes), footnote=footnote)
    if any(not math.isnan(final(r, "eval_success")) for here in cells.values() for r in here):
        lines += scored(f"Final success rate (%){at}", "Share of the final evaluation episodes that succeeded. "
                        "Paper: ADROIT door success rate.", lambda r: final(r, "eval_success"), 100.0, PAPER_SUCCESS)
    lines += propensity_tables(cells, envs, labels, cell, at, footnote)
    return lines, missing(runs, envs, cells, labels, f" ({budget} steps)" if budget else "")


def propensity_tables(cells, envs, labels, cell, at, footnote):
    """The tables of the propensity columns, for the envs and labels with propensity runs (none without):
    each quantity over the last 10 % of steps, and the variation of mean beta after the first 10 %."""
    keys = [key for key, here in cells.items() if any(map(has_propensity, here))]
    if not keys:
        return []
    envs = {env: steps for env, steps in envs.items() if env in {e for e, _ in keys}}
    labels = [label for label in labels if label in {name for _, name in keys}]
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
    lines = [f"# {exp}", "", f"{len(runs)} run{'s' * (len(runs) != 1)} in `{runs_dir}` ({finished} finished), seeds "
             f"{', '.join(map(str, seeds))}; budgets: {budgets(runs)}. Cells are mean ± population std (numpy's "
             "default, ddof=0) over the finished seeds, n = seeds, then each finished seed's value in seed order "
             "(integers; 1 decimal where all are below 100 in size).", ""]
    if len(sets) > 1:
        lines[-2] += (" One table set per budget, largest first; a run of a larger budget that has reached a "
                      "table's budget counts there with its values at that step (†).")
    if exp in COVERS:
        lines[-2] += "".join(f" With {other}'s runs of {env} at {COVERS[exp]['budget']} steps ({', '.join(labels)})."
                             for env, (other, labels) in COVERS[exp]["from"].items())
    # how the page ranks the methods, or the one line on what it left out without scipy
    ranked = have_scipy()
    lines += [("Ranking: score cells (returns, success rate) give after the std the 95 % bootstrap interval of the "
               "mean [lo, hi] (from 2 seeds); under each score table come its pairs of methods and, with several "
               "envs, its aggregate across envs. The intervals are percentile intervals (as rliable; BCa can fail or "
               "degenerate with 3 seeds; a percentile interval is always finite, and collapses to a point where "
               f"every resample gives the same value) of scipy.stats.bootstrap, {BOOTSTRAP['n_resamples']} "
               f"resamples from a generator of seed {BOOTSTRAP_SEED}: the page is the same when regenerated (with "
               f"{versions()}). With 3 "
               "seeds the interval of a mean is the seeds' range (one seed drawn three times has probability 1/27, "
               "above 2.5 %), and that of P(X > Y) mostly [0, 1]: 3 seeds rank little."
               if ranked else "scipy is not installed: no bootstrap intervals, pairs of methods or aggregates across "
               "envs on this page (pip install scipy)."), ""]
    lines += readme_table(exp, runs) if exp in COVERS else []
    notes = [f"unfinished: {r['name']} at step {r['step']} of {r['total']}" for r in runs if not r["finished"]]
    notes += not_begun(exp, runs)
    # one table set per budget (or a single one), each with its notes on missing seeds
    for envs in sets:
        more, missing_notes = tables(runs, envs, max(envs.values()) if len(sets) > 1 else None, ranked)
        lines += more
        notes += missing_notes
    lines += ["## Unfinished and missing runs", ""] + ([f"- {note}" for note in notes] or ["none"]) + [""]
    lines += provenance(runs)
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
    """A row of panels per env: its eval return (one per budget), and its success rate and propensity panels where
    there are data."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print(f"plot.py: matplotlib is not installed, so no {path} (pip install matplotlib)", file=sys.stderr)
        return False
    sets = table_sets(runs)
    rows = defaultdict(list)  # one row of panels per env
    for panel in panels_of(runs, sets):
        rows[panel[0].split(",")[0]].append(panel)
    cols = max(map(len, rows.values()))
    fig, axes = plt.subplots(len(rows), cols, figsize=(5 * cols, 3.6 * len(rows)), squeeze=False)
    labels = sorted({r["label"] for r in runs}, key=label_key)
    colors = {label: f"C{i}" for i, label in enumerate(labels)}
    placed = [(ax, panel) for axes_row, panels in zip(axes, rows.values()) for ax, panel in zip(axes_row, panels)]
    for ax in axes.flat:
        ax.set_visible(any(ax is used for used, _ in placed))
    for ax, (env, title, column, scale, here) in placed:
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
    fig.suptitle(f"{exp} ({budgets(runs)}): mean ± std over seeds"
                 + ("; longer runs cut at a panel's budget" if len(sets) > 1 else ""))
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
    experiments = args.experiments or sorted({r["exp"] for r in runs} | {exp for exp in COVERS if runs_of(exp, runs)})
    if not runs:
        raise SystemExit(f"plot.py: no runs (*/config.json) in {args.runs}")
    if not have_scipy():
        print("plot.py: scipy is not installed, so no bootstrap intervals, pairs of methods or aggregates "
              "(pip install scipy)", file=sys.stderr)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for exp in experiments:
        these = runs_of(exp, runs)
        if not these:
            print(f"{exp}: no runs in {args.runs}")
            continue
        text, notes = report(exp, these, args.runs)
        (out / f"{exp}.md").write_text(text)
        wrote = [str(out / f"{exp}.md")] + ([str(out / f"{exp}.png")] if plot(exp, these, out / f"{exp}.png") else [])
        finished = sum(r["finished"] for r in these)
        print(f"{exp}: {len(these)} run{'s' * (len(these) != 1)}, {finished} finished; wrote {', '.join(wrote)}")
        for note in notes:
            print(f"  {note}")


if __name__ == "__main__":
    main()
