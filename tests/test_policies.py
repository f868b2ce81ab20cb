"""The committed results (results/runs and results/policies, written by `./run.sh publish`): each record names its
paths relative to the repository; each policy holds only what --eval-only needs, computes on any CPU the actions its
probe recorded, and on the kind of CPU that made its run's final evaluation evaluates to that run's logged return.
Every committed policy whose run folder is committed too is checked, so a new one is covered as it lands."""
import csv
import importlib.metadata
import json
import math
import re
import sys

import numpy as np
import pytest
import torch

from algo_helpers import generators
from conftest import ROOT, load

sys.path.insert(0, str(ROOT / "tools"))
import portable  # noqa: E402  (tools/portable.py: the portable mode)

POLICIES, RUNS = ROOT / "results" / "policies", ROOT / "results" / "runs"
COMMITTED = sorted(path.stem for path in POLICIES.glob("*.pt") if (RUNS / path.stem / "metrics.csv").is_file())
# The fast suite evaluates the first seed of each run (env, method and flags: the name without __s<seed>), the slow
# one the others too (each evaluation takes about 3-10 s on one core)
FIRST_SEEDS = {re.sub(r"__s\d+$", "", name): name for name in reversed(COMMITTED)}.values()
KEEP = {"algo", "env", "hidden_size", "seed", "obs_dim", "act_dim", "step", "args", "actor", "cpu", "probe"}


def config_of(name):
    return json.loads((RUNS / name / "config.json").read_text())


def evaluate(name, policy, episodes=None):
    """main's --eval-only on the committed policy `name` at the run's one torch thread, over its run's number of
    evaluation episodes unless given."""
    episodes = episodes or policy["args"]["eval_episodes"]
    return load(policy["algo"]).main(["--env", policy["env"], "--eval-only", "--threads", "1", "--eval-episodes",
                                      str(episodes), "--checkpoint", str(POLICIES / f"{name}.pt")])


def load_policy(name):
    return torch.load(POLICIES / f"{name}.pt", map_location="cpu", weights_only=False)


def strings(value):
    """Every string in a config, however deep."""
    if isinstance(value, dict):
        return [s for v in value.values() for s in strings(v)]
    if isinstance(value, list):
        return [s for v in value for s in strings(v)]
    return [value] if isinstance(value, str) else []


@pytest.mark.parametrize("name", sorted(path.parent.name for path in RUNS.glob("*/config.json")))
def test_a_committed_record_names_its_paths_relative_to_the_repository(name):
    """No string of a committed config.json (flags, argv, each resume's) names an absolute path, whole or as a flag's
    --name=PATH: its run folder is under results/runs, its file the repository's."""
    config = config_of(name)
    assert not [s for s in strings(config) if re.search(r"(^|=)/", s)]
    for part in [config, *config.get("resumes", [])]:
        assert part["args"]["output_dir"] == "results/runs" and part["argv"][0] == f"{config['algo']}.py"
        assert (ROOT / part["argv"][0]).is_file()


@pytest.mark.parametrize("name", COMMITTED)
def test_a_committed_policy_computes_its_probes_actions_on_any_cpu(name):
    """The policy holds what --eval-only needs and no more (< 1 MB), is its run's final one, and its probe is the start
    of the run's evaluation episode (the env's first observation, seeded seed + 100, which no CPU's rounding
    touches); at the probe's observations its actor takes the probe's actions to float32 tolerance, whatever the CPU
    (the same function as published, where a whole episode's return is not reproducible across CPUs)."""
    policy, config = load_policy(name), config_of(name)
    assert set(policy) == KEEP and (POLICIES / f"{name}.pt").stat().st_size < 1_000_000
    assert policy["algo"] == config["algo"] and policy["env"] == config["args"]["env"]
    last = list(csv.DictReader(open(RUNS / name / "metrics.csv")))[-1]
    assert policy["step"] == int(last["step"]) == policy["args"]["total_timesteps"]
    module = load(policy["algo"])
    env = module.make_env(policy["env"])
    first = env.reset(seed=policy["seed"] + 100)[0]
    obs, actions = (torch.as_tensor(policy["probe"][key]) for key in ("obs", "actions"))
    assert len(obs) == len(actions) > 1 and np.allclose(obs[0], first, rtol=1e-5, atol=1e-6)
    actor = module.Actor(policy["obs_dim"], policy["act_dim"], policy["hidden_size"], env.action_space.low,
                         env.action_space.high, generators(1))
    with torch.no_grad():
        for key, t in actor.named_parameters():
            t[0] = policy["actor"][key]
        computed = actor(obs[None])[0]
    assert torch.allclose(computed, actions, rtol=0, atol=1e-4 * float(actor.scale.max()))
    assert not torch.allclose(actions[0], actions[-1], atol=1e-3)  # (a policy that moves, not one held still)


