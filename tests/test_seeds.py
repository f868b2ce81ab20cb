"""--num-seeds K: K seeds trained in lockstep in one process are K independent experiments. One stacked
update equals K single-seed updates; nothing of one seed reaches another; a seed inside a group starts
and draws as it does alone; a group stops, resumes (also under another K) and refuses foreign checkpoints;
a seed whose numbers go non-finite ends alone."""
import numpy as np
import pytest
import torch

from algo_helpers import FAST, generators, load_ckpt, read_metrics, run_main
from test_resilience import resume_and_save, rows, same_state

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
    says so); their per-seed statistics."""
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
        def agent_on(seeds):  # agent_of's networks moved to the device (Adam's state is made there), its generators too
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
            for (c1, a1), (c2, a2) in zip(group_stats, alone_stats):
                assert torch.allclose(c1[k], c2[0], rtol=tol) and (a1 is None) == (a2 is None), (device, dtype)
                assert a1 is None or torch.allclose(a1[k], a2[0], rtol=tol, atol=1e-9 if tol < 1e-5 else 1e-6)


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
    for (ca, aa), (cb, ab) in zip(stats_a, stats_b):
        assert torch.equal(ca[[0, 2]], cb[[0, 2]]) and not torch.equal(ca[1], cb[1])
        if aa is not None:
            assert torch.equal(aa[[0, 2]], ab[[0, 2]])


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


def group_run(module, tmp_path, name, *argv):
    return module.main([str(a) for a in [*RESUME, "--output-dir", tmp_path, "--run-name", name, *argv]])


def test_a_group_stops_and_resumes_exactly(ddpgpp, tmp_path):
    """A group of 2 stopped at an episode boundary and resumed as a group: the same metrics.csv of each
    seed as an uninterrupted group run, and the same final networks."""
    group_run(ddpgpp, tmp_path, "whole__s{seed}", "--total-timesteps", 1400, "--num-seeds", 2, "--propensity")
    group_run(ddpgpp, tmp_path, "split__s{seed}", "--total-timesteps", 1400, "--num-seeds", 2, "--propensity",
              "--stop-after-step", 1000)
    ddpgpp.main([str(a) for a in [*RESUME, "--total-timesteps", 1400, "--num-seeds", 2, "--propensity",
                                   "--resume", tmp_path / "split__s{seed}" / "model.pt"]])
    for seed in (1, 2):
        assert rows(tmp_path / f"split__s{seed}" / "metrics.csv") == rows(tmp_path / f"whole__s{seed}" / "metrics.csv")
        whole, split = (load_ckpt(tmp_path / f"{n}__s{seed}" / "model.pt") for n in ("whole", "split"))
        for key in ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt", "step", "updates"):
            assert same_state(whole[key], split[key]), (seed, key)


def test_a_group_resumes_under_another_group_size(td3, tmp_path):
    """A group of 2 stopped at step 700 resumes as two single runs, and two single runs stopped at one step
    resume as a group: each seed gets back exactly its networks, optimizers, random streams and buffer
    (resumed and saved again at once, with no step between)."""
    group_run(td3, tmp_path, "g__s{seed}", "--total-timesteps", 1000, "--num-seeds", 2, "--stop-after-step", 700)
    for seed in (1, 2):
        group_run(td3, tmp_path, f"one{seed}", "--total-timesteps", 1000, "--seed", seed, "--stop-after-step", 700)
    saved = {path: load_ckpt(path) for path in tmp_path.glob("*/model.pt")}
    for seed in (1, 2):  # the group, one seed at a time
        resume_and_save(td3, *RESUME, "--total-timesteps", 1000, "--seed", seed,
                        "--resume", tmp_path / f"g__s{seed}" / "model.pt")
    resume_and_save(td3, *RESUME, "--total-timesteps", 1000, "--num-seeds", 2,
                    "--resume", tmp_path / "one{seed}" / "model.pt")
    for path, before in saved.items():
        after = load_ckpt(path)
        for key in ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt", "rng", "buffer",
                    "step", "updates"):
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


@pytest.mark.parametrize("case, flags, words", [
    ("other-file", ["--file", "td3"], ["algo 'ddpgpp'", "'td3'"]),
    ("other-env", ["--env", "MountainCarContinuous-v0"],
     ["env 'Pendulum-v1', this run has 'MountainCarContinuous-v0'"]),
    ("other-size", ["--hidden-size", "16"], ["hidden_size 32, this run has 16"]),
    ("more-seeds", ["--num-seeds", "3"], ["g__s3", "does not exist"]),
    ("other-seeds", ["--seed", "2"], ["g__s3", "does not exist"]),
    ("no-seed-in-path", ["--resume-plain"], ["{seed}"]),
])
def test_a_groups_checkpoints_are_refused_by_another_run(group_checkpoints, ddpg, td3, ddpgpp, case, flags, words,
                                                         tmp_path):
    """Resuming a group's checkpoints with another file, env, network size or seed count: one line, and
    the group's folders as they were."""
    modules = {"ddpg": ddpg, "td3": td3, "ddpgpp": ddpgpp}
    module = modules[flags[1]] if flags[0] == "--file" else ddpgpp
    argv = [*RESUME, "--total-timesteps", "800", "--num-seeds", "2", "--resume", str(group_checkpoints)]
    if flags[0] == "--resume-plain":
        argv[argv.index("--resume") + 1] = str(group_checkpoints).replace("{seed}", "1")
    elif flags[0] != "--file":
        argv = [*argv, *flags]
    folders = [group_checkpoints.parent.parent / f"g__s{s}" for s in (1, 2)]
    before = [{p.name: p.read_bytes() for p in f.iterdir() if p.is_file()} for f in folders]
    with pytest.raises(SystemExit) as exit:
        module.main(argv)
    message = exit.value.code
    assert isinstance(message, str) and "\n" not in message and message.startswith(f"{module.ALGO}.py: error: ")
    for word in words:
        assert word in message, (word, message)
    assert [{p.name: p.read_bytes() for p in f.iterdir() if p.is_file()} for f in folders] == before


