"""DDPG, as the TD3 paper's "OurDDPG" baseline (not Lillicrap et al.'s original), the DDPG
baseline of the DDPG++ paper, in one file.

    python ddpg.py --env Hopper-v4

One critic and its target; target y = r + gamma (1-d) Q'(x', mu'(x')) with no target noise; the
actor updated at every step to maximise Q(x, mu(x)); Gaussian exploration noise.
Defaults are the DDPG++ paper's Appendix A; gamma, tau and the buffer size are TD3's.
One departure from Algorithm 1: one update per env step after the burn-in, interleaved with collection,
not a whole trajectory of T steps then T updates. Appendix A's per-env settings (learning starts 10000
on HalfCheetah and Ant, learning rate 1e-4 on Humanoid) are run.sh's to apply, not these defaults.
Every network has a leading seed axis: --num-seeds K trains K independent seeds in lockstep, one
batched matmul per layer for all of them; no gradient, Adam state or statistic mixes between seeds.
What it does to the process that runs it: it writes only into its run folders (--output-dir), and sets
OMP_WAIT_POLICY=PASSIVE where unset (on import, before torch starts), torch's CPU threads (--threads), denormals
flushed to zero, SIGINT and SIGTERM handlers while it trains (put back after), torch's deterministic algorithms with
--torch-deterministic, and MUJOCO_GL=egl where unset with --capture-video.
"""
import copy
import math
import os
from collections import namedtuple
from dataclasses import dataclass, field

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch starts its threads: idle ones sleep, not spin
import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

ALGO = "ddpg"


# ---------------------------------------------------------------------------------------------
# Flags
# ---------------------------------------------------------------------------------------------
def flag(default, help, domain=None):
    """A flag's default, help text and domain: an interval whose ends are numbers, inf or other flags."""
    return field(default=default, metadata={"help": help, "domain": domain})


@dataclass
class Args:  # the algorithm's flags; the plumbing's, in Flags below main, follow them
    env: str = flag("Hopper-v4", "gymnasium env id with a bounded Box action space (also --env-id)")
    seed: int = flag(1, "seed of the first run: its networks, random streams, envs and action spaces (--eval-only: "
                        "the checkpoint's unless given)", "[0, inf)")
    num_seeds: int = flag(1, "train seeds --seed .. --seed+K-1 in lockstep in one process, each its own run folder",
                          "[1, inf)")
    total_timesteps: int = flag(1_000_000, "environment steps to train for", "[1, inf)")
    learning_starts: int = flag(1000, "steps of uniform random actions before the first update (burn-in)",
                                "[0, --total-timesteps)")
    batch_size: int = flag(100, "minibatch size", "[1, --buffer-size]")
    buffer_size: int = flag(1_000_000, "replay buffer capacity in transitions", "[1, inf)")
    learning_rate: float = flag(1e-3, "Adam learning rate of the actor and the critics", "(0, inf)")
    gamma: float = flag(0.99, "discount factor", "[0, 1)")
    tau: float = flag(0.005, "Polyak step of the targets towards the online networks", "(0, 1]")
    hidden_size: int = flag(256, "width of both hidden layers of every network", "[1, inf)")
    exploration_noise: float = flag(0.1, "std of the Gaussian exploration noise, in units of (high-low)/2", "[0, inf)")
    policy_frequency: int = flag(1, "update the actor and all targets on every k-th critic update", "[1, inf)")
    eval_every: int = flag(5000, "steps between deterministic evaluations", "[1, inf)")
    eval_episodes: int = flag(10, "episodes of each evaluation, episode i seeded seed + 100 + i", "[1, inf)")


# ---------------------------------------------------------------------------------------------
# Networks: the actor mu_theta and the critics Q_phi, 256-256 MLPs (Appendix A). Each seed's weights sit on a
# leading seed axis, so one batched matmul per layer (torch.baddbmm) evaluates every seed at once.
# Shapes: S seeds, N critics per seed, B the minibatch; the critics give (S, N, B), the actor (S, B, act_dim)
# ---------------------------------------------------------------------------------------------
def stacked_layers(sizes, rngs, n=None):  # one seed: [nn.Linear(i, o) for i, o in zip(sizes, sizes[1:])]
    """The layers of an MLP of `sizes` for each seed (N = n copies per seed if n is given), each initialised like
    nn.Linear from its own seed's generator: weights (S, [N,] fan_in, fan_out), biases (S, [N,] 1, fan_out)."""
    weights, biases = nn.ParameterList(), nn.ParameterList()
    copies = () if n is None else (n,)
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        bound = 1 / math.sqrt(fan_in)  # nn.Linear's U(-1/sqrt(fan_in), 1/sqrt(fan_in)), weights then biases
        weights.append(nn.Parameter(uniform(rngs, bound, *copies, fan_in, fan_out)))
        biases.append(nn.Parameter(uniform(rngs, bound, *copies, 1, fan_out)))
    return weights, biases


def mlp(weights, biases, h):  # one seed: nn.Sequential(nn.Linear, nn.ReLU, nn.Linear, nn.ReLU, nn.Linear)(h)
    """h (stack, B, in) through the layers, ReLU between: h @ w + b for every member of the stack at once."""
    for i, (w, b) in enumerate(zip(weights, biases)):
        h = torch.baddbmm(b, h, w)  # (stack, B, out), the stack S or S * N; w is nn.Linear's weight transposed
        if i < len(weights) - 1:
            h = torch.relu(h)
    return h


class Actor(nn.Module):
    """mu_theta(x) of each seed: a deterministic policy, tanh squashed into [low, high].
    (S, B, obs_dim) -> (S, B, act_dim)."""

    def __init__(self, obs_dim, act_dim, hidden, low, high, rngs):
        super().__init__()
        self.weights, self.biases = stacked_layers([obs_dim, hidden, hidden, act_dim], rngs)
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32, device=rngs[0].device))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32, device=rngs[0].device))
        self.register_buffer("scale", (self.high - self.low) / 2)

    def forward(self, obs):
        return self.low + (torch.tanh(mlp(self.weights, self.biases, obs)) + 1) * self.scale


class Critic(nn.Module):
    """N = n independent Q-networks Q_1..Q_N(x, u) per seed, each an MLP on [x, u].
    (S, B, obs_dim), (S, B, act_dim) -> (S, N, B)."""

    def __init__(self, obs_dim, act_dim, hidden, n, rngs):
        super().__init__()
        self.weights, self.biases = stacked_layers([obs_dim + act_dim, hidden, hidden, 1], rngs, n)

    def forward(self, obs, action, first=None):  # one seed: [q(torch.cat([obs, action], -1)) for q in (q1, q2)]
        """Q_1..Q_N(x, u) of each seed; first=k evaluates only Q_1..Q_k. The seeds' N critics run as one stack of
        S * N MLPs, critic i of seed s at s * N + i."""
        seeds, n = obs.shape[0], first or self.weights[0].shape[1]
        h = torch.cat([obs, action], -1)  # [x, u]: (S, B, in)
        h = h[:, None].expand(-1, n, -1, -1).flatten(0, 1)  # the same [x, u] for each critic: (S * N, B, in)
        weights = [w[:, :n].flatten(0, 1) for w in self.weights]  # (S, N, in, out) -> (S * N, in, out)
        biases = [b[:, :n].flatten(0, 1) for b in self.biases]  # (S, N, 1, out) -> (S * N, 1, out)
        return mlp(weights, biases, h).view(seeds, n, -1)  # (S * N, B, 1) -> (S, N, B)


