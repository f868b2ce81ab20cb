"""plot.py on a tiny synthetic runs/ folder: the numbers in the tables (mean ± std, then each
seed's value), the notes on missing and unfinished runs, the tables per budget of an experiment
with several budgets, the propensity diagnostics, the PNG; the ranking statistics (bootstrap
intervals, P(X > Y), IQM, seeds needed) against small cases computed by hand, the page without
scipy, the byte-identical regeneration, a page that takes in another experiment's runs, and each run's
method from the flags it was made with, whatever its folder is named."""
import dataclasses
import importlib.util
import json
import math
import os
import re
import shlex
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from algo_helpers import run_child
from conftest import load

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = ("step,time,sps,train_return,train_length,train_episodes,eval_return,eval_std,eval_success,critic_loss,"
           "actor_loss,q_mean,propensity_accuracy,beta_mean,beta_tilde_mean,ess").split(",")

# The header of the README's table of the tasks at 1M, the first table of a COVERS page
README_TABLE = "| task | DDPG | TD3 | DDPG++ | DDPG++ `--propensity` |"


# The flags of the methods the tests' run names give (run.sh's flag tags): the args that make them
TAGS = {"propensity": {"propensity": True}, "learning-rate-1e-3": {"learning_rate": 1e-3},
        "policy-noise-0.2": {"policy_noise": 0.2}, "no-actor-min-q": {"actor_min_q": False}}


def flags_of(label):
    """The args of a method's label ("ddpgpp learning-rate-1e-3"): those of its flag tags."""
    return {key: value for tag in label.split()[1:] for key, value in TAGS[tag].items()}


def write_run(runs, name, algo, seed, rows, exp="quick", env="Hopper-v4", total=1000, flags=None):
    """A run folder as the files write it: config.json (its args: the run's env, seed, budget and names, and `flags`,
    the method's) and metrics.csv (rows: dicts of columns)."""
    folder = runs / name
    folder.mkdir(parents=True)
    args = {"env": env, "seed": seed, "total_timesteps": total, "exp_name": exp, "run_name": name, **(flags or {})}
    (folder / "config.json").write_text(json.dumps({"algo": algo, "args": args}))
    lines = [",".join(COLUMNS)] + [",".join(str(row.get(c, "")) for c in COLUMNS) for row in rows]
    (folder / "metrics.csv").write_text("\n".join(lines) + "\n")


def rows(final_eval, late, extra=None, last=1000):
    """Rows at steps 500, 900, 950, 1000 (up to `last`): an early eval, a training return at 900 that
    lies outside the last 10 % of steps, `late` = [(return, episodes) at 950, at 1000], the final eval."""
    table = [{"step": 500, "eval_return": -1000, "train_return": -5000, "train_episodes": 9},
             {"step": 900, "train_return": -5000, "train_episodes": 9},
             {"step": 950, "train_return": late[0][0], "train_episodes": late[0][1]},
             {"step": 1000, "train_return": late[1][0], "train_episodes": late[1][1], "eval_return": final_eval}]
    return [{**row, **(extra or {})} for row in table if row["step"] <= last]


@pytest.fixture
def runs(tmp_path):
    runs = tmp_path / "runs"
    write_run(runs, "quick__Hopper-v4__ddpg__s1", "ddpg", 1, rows(300, [(100, 1), (200, 3)]))
    write_run(runs, "quick__Hopper-v4__ddpg__s2", "ddpg", 2, rows(500, [(300, 1), (500, 1)]))
    write_run(runs, "quick__Hopper-v4__ddpg__s3", "ddpg", 3, rows(900, [(0, 1), (0, 1)], last=500))  # unfinished
    prop = {"propensity_accuracy": 0.6, "beta_mean": 0.3}
    write_run(runs, "quick__Hopper-v4__ddpgpp__propensity__s1", "ddpgpp", 1, rows(700, [(50, 2), (80, 0)], prop),
              flags=TAGS["propensity"])
    # seed 2 of ddpgpp propensity is missing; a folder run.sh moved aside is ignored
    write_run(runs, "quick__Hopper-v4__ddpgpp__propensity__s2.stale-20240101-000000", "ddpgpp", 2,
              rows(9999, [(0, 1), (0, 1)]), flags=TAGS["propensity"])
    write_run(runs, "Pendulum-v1__td3__1__1700000000", "td3", 1, rows(-150, [(-200, 1), (-100, 1)]), exp="",
              env="Pendulum-v1")
    return runs


def tables_of(md):
    """A page below its third line, which names the runs' folder (tmp_path, whose pytest-N may hold any number)."""
    return md.split("\n", 3)[3]


def plot(*args, block=(), cwd=None):
    """plot.py run with `args` in a fresh interpreter (in folder cwd) in which the modules `block` cannot be
    imported."""
    code = ("import sys, runpy; " + "".join(f"sys.modules[{name!r}] = None; " for name in block)
            + f"sys.argv = ['plot.py'] + {list(map(str, args))!r}; "
            + f"runpy.run_path({str(ROOT / 'plot.py')!r}, run_name='__main__')")
    result = run_child([sys.executable, "-c", code], 60, cwd=cwd)
    assert result.returncode == 0, result.stderr
    return result


# The tests of the tables as they are without the ranking: neither matplotlib nor scipy importable
NEITHER = ("matplotlib", "scipy")


