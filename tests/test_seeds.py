"""--num-seeds K: K seeds trained in lockstep in one process are K independent experiments. One stacked
update equals K single-seed updates; nothing of one seed reaches another; a seed inside a group starts
and draws as it does alone; a group stops, resumes (also under another K) and refuses foreign checkpoints
and folders another run holds; its files are written aside, synced and renamed, a group's checkpoints
together; the replay buffers of all its seeds must fit the memory available; a seed whose numbers go
non-finite stops the group in one line naming it."""
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from algo_helpers import FAST, error_of, load_ckpt, read_metrics, run_main
from test_resilience import STATE, folder_bytes, resume, resume_and_save, rows, same_state

OBS, ACT, BATCH, SEEDS = 5, 2, 64, [4, 5, 6]
VARIANTS = {"ddpg": ("ddpg", []), "td3": ("td3", []), "ddpgpp": ("ddpgpp", []),
            "ddpgpp-propensity": ("ddpgpp", ["--propensity"]),
            "ddpgpp-propensity-q1": ("ddpgpp", ["--propensity", "--no-actor-min-q"])}


@pytest.fixture(params=list(VARIANTS))
def variant(request):
    name, extra = VARIANTS[request.param]
    return request.getfixturevalue(name), extra


def agent_of(module, args, seeds, dtype=torch.float32):
    rngs = [torch.Generator().manual_seed(s) for s in seeds]
    agent = module.make_agent(args, OBS, ACT, -np.ones(ACT), np.ones(ACT), rngs)
    for net in agent[:4]:
        net.to(dtype)
    return agent, rngs