# Algorithm 1's networks: the actor, the critics, their targets, and their optimizers
Agent = namedtuple("Agent", "actor critic actor_target critic_target actor_opt critic_opt")


def make_agent(args, obs_dim, act_dim, low, high, rngs):
    """Initialise the actor mu_theta, the N critics Q_phi_1..Q_phi_N and their targets (copies), and Adam for each."""
    actor = Actor(obs_dim, act_dim, args.hidden_size, low, high, rngs)
    critic = Critic(obs_dim, act_dim, args.hidden_size, 1, rngs)  # N = 1: one critic
    actor_target, critic_target = (copy.deepcopy(net).requires_grad_(False) for net in (actor, critic))  # frozen
    fused = {"fused": True} if rngs[0].device.type in ("cpu", "cuda") else {"foreach": True}
    return Agent(actor, critic, actor_target, critic_target,
                 torch.optim.Adam(actor.parameters(), lr=args.learning_rate, **fused),
                 torch.optim.Adam(critic.parameters(), lr=args.learning_rate, **fused))


def uniform(rngs, bound, *shape):
    """A U(-bound, bound) draw of `shape` for each seed from its own generator: (S, *shape)."""
    return torch.stack([torch.empty(shape, device=g.device).uniform_(-bound, bound, generator=g) for g in rngs])


def randn(rngs, *shape):
    """A standard normal draw of `shape` for each seed from its own generator: (S, *shape)."""
    return torch.stack([torch.randn(shape, generator=g, device=g.device) for g in rngs])


# ---------------------------------------------------------------------------------------------
# Replay buffer D of each seed: preallocated on the training device, sampled with one gather
# ---------------------------------------------------------------------------------------------
Batch = namedtuple("Batch", "obs actions rewards dones next_obs")  # (S, B, ...) each


class ReplayBuffer:
    """The last `capacity` transitions (x, u, r, d, x') of each seed, one row each; d marks termination
    only. The seeds add in lockstep: transition t of every seed sits in row t % capacity."""

    def __init__(self, seeds, capacity, obs_dim, act_dim, device, hold=False):
        self.capacity, self.obs_dim, self.act_dim = capacity, obs_dim, act_dim
        shape = (seeds, capacity, 2 * obs_dim + act_dim + 2)  # hold: write every page now, not as it fills
        self.data = (torch.zeros if hold else torch.empty)(shape, dtype=torch.float32, device=device)
        self.seed_index = torch.arange(seeds, device=device)[:, None]
        self.added = 0  # transitions added per seed, ever

    @property
    def size(self):
        return min(self.added, self.capacity)

    def add(self, obs, action, reward, terminated, next_obs):
        """One transition of each seed: arrays with a leading seed axis."""
        rows = np.concatenate([obs, action, np.stack([reward, terminated], 1), next_obs], 1).astype(np.float32)
        self.data[:, self.added % self.capacity] = torch.from_numpy(rows).to(self.data.device)
        self.added += 1

    def sample(self, batch_size, rngs):
        """A minibatch of each seed's own transitions, its indices drawn from its own generator."""
        index = torch.stack([torch.randint(self.size, (batch_size,), generator=g, device=g.device) for g in rngs])
        rows = self.data[self.seed_index, index]
        o, a = self.obs_dim, self.act_dim
        return Batch(rows[..., :o], rows[..., o:o + a], rows[..., o + a], rows[..., o + a + 1], rows[..., o + a + 2:])


# ---------------------------------------------------------------------------------------------
# Algorithm 1, steps 2-6: target, actor objective, target update, and the update they make up
# ---------------------------------------------------------------------------------------------
def td_target(batch, actor_target, critic_target, gamma):
    """Step 2: y = r + gamma (1 - d) Q'(x', mu'(x')), one target critic, no target noise.
    d is termination only: a time-limit truncation bootstraps. (S, B)."""
    with torch.no_grad():
        q_next = critic_target(batch.next_obs, actor_target(batch.next_obs))[:, 0]
        return batch.rewards + gamma * (1 - batch.dones) * q_next


def actor_loss(obs, action, critic):
    """Step 5: minus the batch mean of Q(x, mu(x)), for each seed."""
    return -critic(obs, action)[:, 0].mean(-1)


@torch.no_grad()  # else each in-place step is recorded by autograd, and the graph grows without end
def soft_update(target, online, tau):
    """Step 6: target <- (1 - tau) target + tau online, for every parameter."""
    torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)


def update(agent, batch, update_actor, args, rngs):
    """Algorithm 1, steps 2-6, on one minibatch of each seed. Each seed's losses are summed into one
    backward pass; as no seed's parameters enter another's loss, no gradient or Adam state mixes.
    Returns per-seed statistics as device tensors only (no host sync)."""
    actor, critic, actor_target, critic_target, actor_opt, critic_opt = agent
    # Step 2: the target y
    y = td_target(batch, actor_target, critic_target, args.gamma)
    # Step 3: the critic regresses y, (1/|B|) sum (y - Q(x, u))^2
    q = critic(batch.obs, batch.actions)
    critic_loss = ((q - y[:, None]) ** 2).mean(2).sum(1)  # q (S, N, B): the mean over B, the sum over the N
    critic_opt.zero_grad(set_to_none=True)
    critic_loss.sum().backward()  # (no operation across seeds, a global gradient-norm clip say, may enter here)
    critic_opt.step()
    critic_stats = torch.stack([critic_loss.detach(), q.detach().mean((1, 2))], 1)
    if not update_actor:
        return critic_stats, None
    action = actor(batch.obs)
    # Step 5: the actor ascends Q at its own action
    loss = actor_loss(batch.obs, action, critic)
    actor_opt.zero_grad(set_to_none=True)
    loss.sum().backward(inputs=list(actor.parameters()))
    actor_opt.step()
    # Step 6: Polyak averaging of all targets
    soft_update(critic_target, critic, args.tau)
    soft_update(actor_target, actor, args.tau)
    return critic_stats, torch.stack([loss.detach()], 1)


# ---------------------------------------------------------------------------------------------
# Acting and evaluation: deterministic episodes on a separate env per seed, reseeded every time
# ---------------------------------------------------------------------------------------------
@torch.no_grad()
def act(actor, obs, noise=0.0, rngs=None):
    """mu(x) + N(0, (noise * scale)^2) for each seed, the noise from its own generator, clipped to [low, high];
    noise=0 is the deterministic policy. obs (S, obs_dim) -> actions (S, act_dim), as numpy."""
    obs = torch.as_tensor(obs, dtype=torch.float32, device=actor.low.device)
    action = actor(obs.unsqueeze(1)).squeeze(1)  # each seed's state as a batch of B = 1: (S, 1, obs_dim)
    if noise > 0:
        action = (action + randn(rngs, action.shape[-1]) * noise * actor.scale).clamp(actor.low, actor.high)
    return action.cpu().numpy()