def load_plot():
    """plot.py as a module."""
    spec = importlib.util.spec_from_file_location("plot_module", ROOT / "plot.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_tables_and_notes(runs, tmp_path):
    out = tmp_path / "results"
    stdout = plot("--runs", runs, "--out", out, "quick", block=NEITHER).stdout
    md = (out / "quick.md").read_text()
    lines = md.splitlines()
    header = next(line for line in lines if line.startswith("| env |"))
    assert header == "| env | steps | ddpg | paper (ddpg) | ddpgpp propensity |"
    final, train, *_ = [line for line in lines if line.startswith("| Hopper-v4 |")]
    # final evals: ddpg 300, 500 -> 400 +- 100; ddpgpp propensity: 700 alone; the unfinished seed 3 left out
    assert final == "| Hopper-v4 | 1000 | 400.0 ± 100.0 (n=2): 300, 500 | 1501 | 700.0 ± 0.0 (n=1): 700 |"
    # last 10 % of steps (rows at 950 and 1000), weighted by episodes: (100 + 3 * 200) / 4 = 175 and
    # (300 + 500) / 2 = 400 -> 287.5 +- 112.5; ddpgpp propensity: the 1000 row has no episodes -> 50
    # (below 100: one decimal)
    assert train == "| Hopper-v4 | 1000 | 287.5 ± 112.5 (n=2): 175, 400 | 50.0 ± 0.0 (n=1): 50.0 |"
    assert "Final success rate" not in md
    # a single budget: one table set, titles without a budget, no daggers; the propensity tables
    # (test_propensity_diagnostics) of the one propensity run, whose rows all have accuracy 0.6 and
    # beta 0.3 and no beta~ or ESS: its only method column
    assert [line for line in lines if line.startswith("## ")] == [
        "## Final evaluation return", "## Training return, last 10 % of steps",
        "## Highest evaluation return over training"] + PROPENSITY_TITLES + ["## Unfinished and missing runs",
                                                                            "## Provenance"]
    assert [rows for title, rows in sections(md).items() if title in PROPENSITY_TITLES] == [
        ["| Hopper-v4 | 1000 | 0.600 ± 0.000 (n=1): 0.600 |"], ["| Hopper-v4 | 1000 | 0.300 ± 0.000 (n=1): 0.300 |"],
        ["| Hopper-v4 | 1000 | – |"], ["| Hopper-v4 | 1000 | – |"],
        ["| Hopper-v4 | 1000 | 0.0 ± 0.0 (n=1): 0.0 |"]]
    assert "†" not in md and "population std (numpy's default, ddof=0)" in md and "in seed order" in md
    for note in ("unfinished: quick__Hopper-v4__ddpg__s3 at step 500 of 1000",
                 "missing: Hopper-v4 ddpgpp propensity seeds 2, 3"):
        assert note in md and note in stdout
    assert "9999" not in tables_of(md)
    assert "matplotlib is not installed" in plot("--runs", runs, "--out", out, "quick", block=NEITHER).stderr
    assert not (out / "quick.png").exists() and not (out / "td3.md").exists()


PROPENSITY_TITLES = [
    "## Propensity classifier accuracy, last 10 % of steps", "## Mean β (raw), last 10 % of steps",
    "## Mean β̃, last 10 % of steps", "## Effective sample size (fraction of the batch), last 10 % of steps",
    "## Variation of mean β after the first 10 % of steps (%)"]


def sections(md):
    """The table rows (header and rule left out) under each title of a report: {'## title': [row, ...]}."""
    parts = [part.partition("\n") for part in md.split("\n## ")[1:]]
    return {f"## {title}": [line for line, below in zip(body.splitlines(), body.splitlines()[1:] + [""])
                            if line.startswith("| ") and not below.startswith("|---")]
            for title, _, body in parts}


def propensity_rows(columns, eval_at=()):
    """Rows of metrics.csv: columns = {step: (accuracy, beta, beta~, ESS) or None (no propensity values)}, an
    eval return at the steps `eval_at`."""
    names = ("propensity_accuracy", "beta_mean", "beta_tilde_mean", "ess")
    return [{"step": step, **dict(zip(names, values or ())), **({"eval_return": 1} if step in eval_at else {})}
            for step, values in columns.items()]


def test_propensity_diagnostics(tmp_path):
    """The propensity tables: each column's mean over the rows in the last 10 % of steps, and the
    coefficient of variation of beta_mean over the rows after the first 10 %, per budget (a longer run
    cut at it); for the envs and methods with propensity runs only."""
    runs = tmp_path / "runs"
    # seed 1, 1000 steps. Last 10 %: rows 950 and 1000 (900 is not past 0.9 * 1000); after the first 10 %:
    # rows 500 to 1000 (100 is not past 0.1 * 1000)
    write_run(runs, "p__Hopper-v4__ddpgpp__propensity__s1", "ddpgpp", 1, propensity_rows(
        {100: (0.9, 0.1, 0.1, 0.1), 500: (0.8, 0.9, 0.9, 0.9), 900: (0.8, 1.1, 0.9, 0.9),
         950: (0.6, 0.9, 0.3, 0.6), 1000: (0.5, 1.1, 0.5, 0.8)}, eval_at=[1000]), exp="p", flags=TAGS["propensity"])
    # seed 2, 2000 steps; the row at 975 has no propensity values
    write_run(runs, "p__Hopper-v4__ddpgpp__propensity__s2", "ddpgpp", 2, propensity_rows(
        {100: (0.9, 9.0, 0.1, 0.1), 500: (0.7, 0.5, 0.2, 0.4), 900: (0.7, 0.5, 0.2, 0.4), 950: (0.7, 0.5, 0.2, 0.4),
         975: None, 1000: (0.7, 0.5, 0.2, 0.4), 1500: (0.99, 1.0, 0.99, 0.99), 1800: (0.99, 1.0, 0.99, 0.99),
         1900: (0.5, 1.0, 0.6, 0.9), 2000: (0.6, 1.0, 0.8, 0.7)}, eval_at=[1000, 2000]), exp="p", total=2000,
        flags=TAGS["propensity"])
    # methods and envs without propensity columns: no column and no row in the propensity tables
    write_run(runs, "p__Hopper-v4__td3__s1", "td3", 1, long_rows((1, [(1, 1), (1, 1)]), (1, [(1, 1), (1, 1)])),
              exp="p", total=2000)
    write_run(runs, "p__HalfCheetah-v4__td3__s1", "td3", 1, rows(300, [(1, 1), (1, 1)]), exp="p", env="HalfCheetah-v4")
    plot("--runs", runs, "--out", tmp_path / "results", block=NEITHER)
    md = (tmp_path / "results" / "p.md").read_text()
    tables = sections(md)
    titles = [title for title in tables if "β" in title or "ropensity" in title or "sample size" in title]
    assert titles == [f"{title}, {budget} steps" for budget in (2000, 1000) for title in PROPENSITY_TITLES]
    assert md.splitlines().count("| env | steps | ddpgpp propensity |") == 10
    # 2000 steps, seed 2 alone. Last 10 %: rows 1900 and 2000, accuracy (0.5 + 0.6) / 2, beta 1, beta~
    # (0.6 + 0.8) / 2, ESS (0.9 + 0.7) / 2; after the first 10 % (rows 500 to 2000): beta 0.5 four times and
    # 1.0 four times, mean 0.75, std 0.25, 33.3 %
    assert [tables[title] for title in titles[:5]] == [[f"| Hopper-v4 | 2000 | {cell} |"] for cell in (
        "0.550 ± 0.000 (n=1): 0.550", "1.000 ± 0.000 (n=1): 1.000", "0.700 ± 0.000 (n=1): 0.700",
        "0.800 ± 0.000 (n=1): 0.800", "33.3 ± 0.0 (n=1): 33.3")]
    # 1000 steps: seed 1 and seed 2 cut (dagger). Seed 1: accuracy (0.6 + 0.5) / 2 = 0.55, beta (0.9 + 1.1) / 2
    # = 1, beta~ 0.4, ESS 0.7; beta over rows 500 to 1000: 0.9, 1.1, 0.9, 1.1, mean 1, std 0.1, 10 %. Seed 2:
    # rows 950 and 1000 (975 has no values): 0.7, 0.5, 0.2, 0.4; beta 0.5 at rows 500 to 1000 (9.0 at 100
    # left out): 0 %
    assert [tables[title] for title in titles[5:]] == [[f"| Hopper-v4 | 1000 | {cell} † |"] for cell in (
        "0.625 ± 0.075 (n=2): 0.550, 0.700", "0.750 ± 0.250 (n=2): 1.000, 0.500",
        "0.300 ± 0.100 (n=2): 0.400, 0.200", "0.550 ± 0.150 (n=2): 0.700, 0.400", "5.0 ± 5.0 (n=2): 10.0, 0.0")]
    # the rows of 1500 and 1800 (0.99) lie in no table
    assert "coefficient of variation" in md and "Fig. 4b" in md and "0.99" not in tables_of(md)

    runs = tmp_path / "runs"
    for name, seed, final_eval, success in (("door-a", 1, 10, 0.2), ("door-b", 2, 20, 0.4)):
        write_run(runs, name, "td3", seed, rows(final_eval, [(1, 1), (1, 1)], {"eval_success": success}), exp="adroit",
                  env="AdroitHandDoor-v1")
    plot("--runs", runs, "--out", tmp_path / "results", block=NEITHER)
    md = (tmp_path / "results" / "adroit.md").read_text()
    assert "| AdroitHandDoor-v1 | 1000 | 15.0 ± 5.0 (n=2): 10.0, 20.0 |" in md          # label: the algorithm
    assert "| AdroitHandDoor-v1 | 1000 | 30.0 ± 10.0 (n=2): 20.0, 40.0 | 0 |" in md     # success %, paper TD3 0


def test_one_budget_per_env_is_one_table_set(tmp_path):
    """Each env with its own budget (as table1: Hopper 3M, the rest 10M): one table set as before."""
    runs = tmp_path / "runs"
    write_run(runs, "t__Hopper-v4__td3__s1", "td3", 1, rows(300, [(100, 1), (200, 1)]), exp="t")
    write_run(runs, "t__Walker2d-v4__td3__s1", "td3", 1, long_rows((0, [(0, 1), (0, 1)]), (900, [(400, 1), (600, 1)])),
              exp="t", env="Walker2d-v4", total=2000)
    plot("--runs", runs, "--out", tmp_path / "results", block=NEITHER)
    md = (tmp_path / "results" / "t.md").read_text()
    assert "| Walker2d-v4 | 2000 | 900.0 ± 0.0 (n=1): 900 | 4753 |" in md
    assert "| Hopper-v4 | 1000 | 300.0 ± 0.0 (n=1): 300 | 2752 |" in md
    assert [line for line in md.splitlines() if line.startswith("## ")] == [
        "## Final evaluation return", "## Training return, last 10 % of steps",
        "## Highest evaluation return over training", "## Unfinished and missing runs", "## Provenance"]
    assert "†" not in md


def long_rows(at_1000, at_2000, last=2000):
    """Rows of a 2000-step run (up to `last`): those of rows(*at_1000) up to step 1000, then an eval
    and a training return at 1500 and a training return at 1800 (outside the last 10 % of both
    budgets), and at_2000 = (final eval, [(return, episodes) at 1900, at 2000])."""
    final_eval, late = at_2000
    table = rows(*at_1000) + [
        {"step": 1500, "eval_return": 77777, "train_return": 77777, "train_episodes": 9},
        {"step": 1800, "train_return": 88888, "train_episodes": 9},
        {"step": 1900, "train_return": late[0][0], "train_episodes": late[0][1]},
        {"step": 2000, "train_return": late[1][0], "train_episodes": late[1][1], "eval_return": final_eval}]
    return [row for row in table if row["step"] <= last]


@pytest.fixture
def two_budgets(tmp_path):
    """An experiment as mid: td3 and ddpgpp at 2000 steps on HalfCheetah and (td3) Walker2d; at 1000
    steps on HalfCheetah, ddpgpp learning-rate-1e-3 (its td3 and ddpgpp: the first 1000 steps of
    the 2000-step runs). Seeds 1, 2, 10 (s10 sorts before s2 by folder name)."""
    runs = tmp_path / "runs"
    td3 = {1: ((300, [(100, 1), (200, 3)]), (3000, [(1000, 1), (2000, 1)])),
           2: ((500, [(300, 1), (500, 1)]), (5000, [(3000, 1), (3000, 1)])),
           10: ((700, [(600, 1), (600, 1)]), (4000, [(2000, 1), (2000, 3)]))}
    for seed, (at_1000, at_2000) in td3.items():
        for env in ("HalfCheetah-v4", "Walker2d-v4"):
            write_run(runs, f"mid__{env}__td3__s{seed}", "td3", seed, long_rows(at_1000, at_2000),
                      exp="mid", env=env, total=2000)
    write_run(runs, "mid__HalfCheetah-v4__ddpgpp__s1", "ddpgpp", 1,
              long_rows((200, [(150, 1), (150, 1)]), (2500, [(2500, 1), (2500, 1)])), exp="mid", env="HalfCheetah-v4",
              total=2000)
    # seed 2 is still going, past step 1000: it counts at 1000 steps; seed 10 is missing
    write_run(runs, "mid__HalfCheetah-v4__ddpgpp__s2", "ddpgpp", 2,
              long_rows((400, [(250, 1), (250, 1)]), (0, [(0, 1), (0, 1)]), last=1500), exp="mid", env="HalfCheetah-v4",
              total=2000)
    lr = {1: (600, [(50, 1), (70, 1)]), 2: (800, [(20, 1), (30, 1)]), 10: (1000, [(45.5, 1), (45.5, 1)])}
    for seed, at_1000 in lr.items():
        write_run(runs, f"mid__HalfCheetah-v4__ddpgpp__learning-rate-1e-3__s{seed}", "ddpgpp", seed, rows(*at_1000),
                  exp="mid", env="HalfCheetah-v4", total=1000, flags=TAGS["learning-rate-1e-3"])
    return runs


def test_the_readme_table_gives_a_row_per_task_and_a_column_per_method(tmp_path):
    """A COVERS page's table for the README: a row per env (named without its version), a column per method (the
    README's names), each cell the mean final eval of the finished seeds in integers, with scipy its 95 % bootstrap
    interval (within the seeds' range), the best mean of each row in bold, '–' where a method has no finished seed,
    and how many seeds where a cell has fewer than the table's most."""
    runs_dir = tmp_path / "runs"
    for env, label, scores in (("Hopper-v4", "td3", [100, 200, 600]), ("Hopper-v4", "ddpgpp", [400, 500]),
                               ("Walker2d-v4", "td3", [700, 900])):
        for seed, score in enumerate(scores, 1):
            write_run(runs_dir, f"quick__{env}__{label}__s{seed}", label, seed, rows(score, [(0, 1), (0, 1)]), env=env)
    write_run(runs_dir, "quick__Hopper-v4__td3__s4", "td3", 4, rows(9999, [(0, 1), (0, 1)], last=500))  # unfinished
    plot_module = load_plot()
    plot_module.COVERS = {"quick": {"budget": 1000, "envs": ("Hopper-v4", "Walker2d-v4"), "methods": ("td3", "ddpgpp"),
                                    "from": {}}}
    runs, _ = plot_module.load_runs(runs_dir)
    table = plot_module.readme_table("quick", runs)[4:]
    assert table[:2] == ["| task | TD3 | DDPG++ |", "|---|---|---|"] and table[-1] == ""
    cells = {row.split(" | ")[0][2:]: row[2:-2].split(" | ")[1:] for row in table[2:-1]}
    assert list(cells) == ["Hopper", "Walker2d"] and cells["Walker2d"][1] == "–"
    scipy = plot_module.have_scipy()
    for cell, mean, seeds in ((cells["Hopper"][0], "300", [100, 200, 600]), (cells["Hopper"][1], "**450**", [400, 500]),
                              (cells["Walker2d"][0], "**800**", [700, 900])):
        found = re.fullmatch(r"(\S+)(?: \[(\d+), (\d+)\])?(?: \((\d) of 3 seeds\))?", cell)
        assert found and found[1] == mean and (found[2] is not None) == scipy, cell
        assert found[4] == (None if len(seeds) == 3 else str(len(seeds))), cell
        assert not scipy or min(seeds) <= int(found[2]) <= int(mean.strip("*")) <= int(found[3]) <= max(seeds), cell
    assert "## Summary, 1000 steps (the README's table)" in plot_module.report("quick", runs, runs_dir)[0]


def markdown_table(text, header):
    """The lines of the markdown table under `header` in text, header included."""
    lines = text.splitlines()
    start = lines.index(header)
    return lines[start:start + next(i for i, line in enumerate(lines[start:] + [""]) if not line.startswith("|"))]


def test_the_readmes_table_is_the_one_its_page_opens_with():
    """The README's table of the tasks at 1M is, row for row, the first table of results/mujoco1m.md, which plot.py
    writes from the committed runs: no number in it is typed by hand."""
    readme, page = ((ROOT / name).read_text() for name in ("README.md", "results/mujoco1m.md"))
    tasks = load_plot().COVERS["mujoco1m"]["envs"]
    assert len(markdown_table(page, README_TABLE)) == 2 + len(tasks) >= 2 + 5  # a row per task, Ant's included
    assert markdown_table(readme, README_TABLE) == markdown_table(page, README_TABLE)


def test_the_committed_pages_are_what_plot_writes_from_the_committed_runs(tmp_path):
    """Every results/<experiment>.md, written again by plot.py from results/runs, byte for byte, with the scipy and
    numpy that each page names (their bootstrap intervals may differ under others)."""
    pytest.importorskip("scipy")
    pages = sorted(p for p in (ROOT / "results").glob("*.md") if not p.name.endswith("-notes.md"))
    versions = load_plot().versions()
    for page in pages:
        if versions not in page.read_text():
            pytest.skip(f"{page.name} was written with other versions than this {versions}")
    plot("--runs", "results/runs", "--out", tmp_path, *[p.stem for p in pages], block=("matplotlib",), cwd=ROOT)
    for page in pages:
        assert (tmp_path / page.name).read_text() == page.read_text(), page.name


def test_the_tests_pin_the_versions_that_wrote_the_committed_pages():
    """tests/requirements.txt pins the scipy and numpy that each committed page names, so that where the tests are
    installed as the README says (CI), the byte-for-byte check above runs and does not skip."""
    pins = dict(re.findall(r"^([a-z-]+)==(\S+)$", (ROOT / "tests" / "requirements.txt").read_text(), re.M))
    pages = sorted(p for p in (ROOT / "results").glob("*.md") if not p.name.endswith("-notes.md"))
    assert pages and all(f"scipy {pins['scipy']}, numpy {pins['numpy']}" in page.read_text() for page in pages)


def test_cleanrls_td3_stands_beside_the_training_return_of_its_budget_only(two_budgets):
    """CleanRL's published TD3 training return: a column beside td3's in the training-return table of the rows of
    its budget (here the fixture's 2000 steps stand for its 1M), in no table of another budget, in no eval table."""
    plot_module = load_plot()
    plot_module.ANCHOR_BUDGET = 2000
    runs, _ = plot_module.load_runs(two_budgets)
    lines = plot_module.report("mid", plot_module.runs_of("mid", runs), two_budgets)[0].splitlines()
    tables = {title: lines[i + 4:] for i, title in enumerate(lines) if title.startswith("## ")}
    header = lambda title: tables[title][0]
    assert header("## Training return, last 10 % of steps, 2000 steps") == (
        "| env | steps | td3 | CleanRL (td3) | ddpgpp |")
    cheetah, walker = tables["## Training return, last 10 % of steps, 2000 steps"][2:4]
    assert cheetah.split(" | ")[3] == "9583 ± 126" and walker.split(" | ")[3] == "4058 ± 659", (cheetah, walker)
    assert "CleanRL" not in header("## Training return, last 10 % of steps, 1000 steps")
    assert "CleanRL" not in header("## Final evaluation return, 2000 steps")
    assert "CleanRL: its published TD3 and DDPG (3 seeds" in "\n".join(lines) and "at 2000 steps." in "\n".join(lines)


def test_tables_per_budget(two_budgets, tmp_path):
    out = tmp_path / "results"
    stdout = plot("--runs", two_budgets, "--out", out, "mid", block=NEITHER).stdout
    md = (out / "mid.md").read_text()
    lines = md.splitlines()
    # one table set per budget, largest first
    assert [line for line in lines if line.startswith("## ")] == [
        "## Final evaluation return, 2000 steps", "## Training return, last 10 % of steps, 2000 steps",
        "## Highest evaluation return over training, 2000 steps",
        "## Final evaluation return, 1000 steps", "## Training return, last 10 % of steps, 1000 steps",
        "## Highest evaluation return over training, 1000 steps", "## Unfinished and missing runs", "## Provenance"]
    headers = [line for line in lines if line.startswith("| env |")]
    assert headers[0] == "| env | steps | td3 | paper (td3) | ddpgpp | paper (ddpgpp) |"
    assert headers[3] == "| env | steps | td3 | paper (td3) | ddpgpp | paper (ddpgpp) | ddpgpp learning-rate-1e-3 |"
    cheetah = [line for line in lines if line.startswith("| HalfCheetah-v4 |")]
    walker = [line for line in lines if line.startswith("| Walker2d-v4 |")]
    assert len(cheetah) == 6 and len(walker) == 3    # Walker2d has no 1000-step runs: not in those tables
    cheetah = cheetah[:2] + cheetah[3:5]  # the final eval and training return (the highest eval: its own test)
    # 2000 steps: the last rows, seeds in seed order (1, 2, 10); ddpgpp: the finished seed 1 alone
    assert cheetah[0] == ("| HalfCheetah-v4 | 2000 | 4000.0 ± 816.5 (n=3): 3000, 5000, 4000 | 12507 | "
                          "2500.0 ± 0.0 (n=1): 2500 | 15342 |")
    assert walker[0] == "| Walker2d-v4 | 2000 | 4000.0 ± 816.5 (n=3): 3000, 5000, 4000 | 4753 | – | 5701 |"
    # training over 1800 < step <= 2000: (1000 + 2000) / 2, 3000, (2000 + 3 * 2000) / 4; ddpgpp 2500
    assert cheetah[1] == ("| HalfCheetah-v4 | 2000 | 2166.7 ± 623.6 (n=3): 1500, 3000, 2000 | "
                          "2500.0 ± 0.0 (n=1): 2500 |")
    # 1000 steps: td3 and ddpgpp (with the still-going seed 2) at their row 1000 (the last rows would give
    # 3000, 5000, 4000), daggered; the 1000-step runs as they are (training returns below 100: one decimal)
    assert cheetah[2] == ("| HalfCheetah-v4 | 1000 | 500.0 ± 163.3 (n=3): 300, 500, 700 † | 12507 | "
                          "300.0 ± 100.0 (n=2): 200, 400 † | 15342 | 800.0 ± 163.3 (n=3): 600, 800, 1000 |")
    # training over 900 < step <= 1000 (the rows at 1500 to 2000 left out): 175, 400, 600; 150, 250; 60, 25, 45.5
    assert cheetah[3] == ("| HalfCheetah-v4 | 1000 | 391.7 ± 173.6 (n=3): 175, 400, 600 † | "
                          "200.0 ± 50.0 (n=2): 150, 250 † | 43.5 ± 14.4 (n=3): 60.0, 25.0, 45.5 |")
    footnote = ("† the first 1000 steps of the longer runs: their rows of metrics.csv up to step 1000 (same flags "
                "and code as a run of 1000 steps")
    assert md.count(footnote) == 3 and "† the first 2000" not in md
    assert md.index(footnote) > md.index("## Final evaluation return, 1000 steps")
    # notes: the unfinished run, and the missing seed per budget
    for note in ("unfinished: mid__HalfCheetah-v4__ddpgpp__s2 at step 1500 of 2000",
                 "missing: HalfCheetah-v4 ddpgpp seeds 10 (2000 steps)",
                 "missing: HalfCheetah-v4 ddpgpp seeds 10 (1000 steps)"):
        assert f"- {note}" in md and note in stdout
    assert sum(line.startswith("- ") for line in lines) == 3
    # the eval and training return at 1500 and 1800: only in the highest evaluation of 2000 steps
    assert [title for title, rows in sections(md).items() if "77777" in "".join(rows)] == [
        "## Highest evaluation return over training, 2000 steps"]
    assert "88888" not in tables_of(md)


def test_wall_time(tmp_path):
    """The wall-time table sums the time column over the processes of a resumed run (the clock starts
    at 0 again after each resume), cut at each budget; runs without a time column have no such table
    (test_tables_and_notes)."""
    runs = tmp_path / "runs"
    clocks = {1: {500: 60, 900: 120, 950: 30, 1000: 60, 1500: 300, 1800: 60, 1900: 120, 2000: 180},  # resumed twice
              2: {500: 100, 900: 200, 950: 250, 1000: 300, 1500: 600, 1800: 900, 1900: 1000, 2000: 1200}}
    for seed, clock in clocks.items():
        table = [{**row, "time": clock[row["step"]]} for row in long_rows((1, [(1, 1), (1, 1)]), (2, [(1, 1), (1, 1)]))]
        write_run(runs, f"mid__HalfCheetah-v4__td3__s{seed}", "td3", seed, table, exp="mid", env="HalfCheetah-v4",
                  total=2000)
    write_run(runs, "mid__HalfCheetah-v4__ddpgpp__learning-rate-1e-3__s1", "ddpgpp", 1,
              [{**row, "time": 6 * row["step"] / 100} for row in rows(1, [(1, 1), (1, 1)])], exp="mid",
              env="HalfCheetah-v4", flags=TAGS["learning-rate-1e-3"])
    plot("--runs", runs, "--out", tmp_path / "results", "mid", block=NEITHER)
    lines = (tmp_path / "results" / "mid.md").read_text().splitlines()
    for budget in (2000, 1000):
        assert f"## Training wall time (minutes), {budget} steps" in lines
    cells = [line for line in lines if line.startswith("| HalfCheetah-v4 |")]
    # seed 1: (120 + 300 + 180) s = 10 min at 2000, (120 + 60) s = 3 min at 1000; seed 2: 20 and 5 min;
    # the 1000-step run: 60 s
    assert "| HalfCheetah-v4 | 2000 | 15.0 ± 5.0 (n=2): 10.0, 20.0 |" in cells
    assert "| HalfCheetah-v4 | 1000 | 4.0 ± 1.0 (n=2): 3.0, 5.0 † | 1.0 ± 0.0 (n=1): 1.0 |" in cells


def test_a_page_and_the_console_count_one_run_as_one_run(tmp_path):
    """A quick start's single run reads "1 run", on its page and in plot.py's line; several read "N runs"."""
    runs = tmp_path / "runs"
    write_run(runs, "Pendulum-v1__ddpgpp__1__1700000000", "ddpgpp", 1, rows(-150, [(-200, 1), (-100, 1)]), exp="",
              env="Pendulum-v1")
    for name in ("quick__Hopper-v4__td3__s1", "quick__Hopper-v4__td3__s2"):
        write_run(runs, name, "td3", int(name[-1]), rows(300, [(100, 1), (200, 3)]))
    out = plot("--runs", runs, "--out", tmp_path / "results", "ddpgpp", "quick", block=NEITHER).stdout
    assert "ddpgpp: 1 run, 1 finished" in out and "quick: 2 runs, 2 finished" in out
    assert (tmp_path / "results" / "ddpgpp.md").read_text().splitlines()[2].startswith("1 run in ")
    assert (tmp_path / "results" / "quick.md").read_text().splitlines()[2].startswith("2 runs in ")


def test_cleanrls_td3_stands_beside_td3_at_cleanrls_settings_too(tmp_path):
    """mujoco1m's diagnostic arm, td3 at CleanRL's settings as run.sh runs it: CleanRL's HalfCheetah number stands
    beside it as beside plain td3 (the same training-return statistic on both sides)."""
    runs = tmp_path / "runs"
    cheetah = ("--env", "HalfCheetah-v4", "--exp-name", "mujoco1m", "--learning-starts", "10000")
    end = ({"step": 1000000, "eval_return": 1, "train_return": 9000, "train_episodes": 1},)
    write_made(runs, "a", made("td3", *cheetah), end)
    write_made(runs, "b", made("td3", *cheetah, "--learning-rate=3e-4", "--batch-size=256", "--learning-starts=25000"),
               end)
    plot_module = load_plot()
    lines = plot_module.report("mujoco1m", plot_module.load_runs(runs)[0], runs)[0].splitlines()
    table = lines[lines.index("## Training return, last 10 % of steps") + 4:]
    arm = "td3 learning-rate-3e-4 batch-size-256 learning-starts-25000"
    assert table[0] == f"| env | steps | td3 | CleanRL (td3) | {arm} | CleanRL ({arm}) |"
    assert table[2].split(" | ")[3:] == ["9583 ± 126", "9000.0 ± 0.0 (n=1): 9000", "9583 ± 126 |"]


def test_the_highest_evaluation_is_each_runs_maximum_beside_the_td3_papers_at_its_budget(two_budgets):
    """The highest-evaluation table: each finished run's largest eval_return wherever it lies (here at step 1500,
    between an early and the final eval), of a longer run cut to a budget its largest up to it; the TD3 paper's
    Table 1 beside td3 on the rows of the anchors' budget only (here the fixture's 2000 steps stand for its 1M)."""
    plot_module = load_plot()
    plot_module.ANCHOR_BUDGET = 2000
    runs, _ = plot_module.load_runs(two_budgets)
    md = plot_module.report("mid", plot_module.runs_of("mid", runs), two_budgets)[0]
    lines = md.splitlines()
    header = lambda title: lines[lines.index(title) + 4]
    tables = sections(md)
    assert header("## Highest evaluation return over training, 2000 steps") == (
        "| env | steps | td3 | TD3 paper (td3) | ddpgpp |")
    assert tables["## Highest evaluation return over training, 2000 steps"] == [
        "| HalfCheetah-v4 | 2000 | 77777.0 ± 0.0 (n=3): 77777, 77777, 77777 | 9637 ± 859 | "
        "77777.0 ± 0.0 (n=1): 77777 |",
        "| Walker2d-v4 | 2000 | 77777.0 ± 0.0 (n=3): 77777, 77777, 77777 | 4683 ± 540 | – |"]
    # 1000 steps: the evals at 500 (-1000) and 1000 of the cut runs, daggered; no TD3 paper column
    assert header("## Highest evaluation return over training, 1000 steps") == (
        "| env | steps | td3 | ddpgpp | ddpgpp learning-rate-1e-3 |")
    assert tables["## Highest evaluation return over training, 1000 steps"] == [
        "| HalfCheetah-v4 | 1000 | 500.0 ± 163.3 (n=3): 300, 500, 700 † | 300.0 ± 100.0 (n=2): 200, 400 † | "
        "800.0 ± 163.3 (n=3): 600, 800, 1000 |"]
    assert "TD3 paper: its Table 1 (10 seeds, the max average return" in md and "at 2000 steps;" in md


def test_a_page_names_its_budgets_and_the_papers(runs, tmp_path):
    """Each page's third line gives each env's budgets and, for the paper's tasks, the paper's (10M steps, Hopper
    3M): a short run is labelled as the share of the paper's budget it is."""
    out = tmp_path / "results"
    plot("--runs", runs, "--out", out, "quick", "td3", block=NEITHER)
    assert "; budgets: Hopper-v4 1000 steps of the paper's 3000000. " in (out / "quick.md").read_text().splitlines()[2]
    assert "; budgets: Pendulum-v1 1000 steps. " in (out / "td3.md").read_text().splitlines()[2]
    two = [dict(r, env="Humanoid-v4", total=total) for r, total in zip(load_plot().load_runs(runs)[0], (300000, 5))]
    assert load_plot().budgets(two) == "Humanoid-v4 300000 and 5 steps of the paper's 10000000"


def test_png_panels(runs):
    """The PNG's panels: quick's Hopper eval return, then the four propensity columns of its propensity run."""
    module = load_plot()
    quick = [r for r in module.load_runs(runs)[0] if r["exp"] == "quick"]
    panels = module.panels_of(quick, module.table_sets(quick))
    assert [(env, column) for env, _, column, _, _ in panels] == [("Hopper-v4", column) for column in (
        "eval_return", "propensity_accuracy", "beta_mean", "beta_tilde_mean", "ess")]
    assert len(panels[0][4]) == 4 and all([r["name"] for r in here] == ["quick__Hopper-v4__ddpgpp__propensity__s1"]
                                          for *_, here in panels[1:])


@pytest.mark.skipif(importlib.util.find_spec("matplotlib") is None, reason="matplotlib is not installed")
def test_png(runs, tmp_path):
    out = tmp_path / "results"
    plot("--runs", runs, "--out", out)
    for exp in ("quick", "td3"):
        assert (out / f"{exp}.png").stat().st_size > 10_000 and (out / f"{exp}.md").exists()


@pytest.mark.skipif(importlib.util.find_spec("matplotlib") is None, reason="matplotlib is not installed")
def test_png_two_budgets(two_budgets, tmp_path):
    plot("--runs", two_budgets, "--out", tmp_path / "results", "mid")
    assert (tmp_path / "results" / "mid.png").stat().st_size > 10_000


# ---------------------------------------------------------------------------------------------
# Ranking
# ---------------------------------------------------------------------------------------------
needs_scipy = pytest.mark.skipif(importlib.util.find_spec("scipy") is None, reason="scipy is not installed")


def test_probability_of_improvement():
    """P(X > Y) over the 3 x 3 pairs of seeds, ties counting half: x = 1 beats only y = 0 (1), x = 2 ties
    twice and beats 0 (0.5 + 0.5 + 1), x = 3 beats all three (3): 6 / 9; the other way 3 / 9."""
    module = load_plot()
    x, y = np.array([1.0, 2.0, 3.0]), np.array([2.0, 2.0, 0.0])
    assert module.improvement(x, y) == pytest.approx(6 / 9)
    assert module.improvement(y, x) == pytest.approx(3 / 9)
    # along the last axis of stacked resamples, as the bootstrap calls it: one value per row
    assert module.improvement(np.stack([x, y]), np.stack([y, x])) == pytest.approx([6 / 9, 3 / 9])
    assert module.difference(x, y) == pytest.approx(2 - 4 / 3)


@needs_scipy
def test_iqm():
    """The IQM cuts int(n / 4) values at each end: of 8 values the middle 4, (3 + 5 + 6 + 7) / 4; of two
    samples together (9 values, 2 cut at each end) the middle 5, (2 + 3 + 4 + 5 + 6) / 5."""
    module = load_plot()
    assert module.iqm(np.array([8.0, 1.0, 7.0, 2.0, 6.0, 3.0, 5.0, 100.0])) == pytest.approx(5.25)
    assert module.iqm(np.array([1.0, 5.0, 9.0, 3.0]), np.array([2.0, 4.0, 6.0, -50.0, 70.0])) == pytest.approx(4)


@needs_scipy
def test_intervals():
    """Percentile bootstrap intervals: of the mean of two seeds 300 and 500, the resampled means are 300,
    400, 500 with probabilities 1/4, 1/2, 1/4, so the 2.5 and 97.5 percentiles are 300 and 500; of three
    seeds, each seed drawn three times has probability 1/27 > 2.5 %, so the interval is the seeds' range;
    identical values and every x above every y collapse it to a point; a single seed has none."""
    module = load_plot()
    assert module.interval([np.array([300.0, 500.0])], module.mean) == (300, 500)
    values = np.array([3.0, 10.0, 4.0])
    low, high = module.interval([values], module.mean)
    assert (low, high) == (3, 10) and low <= values.mean() <= high
    values = np.array([1.0, 2.0, 3.0, 10.0, 4.0, 6.0])
    low, high = module.interval([values], module.mean)
    assert 1 < low < values.mean() < high < 10
    assert module.interval([np.array([5.0, 5.0, 5.0])], module.mean) == (5, 5)
    assert module.interval([np.array([7.0, 8.0, 9.0]), np.array([1.0, 2.0, 3.0])], module.improvement) == (1, 1)
    assert module.interval([np.array([7.0]), np.array([1.0, 2.0])], module.improvement) is None
    # seeded: the same interval again
    values = np.array([1.0, 2.0, 3.0, 10.0])
    assert module.interval([values], module.mean) == module.interval([values], module.mean)


@needs_scipy
def test_seeds_needed():
    """Colas et al.'s N = (s_x² + s_y²)(t_0.975 + t_0.8)² / difference², iterated on the t quantiles.
    Difference 1 and both sample stds 1 (Cohen's d = 1), degrees of freedom 2N - 2: N = 16 (df 30,
    t quantiles 2.042 and 0.854) needs 2 (2.042 + 0.854)² = 16.77 > 16 seeds, N = 17 (df 32: 2.037 and
    0.853) 2 (2.037 + 0.853)² = 16.70 <= 17: 17 (Cohen's tables give 17 for d = 1 too). One spread 0 (the
    Welch degrees of freedom N - 1), the other 1, difference 4: N = 2 (df 1: 12.706 + 1.376) needs 14.08² / 16
    = 12.4 > 2, N = 3 (df 2: 4.303 + 1.061) 5.364² / 16 = 1.80 <= 3: 3."""
    module = load_plot()
    assert module.seeds_needed(np.array([0.0, 1.0, 2.0]), np.array([1.0, 2.0, 3.0])) == 17
    assert module.seeds_needed(np.array([5.0, 5.0, 5.0]), np.array([0.0, 1.0, 2.0])) == 3
    assert module.seeds_needed(np.array([1.0, 3.0]), np.array([3.0, 1.0])) == math.inf     # equal means
    assert module.seeds_needed(np.array([2.0, 2.0]), np.array([1.0, 1.0])) == 2            # no spread


@pytest.fixture
def ranked(tmp_path):
    """Two envs, td3 and ddpgpp, 3 seeds each; ddpgpp propensity on HalfCheetah alone, one seed."""
    runs = tmp_path / "runs"
    finals = {("HalfCheetah-v4", "td3"): (90, 100, 110), ("HalfCheetah-v4", "ddpgpp"): (50, 100, 160),
              ("Walker2d-v4", "td3"): (10, 20, 30), ("Walker2d-v4", "ddpgpp"): (20, 40, 64),
              ("HalfCheetah-v4", "ddpgpp propensity"): (70,)}
    for (env, label), values in finals.items():
        for seed, value in enumerate(values, 1):
            write_run(runs, f"r__{env}__{label.replace(' ', '__')}__s{seed}", label.split()[0], seed,
                      rows(value, [(value, 1), (value, 1)]), exp="r", env=env, flags=flags_of(label))
    return runs


@needs_scipy
def test_ranked_page(ranked, tmp_path):
    """The cells with their intervals, the pairs table right after the cell table, and the aggregate."""
    plot("--runs", ranked, "--out", tmp_path / "results", block=("matplotlib",))
    md = (tmp_path / "results" / "r.md").read_text()
    titles = [line for line in md.splitlines() if line.startswith("## ")]
    assert titles[:3] == ["## Final evaluation return", "## Final evaluation return: pairs of methods",
                          "## Final evaluation return: across envs"]
    tables = sections(md)
    # 3 seeds: the interval of the mean is the seeds' range (test_intervals); one seed: none
    assert tables["## Final evaluation return"] == [
        "| HalfCheetah-v4 | 1000 | 100.0 ± 8.2 [90, 110] (n=3): 90, 100, 110 | 12507 | "
        "103.3 ± 45.0 [50, 160] (n=3): 50, 100, 160 | 15342 | 70.0 ± 0.0 (n=1): 70.0 |",
        "| Walker2d-v4 | 1000 | 20.0 ± 8.2 [10.0, 30.0] (n=3): 10.0, 20.0, 30.0 | 4753 | "
        "41.3 ± 18.0 [20.0, 64.0] (n=3): 20.0, 40.0, 64.0 | 5701 | – |"]
    module = load_plot()
    cheetah = np.array([50.0, 100.0, 160.0]), np.array([90.0, 100.0, 110.0])
    walker = np.array([20.0, 40.0, 64.0]), np.array([10.0, 20.0, 30.0])
    pairs = [row.split(" | ") for row in tables["## Final evaluation return: pairs of methods"]]
    assert [row[:4] for row in pairs] == [
        ["| HalfCheetah-v4", "1000", "ddpgpp", "td3"], ["| HalfCheetah-v4", "1000", "ddpgpp propensity", "td3"],
        ["| HalfCheetah-v4", "1000", "ddpgpp propensity", "ddpgpp"], ["| Walker2d-v4", "1000", "ddpgpp", "td3"]]
    # HalfCheetah, ddpgpp against td3: x = 50 beats none, 100 beats 90 and ties 100 (1.5), 160 beats all: 4.5 / 9;
    # difference 103.3 - 100 (integers, as the cells). Walker2d: 20 beats 10, ties 20 (1.5), 40 and 64 beat
    # all (6): 7.5 / 9; 41.3 - 20 (1 decimal: all below 100)
    for row, p, diff, places, (x, y) in ((pairs[0], "0.50", "3", 0, cheetah), (pairs[3], "0.83", "21.3", 1, walker)):
        low, high = module.interval([x, y], module.improvement)
        assert row[4] == f"{p} [{low:.2f}, {high:.2f}]" and low <= float(p) <= high
        low, high = module.interval([x, y], module.difference)
        assert row[5] == f"{diff} [{low:.{places}f}, {high:.{places}f}]" and low <= float(diff) <= high
        assert row[6] == f"{module.seeds_needed(x, y)} |"
    # a single seed against 3: P(X > Y) 70 against 90, 100, 110 is 0, no interval, no seed count
    assert pairs[1][4:] == ["0.00", "-30", "– |"]
    # aggregate: each run over TD3's mean on its env (100, 20). ddpgpp 0.5, 1, 1.6, 1, 2, 3.2: the middle four
    # (one cut at each end of 6) 1, 1, 1.6, 2 -> 1.4; td3 0.9, 1, 1.1, 0.5, 1, 1.5 -> 0.9, 1, 1, 1.1 -> 1.0;
    # ddpgpp propensity (HalfCheetah alone) left out
    aggregate = {row.split(" | ")[0]: row.split(" | ")[1] for row in tables["## Final evaluation return: across envs"]}
    assert list(aggregate) == ["| td3", "| ddpgpp"] and "left out: ddpgpp propensity." in md
    for label, iqm in (("td3", 1.0), ("ddpgpp", 1.4)):
        point, low, high = map(float, re.findall(r"[\d.]+", aggregate[f"| {label}"]))
        assert point == iqm and low <= iqm <= high
    assert "TD3's mean is 1 on each env" in md and "stratified" in md and "percentile" in md


@needs_scipy
def test_the_aggregate_leaves_out_the_envs_without_td3_and_names_them(ranked, tmp_path):
    """A third env where only ddpg has run (TD3, the normaliser, none): the aggregate is over the other two, as
    without it, and its text names the env left out; with TD3 on one env alone, no aggregate, and why."""
    plot("--runs", ranked, "--out", tmp_path / "before", block=("matplotlib",))
    write_run(ranked, "r__Ant-v4__ddpg__s1", "ddpg", 1, rows(5, [(5, 1), (5, 1)]), exp="r", env="Ant-v4",
              flags=flags_of("ddpg"))
    plot("--runs", ranked, "--out", tmp_path / "after", block=("matplotlib",))
    title = "## Final evaluation return: across envs"
    before, after = ((tmp_path / d / "r.md").read_text() for d in ("before", "after"))
    assert sections(after)[title] == sections(before)[title] and len(sections(after)[title]) == 2
    assert ("Left out: Ant-v4, where TD3, the normaliser, has no finished run or a mean not above 0."
            in after.split(title)[1].split("## ")[0])
    for run in ranked.glob("r__Walker2d-v4__td3__s*"):
        shutil.rmtree(run)
    plot("--runs", ranked, "--out", tmp_path / "one", block=("matplotlib",))
    assert ("No aggregate: fewer than two envs. Left out: Walker2d-v4, Ant-v4, where TD3"
            in (tmp_path / "one" / "r.md").read_text())


@needs_scipy
def test_the_aggregate_leaves_out_an_env_that_a_method_of_several_envs_lacks(ranked, tmp_path):
    """A third env where TD3 and DDPG have run but not ddpgpp (on the other two): the aggregate stays over the two
    envs that every method of several envs has run, its rows as without the third, and its text names the env; a
    method on one env alone (ddpgpp propensity) leaves no env out."""
    plot("--runs", ranked, "--out", tmp_path / "before", block=("matplotlib",))
    for algo, value in (("ddpg", 5), ("td3", 50)):
        write_run(ranked, f"r__Ant-v4__{algo}__s1", algo, 1, rows(value, [(5, 1), (5, 1)]), exp="r", env="Ant-v4",
                  flags=flags_of(algo))
    plot("--runs", ranked, "--out", tmp_path / "after", block=("matplotlib",))
    title = "## Final evaluation return: across envs"
    before, after = ((tmp_path / d / "r.md").read_text() for d in ("before", "after"))
    assert sections(after)[title] == sections(before)[title] and len(sections(after)[title]) == 2
    text = after.split(title)[1].split("## ")[0]
    assert "Over HalfCheetah-v4, Walker2d-v4 (" in text and "Left out: Ant-v4, where a method with runs on" in text


@needs_scipy
def test_regenerated_pages_are_byte_identical(ranked, tmp_path):
    """The bootstrap is seeded: two runs of plot.py into two folders write the same bytes."""
    for out in ("a", "b"):
        plot("--runs", ranked, "--out", tmp_path / out, block=("matplotlib",))
    assert (tmp_path / "a" / "r.md").read_bytes() == (tmp_path / "b" / "r.md").read_bytes()
    assert "[" in (tmp_path / "a" / "r.md").read_text()


def test_without_scipy(ranked, tmp_path):
    """Without scipy the tables are written, without intervals, pairs or aggregates, and one line says so."""
    result = plot("--runs", ranked, "--out", tmp_path / "results", block=NEITHER)
    md = (tmp_path / "results" / "r.md").read_text()
    line = ("scipy is not installed: no bootstrap intervals, pairs of methods or aggregates across envs on this page "
            "(pip install scipy).")
    assert md.splitlines().count(line) == 1 and "scipy is not installed" in result.stderr
    assert "| HalfCheetah-v4 | 1000 | 100.0 ± 8.2 (n=3): 90, 100, 110 | 12507 |" in md
    assert "pairs of methods\n" not in md and "across envs\n" not in md and "[" not in md


def test_page_takes_in_another_experiments_runs(tmp_path):
    """mujoco1m's page (COVERS): its own runs, hopper's 1M runs of its three methods on Hopper (not hopper's
    300k arms or shorter runs), and notes on the envs and methods without runs yet."""
    runs = tmp_path / "runs"
    one_row = [{"step": 1000000, "eval_return": 3000, "train_return": 2000, "train_episodes": 1}]
    for label in ("td3", "ddpgpp", "ddpgpp propensity", "ddpgpp policy-noise-0.2"):
        write_run(runs, f"hopper__Hopper-v4__{label.replace(' ', '__')}__s1", label.split()[0], 1, one_row,
                  exp="hopper", total=1000000, flags=flags_of(label))
    write_run(runs, "hopper__Hopper-v4__ddpgpp__no-actor-min-q__s1", "ddpgpp", 1, rows(5, [(5, 1), (5, 1)]),
              exp="hopper", flags=TAGS["no-actor-min-q"])
    write_run(runs, "mujoco1m__HalfCheetah-v4__td3__s1", "td3", 1, [{"step": 5000}], exp="mujoco1m",
              env="HalfCheetah-v4", total=1000000)
    stdout = plot("--runs", runs, "--out", tmp_path / "results", block=NEITHER).stdout
    md = (tmp_path / "results" / "mujoco1m.md").read_text()
    header = next(line for line in md.split("## Final evaluation return")[1].splitlines() if line.startswith("| env"))
    assert header == "| env | steps | td3 | paper (td3) | ddpgpp | paper (ddpgpp) | ddpgpp propensity |"
    assert "| Hopper | – | **3000** | **3000** | **3000** |" in md  # the README's table (no scipy: no intervals)
    assert "4 runs in" in md and "With hopper's runs of Hopper-v4 at 1000000 steps" in md
    assert "| Hopper-v4 | 1000000 | 3000.0 ± 0.0 (n=1): 3000 | 2752 |" in md and "policy-noise" not in md
    for note in ["unfinished: mujoco1m__HalfCheetah-v4__td3__s1 at step 5000 of 1000000"] + [
            f"missing: {env} {label}: no runs yet (mujoco1m__{env}__{label.replace(' ', '__')}__s*)"
            for env in ("HalfCheetah-v4", "Walker2d-v4", "Hopper-v4", "Humanoid-v4", "Ant-v4")
            for label in ("ddpg", "td3", "ddpgpp", "ddpgpp propensity")
            if (env, label) != ("HalfCheetah-v4", "td3") and (env == "Hopper-v4") <= (label == "ddpg")]:
        assert f"- {note}" in md and note in stdout
    assert sum(line.startswith("- ") for line in md.splitlines()) == 1 + 5 * 4 - 1 - 3
    assert "mujoco1m: 4 runs" in stdout and "hopper: 5 runs" in stdout


# ---------------------------------------------------------------------------------------------
# A run's method: from the flags it was made with, whatever its folder is named
# ---------------------------------------------------------------------------------------------
def made(algo, *flags):
    """The config.json that `python <algo>.py FLAGS` writes: every flag's value as the file parses FLAGS, and argv."""
    args = load(algo).parse_args(list(flags))
    return {"algo": algo, "args": {**dataclasses.asdict(args), "group": [args.seed, args.num_seeds]},
            "argv": [f"{algo}.py", *flags]}


def write_made(runs, name, config, rows=({"step": 1000, "eval_return": 1, "train_return": 1, "train_episodes": 1},)):
    """A run folder named `name` with that config.json and metrics.csv (rows: dicts of columns)."""
    folder = runs / name
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(config))
    lines = [",".join(COLUMNS)] + [",".join(str(row.get(c, "")) for c in COLUMNS) for row in rows]
    (folder / "metrics.csv").write_text("\n".join(lines) + "\n")


