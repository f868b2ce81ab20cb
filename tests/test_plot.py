"""plot.py on a tiny synthetic runs/ folder: the numbers in the tables, the notes on missing and
unfinished runs, and the PNG."""
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = ("step,time,sps,train_return,train_length,train_episodes,eval_return,eval_std,eval_success,critic_loss,"
           "actor_loss,q_mean,propensity_accuracy,beta_mean,beta_tilde_mean,ess").split(",")


def write_run(runs, name, algo, seed, rows, exp="quick", env="Hopper-v4", total=1000):
    """A run folder as the files write it: config.json and metrics.csv (rows: dicts of columns)."""
    folder = runs / name
    folder.mkdir(parents=True)
    args = {"env": env, "seed": seed, "total_timesteps": total, "exp_name": exp, "run_name": name}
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
    write_run(runs, "quick__Hopper-v4__ddpgpp__propensity__s1", "ddpgpp", 1, rows(700, [(50, 2), (80, 0)], prop))
    # seed 2 of ddpgpp propensity is missing; a folder run.sh moved aside is ignored
    write_run(runs, "quick__Hopper-v4__ddpgpp__propensity__s2.stale-20240101-000000", "ddpgpp", 2, rows(9999, [(0, 1), (0, 1)]))
    write_run(runs, "Pendulum-v1__td3__1__1700000000", "td3", 1, rows(-150, [(-200, 1), (-100, 1)]), exp="", env="Pendulum-v1")
    return runs


def plot(*args, block_matplotlib=False):
    code = ("import sys, runpy; " + ("sys.modules['matplotlib'] = None; " if block_matplotlib else "")
            + f"sys.argv = ['plot.py'] + {list(map(str, args))!r}; runpy.run_path({str(ROOT / 'plot.py')!r}, run_name='__main__')")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    return result


def test_tables_and_notes(runs, tmp_path):
    out = tmp_path / "results"
    stdout = plot("--runs", runs, "--out", out, "quick", block_matplotlib=True).stdout
    md = (out / "quick.md").read_text()
    lines = md.splitlines()
    header = next(line for line in lines if line.startswith("| env |"))
    assert header == "| env | steps | ddpg | paper (ddpg) | ddpgpp propensity |"
    final, train = [line for line in lines if line.startswith("| Hopper-v4 |")]
    # final evals: ddpg 300, 500 -> 400 +- 100; ddpgpp propensity: 700 alone; the unfinished seed 3 left out
    assert final == "| Hopper-v4 | 1000 | 400.0 ± 100.0 (n=2) | 1501 | 700.0 ± 0.0 (n=1) |"
    # last 10 % of steps (rows at 950 and 1000), weighted by episodes: (100 + 3 * 200) / 4 = 175 and
    # (300 + 500) / 2 = 400 -> 287.5 +- 112.5; ddpgpp propensity: the 1000 row has no episodes -> 50
    assert train == "| Hopper-v4 | 1000 | 287.5 ± 112.5 (n=2) | 50.0 ± 0.0 (n=1) |"
    assert "Final success rate" not in md
    for note in ("unfinished: quick__Hopper-v4__ddpg__s3 at step 500 of 1000", "missing: Hopper-v4 ddpgpp propensity seeds 2, 3"):
        assert note in md and note in stdout
    assert "9999" not in md
    assert "matplotlib is not installed" in plot("--runs", runs, "--out", out, "quick", block_matplotlib=True).stderr
    assert not (out / "quick.png").exists() and not (out / "td3.md").exists()


def test_run_without_a_kit_name_and_success_rate(tmp_path):
    runs = tmp_path / "runs"
    write_run(runs, "door-a", "td3", 1, rows(10, [(1, 1), (1, 1)], {"eval_success": 0.2}), exp="adroit", env="AdroitHandDoor-v1")
    write_run(runs, "door-b", "td3", 2, rows(20, [(1, 1), (1, 1)], {"eval_success": 0.4}), exp="adroit", env="AdroitHandDoor-v1")
    plot("--runs", runs, "--out", tmp_path / "results", block_matplotlib=True)
    md = (tmp_path / "results" / "adroit.md").read_text()
    assert "| AdroitHandDoor-v1 | 1000 | 15.0 ± 5.0 (n=2) |" in md          # label: the algorithm
    assert "| AdroitHandDoor-v1 | 1000 | 30.0 ± 10.0 (n=2) | 0 |" in md     # success %, paper TD3 0


@pytest.mark.skipif(importlib.util.find_spec("matplotlib") is None, reason="matplotlib is not installed")
def test_png(runs, tmp_path):
    out = tmp_path / "results"
    plot("--runs", runs, "--out", out)
    for exp in ("quick", "td3"):
        assert (out / f"{exp}.png").stat().st_size > 10_000 and (out / f"{exp}.md").exists()