def evaluate(actor, envs, seeds, episodes, alive=None):
    """(mean, std, success rate) of the returns of `episodes` noiseless episodes of each seed's actor on its
    own env, episode i seeded seed + 100 + i; the success rate where the env's info has "success" (an
    episode succeeds when its last step does), else nan. The seeds step in lockstep, one forward for all."""
    alive = np.ones(len(envs), dtype=bool) if alive is None else alive
    returns, successes, current = [[] for _ in envs], [[] for _ in envs], np.zeros(len(envs))
    obs = np.stack([env.reset(seed=seed + 100)[0] for env, seed in zip(envs, seeds)])
    while any(len(r) < episodes for r, on in zip(returns, alive) if on):
        actions = act(actor, obs)
        for k, env in enumerate(envs):
            if not alive[k] or len(returns[k]) == episodes:
                continue
            obs[k], reward, terminated, truncated, info = env.step(actions[k])
            current[k] += float(reward)
            if terminated or truncated:
                returns[k].append(current[k])
                successes[k] += [float(info["success"])] if "success" in info else []
                current[k] = 0.0
                if len(returns[k]) < episodes:
                    obs[k] = env.reset(seed=seeds[k] + 100 + len(returns[k]))[0]
    return [(float(np.mean(r)), float(np.std(r)), float(np.mean(s)) if s else math.nan) if r else (math.nan,) * 3
            for r, s in zip(returns, successes)]


# ---------------------------------------------------------------------------------------------
# Training loop
# ---------------------------------------------------------------------------------------------
def main(argv=None):
    args = parse_args(argv)  # every flag checked against its domain: bad input ends here, in one line
    seeds = list(range(args.seed, args.seed + args.num_seeds))
    device = set_up_torch(args)  # the device; torch's threads, determinism and denormals (process-wide)
    envs = [make_env(args.env) for _ in seeds]  # one plain env per seed (the loop resets it), and one to evaluate on
    eval_envs = [make_env(args.env) for _ in seeds]
    for env, seed in [*zip(envs, seeds), *zip(eval_envs, [seed + 100 for seed in seeds])]:  # each seeded: its first
        env.reset(seed=seed), env.action_space.seed(seed), env.observation_space.seed(seed)  # reset and its spaces
    obs_dim, act_dim = envs[0].observation_space.shape[0], envs[0].action_space.shape[0]
    rngs = [torch.Generator(device).manual_seed(seed) for seed in seeds]  # each seed's own random stream
    agent = make_agent(args, obs_dim, act_dim, envs[0].action_space.low, envs[0].action_space.high, rngs)
    if args.eval_only:
        return evaluate_checkpoint(args, agent, eval_envs)
    run = Run(args, seeds, device, agent, obs_dim, act_dim)  # its folders and --resume checked, memory and disk sized
    # Initialise D = {}: the replay buffer, of at most --total-timesteps rows (the ring cannot wrap sooner)
    buffer = ReplayBuffer(len(seeds), run.capacity, obs_dim, act_dim, device, hold=args.check_resources)
    start_step, updates = run.restore(agent, buffer, rngs, envs) if args.resume else (0, 0)  # (--resume: as saved)
    update_after = args.learning_starts + start_step - buffer.added  # (a resume without a saved D refills it first)
    policy, update_step = agent.actor, update
    if args.compile:  # opt-in; measured no faster on a 2-core CPU after a ~20 s compile (docs/speed.md)
        policy, update_step = torch.compile(agent.actor), torch.compile(update)

    obs = np.zeros((len(seeds), obs_dim))
    done = np.ones(len(seeds), dtype=bool)  # each seed's episode ended: its env resets before the next step
    alive = np.ones(len(seeds), dtype=bool)  # the seeds still training: one whose numbers go non-finite ends alone
    returns, lengths = np.zeros(len(seeds)), np.zeros(len(seeds), dtype=int)
    episodes, sums, counts = [[] for _ in seeds], [0, 0], [0, 0]  # since the last row: episodes, update statistics
    with run:  # the folders held and written; until it ends, Ctrl-C or SIGTERM sets run.signal (the loop then stops)
        for step in range(start_step + 1, args.total_timesteps + 1):
            for k in np.flatnonzero(done):  # a new episode for each seed whose last one ended
                obs[k], _ = envs[k].reset()
            returns[done], lengths[done], done[:] = 0.0, 0, False
            # Collect: uniform actions during burn-in, then mu(x) + exploration noise; one step of each seed's env
            if step <= args.learning_starts:
                action = np.stack([env.action_space.sample() for env in envs])
            else:
                action = act(policy, obs, args.exploration_noise, rngs)
                alive &= np.isfinite(action).all(1)
            next_obs, reward, terminated = obs.copy(), np.zeros(len(seeds)), np.zeros(len(seeds), dtype=bool)
            for k in np.flatnonzero(alive):
                next_obs[k], reward[k], terminated[k], truncated, _ = envs[k].step(action[k])
                done[k] = terminated[k] or truncated
            # Store (x, u, r, d, x'): d = terminated; a truncated transition keeps its real final x'
            buffer.add(obs, action, reward, terminated, next_obs)
            returns, lengths, obs = returns + reward, lengths + 1, next_obs
            for k in np.flatnonzero(done):
                episodes[k].append((returns[k], lengths[k]))

            # One update per env step after the burn-in; actor and targets every k-th update
            if step > update_after:
                updates += 1
                batch = buffer.sample(args.batch_size, rngs)
                for i, stats in enumerate(update_step(agent, batch, updates % args.policy_frequency == 0, args, rngs)):
                    if stats is not None:  # the critics' statistics, and the actor's where it was updated
                        sums[i], counts[i] = sums[i] + stats, counts[i] + 1

            evaluation = None
            if step % args.eval_every == 0 or step == args.total_timesteps:
                evaluation = evaluate(agent.actor, eval_envs, seeds, args.eval_episodes, alive)
            last = run.signal or step in (args.stop_after_step, args.total_timesteps)
            if evaluation is not None or step % args.log_every == 0 or last:  # a row of metrics.csv for each seed
                alive = run.log(step, episodes, sums, counts, evaluation, alive)  # less the seeds gone non-finite
                episodes, sums, counts = [[] for _ in seeds], [0, 0], [0, 0]
            if args.checkpoint_every and step % args.checkpoint_every == 0 or last and args.save_model:
                run.save(step, updates, agent, buffer, rngs, envs, done, alive)
            if last:
                break
    return run.finish(step, agent.actor)


# =============================================================================================
# Plumbing: flags, run folders (logs, checkpoints, resume), sizing, --eval-only and video; none of it the algorithm.
# =============================================================================================
import argparse, contextlib, dataclasses, hashlib, importlib.metadata, importlib.util  # noqa: E401, E402
import json, platform, re, shutil, signal, sys, time  # noqa: E401, E402 (the algorithm above needs none of them)
from pathlib import Path  # noqa: E402

COLUMNS = ["step", "time", "sps", "train_return", "train_length", "train_episodes", "eval_return", "eval_std",
           "eval_success", "critic_loss", "actor_loss", "q_mean", "propensity_accuracy", "beta_mean",
           "beta_tilde_mean", "ess"]
STATS = (("critic_loss", "q_mean"), ("actor_loss", "propensity_accuracy", "beta_mean", "beta_tilde_mean", "ess"))
NETWORKS, OPTIMIZERS = ("actor", "critic", "actor_target", "critic_target"), ("actor_opt", "critic_opt")
MARGIN = 0.9  # a run may plan to take at most this share of the memory and of the disk that are free at its start
PROC, CGROUP = Path("/proc"), Path("/sys/fs/cgroup")  # where free_memory reads (the tests point them elsewhere)
START, HELD = int(time.time()), []  # the start, in default run names; the run folders' .lock files held, open