def labels_of(runs):
    """Folder name -> the method plot.py gives its run."""
    return {r["name"]: r["label"] for r in load_plot().load_runs(runs)[0]}


def test_two_runs_that_differ_in_a_flag_are_two_methods_whatever_their_folders_are_named(tmp_path):
    """Issue 48: `ddpgpp.py --env Pendulum-v1 --propensity` and `ddpgpp.py --env Pendulum-v1` in one folder (folders
    named a and b, not as run.sh names them) are two methods, ddpgpp and ddpgpp propensity, not one ddpgpp (n=2)."""
    runs = tmp_path / "runs"
    for name, flags in (("a", ()), ("b", ("--propensity",))):
        write_made(runs, name, made("ddpgpp", "--env", "Pendulum-v1", "--total-timesteps", "1000", "--learning-starts",
                                    "100", *flags))
    assert labels_of(runs) == {"a": "ddpgpp", "b": "ddpgpp propensity"}
    plot("--runs", runs, "--out", tmp_path / "results", block=NEITHER)
    md = (tmp_path / "results" / "ddpgpp.md").read_text()
    assert "| env | steps | ddpgpp | ddpgpp propensity |" in md and "(n=2)" not in md


def test_a_numeric_flag_makes_its_own_method_written_as_run_sh_writes_it(tmp_path):
    """--learning-rate 1e-3 (ddpgpp.py's default 3e-4): ddpgpp learning-rate-1e-3, the value as run.sh's run names
    write it whatever the command line's spelling (0.001); several flags in the order the command line gave them, the
    same flags in another order the same method (the first run's label); a flag at the file's default names
    nothing. A config without a flag, with a flag the file no longer has, or of a file that is not there: no crash."""
    runs = tmp_path / "runs"
    pendulum = ("--env", "Pendulum-v1", "--total-timesteps", "1000", "--learning-starts", "100")
    for name, flags in (("a", ()), ("b", ("--learning-rate", "1e-3")), ("c", ("--learning-rate=0.001",)),
                        ("d", ("--batch-size", "256", "--learning-rate", "1e-4")),
                        ("e", ("--learning-rate", "1e-4", "--batch-size=256")), ("f", ("--policy-noise", "0.0")),
                        ("g", ("--no-actor-min-q", "--exploration-noise", "0.1", "--propensity"))):
        write_made(runs, name, made("ddpgpp", *pendulum, *flags))
    assert labels_of(runs) == {"a": "ddpgpp", "b": "ddpgpp learning-rate-1e-3", "c": "ddpgpp learning-rate-1e-3",
                               "d": "ddpgpp batch-size-256 learning-rate-1e-4",
                               "e": "ddpgpp batch-size-256 learning-rate-1e-4", "f": "ddpgpp",
                               "g": "ddpgpp no-actor-min-q exploration-noise-0.1 propensity"}
    method = load_plot().method
    assert method("ddpgpp", {"env": "Hopper-v4", "propensity": True, "a_flag_gone": 3}) == "ddpgpp propensity"
    assert method("ddpgpp", {"learning_rate": 3e-4, "policy_noise": 0.2}, ["ddpgpp.py", "--policy-n", "0.2"]) == (
        "ddpgpp policy-noise-0.2")  # (an abbreviation argparse takes)
    assert method("sac", {"env": "Hopper-v4", "learning_rate": 1.0}) == "sac"