def random_batch(module, seeds, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return module.Batch(torch.randn(seeds, BATCH, OBS, generator=g).to(dtype),
                        (torch.rand(seeds, BATCH, ACT, generator=g) * 2 - 1).to(dtype),
                        torch.randn(seeds, BATCH, generator=g).to(dtype),
                        (torch.rand(seeds, BATCH, generator=g) < 0.2).to(dtype),
                        torch.randn(seeds, BATCH, OBS, generator=g).to(dtype))


def seed_state(agent, k):
    """Seed k's slice of every parameter, target parameter and Adam moment, and the Adam step counts."""
    state = {f"{net}.{name}": p.detach()[k]
             for net, module in zip(("actor", "critic", "actor_target", "critic_target"), agent)
             for name, p in module.named_parameters()}
    for name, opt in zip(("actor_opt", "critic_opt"), agent[4:]):
        for i, p in enumerate(opt.param_groups[0]["params"]):
            for key, value in opt.state[p].items():
                state[f"{name}.{i}.{key}"] = value[k] if value.dim() else value
    return state


def updates(module, agent, batch, args, rngs, n=4):
    """n updates on the same minibatch, the actor on every second one (and on every one where the file
    says so); their per-seed statistics, a dict by name each."""
    return [module.update(agent, batch, i % 2 == 1 or args.policy_frequency == 1, args, rngs) for i in range(n)]


def test_a_stacked_update_equals_single_seed_updates(variant):
    """K seeds' updates in one stack equal K single-seed updates on the same minibatches: every parameter,
    target and Adam state to 1e-6 relative, and the statistics. In float64, so that what is compared is
    the arithmetic (float32 rounds a stack of one in another kernel than a stack of three, by an ulp).
    On the CPU always; where CUDA is available also on the GPU (the device's generators, networks and
    minibatches), in float64 to 1e-6 and in float32, the dtype the files train in, to 1e-4 of each
    tensor's norm: the rounding of four updates, far below what a seed-mixing bug changes (order 1)."""
    module, extra = variant
    args = module.parse_args(extra)
    cases = [("cpu", torch.float64, 1e-6)] + ([("cuda", torch.float64, 1e-6), ("cuda", torch.float32, 1e-4)]
                                              if torch.cuda.is_available() else [])
    for device, dtype, tol in cases:
        def agent_on(seeds, device=device, dtype=dtype):  # agent_of's networks, and the generators, on the device
            agent, _ = agent_of(module, args, seeds, dtype)
            for net in agent[:4]:
                net.to(device)
            return agent, [torch.Generator(device).manual_seed(s) for s in seeds]

        batch = module.Batch(*(t.to(device) for t in random_batch(module, len(SEEDS), dtype)))
        group, group_rngs = agent_on(SEEDS)
        group_stats = updates(module, group, batch, args, group_rngs)
        for k, seed in enumerate(SEEDS):
            alone, rngs = agent_on([seed])
            alone_stats = updates(module, alone, module.Batch(*(t[k:k + 1] for t in batch)), args, rngs)
            want, got = seed_state(alone, 0), seed_state(group, k)
            assert want.keys() == got.keys() and any(".exp_avg_sq" in key for key in want)
            assert all(v.device.type == device for v in got.values() if v.dim()), device
            for key in want:
                assert (got[key] - want[key]).norm() <= tol * want[key].norm() + 1e-30, (device, dtype, key)
            for stats, alone in zip(group_stats, alone_stats):
                assert stats.keys() == alone.keys() >= {"critic_loss", "q_mean"}, (device, dtype)
                assert all(v.shape == (len(SEEDS),) and v.device.type == device for v in stats.values())
                for key in stats:
                    assert torch.allclose(stats[key][k], alone[key][0], rtol=tol, atol=1e-9 if tol < 1e-5 else 1e-6), \
                        (device, dtype, key)
            assert any("actor_loss" in stats for stats in group_stats)  # (the actor's statistics compared too)


def test_changing_one_seeds_minibatch_changes_no_other_seed(variant):
    """Another minibatch for seed 1 (observations and actions both) leaves the other seeds' parameters,
    Adam states and statistics (beta~ among them) bitwise as they were, and changes seed 1's."""
    module, extra = variant
    args = module.parse_args(extra)
    batch = random_batch(module, len(SEEDS))
    other = random_batch(module, len(SEEDS), seed=1)
    changed = module.Batch(*(torch.cat([t[:1], u[1:2], t[2:]]) for t, u in zip(batch, other)))
    results = []
    for b in (batch, changed):
        agent, rngs = agent_of(module, args, SEEDS)
        results.append((updates(module, agent, b, args, rngs), [seed_state(agent, k) for k in range(len(SEEDS))]))
    (stats_a, state_a), (stats_b, state_b) = results
    for k in range(len(SEEDS)):
        same = all(torch.equal(state_a[k][key], state_b[k][key]) for key in state_a[k] if ".step" not in key)
        assert same == (k != 1), k
    for a, b in zip(stats_a, stats_b):
        assert a.keys() == b.keys() and not torch.equal(a["critic_loss"][1], b["critic_loss"][1])
        assert all(torch.equal(a[key][[0, 2]], b[key][[0, 2]]) for key in a), a.keys()


def test_propensity_fit_of_a_stack_is_each_seeds_own_fit(ddpgpp):
    """The classifier of a stack of seeds fits each seed on its own actions: the same beta~, accuracy and
    mean beta as a fit of that seed alone (min-max normalised over that seed's batch only). In float64, as the
    stacked update's test, so that what is compared is the arithmetic: a stack of one takes other kernels, whose
    rounding four Newton solves amplify, measured (300 seeded cases, MKL's AVX-512, AVX2 and SSE4.2 paths) to 83
    float32 epsilons of beta~'s range [0, 1] (1e-5, past the float32 tolerances of a dot product), 27 float64
    ones (6e-15); to 1e-12 here, far below what fitting one seed on another's actions changes (order 1)."""
    g = torch.Generator().manual_seed(3)
    buffer = torch.randn(3, 128, ACT, generator=g, dtype=torch.float64)
    policy = torch.randn(3, 128, ACT, generator=g, dtype=torch.float64) + torch.tensor([0.0, 1.0, 3.0])[:, None, None]
    stacked = ddpgpp.propensity_weights(buffer, policy)
    assert stacked[0].dtype == stacked[2].dtype == torch.float64  # (the accuracy, a share of the batch, is float32)
    for k in range(3):
        alone = ddpgpp.propensity_weights(buffer[k:k + 1], policy[k:k + 1])
        for s, a in zip(stacked, alone):
            assert torch.allclose(s[k], a[0], rtol=1e-12, atol=1e-12)
    assert [float(b.min()) for b in stacked[0]] == [0.0] * 3 and [float(b.max()) for b in stacked[0]] == [1.0] * 3


# ---------------------------------------------------------------------------------------------
# Whole runs: a seed in a group is the experiment it is alone
# ---------------------------------------------------------------------------------------------
STARTS = 200
GROUP = [*FAST, "--total-timesteps", "300", "--learning-starts", str(STARTS), "--eval-every", str(STARTS),
         "--eval-episodes", "2", "--log-every", "100", "--stop-after-step", str(STARTS + 1)]


def recorded_run(module, tmp_path, name, *argv, monkeypatch):
    """A run of main() that records the first minibatch it samples and every normal draw of the seeds'
    generators (per seed), and its checkpoint after the burn-in (the initial weights)."""
    record = {"batches": [], "draws": []}
    sample, randn = module.ReplayBuffer.sample, module.randn

    def recording_sample(self, *a):
        batch = sample(self, *a)
        record["batches"].append(batch)
        return batch

    def recording_randn(rngs, *shape):
        out = randn(rngs, *shape)
        record["draws"].append(out)
        return out

    weights = {}
    save = torch.save

    def keep(obj, f):
        weights.setdefault(obj["seed"], obj)
        save(obj, f)

    with monkeypatch.context() as patch:  # (undone as the run ends, the test's other patches left as they are)
        patch.setattr(module.ReplayBuffer, "sample", recording_sample)
        patch.setattr(module, "randn", recording_randn)
        patch.setattr(module.torch, "save", keep)
        run_main(module, tmp_path, *GROUP, *argv, "--checkpoint-every", str(STARTS), name=name)
    return record, weights


def test_a_seed_in_a_group_starts_and_draws_as_it_does_alone(variant, tmp_path, monkeypatch):
    """Seed 2 inside --seed 1 --num-seeds 3 and --seed 2 alone: the same initial weights and Adam state,
    the same first minibatch and noise draws, and the same metrics rows up to the first update (the
    burn-in's training returns exactly, the first evaluation, made with the initial weights, to 1e-3)."""
    module, extra = variant
    group, group_weights = recorded_run(module, tmp_path, "g__s{seed}", *extra, "--seed", "1", "--num-seeds", "3",
                                        monkeypatch=monkeypatch)
    alone, alone_weights = recorded_run(module, tmp_path, "alone", *extra, "--seed", "2", monkeypatch=monkeypatch)
    for key in ("actor", "critic", "actor_target", "critic_target", "rng"):
        assert same_state(group_weights[2][key], alone_weights[2][key]), key
    assert not same_state(group_weights[1]["actor"], group_weights[2]["actor"])
    first_group, first_alone = group["batches"][0], alone["batches"][0]
    assert all(torch.equal(g[1], a[0]) for g, a in zip(first_group, first_alone))
    assert not torch.equal(first_group.obs[0], first_group.obs[1])
    assert len(group["draws"]) == len(alone["draws"]) > 0
    assert all(torch.equal(g[1], a[0]) and not torch.equal(g[0], g[1]) for g, a in zip(group["draws"], alone["draws"]))
    group_rows = read_metrics(tmp_path / "g__s2" / "metrics.csv")
    alone_rows = read_metrics(tmp_path / "alone" / "metrics.csv")
    burn_in = [r for r in alone_rows if int(r["step"]) <= STARTS]
    assert len(burn_in) == 2 and [r["train_return"] for r in group_rows[:2]] == [r["train_return"] for r in burn_in]
    assert burn_in[-1]["eval_return"]
    assert float(group_rows[1]["eval_return"]) == pytest.approx(float(burn_in[-1]["eval_return"]), rel=1e-3)


def test_run_names_fill_in_each_seed(td3, tmp_path):
    """--run-name holds {seed}, filled in per folder; a name without it gets __s<seed> when K > 1; the
    default name holds the seed; each folder's config.json has its own seed."""
    short = [*FAST, "--total-timesteps", "20", "--learning-starts", "10", "--eval-episodes", "1", "--no-save-model",
             "--output-dir", str(tmp_path)]
    td3.main([*short, "--seed", "7", "--num-seeds", "2", "--run-name", "a-{seed}-b"])
    td3.main([*short, "--seed", "7", "--num-seeds", "2", "--run-name", "plain"])
    result = td3.main([*short, "--seed", "7", "--num-seeds", "2"])
    made = sorted(p.name for p in tmp_path.iterdir())
    assert {"a-7-b", "a-8-b", "plain__s7", "plain__s8"} <= set(made)
    defaults = [name for name in made if name.startswith("Pendulum-v1__td3__")]
    assert len(defaults) == 2 and [name.split("__")[2] for name in defaults] == ["7", "8"]
    assert [p.split("/")[-1] for p in result["run_dirs"]] == defaults
    import json
    configs = [json.loads((tmp_path / name / "config.json").read_text()) for name in ("a-7-b", "a-8-b")]
    assert [config["args"]["seed"] for config in configs] == [7, 8]


# ---------------------------------------------------------------------------------------------
# Stop, resume and refuse as a group
# ---------------------------------------------------------------------------------------------
RESUME = ["--env", "Pendulum-v1", "--hidden-size", "32", "--batch-size", "32", "--learning-starts", "300",
          "--eval-every", "400", "--eval-episodes", "2", "--log-every", "200", "--threads", "1"]


def group_argv(tmp_path, name, *argv):
    """RESUME's flags for a run named `name` under tmp_path, then argv."""
    return [str(a) for a in [*RESUME, "--output-dir", tmp_path, "--run-name", name, *argv]]


def group_run(module, tmp_path, name, *argv):
    return module.main(group_argv(tmp_path, name, *argv))


def test_a_group_stops_and_resumes_exactly(ddpgpp, tmp_path):
    """A group of 2 stopped at an episode boundary and resumed as a group by --resume PATH alone (its
    checkpoints' flags): the same metrics.csv of each seed as an uninterrupted group run, and the same final
    networks, optimizers, random streams and buffer."""
    group_run(ddpgpp, tmp_path, "whole__s{seed}", "--total-timesteps", 1400, "--num-seeds", 2, "--propensity")
    group_run(ddpgpp, tmp_path, "split__s{seed}", "--total-timesteps", 1400, "--num-seeds", 2, "--propensity",
              "--stop-after-step", 1000)
    resume(ddpgpp, tmp_path / "split__s{seed}" / "model.pt")
    for seed in (1, 2):
        assert rows(tmp_path / f"split__s{seed}" / "metrics.csv") == rows(tmp_path / f"whole__s{seed}" / "metrics.csv")
        whole, split = (load_ckpt(tmp_path / f"{n}__s{seed}" / "model.pt") for n in ("whole", "split"))
        for key in STATE:
            assert same_state(whole[key], split[key]), (seed, key)


def test_a_group_resumes_under_another_group_size(td3, tmp_path):
    """A group of 2 stopped at step 700 resumes as two single runs (one by its own path, the other picked
    from the group's {seed} path by --seed and --num-seeds 1), and two single runs stopped at one step resume
    as a group (--num-seeds 2), by --resume and nothing else of their flags: each seed gets back exactly its
    networks, optimizers, random streams, buffer rows and count (resumed and saved again at once, with no
    step between)."""
    group_run(td3, tmp_path, "g__s{seed}", "--total-timesteps", 1000, "--num-seeds", 2, "--stop-after-step", 700)
    for seed in (1, 2):
        group_run(td3, tmp_path, f"one{seed}", "--total-timesteps", 1000, "--seed", seed, "--stop-after-step", 700)
    saved = {path: load_ckpt(path) for path in tmp_path.glob("*/model.pt")}
    resume_and_save(td3, "--resume", tmp_path / "g__s1" / "model.pt")  # the group, one seed at a time
    resume_and_save(td3, "--seed", 2, "--num-seeds", 1, "--resume", tmp_path / "g__s{seed}" / "model.pt")
    resume_and_save(td3, "--num-seeds", 2, "--resume", tmp_path / "one{seed}" / "model.pt")
    assert all(0 < len(ckpt["buffer"]["rows"]) == ckpt["buffer"]["added"] == 700 for ckpt in saved.values())
    for path, before in saved.items():
        after = load_ckpt(path)
        for key in STATE:
            assert same_state(before[key], after[key]), (path, key)
    assert not same_state(saved[tmp_path / "g__s1" / "model.pt"]["actor"],
                          saved[tmp_path / "g__s2" / "model.pt"]["actor"])


@pytest.fixture(scope="module")
def group_checkpoints(tmp_path_factory):
    """A stopped ddpgpp group of 2 (seeds 1, 2)."""
    from conftest import load
    tmp = tmp_path_factory.mktemp("group")
    group_run(load("ddpgpp"), tmp, "g__s{seed}", "--total-timesteps", 800, "--num-seeds", 2, "--stop-after-step", 400)
    return tmp / "g__s{seed}" / "model.pt"


@pytest.mark.parametrize("case, file, flags, words", [
    ("other-file", "td3", [], ["checkpoint", "is for algo 'ddpgpp', this run has 'td3'"]),
    ("other-env", "ddpgpp", ["--env", "MountainCarContinuous-v0"],
     ["--env 'MountainCarContinuous-v0' is not its checkpoint's 'Pendulum-v1'", "--num-seeds"]),
    ("other-size", "ddpgpp", ["--hidden-size", "16"], ["--hidden-size 16 is not its checkpoint's 32"]),
    ("other-gamma", "ddpgpp", ["--gamma", "0.9"], ["--gamma 0.9 is not its checkpoint's 0.99"]),
    ("more-seeds", "ddpgpp", ["--num-seeds", "3"], ["cannot read checkpoint", "g__s3"]),
    ("other-seeds", "ddpgpp", ["--seed", "2"], ["cannot read checkpoint", "g__s3"]),
    ("no-seed-in-path", "ddpgpp", ["--num-seeds", "2"], ["--resume of several seeds needs {seed}"]),
])
def test_a_groups_checkpoints_are_refused_by_another_run(group_checkpoints, request, case, file, flags, words):
    """Resuming a group's checkpoints with another file, or with a flag beside --resume that differs from the
    checkpoints' and is not one a resume may change (env, network size, gamma), or with seeds the group lacks, or
    several seeds from a path without {seed}: one line, naming what differs, and the group's folders as they
    were."""
    module = request.getfixturevalue(file)
    path = str(group_checkpoints).replace("{seed}", "1") if case == "no-seed-in-path" else str(group_checkpoints)
    folders = [group_checkpoints.parent.parent / f"g__s{s}" for s in (1, 2)]
    before = [folder_bytes(folder) for folder in folders]
    message = error_of(module, ["--resume", path, *flags])
    assert isinstance(message, str) and "\n" not in message and message.startswith(f"{module.ALGO}.py: error: ")
    for word in words:
        assert word in message, (word, message)
    assert [folder_bytes(folder) for folder in folders] == before


def test_checkpoints_at_different_steps_are_refused_as_a_group(td3, tmp_path):
    for seed, stop in ((1, 400), (2, 600)):
        group_run(td3, tmp_path, f"r{seed}", "--total-timesteps", 800, "--seed", seed, "--stop-after-step", stop)
    with pytest.raises(SystemExit) as exit:
        td3.main([*RESUME, "--total-timesteps", "800", "--num-seeds", "2",
                  "--resume", str(tmp_path / "r{seed}" / "model.pt")])
    assert all(words in exit.value.code for words in ("different steps", "seed 1: 400", "seed 2: 600"))


def snapshot(folders):
    """Every file below each folder as bytes, but the .lock files (which a refused run may take and let go of)."""
    return [{name: data for name, data in folder_bytes(folder).items() if name != ".lock"} for folder in folders]


@pytest.mark.parametrize("case", ["new", "resume"])
def test_a_group_one_of_whose_folders_another_run_holds_is_refused_leaving_every_folder_as_it_was(td3, tmp_path,
                                                                                                  case):
    """A group of 2 whose second folder's .lock another process holds (here the test, as a run holds it: flock'ed,
    its pid and host in the file), started anew or as the --resume of its stopped checkpoints: refused in one line
    naming that folder and its holder, before the group writes or changes a file in either folder (but .lock); once
    the holder lets go, the same command goes through (a refused new run left no run there to refuse it)."""
    import fcntl
    stop = ["--total-timesteps", 800, "--num-seeds", 2, "--stop-after-step", 400]
    folders = [tmp_path / f"g__s{s}" for s in (1, 2)]
    if case == "resume":
        group_run(td3, tmp_path, "g__s{seed}", *stop)
    argv = ["--resume", str(tmp_path / "g__s{seed}" / "model.pt"), "--stop-after-step", "600"] if case == "resume" \
        else group_argv(tmp_path, "g__s{seed}", *stop)
    folders[1].mkdir(exist_ok=True)
    with open(folders[1] / ".lock", "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        lock.truncate(0), lock.write("4242 elsewhere\n"), lock.flush()
        before = snapshot(folders)
        message = error_of(td3, argv)
        assert message.startswith("td3.py: error: ") and "\n" not in message
        assert f"{folders[1]} is in use by process 4242 elsewhere" in message
        assert snapshot(folders) == before
    assert td3.main(argv)["step"] == {"new": 400, "resume": 600}[case]


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="names a synced file by its /proc/self/fd link")
def test_each_file_is_synced_aside_then_renamed_over_its_name_a_groups_checkpoints_all_synced_first(td3, tmp_path,
                                                                                                   monkeypatch):
    """Every file a group run writes in its folders (config.json, metrics.csv, model.pt) is written into NAME.tmp,
    synced (os.fsync), then renamed over NAME (os.replace), never written in place; at each checkpoint every seed's
    model.pt.tmp is synced before any seed's model.pt is replaced, so that a kill leaves each seed a whole
    checkpoint, all of one step."""
    import os
    events, real_fsync, real_replace = [], os.fsync, os.replace

    def fsync(fd):
        events.append(("sync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(src, dst, **kwargs):
        events.append(("replace", str(src), str(dst)))
        return real_replace(src, dst, **kwargs)
    monkeypatch.setattr(td3.os, "fsync", fsync)
    monkeypatch.setattr(td3.os, "replace", replace)
    group_run(td3, tmp_path, "g__s{seed}", "--total-timesteps", 400, "--num-seeds", 2, "--checkpoint-every", 200)
    monkeypatch.undo()
    events = [e for e in events if e[1].startswith(str(tmp_path))]
    synced = set()
    for kind, src, *dst in events:  # each rename of a file synced since it was last renamed, into NAME from NAME.tmp
        if kind == "sync":
            synced.add(src)
        else:
            assert src in synced and src == dst[0] + ".tmp", (src, dst)
            synced.remove(src)
    folders = [tmp_path / f"g__s{s}" for s in (1, 2)]
    written = {(Path(dst[0]).parent, Path(dst[0]).name) for kind, _, *dst in events if kind == "replace"}
    assert written == {(f, name) for f in folders for name in ("config.json", "metrics.csv", "model.pt")}
    models = [e[:2] for e in events if e[1].endswith("model.pt.tmp")]
    aside = {str(f / "model.pt.tmp") for f in folders}
    rounds = [models[i:i + 4] for i in range(0, len(models), 4)]
    assert len(rounds) == 2 and all({e[1] for e in r[:2]} == {e[1] for e in r[2:]} == aside for r in rounds)
    assert all([e[0] for e in r] == ["sync", "sync", "replace", "replace"] for r in rounds)


def test_a_seed_whose_loss_goes_non_finite_stops_the_run_in_one_line_naming_that_seed(ddpg, tmp_path, monkeypatch):
    """NaN targets for seed 2 only, from the 301st update (step 601) on: the whole group stops at the next row
    (step 800) in one line naming seed 2, the steps and the quantity, and the group's last whole checkpoints
    (step 400) with the --resume path that continues them; no seed trains or saves past that row, no error file is
    left, and that path alone, once the numbers are finite again, continues every seed from step 400."""
    real_target, real_act, calls = ddpg.td_target, ddpg.act, []

    def td_target(batch, *args):
        calls.append(1)
        y = real_target(batch, *args)
        return torch.cat([y[:1], y[1:2] * float("nan"), y[2:]]) if len(calls) > 300 else y

    with monkeypatch.context() as patch:
        patch.setattr(ddpg, "td_target", td_target)
        patch.setattr(ddpg, "act", lambda *a, **k: np.nan_to_num(real_act(*a, **k)))  # keep acting
        message = error_of(ddpg, group_argv(tmp_path, "r__s{seed}", "--total-timesteps", 1200, "--num-seeds", 3,
                                            "--checkpoint-every", 400))
    assert message.startswith("ddpg.py: error: seed 2: non-finite critic_loss in steps 601-800") and "\n" not in message
    assert "seed 1" not in message and "seed 3" not in message and "step 400" in message
    [path] = re.findall(r"--resume (\S+)", message)
    assert path == str(tmp_path / "r__s{seed}" / "model.pt")
    assert {p.name for p in tmp_path.rglob("*") if p.is_file()} == {"config.json", "metrics.csv", "model.pt", ".lock"}
    steps = {s: [int(r["step"]) for r in read_metrics(tmp_path / f"r__s{s}" / "metrics.csv")] for s in (1, 2, 3)}
    assert steps[2] == [200, 400, 600, 800] and all(set(steps[s]) <= {200, 400, 600, 800} for s in (1, 3))
    assert [load_ckpt(tmp_path / f"r__s{s}" / "model.pt")["step"] for s in (1, 2, 3)] == [400] * 3
    assert resume(ddpg, path, "--stop-after-step", 600)["step"] == 600
    for s in (1, 2, 3):
        assert [int(r["step"]) for r in read_metrics(tmp_path / f"r__s{s}" / "metrics.csv")] == [200, 400, 600]
        ckpt = load_ckpt(tmp_path / f"r__s{s}" / "model.pt")
        assert ckpt["step"] == 600 and all(torch.isfinite(v).all() for v in ckpt["critic"].values())


# ---------------------------------------------------------------------------------------------
# What a group may hold: every seed's replay buffer
# ---------------------------------------------------------------------------------------------
def fake_meminfo(module, tmp_path, monkeypatch, kilobytes):
    """The module's check_memory reading MemAvailable: `kilobytes` kB from a file of the test's (/proc/meminfo as
    check_memory names it, through the module's Path)."""
    meminfo, real = tmp_path / "meminfo", module.Path
    meminfo.write_text(f"MemTotal: {10 * kilobytes} kB\nMemAvailable: {kilobytes} kB\n")
    monkeypatch.setattr(module, "Path", lambda *parts: real(meminfo) if parts == ("/proc/meminfo",) else real(*parts))


def test_a_groups_replay_buffers_over_nine_tenths_of_the_available_memory_are_refused(td3, tmp_path, monkeypatch):
    """The replay buffers of a group, every seed's (here 2 x 20 rows of 36 bytes, Pendulum-v1's 2 * 3 + 1 + 2
    floats: 1440 bytes), over 90 % of MemAvailable (here 1 kB): refused in one line naming --num-seeds before a run
    folder is made; the same run of one seed (720 bytes) goes on."""
    fake_meminfo(td3, tmp_path, monkeypatch, 1)
    tiny = ["--total-timesteps", 20, "--learning-starts", 10, "--eval-episodes", 1]
    message = error_of(td3, group_argv(tmp_path, "g__s{seed}", *tiny, "--num-seeds", 2))
    assert message.startswith("td3.py: error: the replay buffer") and "--num-seeds" in message and "\n" not in message
    assert sorted(p.name for p in tmp_path.iterdir()) == ["meminfo"]
    assert group_run(td3, tmp_path, "alone", *tiny)["step"] == 20
