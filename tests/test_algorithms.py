"""Each file implements the algorithm its name says: the target y, the critics' regression, the actor's
objective, the networks and their initialisation, the delays and Polyak steps of the training loop, its
exploration, the evaluation, the replay buffer and what the loop stores in it.
Batches carry a leading seed axis (two seeds here); the networks compute every seed's slice."""
import copy
import inspect
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from algo_helpers import (FAST, N_CRITICS, PAPER_DEFAULTS, TINY_ENV, TINY_LIMIT, TINY_SUCCESS_ENV, TINY_TERMINAL_AT,
                          ClipActor, assert_rounding_close, generators, linear_critic, load_ckpt, make_batch,
                          noise_kwargs, read_metrics, register_tiny_env, register_tiny_success_env, run_main)

OBS, ACT, GAMMA = 3, 2, 0.9
LOW, HIGH = [-2.0, 0.0], [2.0, 1.0]  # asymmetric bounds, scale (2, 0.5)


def bootstrap(batch, q_next):
    """The tests' own r + gamma (1 - d) Q."""
    return batch.rewards + GAMMA * (1 - batch.dones) * q_next


def switching(q):
    """Both heads are the minimum somewhere, so min, Q1 and Q2 give different answers (q: seeds, heads, batch)."""
    return bool((q[:, 0] < q[:, 1]).any() and (q[:, 1] < q[:, 0]).any())


# ---------------------------------------------------------------------------------------------
# The target y
# ---------------------------------------------------------------------------------------------
def test_ddpg_target_uses_its_single_target_critic_at_the_target_action(ddpg):
    """DDPG: y = r + gamma (1-d) Q'(x', mu'(x')), Q' evaluated at the noiseless target action."""
    batch, actor, critic = make_batch(ddpg, 64, OBS, ACT), ClipActor(LOW, HIGH), linear_critic(1, OBS, ACT)
    y = ddpg.td_target(batch, actor, critic, GAMMA)
    mu = actor(batch.next_obs)
    assert all(torch.equal(a, mu) for a in critic.actions)
    assert y.shape == batch.rewards.shape
    assert torch.allclose(y, bootstrap(batch, critic.heads(batch.next_obs, mu)[:, 0]), atol=1e-6)


def test_td3_target_is_the_min_of_twin_critics_at_the_smoothed_action(td3):
    """TD3: y = r + gamma (1-d) min(Q1', Q2') at mu'(x') + noise, the noise actually there."""
    batch, actor, critic = make_batch(td3, 64, OBS, ACT), ClipActor(LOW, HIGH), linear_critic(2, OBS, ACT)
    y = td3.td_target(batch, actor, critic, GAMMA, **noise_kwargs(td3))
    smoothed = critic.actions[-1]
    assert not torch.allclose(smoothed, actor(batch.next_obs))
    q = critic.heads(batch.next_obs, smoothed)
    assert switching(q)
    assert torch.allclose(y, bootstrap(batch, q.min(1).values), atol=1e-6)