def run_sh_grids(tmp_path):
    """Every process of every run.sh experiment (one seed each, as its --dry-run prints it): (run name, argv)."""
    grids = (ROOT / "run.sh").read_text().split('GRIDS="', 1)[1].split('"', 1)[0]
    found = []
    for experiment in dict.fromkeys(re.findall(r"^(\w+) ", grids, re.M)):
        result = run_child(["bash", str(ROOT / "run.sh"), experiment, "--dry-run", "--seeds", "1", "--output-dir",
                            str(tmp_path / "grid"), "--no-plan"], 60, cwd=tmp_path,
                           env={**os.environ, "PYTHON": sys.executable})
        assert result.returncode == 0, result.stderr
        for line in result.stdout.splitlines():
            if not line.startswith(("#", "run.sh: ")):
                words = shlex.split(line)
                argv = [Path(words[1]).name] + words[2:]
                found.append((argv[argv.index("--run-name") + 1], argv))
    return found


def test_the_runs_of_run_sh_get_the_methods_of_their_run_names_whatever_their_folders_are_named(tmp_path):
    """Each process of each run.sh grid, its config as the file writes it (with run.sh's per-env settings: learning
    starts min(paper, steps / 10), Humanoid's learning rate 1e-4; the CleanRL-settings td3 arm's flags after them) in
    a folder named by a number: the method of its run name (<experiment>__<env>__<method...>__s<seed>). But delay's
    td3 --policy-frequency=2, td3.py's default: plain td3."""
    grid = run_sh_grids(tmp_path)
    runs = tmp_path / "runs"
    expected = {}
    for i, (name, argv) in enumerate(grid):
        write_made(runs, f"{i:03d}", made(argv[0][:-3], *argv[1:]))
        expected[f"{i:03d}"] = " ".join(name.split("__")[2:-1])
    assert len(grid) > 50 and "td3 learning-rate-3e-4 batch-size-256 learning-starts-25000" in expected.values()
    expected.update({i: "td3" for i, label in expected.items() if label == "td3 policy-frequency-2"})
    assert labels_of(runs) == expected