@pytest.mark.parametrize("name", [name if name in FIRST_SEEDS else pytest.param(name, marks=pytest.mark.slow)
                                  for name in COMMITTED if load_policy(name)["cpu"]])
def test_a_committed_policy_evaluates_as_its_run_did_on_its_cpu_kind(name):
    """On the kind of CPU that made the run's final evaluation (policy["cpu"], from its checkpoint; the same make,
    model and torch instruction set, and the same torch, gymnasium, mujoco and numpy as the run's last segment),
    --eval-only at one thread gives the logged final eval return to the digit (metrics.csv's 6 significant ones).
    Elsewhere MuJoCo amplifies another CPU's float rounding over 1000 steps (-8.3 % to +1.4 % measured on committed
    policies): skipped (an expected skip of .ci/run), the portable check below holds there. (Policies whose run
    recorded no CPU kind have only that check.)"""
    policy, config = load_policy(name), config_of(name)
    module, segment = load(policy["algo"]), [config, *config.get("resumes", [])][-1]
    here = {"cpu": module.cpu_kind(), **{key: importlib.metadata.version(key)
                                         for key in ("torch", "gymnasium", "mujoco", "numpy")}}
    made = {"cpu": policy["cpu"], **{key: segment[key] for key in ("torch", "gymnasium", "mujoco", "numpy")}}
    if made != here:
        pytest.skip(f"made on another CPU kind or stack: {made}, here {here}")
    last = list(csv.DictReader(open(RUNS / name / "metrics.csv")))[-1]
    assert f"{evaluate(name, policy)['eval_return']:.6g}" == last["eval_return"]


@pytest.mark.parametrize("algo", sorted({config_of(name)["algo"] for name in COMMITTED}))
def test_evaluating_a_committed_policy_twice_gives_the_same_result(algo):
    """On one machine the evaluation is deterministic: the same policy twice gives exactly the same returns (the
    first committed policy of each file, two episodes: the first rounding that differed would show)."""
    name = next(name for name in COMMITTED if config_of(name)["algo"] == algo)
    first, second = (evaluate(name, load_policy(name), episodes=2) for _ in range(2))
    assert first.keys() == second.keys() and all(math.isnan(first[key]) and math.isnan(second[key])
                                                 or first[key] == second[key] for key in first)


def test_every_committed_policy_evaluates_to_its_portable_return_on_any_cpu():
    """In the portable mode (tools/portable.py: MKL's compatible branch, torch's scalar kernels, one thread) each
    committed policy's first evaluation episode returns, to the last bit, what `run.sh publish` recorded in
    results/policies/portable.json, on this CPU whatever its kind: a policy, MuJoCo, gymnasium or torch that moved
    fails here. Where this kind is neither the one that recorded a return nor one listed as reproducing them all, a
    difference is the mode failing to be portable: an expected failure (xfail) that names the kinds, once each."""
    book = json.loads((POLICIES / "portable.json").read_text())
    assert book["mode"] == portable.MODE and sorted(book["policies"]) == COMMITTED  # (a new policy is covered)
    found = portable.portable_returns([POLICIES / f"{name}.pt" for name in COMMITTED])
    differ = {name: (entry["return"], found["returns"][name]) for name, entry in book["policies"].items()
              if found["returns"][name] != entry["return"]}
    mine = [name for name in differ if found["cpu"] in (book["policies"][name]["cpu"], *book["reproduced_on"])]
    assert not mine, f"on {found['cpu']}, a kind that reproduced them: {mine[0]} recorded, got {differ[mine[0]]}"
    if differ:
        kinds = sorted({book["policies"][name]["cpu"] for name in differ})
        pytest.xfail(f"the portable mode does not reproduce here ({found['cpu']}) {len(differ)} of {len(COMMITTED)} "
                     f"returns recorded on {kinds}: e.g. {next(iter(differ))} {next(iter(differ.values()))}")