# Flags. Promise: bad input ends the run in one line on stderr, exit status 1, before a folder is made or a step taken
@dataclass
class Flags(Args):  # every flag: the algorithm's (Args), then the plumbing's; parse_args gives them as one object
    log_every: int = flag(1000, "steps between rows of metrics.csv and progress lines", "[1, inf)")
    device: str = flag("auto", "auto, cpu, cuda or cuda:N")
    threads: int = flag(0, "torch CPU threads (0: one a seed, at most one a core it may use; idle threads sleep)",
                        "[0, 1024]")
    check_resources: bool = flag(True, "refuse a run needing over 0.9 of free memory or disk; hold its buffer at once")
    torch_deterministic: bool = flag(False,
                                     "torch.use_deterministic_algorithms (CPU runs are deterministic without it)")
    output_dir: str = flag("runs", "folder that holds the run folders")
    run_name: str = flag("", "name of each run folder, {seed} filled in (default: env__algo__{seed}__time)")
    exp_name: str = flag("", "experiment this run belongs to, for grouping in plots (default: the algorithm)")
    save_model: bool = flag(True, "write model.pt at the end of the run and when stopped")
    checkpoint_every: int = flag(0, "steps between rolling checkpoints (0: only at the end)", "[0, inf)")
    save_buffer: bool = flag(True, "keep the replay buffer's rows with each checkpoint (buffer-STEP.npy)")
    resume: str = flag("", "continue the run of this model.pt ({seed} in the path: each seed's), appending to its logs")
    stop_after_step: int = flag(0, "stop cleanly after this step, with a checkpoint (0: never)",
                                "[0, --total-timesteps]")
    checkpoint: str = flag("", "model.pt to load for --eval-only")
    eval_only: bool = flag(False, "evaluate --checkpoint and exit")
    capture_video: bool = flag(False, "write a GIF of one evaluation episode at the end (MuJoCo needs EGL or OSMesa)")
    tensorboard: bool = flag(False, "also log to tensorboard (needs tensorboard)")
    track: bool = flag(False, "also log to Weights & Biases (needs wandb)")
    wandb_project: str = flag("ddpgpp-kit", "Weights & Biases project for --track")
    compile: bool = flag(False, "torch.compile the update and the policy (experimental)")


class Parser(argparse.ArgumentParser):
    def error(self, message):  # a mistyped flag: one line, not argparse's whole usage block
        fail(f"{message} (usage: {self.prog} [flags]; see --help)")