def test_the_committed_runs_keep_their_methods_whatever_their_folders_are_named(tmp_path):
    """Each committed run's config.json (results/runs: made by run.sh, some resumed; HalfCheetah's with learning
    starts 10000) in a folder named by a number: the method of its folder's name, as the pages show it."""
    runs, expected = tmp_path / "runs", {}
    for i, config in enumerate(sorted((ROOT / "results" / "runs").glob("*/config.json"))):
        write_made(runs, f"{i:03d}", json.loads(config.read_text()))
        expected[f"{i:03d}"] = " ".join(config.parent.name.split("__")[2:-1])
    assert len(expected) > 80 and "ddpgpp learning-rate-1e-3 exploration-noise-0.1" in expected.values()
    assert labels_of(runs) == expected


def test_run_sh_s_per_env_settings_name_no_method(tmp_path):
    """The flags run.sh gives every run of an env (Appendix A) name no method: learning starts 10000 on HalfCheetah
    and min(paper, steps / 10) on any env (as the file's default, 1000, does), learning rate 1e-4 on Humanoid (where
    the file's 3e-4 is a learning-rate arm); the CleanRL-settings td3 arm's learning starts do (run.sh's name)."""
    runs = tmp_path / "runs"
    cheetah, humanoid = ("--env", "HalfCheetah-v4", "--total-timesteps", "1000000"), ("--env", "Humanoid-v4")
    for name, algo, flags in (
            ("a", "td3", (*cheetah, "--learning-starts", "10000")),
            ("b", "ddpgpp", (*cheetah, "--learning-starts", "10000", "--propensity")),
            ("c", "td3", (*cheetah, "--learning-starts", "10000", "--learning-rate=3e-4", "--batch-size=256",
                          "--learning-starts=25000")),
            ("d", "ddpgpp", (*humanoid, "--learning-starts", "1000", "--learning-rate", "1e-4")),
            ("e", "ddpgpp", humanoid),
            ("f", "ddpg", cheetah),
            ("g", "ddpgpp", ("--env", "Hopper-v4", "--total-timesteps", "2000", "--learning-starts", "200")),
            ("h", "ddpgpp", ("--env", "Hopper-v4", "--total-timesteps", "2000")),
            ("i", "ddpgpp", (*cheetah, "--learning-starts", "5000"))):
        write_made(runs, name, made(algo, *flags))
    assert labels_of(runs) == {"a": "td3", "b": "ddpgpp propensity",
                               "c": "td3 learning-rate-3e-4 batch-size-256 learning-starts-25000", "d": "ddpgpp",
                               "e": "ddpgpp learning-rate-3e-4", "f": "ddpg", "g": "ddpgpp", "h": "ddpgpp",
                               "i": "ddpgpp learning-starts-5000"}