def test_checkpoints_at_different_steps_are_refused_as_a_group(td3, tmp_path):
    for seed, stop in ((1, 400), (2, 600)):
        group_run(td3, tmp_path, f"r{seed}", "--total-timesteps", 800, "--seed", seed, "--stop-after-step", stop)
    with pytest.raises(SystemExit) as exit:
        td3.main([*RESUME, "--total-timesteps", "800", "--num-seeds", "2",
                  "--resume", str(tmp_path / "r{seed}" / "model.pt")])
    assert all(words in exit.value.code for words in ("different steps", "seed 1: 400", "seed 2: 600"))


def test_a_seed_whose_loss_goes_non_finite_ends_alone(ddpg, tmp_path, monkeypatch):
    """NaN targets for seed 2 only, from the 301st update on: seed 2 ends at the next row, its error.txt and
    the final message naming the steps and the quantity, its last good checkpoint kept; seeds 1 and 3
    train to the end and write their final checkpoints; the run then exits with status 1."""
    real_target, real_act, calls = ddpg.td_target, ddpg.act, []

    def td_target(batch, *args):
        calls.append(1)
        y = real_target(batch, *args)
        return torch.cat([y[:1], y[1:2] * float("nan"), y[2:]]) if len(calls) > 300 else y

    monkeypatch.setattr(ddpg, "td_target", td_target)
    monkeypatch.setattr(ddpg, "act", lambda *a, **k: np.nan_to_num(real_act(*a, **k)))  # keep acting
    with pytest.raises(SystemExit) as exit:
        group_run(ddpg, tmp_path, "r__s{seed}", "--total-timesteps", 1200, "--num-seeds", 3, "--checkpoint-every", 400)
    message = exit.value.code
    assert "seed 2: non-finite critic_loss in steps 601-800" in message and "\n" not in message
    assert "seed 1" not in message and "seed 3" not in message
    assert "non-finite critic_loss in steps 601-800" in (tmp_path / "r__s2" / "error.txt").read_text()
    steps = {s: [int(r["step"]) for r in read_metrics(tmp_path / f"r__s{s}" / "metrics.csv")] for s in (1, 2, 3)}
    assert steps[2] == [200, 400, 600, 800] and steps[1] == steps[3] == [200, 400, 600, 800, 1000, 1200]
    ckpts = {s: load_ckpt(tmp_path / f"r__s{s}" / "model.pt") for s in (1, 2, 3)}
    assert [ckpts[s]["step"] for s in (1, 2, 3)] == [1200, 400, 1200]
    assert all(torch.isfinite(v).all() for s in (1, 3) for v in ckpts[s]["critic"].values())