def parse_args(argv=None):
    """The flags, each in its domain (an interval whose ends are numbers, inf or flags), none that cannot go together,
    each file to read there and each package needed installed."""
    parser = Parser(prog=Path(__file__).name, description=__doc__.split("\n\n")[0],
                    formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in dataclasses.fields(Flags):
        names, domain = ["--" + f.name.replace("_", "-")] + ["--env-id"] * (f.name == "env"), f.metadata["domain"]
        kind = {"action": argparse.BooleanOptionalAction} if f.type is bool else {"type": f.type}
        help = f.metadata["help"] + f" (in {domain})" * bool(domain)
        parser.add_argument(*names, **kind, default=f.default, help=help)
    a = Flags(**vars(parser.parse_args(argv)))
    a.seed_given = parser.parse_args(argv, argparse.Namespace(seed=None)).seed is not None  # (for --eval-only)
    a.exp_name = a.exp_name or ALGO
    for f in (f for f in dataclasses.fields(Flags) if f.metadata["domain"]):
        value, domain = getattr(a, f.name), f.metadata["domain"]
        lo, hi = (float(getattr(a, e[2:].replace("-", "_")) if e[:2] == "--" else e) for e in domain[1:-1].split(", "))
        if not ((lo < value if domain[0] == "(" else lo <= value)  # (nan lies in none)
                and (value < hi if domain[-1] == ")" else value <= hi)):
            fail(f"--{f.name.replace('_', '-')} must be in {domain}, got {value!r}")
    seeds, cuda, count = range(a.seed, a.seed + a.num_seeds), torch.cuda.is_available(), torch.cuda.device_count()
    reads = [a.checkpoint] if a.eval_only else [a.resume.replace("{seed}", str(s)) for s in seeds] if a.resume else []
    for bad, message in [  # the flags cannot work together when ...
        (not re.fullmatch(r"auto|cpu|cuda(:\d+)?", a.device),
         f"--device must be auto, cpu, cuda or cuda:N, got {a.device!r}"),
        (seeds[-1] + 99 + a.eval_episodes >= 2**32, f"--seed {a.seed}: the seeds it derives (up to seed + num-seeds + "
                                                    "100 + eval-episodes) must stay below 2^32, numpy's limit"),
        ("/" in a.run_name or a.run_name in (".", ".."),
         f"--run-name must be a folder name, without /, got {a.run_name!r}"),
        (a.eval_only and not a.checkpoint, "--eval-only needs --checkpoint PATH"),
        (a.checkpoint and not a.eval_only, "--checkpoint is read by --eval-only; to continue a run, use --resume PATH"),
        (a.eval_only and bool(a.resume), "--eval-only and --resume cannot be combined"),
        (a.eval_only and a.num_seeds > 1, "--eval-only evaluates one checkpoint: use --num-seeds 1"),
        (a.num_seeds > 1 and a.resume and "{seed}" not in a.resume,
         "--resume of several seeds needs {seed} in its path"),
        (a.device.startswith("cuda") and not cuda, f"--device {a.device} but CUDA is not available"),
        (a.device[:5] == "cuda:" and cuda and int(a.device[5:]) >= count, f"--device {a.device}: {count} CUDA devices"),
        *[(not Path(p).is_file(), f"checkpoint {p} {'is not a file' if Path(p).exists() else 'does not exist'}")
          for p in reads],
        *[(wanted and not importlib.util.find_spec(package),
           f"{name} needs the {package} package: pip install {package}") for wanted, name, package in (
              (a.tensorboard, "--tensorboard", "tensorboard"), (a.track, "--track", "wandb"),
              (a.capture_video, "--capture-video", "imageio"))]]:
        if bad:
            fail(message)
    return a


def fail(message):
    """Bad input, or a run that cannot go on: one line on stderr, exit status 1, no traceback; its folders let go."""
    release()
    raise SystemExit(f"{Path(__file__).name}: error: " + " ".join(str(message).split()))


def set_up_torch(args):
    """The device; torch's threads, --torch-deterministic, and denormals flushed (Adam's moments of dead ReLU units
    decay into them, slow on CPUs)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()  # it may use
    torch.set_num_threads(args.threads or min(args.num_seeds, cores))  # (docs/speed.md: one seed gains nothing)
    if args.torch_deterministic:  # (imports torch's compiler stack, about 3 s, so only when asked)
        torch.use_deterministic_algorithms(True)
    torch.set_flush_denormal(True)
    return torch.device(("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device)


def make_env(env_id, render_mode=None):
    """The env of env_id, or one line where it cannot be made here or has no bounded Box action space."""
    try:
        if env_id not in gym.registry and importlib.util.find_spec("gymnasium_robotics"):
            gym.register_envs(importlib.import_module("gymnasium_robotics"))  # (AdroitHandDoor-v1, ...)
        env = gym.make(env_id, render_mode=render_mode) if render_mode else gym.make(env_id)
    except Exception as error:  # an unknown id, one gymnasium cannot parse, a missing dependency
        fail(f"unknown env {env_id!r}, or one that cannot be made here ({type(error).__name__}: {error})")
    env = gym.wrappers.FlattenObservation(env) if isinstance(env.observation_space, gym.spaces.Dict) else env
    space, model = env.action_space, getattr(env.unwrapped, "model", None)
    if not isinstance(space, gym.spaces.Box) or not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
        fail(f"{env_id} has a {type(space).__name__} action space; these algorithms need a Box with finite bounds")
    if render_mode and model is not None and "track" in [model.camera(i).name for i in range(model.ncam)]:
        env.unwrapped.mujoco_renderer.camera_id = model.camera("track").id  # (MuJoCo: the camera following the body)
    return env


# Run folders. Promises: one writer a folder (its .lock, flock'ed until the run ends, by the OS at the latest as the
# process exits; another process refused in one line naming the holder); config.json (flags, versions, this file's
# hash and commit, CPU kind; a resume adds its own); metrics.csv of whole rows, a resume dropping those past its
# checkpoint; a failed write (a full disk) stops the run in one line, the last checkpoint kept; each file written
# aside, synced, then renamed, so a kill leaves each whole; --resume continues exactly (on CPU, from an episode's end).
class Run:
    """Each seed's run folder: config.json, metrics.csv, trackers, and its checkpoint: model.pt (networks, Adam's
    state, random streams, step) and buffer-STEP.npy (the buffer's rows). Until its with-block ends: the folders
    held, and SIGINT or SIGTERM sets .signal to its name (a second Ctrl-C exits at once)."""

    def __init__(self, args, seeds, device, agent, obs_dim, act_dim):
        self.args, self.seeds, self.device, self.signal, self.ended = args, seeds, device, None, {}
        self.dirs, self.capacity, self.step = run_dirs(args, seeds), min(args.buffer_size, args.total_timesteps), None
        hold([folder for folder in self.dirs if folder.is_dir()])
        for folder, there in ((f, next(p for p in (f, *f.parents) if p.exists())) for f in self.dirs):
            if not args.resume and any((folder / name).exists() for name in ("config.json", "metrics.csv", "model.pt")):
                fail(f"{folder} already holds a run: pass a new --run-name, or --resume {folder / 'model.pt'}")
            if not there.is_dir() or not os.access(there, os.W_OK):
                fail(f"cannot {'write' if there.is_dir() else 'make'} the run folder {folder}: {there} is "
                     + ("not writable" if there.is_dir() else "a file"))
        paths = [Path(args.resume.replace("{seed}", str(seed))) for seed in seeds] if args.resume else []
        self.loaded = [load_checkpoint(path, args, obs_dim, act_dim, seed) for path, seed in zip(paths, seeds)]
        if len({c["step"] for c in self.loaded}) > 1:
            fail("the checkpoints are at different steps (" + ", ".join(f"seed {s}: {c['step']}" for s, c in zip(
                seeds, self.loaded)) + "): resume them in groups of one step each")
        for path, c in zip(paths, self.loaded):
            self.step, b = c["step"], c["buffer"] or {"capacity": self.capacity, "added": 0, "file": None}
            for bad, message in [
                (args.total_timesteps < self.step, f"--total-timesteps ({args.total_timesteps}) is below the "
                                                   f"checkpoint's step ({self.step})"),
                (0 < args.stop_after_step <= self.step, f"--stop-after-step ({args.stop_after_step}) must be after "
                                                        f"the checkpoint's step ({self.step})"),
                (b["capacity"] != self.capacity and b["added"] > min(b["capacity"], self.capacity),
                 f"checkpoint {path} holds a replay buffer of {b['capacity']} rows that this run's {self.capacity} "
                 f"would reorder: resume with its --buffer-size, {c['args']['buffer_size']}"),
                (b["file"] and not (path.parent / b["file"]).is_file(),  # (no buffer saved: no file to find)
                 f"checkpoint {path} names the buffer {b['file']}: missing")]:
                if bad:
                    fail(message)
        if args.total_timesteps == self.step:
            print(f"{', '.join(map(str, paths))}: the run is complete at step {self.step}, its --total-timesteps; "
                  "nothing to do (a larger --total-timesteps extends it)")
            release()
            raise SystemExit(0)
        check_fits(args, device, agent, self.dirs, obs_dim, act_dim)

    def __enter__(self):
        try:
            for folder, seed in zip(self.dirs, self.seeds):
                folder.mkdir(parents=True, exist_ok=True)
                hold([folder])
                resumed = self.step is not None and (folder / "metrics.csv").exists()
                old = json.loads((folder / "config.json").read_text()) if resumed else None
                config = run_config(self.args, self.device, seed)  # (a resume's added to the run's)
                config = config if old is None else {**old, "resumes": [*old.get("resumes", []), config]}
                rows = (folder / "metrics.csv").read_text().splitlines(True)[1:] if resumed else []
                keep = [row for row in rows if row.endswith("\n") and len(row.split(",")) == len(COLUMNS)
                        and int(row.split(",")[0]) <= self.step]  # (whole rows up to the checkpoint's step)
                write_atomic(folder / "metrics.csv", "".join([",".join(COLUMNS) + "\n", *keep]).encode())
                write_atomic(folder / "config.json", json.dumps(config, indent=2).encode())
        except OSError as error:
            fail(f"cannot write {error.filename} ({error.strerror})")
        self.writers, self.trackers = [], []  # the optional mirrors of the rows
        if self.args.tensorboard:
            from torch.utils.tensorboard import SummaryWriter
            self.writers = [SummaryWriter(str(folder)) for folder in self.dirs]
        if self.args.track:
            import wandb
            self.trackers = [wandb.init(project=self.args.wandb_project, name=folder.name, dir=str(folder),
                                        config={**dataclasses.asdict(self.args), "seed": seed}, resume="allow",
                                        reinit="create_new") for folder, seed in zip(self.dirs, self.seeds)]
        self.last_train, self.last_eval = [math.nan] * len(self.seeds), [math.nan] * len(self.seeds)
        self.started, self.since, self.since_step = time.time(), time.time(), self.step or 0
        self.handlers = {s: signal.signal(s, self.catch) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def catch(self, signum, frame):
        if self.signal is None:
            self.signal = signal.Signals(signum).name
            print(f"\n{self.signal}: finishing this step, then saving and exiting (again to quit at once)", flush=True)
        elif signum == signal.SIGINT:  # (a repeated SIGTERM does not: a scheduler may send it to process and group)
            raise KeyboardInterrupt

    def __exit__(self, *_):
        for s, handler in self.handlers.items():
            signal.signal(s, handler)
        for writer in self.writers:
            writer.close()
        for tracker in self.trackers:
            tracker.finish()
        release()

    def log(self, step, episodes, sums, counts, evaluation, alive):
        """A row of each training seed's means since the last, and a progress line; returns alive less the seeds whose
        actor output (alive cleared) or losses went non-finite: they end here, their error.txt saying why."""
        now, steps, alive = time.time(), f"in steps {self.since_step + 1}-{step}", alive.copy()
        sps, means = (step - self.since_step) / max(now - self.since, 1e-9), [
            (s / n).tolist() if n else [()] * len(self.seeds) for s, n in zip(sums, counts)]
        for k, folder in enumerate(self.dirs):
            if not alive[k] and k not in self.ended:
                self.end(k, f"non-finite actor output {steps}")
            if k in self.ended:
                alive[k] = False
                continue
            row = {"step": step, "time": round(now - self.started, 2), "sps": round(sps, 1), **dict(zip(
                ("train_return", "train_length", "train_episodes"), [*np.mean(episodes[k], 0), len(episodes[k])]
                if episodes[k] else [])), **dict(zip(STATS[0], means[0][k])), **dict(zip(STATS[1], means[1][k])),
                **dict(zip(("eval_return", "eval_std", "eval_success"), evaluation[k] if evaluation else []))}
            self.last_train[k] = row.get("train_return", self.last_train[k])
            self.last_eval[k] = row.get("eval_return", self.last_eval[k])
            text = ",".join("" if row.get(c) is None or math.isnan(row[c]) else str(row[c]) if isinstance(row[c], int)
                            else f"{row[c]:.6g}" for c in COLUMNS) + "\n"
            size = (folder / "metrics.csv").stat().st_size
            try:
                with open(folder / "metrics.csv", "a") as f:
                    f.write(text)
            except OSError as error:
                with contextlib.suppress(OSError):
                    os.truncate(folder / "metrics.csv", size)  # (the row cut back off: whole rows only)
                fail(f"cannot write {folder / 'metrics.csv'} ({error.strerror}) at step {step}: the run stops; "
                     + self.kept())
            scalars = {key: v for key, v in row.items() if math.isfinite(v)}
            for writer in self.writers[k:k + 1]:
                for key, value in scalars.items():
                    writer.add_scalar(key, value, step)
            for tracker in self.trackers[k:k + 1]:
                tracker.log(scalars, step=step)
            bad = [key for key in ("critic_loss", "actor_loss", "q_mean") if not math.isfinite(row.get(key, 0))]
            if bad:
                self.end(k, f"non-finite {bad[0]} {steps}")
                alive[k] = False
        on = np.flatnonzero(alive)
        print(f"{step}/{self.args.total_timesteps} | {sps:.0f} SPS" + f" x {len(on)} seeds" * (len(self.seeds) > 1)
              + f" | ETA {(self.args.total_timesteps - step) / max(sps, 1e-9) / 60:.0f} min"
              + f" | train return {' '.join(f'{self.last_train[k]:.1f}' for k in on)}"
              + f" | eval return {' '.join(f'{self.last_eval[k]:.1f}' for k in on)}", flush=True)
        self.since, self.since_step = time.time(), step
        if not alive.any():
            fail("; ".join(self.ended.values()))
        return alive

    def end(self, k, message):
        """Seed k stops training; its logs and last good checkpoint stay, its error.txt says why."""
        path = self.dirs[k] / "model.pt"
        self.ended[k] = (f"seed {self.seeds[k]}: {message}; logs kept in {self.dirs[k]}, last good checkpoint "
                         f"{path if path.exists() else '(none)'} left as it was")
        (self.dirs[k] / "error.txt").write_text(self.ended[k] + "\n")
        print(self.ended[k], flush=True)

    def save(self, step, updates, agent, buffer, rngs, envs, episode_ended, alive):
        """Each training seed's buffer-STEP.npy and model.pt written aside, then all renamed into place: a failed write
        removes them and stops the run in one line, the last checkpoints left whole."""
        training, written, name = np.flatnonzero(alive), [], f"buffer-{step}.npy" if self.args.save_buffer else None
        try:
            for k in training:
                if name:  # the filled rows in ring order (one of this step there already is not removed on failure)
                    written += [] if (self.dirs[k] / name).exists() else [self.dirs[k] / name]
                    save_rows(self.dirs[k] / name, buffer, k)
                state = {"algo": ALGO, "env": self.args.env, "hidden_size": self.args.hidden_size,
                         "seed": self.seeds[k], "obs_dim": buffer.obs_dim, "act_dim": buffer.act_dim, "step": step,
                         "updates": updates, "episode_boundary": bool(episode_ended[k]), "cpu": cpu_kind(),
                         "args": dataclasses.asdict(self.args),
                         **{net: seed_part(dict(getattr(agent, net).named_parameters()), k) for net in NETWORKS},
                         **{opt: seed_part(getattr(agent, opt).state_dict()["state"], k) for opt in OPTIMIZERS},
                         "rng": {"torch": rngs[k].get_state(), "env": envs[k].unwrapped.np_random.bit_generator.state,
                                 "action_space": envs[k].action_space.np_random.bit_generator.state},
                         "buffer": name and {"file": name, "added": buffer.added, "capacity": buffer.capacity}}
                written.append(self.dirs[k] / "model.pt.new")
                write_atomic(written[-1], lambda f: torch.save(state, f))
        except OSError as error:
            for path in written:
                path.unlink(missing_ok=True)
            fail(f"cannot write {error.filename} ({error.strerror}) at step {step}: the run stops; {self.kept()}")
        for k in training:
            os.replace(self.dirs[k] / "model.pt.new", self.dirs[k] / "model.pt")
            for old in set(self.dirs[k].glob("buffer-*.npy")) - {self.dirs[k] / str(name)}:
                old.unlink()  # (no checkpoint names it now)
        self.step = step

    def kept(self):
        """Where the last whole checkpoints are, with the --resume path that goes on (a group's: {seed})."""
        folder = self.dirs[0] if len(self.dirs) == 1 else run_dirs(self.args, ["{seed}"] * len(self.dirs))[0]
        return ("it has no checkpoint yet" if self.step is None else
                f"its checkpoints of step {self.step} are whole: continue with --resume {folder / 'model.pt'}")

    def restore(self, agent, buffer, rngs, envs):
        """Each seed's networks, Adam's state, random streams and buffer rows as its --resume checkpoint saved them (the
        buffer left empty where one has none); returns the checkpoint's step and update count."""
        with torch.no_grad():
            for net, (name, t) in ((net, p) for net in NETWORKS for p in getattr(agent, net).named_parameters()):
                t.copy_(torch.stack([c[net][name] for c in self.loaded]))
        for name, opt in ((name, getattr(agent, name)) for name in OPTIMIZERS):
            opt.load_state_dict({**opt.state_dict(), "state": stacked([c[name] for c in self.loaded])})
        for k, ckpt in enumerate(self.loaded):
            rngs[k].set_state(ckpt["rng"]["torch"])
            envs[k].unwrapped.np_random.bit_generator.state = ckpt["rng"]["env"]
            envs[k].action_space.np_random.bit_generator.state = ckpt["rng"]["action_space"]
        if all(c["buffer"] for c in self.loaded) and len({c["buffer"]["added"] for c in self.loaded}) == 1:
            for k, (folder, ckpt) in enumerate(zip(self.dirs, self.loaded)):
                load_rows(folder / ckpt["buffer"]["file"], buffer, k, ckpt["buffer"]["added"])
        else:
            print(f"resuming without a saved replay buffer: refilling it with {self.args.learning_starts} steps of the "
                  "resumed policy (with its exploration noise) before the next update")
        if not all(ckpt["episode_boundary"] for ckpt in self.loaded):
            print("the checkpoint fell mid-episode: the resumed run starts a new episode")
        print(f"resumed {', '.join(map(str, self.dirs))} at step {self.step}")
        updates, self.loaded = self.loaded[0]["updates"], []  # (no longer needed)
        return self.step, updates

    def finish(self, step, actor):
        """The end in one line (exit status 1 if a signal stopped it or a seed ended), the video if asked."""
        folders, args = ", ".join(map(str, self.dirs)), self.args
        if self.signal:  # (exit status 1, a line that is no error)
            raise SystemExit(f"stopped by {self.signal} at step {step}; logs in {folders}; {self.kept()}")
        if self.ended:
            fail("; ".join(self.ended.values()))
        if args.capture_video and step == args.total_timesteps:
            record_video(actor, args.env, self.seeds, self.dirs)
        print(f"{'done' if step == args.total_timesteps else 'stopped (--stop-after-step)'} at step {step}: eval "
              f"return {' '.join(f'{v:.2f}' for v in self.last_eval)}; logs in {folders}")
        return {"run_dirs": [str(d) for d in self.dirs], "run_dir": str(self.dirs[0]), "step": step,
                "eval_returns": self.last_eval, "eval_return": self.last_eval[0]}


def run_dirs(args, seeds):
    """Each seed's run folder: its --resume checkpoint's, else --output-dir/--run-name with {seed} filled in (a name
    without {seed} gets __s<seed> when there are several seeds)."""
    if args.resume:
        return [Path(args.resume.replace("{seed}", str(seed))).parent for seed in seeds]
    name = args.run_name or f"{args.env}__{ALGO}__{{seed}}__{START}"
    name += "__s{seed}" * ("{seed}" not in name and len(seeds) > 1)
    return [Path(args.output_dir) / name.replace("{seed}", str(seed)) for seed in seeds]


def hold(folders):
    """This process's flock on each folder's .lock, the file naming the process, or one line naming its holder."""
    if os.name != "posix":  # (no flock there: the folders are not held)
        return
    import fcntl
    for path in (folder / ".lock" for folder in folders if str(folder / ".lock") not in [f.name for f in HELD]):
        f = open(path, "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            f.close()
            fail(f"{path.parent} is in use by process {holder}: one process at a time writes a run folder")
        f.truncate(0), f.write(f"{os.getpid()} {os.uname().nodename}\n"), f.flush()
        HELD.append(f)


def release():
    while HELD:
        HELD.pop().close()


def write_atomic(path, data):
    """data (bytes, or a function writing into a file) into path.tmp, synced, then renamed over path: a kill or failed
    write at any moment leaves the old file whole and no partial one; a failed one raises an OSError naming path."""
    tmp = Path(f"{path}.tmp")
    try:
        with open(tmp, "wb") as f:
            data(f) if callable(data) else f.write(data)
            f.flush(), os.fsync(f.fileno())
        os.replace(tmp, path)
    except (OSError, RuntimeError) as error:  # (torch.save reports a failed write as a RuntimeError)
        tmp.unlink(missing_ok=True)
        raise OSError(getattr(error, "errno", None), getattr(error, "strerror", None) or str(error), str(path))


def save_rows(path, buffer, k):
    """Seed k's filled rows of the replay buffer, in ring order, into path (.npy) by write_atomic."""
    write_atomic(path, lambda f: np.save(f, buffer.data[k, :buffer.size].cpu().numpy()))


def load_rows(path, buffer, k, added):
    """Seed k's rows saved by save_rows back into the ring's first rows, a piece at a time (no second copy of them),
    `added` transitions in all: transition t in row t % capacity, for a ring that had wrapped or grown (see Run)."""
    rows = np.load(path, mmap_mode="r")
    for i in range(0, len(rows), 2**16):
        buffer.data[k, i:i + len(rows[i:i + 2**16])] = torch.from_numpy(np.array(rows[i:i + 2**16]))
    buffer.added = added


def seed_part(state, k):
    """Seed k's part of a state (nested dicts of tensors): each tensor's row k; a 0-dim one (Adam's step) whole."""
    if isinstance(state, dict):
        return {key: seed_part(v, k) for key, v in state.items()}
    return (state.detach()[k] if state.dim() else state).cpu().clone()


def stacked(parts):
    """A group's state from its seeds' parts, seed_part's inverse."""
    if isinstance(parts[0], dict):
        return {key: stacked([p[key] for p in parts]) for key in parts[0]}
    return torch.stack(parts) if parts[0].dim() else parts[0]


def load_checkpoint(path, args, obs_dim, act_dim, seed=None):
    """The checkpoint at `path`, or one line if it cannot be read or is of another algorithm, env, network or seed."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        found = {k: ckpt.get(k) for k in ("algo", "env", "hidden_size", "obs_dim", "act_dim", "seed")}
    except Exception as error:
        fail(f"cannot read checkpoint {path}: {type(error).__name__}: {error}")
    wanted = {"algo": ALGO, "env": args.env, "hidden_size": args.hidden_size, "obs_dim": obs_dim, "act_dim": act_dim}
    for key, value in {**wanted, **({} if seed is None else {"seed": seed})}.items():
        if found[key] != value:
            fail(f"checkpoint {path} is for {key} {found[key]!r}, this run has {value!r}")
    return ckpt


def cpu_kind():
    """What decides a CPU run's float rounding: the CPU's make and model (Linux's /proc/cpuinfo, else the platform's
    name) and the instruction set that torch's kernels use."""
    lines = (PROC / "cpuinfo").read_text().split("\n\n")[0].splitlines() if (PROC / "cpuinfo").is_file() else []
    info = dict(map(str.strip, line.split(":", 1)) for line in lines if ":" in line)
    make = ("{vendor_id} family {cpu family} model {model} stepping {stepping} ({model name})".format_map(info)
            if {"vendor_id", "cpu family", "model", "stepping", "model name"} <= set(info) else platform.processor())
    return f"{make}, torch {torch.backends.cpu.get_cpu_capability()}"


def run_config(args, device, seed):
    """Every flag, the versions, this file's hash and git commit (read from .git, a worktree's too: no git process),
    and the CPU's kind, so that a result traces to its code and machine."""
    source, text = Path(__file__).resolve(), lambda p: p.read_text().strip() if p.is_file() else ""
    git = next((p / ".git" for p in source.parents if (p / ".git").exists()), source)
    git = Path(text(git)[8:]) if git.is_file() and text(git)[:8] == "gitdir: " else git  # (a worktree's)
    common, head = git / (text(git / "commondir") or "."), text(git / "HEAD")
    ref = text(common / head[5:]) if head[:5] == "ref: " else head
    ref = ref or next((line[:40] for line in text(common / "packed-refs").splitlines() if line.endswith(head[4:])), "")
    installed = {(d.metadata["Name"] or "").lower(): d.version for d in importlib.metadata.distributions()}
    return {"algo": ALGO, "args": {**dataclasses.asdict(args), "seed": seed, "group": [args.seed, args.num_seeds]},
            "argv": sys.argv, "device": str(device), "threads": torch.get_num_threads(), "cpu": cpu_kind(),
            "file_sha256": hashlib.sha256(source.read_bytes()).hexdigest(), "git_commit": ref or None,
            "python": sys.version.split()[0],
            **{p: installed.get(p) for p in ("torch", "gymnasium", "mujoco", "numpy")},
            "started": time.strftime("%Y-%m-%d %H:%M:%S")}


# Sizing. Promise: memory and disk sized before the first step, and a run that would not fit refused in one line with
# the numbers (with --check-resources). run.sh's planner (tools/plan.py) sizes a grid by needs and free_memory.
def needs(args, agent, obs_dim, act_dim):
    """A run's peak bytes of memory (buffer rows; gradients and Adam's moments) and of disk (model.pt twice as it is
    replaced, and the buffer's rows twice: the last checkpoint's and the next's)."""
    rows, row = min(args.buffer_size, args.total_timesteps), 4 * (2 * obs_dim + act_dim + 2)
    params = 4 * sum(p.numel() for net in (agent.actor, agent.critic) for p in net.parameters())  # every seed's
    return args.num_seeds * rows * row + 3 * params, 8 * params + 2 * args.save_buffer * args.num_seeds * rows * row


def free_memory(device):
    """Bytes this process may still allocate: on CUDA the GPU's free memory; else the host's MemAvailable, the
    tightest limit less usage (less inactive file cache, which the kernel reclaims) of its cgroup (v2) and ancestors,
    and SLURM's allocation (SLURM_MEM_PER_NODE, else per CPU x CPUs, in MB)."""
    if device.type == "cuda":
        return {"GPU": torch.cuda.mem_get_info(device)[0]}

    def read(path, key=""):  # the number after `key` in a file, or None
        match = re.search(f"^{key}\\s*(\\d+)\\s", path.read_text() + " ", re.M) if path.is_file() else None
        return int(match[1]) if match else None
    cgroups = (PROC / "self/cgroup").read_text() if (PROC / "self/cgroup").is_file() else ""
    own = re.findall(r"^0::/(.*)$", cgroups, re.M)
    kb = read(PROC / "meminfo", "MemAvailable:")
    free = {} if kb is None else {"host": 1024 * kb}
    for folder in (CGROUP / up for up in ([Path(own[0]), *Path(own[0]).parents] if own else [])):
        limit, usage = read(folder / "memory.max"), read(folder / "memory.current")
        if limit is not None and usage is not None:
            spare = limit - usage + (read(folder / "memory.stat", "inactive_file") or 0)
            free["cgroup"] = min(free.get("cgroup", spare), spare)
    env = os.environ
    slurm = int(env.get("SLURM_MEM_PER_NODE", 0)) or int(env.get("SLURM_MEM_PER_CPU", 0)) * int(env.get(
        "SLURM_CPUS_ON_NODE", 1))
    return {**free, "SLURM": 2**20 * slurm} if slurm else free


def check_fits(args, device, agent, folders, obs_dim, act_dim):
    """With --check-resources, a peak (needs) over MARGIN of the free memory or disk refused in one line."""
    (memory, disk), gb = needs(args, agent, obs_dim, act_dim), lambda n: f"{n / 1e9:.2f} GB"
    free, there = free_memory(device), next(p for p in (folders[0], *folders[0].parents) if p.exists())
    disk -= sum(f.stat().st_size for d in folders for f in d.glob("buffer-*.npy"))  # a resumed run's last buffer
    if args.check_resources and not free:
        print(f"cannot read the free memory of this machine: the run's peak of {gb(memory)} is not checked")
    if args.check_resources and free and memory > MARGIN * min(free.values()):
        fail(f"the run needs {gb(memory)} of {'GPU ' * (device.type == 'cuda')}memory at its peak (replay buffers of "
             f"{args.num_seeds} seeds x {min(args.buffer_size, args.total_timesteps)} rows, networks), over "
             f"{MARGIN:.0%} of what is free (" + ", ".join(f"{k} {gb(v)}" for k, v in free.items()) + "): use fewer "
             "--num-seeds or a smaller --buffer-size (or --no-check-resources)")
    if args.check_resources and disk > MARGIN * shutil.disk_usage(there).free:
        fail(f"the run's checkpoints need {gb(disk)} more disk (model.pt, replay buffer rows), over {MARGIN:.0%} of "
             f"the {gb(shutil.disk_usage(there).free)} free under {there}: use --no-save-buffer, a smaller "
             "--buffer-size or another --output-dir (or --no-check-resources)")


# --eval-only and video.
def evaluate_checkpoint(args, agent, eval_envs):
    """--eval-only: one checkpoint's deterministic evaluation (and GIF, if asked), its episodes seeded as in its run
    (from the checkpoint's seed) unless --seed is given."""
    ckpt = load_checkpoint(args.checkpoint, args, agent.actor.weights[0].shape[1], len(agent.actor.low))
    seeds = [args.seed if args.seed_given else ckpt["seed"]]
    with torch.no_grad():
        for name, t in agent.actor.named_parameters():
            t[0] = ckpt["actor"][name]
    [(mean, std, success)] = evaluate(agent.actor, eval_envs, seeds, args.eval_episodes)
    print(f"eval return {mean:.2f} +- {std:.2f} over {args.eval_episodes} episodes" + f", success rate {success:.2f}"
          * (not math.isnan(success)) + f" (step {ckpt['step']}, episodes of seed {seeds[0]})")
    if args.capture_video:
        record_video(agent.actor, args.env, seeds, [Path(args.checkpoint).parent], Path(args.checkpoint).stem)
    return {"eval_return": mean, "eval_std": std, "eval_success": success}


def record_video(actor, env_id, seeds, folders, name="eval", max_bytes=2_000_000):
    """Each seed's first evaluation episode (seeded seed + 100: its return a logged one) as folder/videos/<name>-seed
    <seed>.gif, at half size, 64 colours, ~20 frames a second, or every 2nd, 4th, ... frame where it would pass
    max_bytes; where no renderer starts (MUJOCO_GL, default egl), a line saying why."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import imageio.v3 as iio
    envs = [make_env(env_id, render_mode="rgb_array_list") for _ in seeds]
    try:
        returns = evaluate(actor, envs, seeds, 1)
    except Exception as error:  # MuJoCo's renderer starts at the first render: no EGL or OSMesa library here
        if not re.search(r"EGL|OSMesa|GLFW|OpenGL|display", f"{type(error).__name__} {error}", re.I):
            raise
        return print(f"no video: {type(error).__name__}: {error} (needs MUJOCO_GL=egl or osmesa and its library)")
    for env, seed, folder, (episode_return, *_) in zip(envs, seeds, folders, returns):
        fps, path = env.metadata.get("render_fps", 30), folder / "videos" / f"{name}-seed{seed}.gif"
        frames, skip = env.render(), max(1, round(fps / 20))
        path.parent.mkdir(exist_ok=True)
        while True:  # every skip-th frame, every 2nd pixel
            iio.imwrite(path, np.stack(frames[::skip])[:, ::2, ::2], duration=1000 * skip / fps, loop=0, bits=6)
            if path.stat().st_size <= max_bytes or 2 * skip >= len(frames):
                break
            skip *= 2
        print(f"GIF of an episode of return {episode_return:.2f} written to {path}")


if __name__ == "__main__":
    main()