@pytest.mark.parametrize("policy_noise", [0.2, 5.0])
def test_td3_target_noise_stays_within_the_clip_and_the_action_bounds(td3, policy_noise):
    """TD3's smoothing noise is N(0, policy_noise) clipped to +-noise_clip, both in units of the
    action scale, and the smoothed action stays in [low, high]; each seed draws its own noise."""
    n, clip = 4096, 0.5
    actor, critic = ClipActor(LOW, HIGH), linear_critic(2, OBS, ACT)
    centre, low, high = (actor.low + actor.high) / 2, actor.low, actor.high
    where = torch.cat([centre.expand(n // 2, -1), high.expand(n // 4, -1), low.expand(n // 4, -1)])
    next_obs = torch.cat([where, torch.zeros(n, OBS - ACT)], 1).expand(2, -1, -1)
    batch = make_batch(td3, n, OBS, ACT)._replace(next_obs=next_obs)
    td3.td_target(batch, actor, critic, GAMMA, policy_noise=policy_noise, noise_clip=clip, rngs=generators(2))
    smoothed, mu = critic.actions[-1], actor(batch.next_obs)
    noise = (smoothed - mu) / actor.scale
    assert noise.abs().max() <= clip + 1e-5
    assert (smoothed >= low).all() and (smoothed <= high).all()
    assert not torch.equal(noise[0], noise[1])
    for seed_noise in noise:
        at_centre, at_high, at_low = seed_noise[:n // 2], seed_noise[n // 2:3 * n // 4], seed_noise[3 * n // 4:]
        if policy_noise < clip:  # the Gaussian, barely clipped
            assert torch.allclose(at_centre.std(0), torch.full((ACT,), policy_noise), atol=0.02)
            assert at_centre.mean(0).abs().max() < 0.02
        else:  # almost every draw is clipped to exactly +-clip scale
            assert ((at_centre.abs() - clip).abs() < 1e-5).float().mean() > 0.9
        assert (at_high <= 0).all() and (at_high < 0).any() and (at_low >= 0).all() and (at_low > 0).any()


def test_ddpgpp_target_is_the_min_of_twin_critics_at_the_noiseless_target_action(ddpgpp):
    """DDPG++ at its defaults: y = r + gamma (1-d) min(Q1', Q2')(x', mu'(x')), no noise, so the
    same batch gives the same y twice."""
    batch, actor, critic = make_batch(ddpgpp, 64, OBS, ACT), ClipActor(LOW, HIGH), linear_critic(2, OBS, ACT)
    y = ddpgpp.td_target(batch, actor, critic, GAMMA, **noise_kwargs(ddpgpp))
    again = ddpgpp.td_target(batch, actor, critic, GAMMA, **noise_kwargs(ddpgpp))
    mu = actor(batch.next_obs)
    assert torch.equal(y, again)
    assert all(torch.equal(a, mu) for a in critic.actions)
    q = critic.heads(batch.next_obs, mu)
    assert switching(q)
    assert torch.allclose(y, bootstrap(batch, q.min(1).values), atol=1e-6)


def test_terminal_transitions_do_not_bootstrap_and_the_others_do(algo):
    """d = 1: y = r exactly; d = 0 (a time-limit truncation included): y = r + gamma min Q'."""
    batch, actor = make_batch(algo, 64, OBS, ACT), ClipActor(LOW, HIGH)
    critic = linear_critic(N_CRITICS[algo.ALGO], OBS, ACT)
    y = algo.td_target(batch, actor, critic, GAMMA, **noise_kwargs(algo))
    done = batch.dones == 1
    q = critic.heads(batch.next_obs, critic.actions[-1]).min(1).values
    assert done.any() and (~done).any() and (q[~done].abs() > 1e-3).all()
    assert torch.equal(y[done], batch.rewards[done])
    assert torch.allclose(y[~done], bootstrap(batch, q)[~done], atol=1e-6)


# ---------------------------------------------------------------------------------------------
# Step 3: the critics regress y
# ---------------------------------------------------------------------------------------------
def sgd_agent(module, args):
    """make_agent's networks of two seeds for OBS, ACT in [LOW, HIGH], with plain gradient steps of size 1 in place
    of Adam: what a step changes is then minus the gradient the update computed."""
    agent = module.make_agent(args, OBS, ACT, np.array(LOW), np.array(HIGH), generators(2))
    return agent._replace(actor_opt=torch.optim.SGD(agent.actor.parameters(), lr=1.0),
                          critic_opt=torch.optim.SGD(agent.critic.parameters(), lr=1.0))


def test_every_critic_regresses_y_by_its_mean_squared_error(algo, monkeypatch):
    """Step 3: each critic Q_i of each seed steps along the gradient of (1/|B|) sum_B (y - Q_i(x, u))^2 at the
    buffer's (x, u), y held fixed: the update's step of the critics is the gradient of the sum of these losses
    over the critics (TD3, DDPG++: Q2 is trained as Q1 is); its statistics, by name, each seed's: critic_loss that
    sum, q_mean the mean of Q over the critics and the batch, and no actor_loss on an update without the actor's."""
    args = algo.parse_args(["--hidden-size", "16"])
    agent, n = sgd_agent(algo, args), 32
    batch = make_batch(algo, n, OBS, ACT)
    y = 5 * torch.randn(2, n, generator=torch.Generator().manual_seed(3))
    monkeypatch.setattr(algo, "td_target", lambda *a, **k: y)
    critic = copy.deepcopy(agent.critic)  # as it was before the step
    stats = algo.update(agent, batch, False, args, generators(2))
    q = critic(batch.obs, batch.actions)
    assert q.shape == (2, N_CRITICS[algo.ALGO], n) and set(stats) == {"critic_loss", "q_mean"}  # (no actor step)
    losses = ((y[:, None] - q) ** 2).sum(-1) / n  # (seeds, critics)
    grads = torch.autograd.grad(losses.sum(), list(critic.parameters()))
    for before, after, grad in zip(critic.parameters(), agent.critic.parameters(), grads):
        assert (grad.flatten(2).abs().amax(-1) > 0).all()  # every critic of every seed has something to learn
        assert torch.allclose(before - after, grad, rtol=1e-4, atol=1e-6)
    assert stats["critic_loss"].shape == stats["q_mean"].shape == (2,)
    assert torch.allclose(stats["critic_loss"], losses.sum(1).detach(), rtol=1e-5)
    assert torch.allclose(stats["q_mean"], q.mean((1, 2)).detach(), rtol=1e-5, atol=1e-7)


# ---------------------------------------------------------------------------------------------
# The actor's objective
# ---------------------------------------------------------------------------------------------
def actor_gradient(loss_fn, action):
    """Each seed's loss at `action` and the gradient of their sum with respect to the action."""
    action = action.clone().requires_grad_()
    loss = loss_fn(action)
    return loss, torch.autograd.grad(loss.sum(), action)[0]


def expected_actor(critic, obs, action, weights, use_min):
    """The tests' own loss -mean(w Q) of each seed and its gradient, Q = min over heads or Q1."""
    q = critic.heads(obs, action)
    head = q.argmin(1) if use_min else torch.zeros(obs.shape[:2], dtype=torch.long)
    chosen = q.gather(1, head[:, None])[:, 0]
    return -(weights * chosen).mean(-1), -(weights[..., None] * critic.C[head]) / obs.shape[1]


@pytest.fixture
def actor_case():
    """obs, actions of two seeds and a two-headed linear critic whose minimum switches between heads."""
    g = torch.Generator().manual_seed(1)
    obs, actions = torch.randn(2, 64, OBS, generator=g), torch.rand(2, 64, ACT, generator=g) * 2 - 1
    critic = linear_critic(2, OBS, ACT, seed=1)
    assert switching(critic.heads(obs, actions))
    return obs, actions, critic


def test_ddpg_actor_gradient_comes_from_its_critic(ddpg):
    """DDPG: the actor descends -mean Q(x, mu(x)) of its one critic."""
    batch, critic = make_batch(ddpg, 64, OBS, ACT), linear_critic(1, OBS, ACT)
    loss, grad = actor_gradient(lambda a: ddpg.actor_loss(batch.obs, a, critic), batch.actions)
    want_loss, want_grad = expected_actor(critic, batch.obs, batch.actions, torch.ones(2, 64), use_min=False)
    assert torch.allclose(loss, want_loss, atol=1e-6) and torch.allclose(grad, want_grad, atol=1e-7)


def test_td3_actor_gradient_comes_from_q1(td3, actor_case):
    """TD3: the actor's gradient is that of Q1 alone, also where Q2 is the smaller."""
    obs, actions, critic = actor_case
    loss, grad = actor_gradient(lambda a: td3.actor_loss(obs, a, critic), actions)
    want_loss, want_grad = expected_actor(critic, obs, actions, torch.ones(obs.shape[:2]), use_min=False)
    assert torch.allclose(loss, want_loss, atol=1e-6) and torch.allclose(grad, want_grad, atol=1e-7)


@pytest.mark.parametrize("min_q", [True, False], ids=["min_q", "q1"])
@pytest.mark.parametrize("weighted", [False, True], ids=["unweighted", "beta"])
def test_ddpgpp_actor_gradient_comes_from_min_q_or_q1_weighted_by_beta(ddpgpp, actor_case, min_q, weighted):
    """DDPG++: the actor's gradient is that of beta~ min(Q1, Q2) (Q1 with min_q=False); beta~ = 1
    without propensity."""
    obs, actions, critic = actor_case
    beta = torch.rand(obs.shape[:2], generator=torch.Generator().manual_seed(2)) if weighted else None
    kwargs = {} if min_q else {"min_q": False}  # the default is min(Q1, Q2)
    loss, grad = actor_gradient(lambda a: ddpgpp.actor_loss(obs, a, critic, beta, **kwargs), actions)
    weights = torch.ones(obs.shape[:2]) if beta is None else beta
    want_loss, want_grad = expected_actor(critic, obs, actions, weights, use_min=min_q)
    assert torch.allclose(loss, want_loss, atol=1e-6) and torch.allclose(grad, want_grad, atol=1e-7)


# ---------------------------------------------------------------------------------------------
# The networks
# ---------------------------------------------------------------------------------------------
def mlp_of(weights, biases, h):
    """The tests' own MLP: h @ w + b per layer, ReLU between; and the magnitude of its sums, the largest sum of the
    absolute terms of a layer's output, |h| @ |w| + |b| (what float32's rounding scales with)."""
    magnitude = 0.0
    with torch.no_grad():
        for layer, (w, b) in enumerate(zip(weights, biases)):
            magnitude = max(magnitude, float((h.abs() @ w.abs() + b.abs()).max()))
            h = h @ w + b
            h = torch.relu(h) if layer < len(weights) - 1 else h
    return h, magnitude


def test_critic_heads_are_independent_mlps_of_each_seed_and_first_selects_q1(algo):
    """Critic(...)(x, u) is (seeds, n, batch): head i of seed k the MLP of the [k, i] stacked weights, on
    seed k's inputs (to float32's rounding of the sums in another kernel); first=1 is Q1 only; changing one seed's
    head changes nothing else."""
    seeds, n = 3, 2
    critic = algo.Critic(OBS, ACT, 8, n, generators(seeds))
    g = torch.Generator().manual_seed(4)
    obs, action = torch.randn(seeds, 5, OBS, generator=g), torch.randn(seeds, 5, ACT, generator=g)
    q = critic(obs, action)
    assert q.shape == (seeds, n, 5)
    magnitudes = torch.zeros(seeds, n, 1)
    for k in range(seeds):
        for i in range(n):
            h, magnitudes[k, i] = mlp_of([w[k, i] for w in critic.weights], [b[k, i] for b in critic.biases],
                                         torch.cat([obs[k], action[k]], 1))
            assert_rounding_close(q[k, i], h[:, 0], magnitudes[k, i])
    assert critic(obs, action, first=1).shape == (seeds, 1, 5)
    assert_rounding_close(critic(obs, action, first=1), q[:, :1], magnitudes[:, :1])
    with torch.no_grad():
        critic.weights[0][1, 1].add_(1.0)
    changed = ~torch.isclose(critic(obs, action), q).all(-1)
    assert changed.tolist() == [[False, False], [False, True], [False, False]]


def test_actor_maps_into_the_action_bounds(algo):
    """Actor(x) = low + (tanh(MLP(x)) + 1) scale for each seed's weights, inside [low, high] even for extreme
    inputs (std 100). To float32's rounding of the MLP's sums in another kernel, times scale (tanh' <= 1): that
    reaches 1.3e-5 here on MKL's SSE4.2 path, 5.4e-6 on an AMD EPYC, exactly 0 on AVX-512."""
    actor = algo.Actor(OBS, ACT, 8, np.array(LOW), np.array(HIGH), generators(2))
    obs = torch.randn(2, 256, OBS, generator=torch.Generator().manual_seed(5)) * 100
    action = actor(obs)
    assert action.shape == (2, 256, ACT)
    assert torch.allclose(actor.scale, (torch.tensor(HIGH) - torch.tensor(LOW)) / 2)
    for k in range(2):
        h, magnitude = mlp_of([w[k] for w in actor.weights], [b[k] for b in actor.biases], obs[k])
        assert_rounding_close(action[k], actor.low + (torch.tanh(h) + 1) * actor.scale, magnitude * actor.scale)
    assert (action >= actor.low).all() and (action <= actor.high).all()


def test_every_layer_starts_as_nn_linears_uniform_within_one_over_sqrt_fan_in(algo):
    """Every layer of the actor and of the critics, weights and biases, starts as nn.Linear's U(-1/sqrt(fan_in),
    1/sqrt(fan_in)): no value past the bound, the largest within 10% of it on either side (256 seeds: every tensor
    holds at least 256 draws, so a bound of 1/fan_in, at most 1/sqrt(3) of this one, cannot pass), and, where a tensor
    holds enough draws to tell, half of them within half the bound, as a uniform's (a normal of its variance: 61%)."""
    args = algo.parse_args(["--hidden-size", "32"])
    agent = algo.make_agent(args, OBS, ACT, np.array(LOW), np.array(HIGH), generators(256))
    for net in (agent.actor, agent.critic):
        assert len(net.weights) == len(net.biases) == 3
        for layer, (w, b) in enumerate(zip(net.weights, net.biases)):
            bound = 1 / math.sqrt(w.shape[-2])  # fan_in: weights are (S, [N,] fan_in, fan_out)
            for name, values in (("weights", w), ("biases", b)):
                where = f"{type(net).__name__} layer {layer} {name}"
                values = values.detach().flatten()
                assert values.abs().max() <= bound * (1 + 1e-6), where
                assert values.max() > 0.9 * bound and values.min() < -0.9 * bound, where
                if len(values) >= 2000:
                    assert abs(float((values.abs() < bound / 2).float().mean()) - 0.5) < 0.05, where


def test_the_targets_start_as_copies_and_adam_steps_at_the_learning_rate(algo):
    """Algorithm 1's initialisation: the targets equal the actor and the critics but are copies of their own,
    outside autograd; two hidden layers of --hidden-size, the file's number of critics; one Adam over the actor's
    parameters and one over the critics', each at --learning-rate."""
    args = algo.parse_args(["--hidden-size", "16", "--learning-rate", "0.0123"])
    agent, n = algo.make_agent(args, OBS, ACT, np.array(LOW), np.array(HIGH), generators(2)), N_CRITICS[algo.ALGO]
    for online, target in ((agent.actor, agent.actor_target), (agent.critic, agent.critic_target)):
        for p, t in zip(online.parameters(), target.parameters(), strict=True):
            assert torch.equal(p, t) and p.data_ptr() != t.data_ptr() and p.requires_grad and not t.requires_grad
    assert [tuple(w.shape) for w in agent.actor.weights] == [(2, OBS, 16), (2, 16, 16), (2, 16, ACT)]
    assert [tuple(w.shape) for w in agent.critic.weights] == [(2, n, OBS + ACT, 16), (2, n, 16, 16), (2, n, 16, 1)]
    for optimizer, net in ((agent.actor_opt, agent.actor), (agent.critic_opt, agent.critic)):
        assert isinstance(optimizer, torch.optim.Adam) and [g["lr"] for g in optimizer.param_groups] == [0.0123]
        assert [id(p) for g in optimizer.param_groups for p in g["params"]] == [id(p) for p in net.parameters()]


def test_adam_steps_at_the_papers_learning_rate_by_default(algo):
    """Without --learning-rate both Adams step at Appendix A's rate: 1e-3 (DDPG, TD3), 3e-4 (DDPG++)."""
    agent = algo.make_agent(algo.parse_args([]), OBS, ACT, np.array(LOW), np.array(HIGH), generators(1))
    rate = PAPER_DEFAULTS["learning_rate"][algo.ALGO]
    assert [g["lr"] for opt in (agent.actor_opt, agent.critic_opt) for g in opt.param_groups] == [rate, rate]


# ---------------------------------------------------------------------------------------------
# Exploration: Gaussian noise in units of half the action range, clipped; uniform burn-in
# ---------------------------------------------------------------------------------------------
def test_exploration_noise_is_gaussian_in_units_of_half_the_action_range_and_clipped(algo):
    """act(mu, x, noise, rngs) = clip(mu(x) + N(0, (noise (high - low) / 2)^2), low, high), each seed's draw from its
    own generator; noise 0 is mu(x) itself. mu(x) = x's first entries here, for n seeds: half of them at the box's
    centre (never clipped), a quarter at its upper corner (half of the draws clipped), a quarter at its lower."""
    n, noise = 4000, 0.1
    low, high = torch.tensor(LOW), torch.tensor(HIGH)
    half_range = (high - low) / 2  # (2, 0.5): asymmetric, so that a wrong unit shows
    where = torch.cat([((low + high) / 2).expand(n // 2, -1), high.expand(n // 4, -1), low.expand(n // 4, -1)])
    obs, actor = torch.cat([where, torch.zeros(n, OBS - ACT)], 1).numpy(), ClipActor(LOW, HIGH)
    assert np.array_equal(algo.act(actor, obs), where.numpy())
    actions = torch.as_tensor(algo.act(actor, obs, noise, generators(n)))
    assert (actions >= low).all() and (actions <= high).all()
    deviation = (actions - where) / half_range
    at_centre, at_high, at_low = deviation[:n // 2], deviation[n // 2:3 * n // 4], deviation[3 * n // 4:]
    assert torch.allclose(at_centre.std(0), torch.full((ACT,), noise), rtol=0.05)
    assert at_centre.mean(0).abs().max() < 0.01
    for corner, sign in ((at_high, 1), (at_low, -1)):  # clipped to the bound, not redrawn or squashed
        assert (sign * corner <= 0).all() and 0.4 < float((corner == 0).float().mean()) < 0.6
        assert torch.allclose((sign * corner).clamp(max=0).pow(2).mean(0).sqrt(), torch.full((ACT,), noise / 2 ** 0.5),
                              rtol=0.1)
    alone = algo.act(actor, obs[n // 2:n // 2 + 1], noise, generators(1, first=n // 2))
    assert np.array_equal(alone[0], actions[n // 2].numpy())  # seed k's draw is its generator's, whatever the others


def test_the_loop_explores_uniformly_for_learning_starts_steps_then_with_the_files_noise(algo, tmp_path, monkeypatch):
    """Steps 1..--learning-starts: uniform random actions over the action box (Kolmogorov-Smirnov distance to
    U[-2, 2] on Pendulum below its 1 % critical value), without asking the actor, and no update; every later step
    acts with act(mu, x, --exploration-noise) at the file's default (Appendix A: 0.1, 0.1, 0.2), stores that
    action, and makes one update."""
    starts, total = 1000, 1050
    added, noisy, updated = [], [], []
    real_add, real_act, real_update = algo.ReplayBuffer.add, algo.act, algo.update

    def add(self, obs, action, *rest):
        added.append(np.array(action, copy=True))
        real_add(self, obs, action, *rest)

    def act(actor, obs, noise=0.0, rngs=None):
        action = real_act(actor, obs, noise, rngs)
        if noise:  # (the evaluation acts too, without noise)
            noisy.append((len(added) + 1, noise, action.copy()))
        return action

    monkeypatch.setattr(algo.ReplayBuffer, "add", add)
    monkeypatch.setattr(algo, "act", act)
    monkeypatch.setattr(algo, "update", lambda *a, **k: (updated.append(len(added)), real_update(*a, **k))[1])
    run_main(algo, tmp_path, *FAST, "--total-timesteps", str(total), "--learning-starts", str(starts),
             "--eval-every", str(total), "--eval-episodes", "1", "--no-save-model")
    burn_in = np.sort(np.concatenate(added[:starts])[:, 0])
    cdf = (burn_in + 2) / 4
    steps = np.arange(1, starts + 1) / starts
    assert max(np.abs(steps - cdf).max(), np.abs(steps - 1 / starts - cdf).max()) < 1.63 / starts ** 0.5
    assert [step for step, _, _ in noisy] == list(range(starts + 1, total + 1))
    assert {noise for _, noise, _ in noisy} == {PAPER_DEFAULTS["exploration_noise"][algo.ALGO]}
    assert all(np.array_equal(added[step - 1], action) for step, _, action in noisy)
    assert updated == list(range(starts + 1, total + 1))


# ---------------------------------------------------------------------------------------------
# Evaluation: noiseless episodes, episode i seeded seed + 100 + i, the success rate from info
# ---------------------------------------------------------------------------------------------
class Recorder(gym.Wrapper):
    """An env that records the seed of each reset, and each action with the observation it was taken at."""

    def __init__(self, env):
        super().__init__(env)
        self.seeds, self.steps = [], []

    def reset(self, *, seed=None, options=None):
        self.seeds.append(seed)
        self.obs, info = self.env.reset(seed=seed, options=options)
        return self.obs, info

    def step(self, action):
        self.steps.append((self.obs.copy(), np.array(action, copy=True)))
        self.obs, *rest = self.env.step(action)
        return (self.obs, *rest)


def test_evaluation_is_noiseless_and_seeds_episode_i_with_seed_plus_100_plus_i(algo):
    """evaluate(mu, envs, seeds, 3): seed s's env is reset with s + 100, s + 101, s + 102 for its three episodes and
    given the noiseless mu(x) at every step; it returns each seed's mean and (population) std of the returns and
    nan for a success rate where info has none. By hand on the tiny env: episode e returns 1 + 2 + 3 = 6 (even e,
    terminated at t = 3) or 1 + ... + 5 = 15 (odd e, truncated at t = 5): 6, 15, 6, mean 9, std sqrt(18)."""
    register_tiny_env()
    envs, actor = [Recorder(gym.make(TINY_ENV)) for _ in range(2)], ClipActor([-1.0], [1.0])
    results = algo.evaluate(actor, envs, [7, 30], 3)
    assert [env.seeds for env in envs] == [[107, 108, 109], [130, 131, 132]]
    for env, (mean, std, success) in zip(envs, results):
        assert len(env.steps) == 3 + 5 + 3
        assert all(np.array_equal(action, np.clip(obs[:1], -1, 1)) for obs, action in env.steps)
        assert mean == 9 and std == pytest.approx(math.sqrt(18)) and math.isnan(success)


@pytest.mark.parametrize("episodes, rate", [(3, 2 / 3), (4, 1 / 2)], ids=["3-episodes", "4-episodes"])
def test_evaluation_success_rate_is_the_share_of_episodes_whose_last_step_succeeds(algo, episodes, rate):
    """The success rate where info has "success": the share of episodes whose last step has it, not any step. On
    the tiny success env (every first step has it, the last step where the episode's seed is odd), seed 1's
    episodes, seeded 101, 102, 103, 104: 2 of the first 3 succeed, 2 of 4."""
    register_tiny_success_env()
    [(_, _, success)] = algo.evaluate(ClipActor([-1.0], [1.0]), [gym.make(TINY_SUCCESS_ENV)], [1], episodes)
    assert success == pytest.approx(rate)


def test_the_runs_evaluations_log_the_success_rate(algo, tmp_path):
    """metrics.csv's eval_success holds the evaluation's success rate: on the tiny success env, seed 1's 3
    evaluation episodes (seeded 101, 102, 103) give 2 / 3."""
    _, run_dir = run_main(algo, tmp_path, "--env", register_tiny_success_env(), "--total-timesteps", "20",
                          "--learning-starts", "10", "--batch-size", "4", "--hidden-size", "8", "--eval-every", "20",
                          "--eval-episodes", "3", "--threads", "1", "--no-save-model")
    assert float(read_metrics(run_dir / "metrics.csv")[-1]["eval_success"]) == pytest.approx(2 / 3, rel=1e-5)


# ---------------------------------------------------------------------------------------------
# The training loop's calls, traced through main()
# ---------------------------------------------------------------------------------------------
TRACED = {"ddpg": ("ddpg", []), "td3": ("td3", []), "ddpgpp": ("ddpgpp", []),
          "ddpgpp-propensity": ("ddpgpp", ["--propensity"]),
          "ddpgpp-propensity-q1": ("ddpgpp", ["--propensity", "--no-actor-min-q"])}


@pytest.fixture(scope="module", params=list(TRACED))
def traced(request, tmp_path_factory):
    """A short run of main() with td_target and actor_loss wrapped: the arguments of each call, and
    for td_target y and a second evaluation on the same batch (random state forked, run unchanged);
    and the run's final checkpoint."""
    name, extra = TRACED[request.param]
    module = request.getfixturevalue(name)
    calls = {"td_target": [], "actor_loss": []}
    originals = {key: getattr(module, key) for key in calls}
    make_agent = module.make_agent

    def wrap(key):
        def wrapper(*a, **k):
            out = originals[key](*a, **k)
            bound = inspect.signature(originals[key]).bind(*a, **k)
            bound.apply_defaults()
            record = dict(bound.arguments, out=out)
            if key == "td_target":  # the same batch again, the random streams put back as they were
                rngs = record.get("rngs") or []
                states = [g.get_state() for g in rngs]
                record["again"] = originals[key](*a, **k)
                for g, state in zip(rngs, states):
                    g.set_state(state)
            else:  # the online actor's action at these states, now, and the update's minibatch
                record.update(mu=calls["agent"].actor(record["obs"]).detach(), batch=calls["td_target"][-1]["batch"])
            calls[key].append(record)
            return out
        return wrapper

    with pytest.MonkeyPatch.context() as mp:
        for key in list(calls):
            mp.setattr(module, key, wrap(key))
        mp.setattr(module, "make_agent", lambda *a, **k: calls.setdefault("agent", make_agent(*a, **k)))
        _, run_dir = run_main(module, tmp_path_factory.mktemp(request.param), *FAST, *extra, "--total-timesteps", "100",
                              "--learning-starts", "96", "--eval-every", "100", "--eval-episodes", "1")
    assert len(calls["td_target"]) == 4 and calls["actor_loss"]
    return module, extra, calls, load_ckpt(run_dir / "model.pt")


def test_main_target_uses_the_target_networks(traced):
    """main's target always comes from the same actor and critic, the run's target networks: at the end
    they hold the checkpoint's actor_target and critic_target, not its online networks."""
    _, _, calls, ckpt = traced
    for key, target, online in (("actor_target", "actor_target", "actor"),
                                ("critic_target", "critic_target", "critic")):
        nets = {id(c[key]): c[key] for c in calls["td_target"]}
        assert len(nets) == 1
        state = {name: p[0] for name, p in next(iter(nets.values())).named_parameters()}  # the one seed's slice
        assert all(torch.equal(state[n], ckpt[target][n]) for n in state)
        assert not all(torch.equal(state[n], ckpt[online][n]) for n in state)
    assert all(not c["out"].requires_grad for c in calls["td_target"])


def test_target_networks_stay_out_of_autograd_during_training(traced):
    """After the updates of a run the target networks are still frozen leaves: no parameter requires
    grad or hangs on an autograd graph (which would grow with every soft update)."""
    _, _, calls, _ = traced
    for key in ("actor_target", "critic_target"):
        for p in calls["td_target"][-1][key].parameters():
            assert not p.requires_grad and p.grad_fn is None, key


def test_main_target_is_noisy_only_in_td3(traced):
    """The same batch gives the same y twice in DDPG and DDPG++ (no target noise), not in TD3."""
    module, _, calls, _ = traced
    same = [torch.equal(c["out"], c["again"]) for c in calls["td_target"]]
    assert same == [module.ALGO != "td3"] * len(same)


def test_main_actor_objective_follows_the_flags(traced):
    """Each actor step of main takes actor_loss at the minibatch's states x, at the online actor's mu(x) (with its
    gradient), against the online critics; DDPG++'s with min(Q1, Q2) unless --no-actor-min-q, and beta~ with
    --propensity (a batch of weights in [0, 1], min-max normalised, without gradient), else none."""
    module, extra, calls, _ = traced
    for call in calls["actor_loss"]:
        assert torch.equal(call["obs"], call["batch"].obs)
        assert call["action"].requires_grad and torch.equal(call["action"].detach(), call["mu"])
        assert call["critic"] is calls["agent"].critic
        if module.ALGO != "ddpgpp":
            continue
        assert call["min_q"] is ("--no-actor-min-q" not in extra)
        beta = call["beta_tilde"]
        if "--propensity" not in extra:
            assert beta is None
            continue
        assert beta is not None and beta.shape == call["obs"].shape[:2] and not beta.requires_grad
        assert (beta.min(-1).values == 0).all() and (beta.max(-1).values == 1).all()


# ---------------------------------------------------------------------------------------------
# Delays and Polyak steps, from the checkpoints of a real run after each update
# ---------------------------------------------------------------------------------------------
LEARNING_STARTS, UPDATES, TAU = 40, 6, 0.25
DELAYS = {"ddpg": ("ddpg", [], 1), "td3": ("td3", [], 2), "ddpgpp": ("ddpgpp", [], 1),
          "ddpgpp-propensity": ("ddpgpp", ["--propensity"], 1),
          "td3-frequency-3": ("td3", ["--policy-frequency", "3"], 3)}
NETS = ("actor", "critic", "actor_target", "critic_target")


@pytest.fixture(scope="module", params=list(DELAYS))
def delayed(request, tmp_path_factory):
    """The networks checkpointed after the burn-in and after each of the first UPDATES updates of a
    run with --checkpoint-every 1 (torch.save wrapped to keep a copy of each), and the expected
    policy frequency."""
    name, extra, frequency = DELAYS[request.param]
    module = request.getfixturevalue(name)
    saved, original = {}, torch.save

    def keep(obj, f):
        if obj["step"] >= LEARNING_STARTS:
            saved[obj["step"] - LEARNING_STARTS] = copy.deepcopy({k: obj[k] for k in NETS + ("updates",)})
        original(obj, f)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(module.torch, "save", keep)
        run_main(module, tmp_path_factory.mktemp(request.param), *FAST, *extra, "--total-timesteps", "1000",
                 "--learning-starts", str(LEARNING_STARTS), "--stop-after-step", str(LEARNING_STARTS + UPDATES),
                 "--checkpoint-every", "1", "--eval-every", "1000", "--tau", str(TAU), "--learning-rate", "0.01")
    assert sorted(saved) == list(range(UPDATES + 1))
    assert [saved[k]["updates"] for k in saved] == list(range(UPDATES + 1))
    return saved, frequency


def test_soft_update_is_an_exact_polyak_step_outside_autograd(algo):
    """soft_update(target, online, tau): every target parameter becomes (1 - tau) target + tau online (to float32's
    rounding: a lerp takes other steps), the online ones untouched, the target still a frozen leaf even when online
    requires grad."""
    online, target = algo.Critic(OBS, ACT, 8, 2, generators(2)), algo.Critic(OBS, ACT, 8, 2, generators(2, 5))
    target.requires_grad_(False)
    before = [p.clone() for p in target.parameters()]
    online_before = [p.clone() for p in online.parameters()]
    algo.soft_update(target, online, 0.3)
    for old, new, towards, towards_before in zip(before, target.parameters(), online.parameters(), online_before):
        assert_rounding_close(new, 0.7 * old + 0.3 * towards, old.abs() + towards.abs())
        assert torch.equal(towards, towards_before)
        assert not new.requires_grad and new.grad_fn is None


def changed(before, after):
    return any(not torch.equal(before[k], after[k]) for k in before)


def test_actor_and_targets_change_only_on_every_policy_frequency_th_update(delayed):
    """Update k (counted from 1) changes the actor and all targets iff k % policy_frequency == 0
    (TD3: every 2nd; DDPG, DDPG++: every one); the critic changes on every update."""
    saved, frequency = delayed
    for k in range(1, UPDATES + 1):
        before, after = saved[k - 1], saved[k]
        assert changed(before["critic"], after["critic"]), k
        for net in ("actor", "actor_target", "critic_target"):
            assert changed(before[net], after[net]) == (k % frequency == 0), (k, net)


def test_targets_move_exactly_tau_towards_the_online_networks(delayed):
    """On each policy update: target <- (1 - tau) target + tau online, online after this update."""
    saved, frequency = delayed
    for k in range(frequency, UPDATES + 1, frequency):
        for target, online in (("actor_target", "actor"), ("critic_target", "critic")):
            for name, old in saved[k - 1][target].items():
                new, towards = saved[k][target][name], saved[k][online][name]
                want, scale = (1 - TAU) * old + TAU * towards, old.abs() + towards.abs()
                assert_rounding_close(new, want, scale, f"{target}.{name} after update {k}")
            moved = max((saved[k][target][n] - saved[k - 1][target][n]).abs().max() for n in saved[k][target])
            assert moved > 1e-3, (k, target)  # the check above is not vacuous


# ---------------------------------------------------------------------------------------------
# The replay buffer, and what the loop puts into it
# ---------------------------------------------------------------------------------------------
def transition(i, k=0):
    """Transition i of seed k, every field encoding i and k in exactly representable numbers."""
    return (np.array([i, i + 0.5, -i - 100 * k], np.float32), np.array([i / 8, -k / 8], np.float32), 10.0 + i,
            i % 3 == 0, np.array([i + 1, i + 0.25, -i - 100 * k], np.float32))


def add(buffer, i, seeds):
    """Transition i of every seed."""
    buffer.add(*(np.stack(field) for field in zip(*(transition(i, k) for k in range(seeds)))))


def sampled_indices(buffer, seeds, n=2000):
    """The transitions i of n samples of each seed, each checked field by field against transition(i, k)."""
    batch = buffer.sample(n, generators(seeds))
    assert [tuple(v.shape) for v in batch] == [(seeds, n, 3), (seeds, n, 2), (seeds, n), (seeds, n), (seeds, n, 3)]
    found = []
    for k in range(seeds):
        found.append(set())
        for row in zip(*(v[k] for v in batch)):
            i = int(row[0][0])
            want = transition(i, k)
            assert np.array_equal(row[0].numpy(), want[0]) and np.array_equal(row[1].numpy(), want[1])
            assert float(row[2]) == want[2] and float(row[3]) == float(want[3])
            assert np.array_equal(row[4].numpy(), want[4])
            found[k].add(i)
    return found


def test_buffer_stores_and_samples_what_was_added(algo):
    """Below capacity: size counts the additions; each seed samples whole transitions of its own, all of them."""
    buffer = algo.ReplayBuffer(2, 10, 3, 2, torch.device("cpu"))
    for i in range(6):
        add(buffer, i, 2)
    assert buffer.size == 6 and buffer.added == 6
    assert sampled_indices(buffer, 2) == [set(range(6))] * 2


def test_buffer_wraps_around_at_capacity(algo):
    """Past capacity the oldest transitions are overwritten: only the last `capacity` are sampled."""
    buffer = algo.ReplayBuffer(2, 4, 3, 2, torch.device("cpu"))
    for i in range(10):
        add(buffer, i, 2)
    assert buffer.size == 4 and buffer.added == 10
    assert sampled_indices(buffer, 2) == [{6, 7, 8, 9}] * 2


def test_loop_stores_real_final_observations_and_termination_only(algo, tmp_path, monkeypatch):
    """On a tiny env with a TimeLimit, every transition main stores is one real step (x' = x one step
    later, never a final -> reset pair); a terminated one is marked done, a truncated one is not
    and keeps its real final observation."""
    added = []

    class RecordingBuffer(algo.ReplayBuffer):
        def add(self, obs, action, reward, terminated, next_obs):
            added.append([(np.array(o, copy=True), float(r), bool(d), np.array(n, copy=True))
                          for o, r, d, n in zip(obs, reward, terminated, next_obs)])
            super().add(obs, action, reward, terminated, next_obs)

    monkeypatch.setattr(algo, "ReplayBuffer", RecordingBuffer)
    steps = 40
    run_main(algo, tmp_path, "--env", register_tiny_env(), "--total-timesteps", str(steps), "--learning-starts", "20",
             "--batch-size", "8", "--hidden-size", "8", "--eval-every", str(steps), "--eval-episodes", "1",
             "--threads", "1", "--no-save-model", "--num-seeds", "2", name="run__s{seed}")
    assert len(added) == steps and all(len(seeds) == 2 for seeds in added)
    for k in range(2):
        check_transitions([seeds[k] for seeds in added])


def check_transitions(added):
    """One seed's stored transitions: each one a real step of the tiny env, episodes complete."""
    episodes = {}
    for obs, reward, terminated, next_obs in added:
        episode, t = next_obs
        assert obs[0] == episode and t == obs[1] + 1 and reward == t
        assert terminated == (episode % 2 == 0 and t == TINY_TERMINAL_AT)
        episodes.setdefault(int(episode), []).append((int(obs[1]), terminated))
    *complete, last = sorted(episodes)
    assert complete == list(range(complete[0], last)) and len(complete) >= 4
    for e in complete:
        length = TINY_TERMINAL_AT if e % 2 == 0 else TINY_LIMIT
        assert [t for t, _ in episodes[e]] == list(range(length))
        assert episodes[e][-1][1] == (e % 2 == 0)  # terminated, or truncated with its real final x'