def test_each_page_names_each_runs_commits_cpu_kinds_and_resumes(tmp_path):
    """The Provenance table: a row a run, in name order, with the commits `run.sh publish` recorded (git_commits, else
    git_commit, else none), the CPU kind of each of its processes once each in order (its config's and its resumes'),
    and how many resumes its config.json lists."""
    runs = tmp_path / "runs"
    amd, intel = "AMD family 26 model 2, torch AVX512", "Intel family 6 model 143, torch AVX512"
    configs = {"quick__Hopper-v4__ddpg__s10": {"git_commit": "a" * 40, "cpu": amd},
               "quick__Hopper-v4__ddpg__s2": {"git_commits": ["b" * 40, "c" * 40], "cpu": amd,
                                             "resumes": [{"cpu": intel}, {"cpu": amd}, {}]},
               "quick__Hopper-v4__ddpg__s3": {}}
    for seed, (name, extra) in zip((10, 2, 3), configs.items()):
        write_run(runs, name, "ddpg", seed, rows(100 * seed, [(1, 1), (2, 1)]))
        args = {"env": "Hopper-v4", "seed": seed, "total_timesteps": 1000, "exp_name": "quick", "run_name": name}
        resumes = [{"args": args, **piece} for piece in extra.pop("resumes", [])]
        config = {"algo": "ddpg", "args": args, **extra, **({"resumes": resumes} if resumes else {})}
        (runs / name / "config.json").write_text(json.dumps(config))
    plot("--runs", runs, "--out", tmp_path / "results", "quick", block=NEITHER)
    assert sections((tmp_path / "results" / "quick.md").read_text())["## Provenance"] == [
        f"| quick__Hopper-v4__ddpg__s2 | bbbbbbb, ccccccc | {amd}; {intel} | 3 |",
        "| quick__Hopper-v4__ddpg__s3 | not recorded | not recorded | 0 |",
        f"| quick__Hopper-v4__ddpg__s10 | aaaaaaa | {amd} | 0 |"]
