"""TD3 (Fujimoto, van Hoof, Meger: "Addressing Function Approximation Error in Actor-Critic
Methods"), the baseline of the DDPG++ paper, in one file.

    python td3.py --env Hopper-v4

Twin critics and their targets; target y = r + gamma (1-d) min(Q1', Q2') at the target actor's
action plus clipped noise (target policy smoothing); the actor and the targets updated on every
second critic update (delayed policy updates), the actor maximising Q1.
Defaults are the DDPG++ paper's Appendix A; gamma, tau and the buffer size are TD3's.
One departure from Algorithm 1: one update per env step after the burn-in, interleaved with collection,
not a whole trajectory of T steps then T updates. Appendix A's per-env settings (learning starts 10000
on HalfCheetah and Ant, learning rate 1e-4 on Humanoid) are run.sh's to apply, not these defaults.
Every network has a leading seed axis: --num-seeds K trains K independent seeds in lockstep, one
batched matmul per layer for all of them; no gradient, Adam state or statistic mixes between seeds.
"""
import copy
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn

ALGO = "td3"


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
    policy_frequency: int = flag(2, "update the actor and all targets on every k-th critic update", "[1, inf)")
    policy_noise: float = flag(0.2, "std of the target policy smoothing noise, in units of (high-low)/2 (0: none)",
                               "[0, inf)")
    noise_clip: float = flag(0.5, "clip of the target policy smoothing noise, in units of (high-low)/2", "[0, inf)")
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


class Agent(NamedTuple):
    """Algorithm 1's networks: the actor, the critics, their targets, and their optimizers."""
    actor: Actor
    critic: Critic
    actor_target: Actor
    critic_target: Critic
    actor_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer


def make_agent(args, obs_dim, act_dim, low, high, rngs):
    """Initialise the actor mu_theta, the N critics Q_phi_1..Q_phi_N and their targets (copies), and Adam for each."""
    actor = Actor(obs_dim, act_dim, args.hidden_size, low, high, rngs)
    critic = Critic(obs_dim, act_dim, args.hidden_size, 2, rngs)  # N = 2: twin critics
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
class Batch(NamedTuple):
    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    dones: torch.Tensor
    next_obs: torch.Tensor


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
def td_target(batch, actor_target, critic_target, gamma, policy_noise=0.0, noise_clip=0.5, rngs=None):
    """Step 2: y = r + gamma (1 - d) min(Q1'(x', u'), Q2'(x', u')) at u' = mu'(x'), plus clipped noise from each
    seed's generator where policy_noise > 0 (target policy smoothing). d is termination only: a time-limit
    truncation bootstraps. (S, B)."""
    with torch.no_grad():
        next_action = actor_target(batch.next_obs)
        if policy_noise > 0:  # target policy smoothing (TD3)
            noise = (randn(rngs, *next_action.shape[1:]) * policy_noise).clamp(-noise_clip, noise_clip)
            next_action = (next_action + noise * actor_target.scale).clamp(actor_target.low, actor_target.high)
        q1, q2 = critic_target(batch.next_obs, next_action).unbind(1)  # Q1'(x', u'), Q2'(x', u'): (S, B) each
        q_next = torch.min(q1, q2)
        return batch.rewards + gamma * (1 - batch.dones) * q_next


def actor_loss(obs, action, critic):
    """Step 5: minus the batch mean of Q1(x, mu(x)), for each seed; TD3's actor ignores Q2."""
    q1 = critic(obs, action, first=1)[:, 0]  # Q1(x, mu(x)) alone: (S, B)
    return -q1.mean(-1)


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
    y = td_target(batch, actor_target, critic_target, args.gamma, args.policy_noise, args.noise_clip, rngs)
    # Step 3: both critics regress y, (1/|B|) sum (y - Q_i(x, u))^2 each
    q = critic(batch.obs, batch.actions)
    critic_loss = ((q - y[:, None]) ** 2).mean(2).sum(1)  # q (S, N, B): the mean over B, the sum over the N
    critic_opt.zero_grad(set_to_none=True)
    critic_loss.sum().backward()  # (no operation across seeds, a global gradient-norm clip say, may enter here)
    critic_opt.step()
    critic_stats = torch.stack([critic_loss.detach(), q.detach().mean((1, 2))], 1)
    if not update_actor:
        return critic_stats, None
    action = actor(batch.obs)
    # Step 5: the actor ascends Q1 at its own action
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
    args = parse_args(argv)
    check_args(args)  # every flag in its domain, the paths it reads and writes: bad input ends here, in one line
    seeds = list(range(args.seed, args.seed + args.num_seeds))
    device = torch.device(pick_device(args))
    set_up_torch(args)  # its threads, determinism, denormals

    envs = [make_env(args.env, seed) for seed in seeds]  # one plain env per seed: the loop resets it
    eval_envs = [make_env(args.env, seed + 100) for seed in seeds]
    obs_dim, act_dim = envs[0].observation_space.shape[0], envs[0].action_space.shape[0]
    rngs = [torch.Generator(device).manual_seed(seed) for seed in seeds]  # each seed's own random stream
    agent = make_agent(args, obs_dim, act_dim, envs[0].action_space.low, envs[0].action_space.high, rngs)
    if args.eval_only:
        return evaluate_checkpoint(args, agent, eval_envs, seeds, obs_dim, act_dim)
    checkpoints = Checkpoints(args, seeds, obs_dim, act_dim)  # the run's, and --resume's (loaded, checked)
    # Initialise D = {}: the replay buffer, of at most --total-timesteps rows (the ring cannot wrap sooner)
    with allocate_buffer(args, agent, seeds, obs_dim, act_dim, device):  # (refused here if it would not fit)
        buffer = ReplayBuffer(len(seeds), min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device,
                              hold=args.check_resources)
    logs = Logs(args, seeds, device, checkpoints)  # the run folders
    start_step, updates, refill = 0, 0, False  # a fresh run: no step taken, no update made, D empty
    if args.resume:  # --resume: the checkpoint's networks, random streams, D (or none: refill), step and updates
        start_step, updates, refill = checkpoints.restore(agent, buffer, rngs, envs)
    update_after = start_step + args.learning_starts if refill else args.learning_starts
    policy, update_step = agent.actor, update
    if args.compile:  # opt-in; measured no faster on a 2-core CPU after a ~20 s compile (docs/speed.md)
        update_step = torch.compile(update, mode="reduce-overhead" if args.cudagraphs else None)
        policy = torch.compile(agent.actor)
        print("--compile: the update and the policy compile on their first call (tens of seconds)")

    obs = np.zeros((len(seeds), obs_dim))
    done = np.ones(len(seeds), dtype=bool)  # each seed's episode ended: its env resets before the next step
    alive = np.ones(len(seeds), dtype=bool)  # the seeds still training: one whose numbers go non-finite ends alone
    returns, lengths = np.zeros(len(seeds)), np.zeros(len(seeds), dtype=int)
    interval, step = Interval(len(seeds)), start_step
    with StopOnSignal() as stop:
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
                interval.episodes[k].append((returns[k], lengths[k]))

            # One update per env step after the burn-in; actor and targets every k-th update
            if step > update_after:
                updates += 1
                batch = buffer.sample(args.batch_size, rngs)
                interval.add(*update_step(agent, batch, updates % args.policy_frequency == 0, args, rngs))

            evaluation = None
            if step % args.eval_every == 0 or step == args.total_timesteps:
                evaluation = evaluate(agent.actor, eval_envs, seeds, args.eval_episodes, alive)
            last = stop.signal or step in (args.stop_after_step, args.total_timesteps)
            if evaluation is not None or step % args.log_every == 0 or last:
                logs.write(step, interval, evaluation, alive)  # (ends the seeds whose numbers went non-finite)
            if args.checkpoint_every and step % args.checkpoint_every == 0 or last and args.save_model:
                checkpoints.save(step, updates, agent, buffer, rngs, envs, done, alive)
            if last:
                break
    return finish(logs, step, stop.signal, agent.actor)


# =============================================================================================
# Plumbing: flags, run folders, logs, checkpoints and resume, memory and disk, signals, video. None of it is
# the algorithm: a reader can stop here. Each piece says what it keeps and what it promises; the optional ones
# (Trackers, record_video, the sizing in allocate_buffer) can be dropped by deleting them and their one use.
# =============================================================================================
# The plumbing's own imports: the algorithm above needs none of them
import argparse
import contextlib
import dataclasses
import hashlib
import importlib.metadata
import importlib.util
import io
import itertools
import json
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COLUMNS = ["step", "time", "sps", "train_return", "train_length", "train_episodes", "eval_return", "eval_std",
           "eval_success", "critic_loss", "actor_loss", "q_mean", "propensity_accuracy", "beta_mean",
           "beta_tilde_mean", "ess"]
NETWORKS = ("actor", "critic", "actor_target", "critic_target")
OPTIMIZERS = ("actor_opt", "critic_opt")
START = int(time.time())  # in the default run names
MARGIN = 0.9  # a run may plan to take at most this share of the memory and of the disk that are free at its start
PIECE = 2**26  # bytes of buffer rows that a checkpoint copies at a time as it saves or loads them
CGROUP, PROC = Path("/sys/fs/cgroup"), Path("/proc")  # where free_memory reads the limits (tests point them elsewhere)
HELD = {}  # the run folders' .lock files this process holds, open: path -> file


# Flags: parsing and checking. Promise: bad input ends the run with one line on stderr and exit status 1, before
# any folder is made or any step taken.
@dataclass
class Flags(Args):  # every flag: the algorithm's (Args), then the plumbing's; parse_args gives them as one object
    log_every: int = flag(1000, "steps between rows of metrics.csv and progress lines", "[1, inf)")
    device: str = flag("auto", "auto, cpu, cuda or cuda:N")
    threads: int = flag(1, "torch CPU threads (0: torch's default, one per core, which two runs at once oversubscribe)",
                        "[0, 1024]")
    check_resources: bool = flag(True, "refuse a run needing over 0.9 of free memory or disk; hold its buffer at once")
    torch_deterministic: bool = flag(False,
                                     "torch.use_deterministic_algorithms (CPU runs are deterministic without it)")
    output_dir: str = flag("runs", "folder that holds the run folders")
    run_name: str = flag("", "name of each run folder, {seed} filled in (default: env__algo__{seed}__time)")
    exp_name: str = flag("", "experiment this run belongs to, for grouping in plots (default: the algorithm)")
    save_model: bool = flag(True, "write model.pt at the end of the run and when stopped")
    checkpoint_every: int = flag(0, "steps between rolling checkpoints (0: only at the end)", "[0, inf)")
    save_buffer: bool = flag(True,
                             "keep the replay buffer with the checkpoint, each time only the rows added since the last")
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
    cudagraphs: bool = flag(False, "with --compile on CUDA, capture the update in CUDA graphs (experimental)")


class Parser(argparse.ArgumentParser):
    def error(self, message):  # a mistyped flag: one line, not argparse's whole usage block
        fail(f"{message} (usage: {self.prog} [flags]; see --help)")


def parse_args(argv=None):
    parser = Parser(prog=Path(__file__).name, description=__doc__.split("\n\n")[0],
                    formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in dataclasses.fields(Flags):
        names = ["--" + f.name.replace("_", "-")] + (["--env-id"] if f.name == "env" else [])
        if f.type is bool:
            parser.add_argument(*names, action=argparse.BooleanOptionalAction, default=f.default,
                                help=f.metadata["help"])
        else:
            domain = f" (in {f.metadata['domain']})" if f.metadata["domain"] else ""
            parser.add_argument(*names, type=f.type, default=f.default, help=f.metadata["help"] + domain)
    args = Flags(**vars(parser.parse_args(argv)))
    args.seed_given = parser.parse_args(argv, argparse.Namespace(seed=None)).seed is not None  # (for --eval-only)
    args.exp_name = args.exp_name or ALGO
    return args


def fail(message):
    """Bad input, or a run that cannot go on: one line on stderr, exit status 1, no traceback; its folders let go."""
    release([path.parent for path in HELD])
    raise SystemExit(f"{Path(__file__).name}: error: " + " ".join(str(message).split()))


def in_domain(value, domain, args):
    """Whether value lies in `domain`, e.g. "[0, 1)" or "[1, --buffer-size]" (nan lies in none)."""
    ends = [float(getattr(args, end[2:].replace("-", "_")) if end.startswith("--") else end)
            for end in domain[1:-1].split(", ")]
    return ((ends[0] < value if domain[0] == "(" else ends[0] <= value)
            and (value < ends[1] if domain[-1] == ")" else value <= ends[1]))


def check_args(args):
    """Every flag against its domain (the intervals in Flags) and the combinations that cannot work: the first
    bad one ends the run with one line, before any folder is made or any step taken."""
    for f in dataclasses.fields(Flags):
        value, domain = getattr(args, f.name), f.metadata["domain"]
        if domain and not in_domain(value, domain, args):
            fail(f"--{f.name.replace('_', '-')} must be in {domain}, got {value!r}")
    if not re.fullmatch(r"auto|cpu|cuda(:\d+)?", args.device):
        fail(f"--device must be auto, cpu, cuda or cuda:N, got {args.device!r}")
    a, last_seed = args, args.seed + args.num_seeds - 1 + 100 + args.eval_episodes - 1  # the largest seed it derives
    combinations = [  # the flags cannot work together when ...
        (last_seed >= 2**32, f"--seed {a.seed}: the seeds it derives (up to seed + num-seeds + 100 + eval-episodes) "
                             "must stay below 2^32, numpy's and gymnasium's limit"),
        ("/" in a.run_name or a.run_name in (".", ".."),
         f"--run-name must be a folder name, without /, got {a.run_name!r}"),
        (a.eval_only and not a.checkpoint, "--eval-only needs --checkpoint PATH"),
        (a.checkpoint and not a.eval_only, "--checkpoint is read by --eval-only; to continue a run, use --resume PATH"),
        (a.eval_only and bool(a.resume), "--eval-only and --resume cannot be combined"),
        (a.eval_only and a.num_seeds > 1, "--eval-only evaluates one checkpoint: use --num-seeds 1"),
        (a.num_seeds > 1 and a.resume and "{seed}" not in a.resume,
         "--resume of several seeds needs {seed} in its path"),
        (a.device.startswith("cuda") and not torch.cuda.is_available(),
         f"--device {a.device} but CUDA is not available"),
        (a.device.startswith("cuda:") and torch.cuda.is_available() and int(a.device[5:]) >= torch.cuda.device_count(),
         f"--device {a.device}: this machine has {torch.cuda.device_count()} CUDA device(s)"),
        (a.cudagraphs and not (a.compile and a.device.startswith("cuda")),
         "--cudagraphs needs --compile and --device cuda"),
    ]
    for bad, message in combinations:
        if bad:
            fail(message)
    check_paths(args, list(range(args.seed, args.seed + args.num_seeds)))
    for wanted, name, package in ((a.tensorboard, "--tensorboard", "tensorboard"), (a.track, "--track", "wandb"),
                                  (a.capture_video, "--capture-video", "imageio")):
        if wanted and importlib.util.find_spec(package) is None:
            fail(f"{name} needs the {package} package: pip install {package}")


# Envs: one plain env per seed, reset by the loop, so no final -> reset transition is ever stored; a bad one: one line
def make_env(env_id, seed, render_mode=None):
    """The env, seeded: its first reset, its action and observation spaces."""
    try:
        if env_id not in gym.registry and importlib.util.find_spec("gymnasium_robotics"):
            import gymnasium_robotics  # its envs (AdroitHandDoor-v1, ...) register on import
            gym.register_envs(gymnasium_robotics)
        env = gym.make(env_id, render_mode=render_mode) if render_mode else gym.make(env_id)
    except Exception as error:  # an unknown id, one gymnasium cannot parse, a missing dependency
        fail(f"unknown env {env_id!r}, or one that cannot be made here ({type(error).__name__}: {error})")
    if isinstance(env.observation_space, gym.spaces.Dict):
        env = gym.wrappers.FlattenObservation(env)
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        fail(f"{env_id} has a {type(space).__name__} action space; these algorithms need a Box")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        fail(f"{env_id} has an unbounded Box action space; these algorithms need finite low and high")
    model = getattr(env.unwrapped, "model", None)  # MuJoCo: render from the model's camera that follows the body,
    if render_mode and model is not None and "track" in [model.camera(i).name for i in range(model.ncam)]:
        env.unwrapped.mujoco_renderer.camera_id = model.camera("track").id  # (gymnasium 1.4's default one stays put)
    env.reset(seed=seed)
    env.action_space.seed(seed), env.observation_space.seed(seed)
    return env


# Run folders. Promise: one writer a folder: a process holds each of its run folders' .lock (flock) until its run
# ends, and another process is refused in one line that names the holder.
def run_dirs(args, seeds):
    """Each seed's run folder: that of its --resume checkpoint, else --output-dir/--run-name with {seed}
    filled in (a name without {seed} gets __s<seed> when there are several seeds)."""
    if args.resume:
        return [Path(args.resume.replace("{seed}", str(seed))).parent for seed in seeds]
    name = args.run_name or f"{args.env}__{ALGO}__{{seed}}__{START}"
    name += "__s{seed}" if "{seed}" not in name and len(seeds) > 1 else ""
    return [Path(args.output_dir) / name.replace("{seed}", str(seed)) for seed in seeds]


def check_paths(args, seeds):
    """The checkpoints the run will read and the folders it will write, checked before any is touched."""
    reads = ([args.checkpoint] if args.eval_only else
             [args.resume.replace("{seed}", str(s)) for s in seeds] if args.resume else [])
    for path in reads:
        if not Path(path).is_file():
            fail(f"checkpoint {path} {'is not a file' if Path(path).exists() else 'does not exist'}")
    folders = [] if args.eval_only else run_dirs(args, seeds)
    hold([folder for folder in folders if folder.is_dir()])
    for folder in folders:
        if not args.resume and any((folder / name).exists() for name in ("config.json", "metrics.csv", "model.pt")):
            fail(f"{folder} already holds a run: pass a new --run-name, or --resume {folder / 'model.pt'}")
        there = next(p for p in (folder, *folder.parents) if p.exists())
        if not there.is_dir():
            fail(f"cannot make the run folder {folder}: {there} is a file")
        if not os.access(there, os.W_OK):
            fail(f"cannot write the run folder {folder}: {there} is not writable")


def hold(folders):
    """This process's hold (flock) on each folder's .lock until its run ends, the file naming the process; a folder
    that another process holds is refused in one line naming that one."""
    if os.name != "posix":  # (no flock there: the folders are not held)
        return
    import fcntl
    for path in (folder / ".lock" for folder in folders if folder / ".lock" not in HELD):
        f = open(path, "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            f.close()
            fail(f"{path.parent} is in use by process {holder}: one process at a time writes a run folder")
        f.truncate(0)
        f.write(f"{os.getpid()} {os.uname().nodename}\n")
        f.flush()
        HELD[path] = f


def release(folders):
    for path in (folder / ".lock" for folder in folders):
        if path in HELD:
            HELD.pop(path).close()


def cpu_kind():
    """What decides a CPU run's float rounding, so that a result can be matched to the kind of machine that made it:
    the CPU's make and model (Linux's /proc/cpuinfo; elsewhere the platform's name) and the instruction set that
    torch's kernels use."""
    info = {}
    with contextlib.suppress(OSError):
        info = dict(map(str.strip, line.split(":", 1)) for line in (PROC / "cpuinfo").read_text().split("\n\n")[0]
                    .splitlines() if ":" in line)
    make = ("{vendor_id} family {cpu family} model {model} stepping {stepping} ({model name})".format_map(info)
            if {"vendor_id", "cpu family", "model", "stepping", "model name"} <= set(info) else platform.processor())
    return f"{make}, torch {torch.backends.cpu.get_cpu_capability()}"


def run_config(args, device, seed):
    """Every flag, the package versions, the hash of this file and the CPU's kind, so a result traces to its code."""
    source = Path(__file__).resolve()
    try:
        commit = subprocess.run(["git", "-C", str(source.parent), "rev-parse", "HEAD"], capture_output=True,
                                text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    # the versions from the installed packages' metadata, so that nothing more is imported
    installed = {(d.metadata["Name"] or "").lower(): d.version for d in importlib.metadata.distributions()}
    return {"algo": ALGO, "args": {**dataclasses.asdict(args), "seed": seed, "group": [args.seed, args.num_seeds]},
            "argv": sys.argv, "device": str(device), "threads": torch.get_num_threads(), "cpu": cpu_kind(),
            "file_sha256": hashlib.sha256(source.read_bytes()).hexdigest(), "git_commit": commit,
            "python": sys.version.split()[0], "torch": installed.get("torch"), "gymnasium": installed.get("gymnasium"),
            "mujoco": installed.get("mujoco"), "numpy": installed.get("numpy"),
            "started": time.strftime("%Y-%m-%d %H:%M:%S")}


# Logs. Promise: metrics.csv holds whole rows only, one per step, and a resume drops the rows past its checkpoint;
# a write that fails (a full disk) stops the run at once in one line: the rows before it stay, a resume writes the
# rest again.
class Logs:
    """Each seed's run folder, held by this process (.lock) until the run ends, with config.json (every flag, the
    versions, this file's hash and commit; a resume appends its own) and metrics.csv (a row per --log-every steps, and
    at each evaluation); the seeds that still train; how the run ended."""

    def __init__(self, args, seeds, device, checkpoints):
        self.args, self.seeds, self.checkpoints = args, seeds, checkpoints
        self.dirs = open_run_dirs(args, seeds, device, checkpoints.step)
        self.trackers = Trackers(args, self.dirs, seeds)
        self.training, self.ended = np.ones(len(seeds), dtype=bool), []
        self.last_train, self.last_eval = [math.nan] * len(seeds), [math.nan] * len(seeds)
        self.started = self.interval_start = time.time()
        self.interval_step = checkpoints.step or 0

    def write(self, step, interval, evaluation, alive):
        """A row of each training seed, and a progress line. A seed whose actor output (alive[k] cleared by the loop)
        or losses went non-finite since the last row ends here, alive[k] = False, the others going on."""
        now, steps = time.time(), f"in steps {self.interval_step + 1}-{step}"
        sps = (step - self.interval_step) / max(now - self.interval_start, 1e-9)
        for k, row in enumerate(interval.rows()):
            if self.training[k] and not alive[k]:
                self.end(k, f"non-finite actor output {steps}", alive)
            if not self.training[k]:
                continue
            row.update(step=step, time=round(now - self.started, 2), sps=round(sps, 1))
            self.last_train[k] = row.get("train_return", self.last_train[k])
            if evaluation is not None:
                row["eval_return"], row["eval_std"], row["eval_success"] = evaluation[k]
                self.last_eval[k] = evaluation[k][0]
            try:
                append(self.dirs[k] / "metrics.csv", format_row(row))
            except OSError as error:
                fail(f"cannot write {error.filename} ({error.strerror}) at step {step}: the run stops; "
                     + self.checkpoints.kept())
            self.trackers.log(k, row, step)
            bad = [key for key in ("critic_loss", "actor_loss", "q_mean") if key in row and not math.isfinite(row[key])]
            if bad:
                self.end(k, f"non-finite {bad[0]} {steps}", alive)
        on = np.flatnonzero(self.training)
        print(f"{step}/{self.args.total_timesteps} | {sps:.0f} SPS"
              + (f" x {len(on)} seeds" if len(self.seeds) > 1 else "")
              + f" | ETA {(self.args.total_timesteps - step) / max(sps, 1e-9) / 60:.0f} min"
              + f" | train return {' '.join(f'{self.last_train[k]:.1f}' for k in on)}"
              + f" | eval return {' '.join(f'{self.last_eval[k]:.1f}' for k in on)}", flush=True)
        self.interval_start, self.interval_step = time.time(), step

    def end(self, k, message, alive):
        """Seed k stops training; its logs and last good checkpoint stay, its folder's error.txt says why."""
        path = self.dirs[k] / "model.pt"
        message = (f"seed {self.seeds[k]}: {message}; logs kept in {self.dirs[k]}, last good checkpoint "
                   f"{path if path.exists() else '(none)'} left as it was")
        (self.dirs[k] / "error.txt").write_text(message + "\n")
        print(message, flush=True)
        alive[k] = self.training[k] = False
        self.ended.append(message)
        if not alive.any():
            fail("; ".join(self.ended))


def finish(logs, step, stopped_by, actor):
    """The end of the run: the folders let go, how it ended in one line (exit status 1 if a signal stopped it or a
    seed ended), and the video if asked."""
    logs.trackers.close()
    release(logs.dirs)
    args, folders = logs.args, ", ".join(map(str, logs.dirs))
    if stopped_by:
        raise SystemExit(f"stopped by {stopped_by} at step {step}; logs in {folders}; {logs.checkpoints.kept()}")
    if logs.ended:
        fail("; ".join(logs.ended))
    if args.capture_video and step == args.total_timesteps:
        record_video(actor, args.env, logs.seeds, logs.dirs)
    print(f"{'done' if step == args.total_timesteps else 'stopped (--stop-after-step)'} at step {step}: "
          f"eval return {' '.join(f'{v:.2f}' for v in logs.last_eval)}; logs in {folders}")
    return {"run_dirs": [str(d) for d in logs.dirs], "run_dir": str(logs.dirs[0]), "step": step,
            "eval_returns": logs.last_eval, "eval_return": logs.last_eval[0]}


def open_run_dirs(args, seeds, device, resumed_step):
    """Each seed's run folder, made and held, with its config.json (a resume adds its own to the old one's) and its
    metrics.csv (a resume drops the rows past its step)."""
    folders = run_dirs(args, seeds)
    try:
        for folder in folders:
            folder.mkdir(parents=True, exist_ok=True)
        hold(folders)
        for folder, seed in zip(folders, seeds):
            config = run_config(args, device, seed)
            if resumed_step is not None and (folder / "config.json").exists():
                old = json.loads((folder / "config.json").read_text())
                config = {**old, "resumes": old.get("resumes", []) + [config]}
            trim_metrics(folder / "metrics.csv", -1 if resumed_step is None else resumed_step)
            write_atomic(folder / "config.json", [json.dumps(config, indent=2).encode()])
    except OSError as error:
        fail(f"cannot write {error.filename} ({error.strerror})")
    return folders


class Trackers:
    """Optional mirrors of each seed's rows: tensorboard (--tensorboard) and Weights & Biases (--track). Delete this
    class and its three uses in Logs to drop both."""

    def __init__(self, args, dirs, seeds):
        self.writers, self.runs = [], []
        if args.tensorboard:
            from torch.utils.tensorboard import SummaryWriter
            self.writers = [SummaryWriter(str(folder)) for folder in dirs]
        if args.track:
            import wandb
            self.runs = [wandb.init(project=args.wandb_project, name=folder.name, dir=str(folder), resume="allow",
                                    config={**dataclasses.asdict(args), "seed": seed}, reinit="create_new")
                         for folder, seed in zip(dirs, seeds)]

    def log(self, k, row, step):
        scalars = {key: v for key, v in row.items() if isinstance(v, (int, float)) and math.isfinite(v)}
        for writer in self.writers[k:k + 1]:
            for key, value in scalars.items():
                writer.add_scalar(key, value, step)
        for run in self.runs[k:k + 1]:
            run.log(scalars, step=step)

    def close(self):
        for writer in self.writers:
            writer.close()
        for run in self.runs:
            run.finish()


class Interval:
    """Each seed's update statistics, summed on the device and read once per row, and its finished episodes."""
    NAMES = (("critic_loss", "q_mean"), ("actor_loss", "propensity_accuracy", "beta_mean", "beta_tilde_mean", "ess"))

    def __init__(self, seeds):
        self.seeds, self.sums, self.counts, self.episodes = seeds, [None, None], [0, 0], [[] for _ in range(seeds)]

    def add(self, *stats):
        """The critics' statistics, and the actor's (None where the actor was not updated)."""
        for i, s in enumerate(stats):
            if s is not None:
                self.sums[i] = s.clone() if self.sums[i] is None else self.sums[i] + s  # (--cudagraphs reuses s)
                self.counts[i] += 1

    def rows(self):
        """Each seed's means over the interval, then a new interval."""
        means = [(s / n).tolist() if n else [()] * self.seeds for s, n in zip(self.sums, self.counts)]
        rows = [dict(zip(("train_return", "train_length"), map(float, np.mean(e, 0))), train_episodes=len(e)) if e
                else {} for e in self.episodes]
        for k, row in enumerate(rows):
            for names, values in zip(self.NAMES, means):
                row.update(zip(names, values[k]))
        self.__init__(self.seeds)
        return rows


def trim_metrics(path, last_step):
    """metrics.csv without the rows past last_step (on resume, the checkpoint's step) and a partial last line, so
    that no step repeats; a new one with its header alone."""
    lines = path.read_text().splitlines(keepends=True) if path.exists() else []
    keep = [line for line in lines[1:] if line.endswith("\n") and len(line.split(",")) == len(COLUMNS)
            and int(line.split(",")[0]) <= last_step]
    write_atomic(path, [("".join(lines[:1] + keep) if lines else ",".join(COLUMNS) + "\n").encode()])


def format_row(row):
    return ",".join("" if row.get(c) is None or (isinstance(row[c], float) and math.isnan(row[c]))
                    else f"{row[c]:.6g}" if isinstance(row[c], float) else str(row[c]) for c in COLUMNS) + "\n"


def append(path, text):
    """text appended to path; where the write fails, the file is cut back to its old size and the OSError raised."""
    size = path.stat().st_size if path.exists() else 0
    try:
        with open(path, "a") as f:
            f.write(text)
    except OSError as error:
        with contextlib.suppress(OSError):
            os.truncate(path, size)
        error.filename = str(path)
        raise


# Checkpoints. Promise: a kill at any moment leaves checkpoints that load, and a resume continues exactly (on CPU, at
# an episode boundary); a group's checkpoint is all or nothing: a failed one stops the run at once, its files
# removed, every seed's last checkpoint left whole and named.
class Checkpoints:
    """Each seed's model.pt (networks, Adam's state, random streams, step) with its replay buffer in chunk files
    beside it, buffer/first-last-of-capacity.npy, each checkpoint writing only the rows added since the last; and the
    --resume checkpoints, checked when made, loaded by restore."""

    def __init__(self, args, seeds, obs_dim, act_dim):
        self.args, self.dirs = args, run_dirs(args, seeds)
        self.loaded = load_checkpoints(args, seeds, obs_dim, act_dim) if args.resume else []
        self.step = self.loaded[0]["step"] if self.loaded else None  # of the last whole checkpoints
        self.chunks = [c["buffer"]["chunks"] if c["buffer"] else [] for c in self.loaded] or [[] for _ in seeds]
        self.saved_rows = 0  # buffer rows that the last checkpoints' chunks hold (the seeds add in lockstep)

    def save(self, step, updates, agent, buffer, rngs, envs, episode_ended, alive):
        """Each training seed's chunk of new rows and model.pt, written whole as model.pt.new, then all renamed."""
        training, written, chunks = np.flatnonzero(alive).tolist(), [], {}
        try:
            for k in training:
                chunks[k] = (save_chunk(self.dirs[k], buffer, k, self.chunks[k], self.saved_rows, written)
                             if self.args.save_buffer else None)
                written.append(self.dirs[k] / "model.pt.new")
                save_atomic(checkpoint_state(self.args, k, step, updates, agent, buffer, rngs[k], envs[k],
                                             episode_ended[k], chunks[k]), written[-1])
        except OSError as error:
            for path in written:
                path.unlink(missing_ok=True)
            fail(f"cannot write {error.filename} ({error.strerror}) at step {step}: the run stops; {self.kept()}")
        for k in training:
            os.replace(self.dirs[k] / "model.pt.new", self.dirs[k] / "model.pt")
            self.chunks[k] = chunks[k] or []
            drop_unnamed_chunks(self.dirs[k], self.chunks[k])
        self.step, self.saved_rows = step, buffer.added

    def kept(self):
        """Where the last whole checkpoints are, in words, with the --resume path that goes on (a group's: {seed})."""
        if self.step is None:
            return "it has no checkpoint yet"
        folder = self.dirs[0] if len(self.dirs) == 1 else run_dirs(self.args, ["{seed}"] * len(self.dirs))[0]
        return f"its checkpoints of step {self.step} are whole: continue with --resume {folder / 'model.pt'}"

    def restore(self, agent, buffer, rngs, envs):
        """Each seed's networks, optimizers, random streams and buffer from its --resume checkpoint; returns the step,
        the update count, and whether the buffer must be refilled (a checkpoint without one)."""
        for k, ckpt in enumerate(self.loaded):
            load_state(ckpt, k, agent, rngs[k], envs[k])
        saved = [ckpt["buffer"] for ckpt in self.loaded]
        refill = any(b is None for b in saved) or len({b["added"] for b in saved}) > 1
        if refill:
            print(f"resuming without a saved replay buffer: refilling it with {self.args.learning_starts} steps of "
                  "the resumed policy (with its exploration noise) before the next update")
            self.chunks = [[] for _ in saved]
        else:
            load_buffer(self.dirs, buffer, saved)
            self.saved_rows = buffer.added
        if not all(ckpt["episode_boundary"] for ckpt in self.loaded):
            print("the checkpoint fell mid-episode: the resumed run starts a new episode")
        print(f"resumed {', '.join(map(str, self.dirs))} at step {self.step}")
        updates, self.loaded = self.loaded[0]["updates"], []
        return self.step, updates, refill


def drop_unnamed_chunks(folder, chunks):
    """The chunk files in folder/buffer that no checkpoint names any more, deleted."""
    for chunk in set((folder / "buffer").glob("*.npy")) - {folder / "buffer" / name for *_, name in chunks}:
        chunk.unlink()


def checkpoint_state(args, k, step, updates, agent, buffer, rng, env, episode_ended, chunks):
    """What model.pt holds for seed k: what --eval-only needs (algo, env, network, seed, step, args, actor; the kind
    of CPU that wrote it), and for --resume the other networks, Adam's state, the random streams and the chunks of its
    buffer (None: no buffer)."""
    return {"algo": ALGO, "env": args.env, "hidden_size": args.hidden_size, "seed": args.seed + k,
            "obs_dim": buffer.obs_dim, "act_dim": buffer.act_dim, "step": step, "updates": updates,
            "episode_boundary": bool(episode_ended), "args": dataclasses.asdict(args), "cpu": cpu_kind(),
            **{name: seed_slice(net.named_parameters(), k) for name, net in zip(NETWORKS, agent)},
            **{name: optimizer_slice(opt, k) for name, opt in zip(OPTIMIZERS, agent[4:])},
            "rng": {"torch": rng.get_state(), "env": env.unwrapped.np_random.bit_generator.state,
                    "action_space": env.action_space.np_random.bit_generator.state},
            "buffer": None if chunks is None else {"chunks": chunks, "added": buffer.added,
                                                   "capacity": buffer.capacity}}


def load_state(ckpt, k, agent, rng, env):
    """Seed k's networks, Adam's state and random streams from its checkpoint."""
    for name, net in zip(NETWORKS, agent):
        put_slice(net.named_parameters(), ckpt[name], k)
    for name, opt in zip(OPTIMIZERS, agent[4:]):
        put_optimizer_slice(opt, ckpt[name], k)
    rng.set_state(ckpt["rng"]["torch"])
    env.unwrapped.np_random.bit_generator.state = ckpt["rng"]["env"]
    env.action_space.np_random.bit_generator.state = ckpt["rng"]["action_space"]


def seed_slice(named_tensors, k):
    return {name: t.detach()[k].cpu().clone() for name, t in named_tensors}


@torch.no_grad()
def put_slice(named_tensors, saved, k):
    for name, t in named_tensors:
        t[k] = saved[name].to(t.device)


def optimizer_slice(opt, k):
    """Seed k's part of Adam's state: its slice of every moment, and the step count all seeds share."""
    return [{key: v[k].cpu().clone() if v.dim() else v.cpu().clone() for key, v in opt.state[p].items()}
            for p in opt.param_groups[0]["params"]]


@torch.no_grad()
def put_optimizer_slice(opt, saved, k):
    for p, state in zip(opt.param_groups[0]["params"], saved):
        if not opt.state[p]:  # a fresh optimizer: the moments of every seed, filled in one by one
            opt.state[p] = {key: torch.zeros_like(p) if v.dim() else v.to(p.device) for key, v in state.items()}
        for key, v in state.items():
            (opt.state[p][key][k] if v.dim() else opt.state[p][key]).copy_(v)


def save_chunk(folder, buffer, k, chunks, saved_rows, written):
    """The transitions [saved_rows, added) of seed k still in the ring as a new chunk file, written a PIECE at a time
    and synced before a checkpoint names it (its path added to `written`); returns the chunks the checkpoint names."""
    first, last, width = max(saved_rows, buffer.added - buffer.capacity), buffer.added, buffer.data.shape[-1]
    chunks = [c for c in chunks if c[1] > last - buffer.capacity]  # the chunks still (partly) in the ring
    if last > first:
        name, step = f"{first:012d}-{last:012d}-of-{buffer.capacity}.npy", max(1, PIECE // (4 * width))
        header = io.BytesIO()  # the .npy header, then the rows
        np.lib.format.write_array_header_1_0(header, {"descr": np.dtype("float32").str, "fortran_order": False,
                                                      "shape": (last - first, width)})
        pieces = (buffer.data[k, torch.arange(t, min(t + step, last)) % buffer.capacity].cpu().numpy()
                  for t in range(first, last, step))
        path = folder / "buffer" / name
        path.parent.mkdir(exist_ok=True)
        written += [] if path.exists() else [path]
        write_atomic(path, itertools.chain([header.getvalue()], pieces))
        chunks = [c for c in chunks if c[2] != name] + [[first, last, name]]
    return chunks


def load_buffer(folders, buffer, saved):
    """Each seed's transitions from the chunks its checkpoint names, a PIECE at a time, back in row t % capacity (a
    numbering that load_checkpoints makes sure holds)."""
    added, step = saved[0]["added"], max(1, PIECE // (4 * buffer.data.shape[-1]))
    for k, (folder, s) in enumerate(zip(folders, saved)):
        for first, last, name in s["chunks"]:
            rows = np.load(folder / "buffer" / name, mmap_mode="r")
            for t in range(max(first, added - buffer.capacity), last, step):
                index = torch.arange(t, min(t + step, last))
                piece = torch.from_numpy(np.array(rows[t - first:t - first + len(index)])).to(buffer.data.device)
                buffer.data[k, index % buffer.capacity] = piece
    buffer.added = added


def write_atomic(path, pieces):
    """The bytes-like pieces into path.tmp, flushed and synced, then renamed over path: a kill or a failed write at
    any moment leaves the old file whole and no partial one. An OSError names path."""
    tmp = Path(f"{path}.tmp")
    try:
        with open(tmp, "wb") as f:
            for piece in pieces:
                f.write(piece)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as error:
        tmp.unlink(missing_ok=True)
        error.filename = str(path)
        raise


def save_atomic(obj, path):
    """torch.save(obj) into path by write_atomic (serialised in memory first: on a full disk torch.save's own file
    writer fails with a RuntimeError, not an OSError)."""
    data = io.BytesIO()
    torch.save(obj, data)
    write_atomic(path, [data.getbuffer()])


def load_checkpoint(path, args, obs_dim, act_dim, seed=None):
    """The checkpoint at `path`, refused with one line if it is of another algorithm, env, network or seed."""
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


def load_checkpoints(args, seeds, obs_dim, act_dim):
    """Each seed's checkpoint for --resume, all at one step (the seeds train in lockstep), its buffer chunks present
    and kept in order by this run's buffer. A run already at its --total-timesteps is said to be complete, untouched."""
    paths = [args.resume.replace("{seed}", str(seed)) for seed in seeds]
    checkpoints = [load_checkpoint(path, args, obs_dim, act_dim, seed) for path, seed in zip(paths, seeds)]
    steps = {ckpt["step"] for ckpt in checkpoints}
    if len(steps) > 1:
        fail("the checkpoints are at different steps ("
             + ", ".join(f"seed {s}: {c['step']}" for s, c in zip(seeds, checkpoints))
             + "): resume them in groups of one step each")
    step, capacity = steps.pop(), min(args.buffer_size, args.total_timesteps)
    if args.total_timesteps < step:
        fail(f"--total-timesteps ({args.total_timesteps}) is below the checkpoint's step ({step})")
    if 0 < args.stop_after_step <= step:
        fail(f"--stop-after-step ({args.stop_after_step}) must be after the checkpoint's step ({step})")
    for path, ckpt in zip(paths, checkpoints):
        saved = ckpt["buffer"] or {"chunks": [], "capacity": capacity, "added": 0}
        if saved["capacity"] != capacity and saved["added"] > min(saved["capacity"], capacity):
            fail(f"checkpoint {path} holds a replay buffer of {saved['capacity']} rows that this run's {capacity} "
                 f"would reorder: resume with its --buffer-size, {ckpt['args']['buffer_size']}")
        for *_, name in saved["chunks"]:
            if not (Path(path).parent / "buffer" / name).is_file():
                fail(f"checkpoint {path} names the buffer chunk buffer/{name}, which is missing")
    if args.total_timesteps == step:
        print(f"{', '.join(paths)}: the run is complete at step {step}, its --total-timesteps; nothing to do (a "
              "larger --total-timesteps extends it)")
        release(run_dirs(args, seeds))  # (check_paths took them)
        raise SystemExit(0)
    return checkpoints


# Sizing: memory and disk. Promise: a run that would not fit is refused in one line before its first step.
def set_up_torch(args):
    """torch's CPU threads (--threads), --torch-deterministic, and flushing denormals (Adam's moments of dead ReLU
    units decay into them, slow on CPUs)."""
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.torch_deterministic:  # (imports torch's compiler stack, about 3 s, so only when asked)
        torch.use_deterministic_algorithms(True)
    torch.set_flush_denormal(True)


def pick_device(args):
    """--device auto: CUDA where there is one, else the CPU; else the device named."""
    return ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device


def needs(args, agent, obs_dim, act_dim):
    """A run's peak in bytes: memory (the buffer rows, the gradients and Adam moments to come, a PIECE) and disk
    (model.pt twice as it is replaced; the ring's rows in chunks, and two checkpoints' more once it wraps)."""
    rows, row = min(args.buffer_size, args.total_timesteps), 4 * (2 * obs_dim + act_dim + 2)
    params = 4 * sum(p.numel() for net in agent[:2] for p in net.parameters())  # every seed's actor and critics
    wraps = 2 * min(rows, args.checkpoint_every or rows) if args.total_timesteps > args.buffer_size else 0
    chunks = args.save_buffer * args.num_seeds * (rows + wraps) * row
    return args.num_seeds * rows * row + 3 * params + PIECE, 8 * params + chunks


def free_memory(device):
    """Bytes this process may still allocate, by source: on CUDA the GPU's free memory; else the host's MemAvailable,
    the limit less the usage (less the inactive file cache, which the kernel reclaims) of its memory cgroup and of
    each ancestor (v2, or v1), and SLURM's allocation. Those that cannot be read are left out."""
    if device.type == "cuda":
        return {"GPU": torch.cuda.mem_get_info(device)[0]}

    def read(path, key=r"\A"):  # the number after `key` in a file, or None
        match = re.search(key + r"\s*(\d+)\s", Path(path).read_text() + " ", re.M) if Path(path).is_file() else None
        return int(match[1]) if match else None
    kb, env, cgroups = read(PROC / "meminfo", "MemAvailable:"), os.environ, PROC / "self" / "cgroup"
    free = {} if kb is None else {"host": 1024 * kb}
    for line in cgroups.read_text().splitlines() if cgroups.is_file() else []:
        _, controllers, path = line.split(":", 2)
        v1, own = "memory" in controllers.split(","), Path(path.lstrip("/"))
        root = CGROUP / ("memory" if v1 else "" if (CGROUP / "cgroup.controllers").is_file() else "unified")
        names = (("limit_in_bytes", "usage_in_bytes", "total_inactive_file") if v1
                 else ("max", "current", "inactive_file"))
        for folder in (root / up for up in (own, *own.parents)) if v1 or not controllers else ():
            limit, usage = read(folder / f"memory.{names[0]}"), read(folder / f"memory.{names[1]}")
            if limit is not None and usage is not None and limit < 2**62:  # (v1 writes "no limit" as 2^63 - 4096)
                spare = limit - usage + (read(folder / "memory.stat", "^" + names[2]) or 0)
                free["cgroup"] = min(free.get("cgroup", spare), spare)
    per_cpu = int(env.get("SLURM_MEM_PER_CPU", 0)) * int(env.get("SLURM_CPUS_ON_NODE", 1))
    slurm = 2**20 * (int(env.get("SLURM_MEM_PER_NODE", 0)) or per_cpu)  # (MB)
    return {**free, "SLURM": slurm} if slurm else free


def plan(argv):
    """The planning API that run.sh uses (README: Sizing a run): what the run of `argv` (this file's flags) would
    need, without making a folder or taking a step: {"memory": peak bytes on its device, "disk": bytes its
    checkpoints keep at their peak, "held": bytes its run folders' checkpoints (model.pt, buffer chunks) hold now,
    "device": "cpu" or "cuda", "free_memory": bytes it may allocate there now (-1: unreadable)}. Bad flags:
    SystemExit with the one-line error."""
    args = parse_args(argv)
    env = make_env(args.env, 0)
    obs_dim, act_dim, space = env.observation_space.shape[0], env.action_space.shape[0], env.action_space
    device = torch.device(pick_device(args))
    agent = make_agent(args, obs_dim, act_dim, space.low, space.high, [torch.Generator()] * args.num_seeds)
    memory, disk = needs(args, agent, obs_dim, act_dim)
    held = sum(f.stat().st_size for d in run_dirs(args, range(args.seed, args.seed + args.num_seeds))
               for f in [*(d / "buffer").glob("*.npy"), d / "model.pt"] if f.is_file())
    free = free_memory(device) if device.type == "cpu" or torch.cuda.is_available() else {}
    return {"memory": memory, "disk": disk, "held": held, "device": device.type,
            "free_memory": min(free.values(), default=-1)}


@contextlib.contextmanager
def allocate_buffer(args, agent, seeds, obs_dim, act_dim, device):
    """Around main's making of D: with --check-resources a peak (needs) over MARGIN of the free memory or disk is
    refused in one line, and D's pages are written at once under a lock, so runs started together check in turn."""
    (memory, disk), folders = needs(args, agent, obs_dim, act_dim), run_dirs(args, seeds)
    rows, gb = min(args.buffer_size, args.total_timesteps), lambda n: f"{n / 1e9:.2f} GB"
    with open(os.open(Path(tempfile.gettempdir()) / "ddpg-kit.lock", os.O_RDONLY | os.O_CREAT, 0o666)) as lock:
        if args.check_resources and os.name == "posix":
            import fcntl
            fcntl.flock(lock, fcntl.LOCK_EX)  # released as the file closes
        free, there = free_memory(device), next(p for p in (folders[0], *folders[0].parents) if p.exists())
        disk -= sum(f.stat().st_size for d in folders for f in (d / "buffer").glob("*.npy"))  # a resumed run's chunks
        if args.check_resources and not free:
            print(f"cannot read the free memory of this machine: the run's peak of {gb(memory)} is not checked")
        if args.check_resources and free and memory > MARGIN * min(free.values()):
            fail(f"the run needs {gb(memory)} of {'GPU ' * (device.type == 'cuda')}memory at its peak (replay buffers "
                 f"of {len(seeds)} seeds x {rows} rows, networks), over {MARGIN:.0%} of what is free ("
                 + ", ".join(f"{k} {gb(v)}" for k, v in free.items()) + "): use fewer --num-seeds or a smaller "
                 "--buffer-size (or --no-check-resources)")
        if args.check_resources and disk > MARGIN * shutil.disk_usage(there).free:
            fail(f"the run's checkpoints need {gb(disk)} more disk (model.pt, replay buffer chunks), over "
                 f"{MARGIN:.0%} of the {gb(shutil.disk_usage(there).free)} free under {there}: use --no-save-buffer, "
                 "a smaller --buffer-size or another --output-dir (or --no-check-resources)")
        try:
            yield  # main makes D here
        except (RuntimeError, MemoryError) as error:
            fail(f"cannot allocate the replay buffer: {error}")


# Signals: Ctrl-C and SIGTERM end the run at the end of a step, with a checkpoint.
class StopOnSignal:
    """SIGINT / SIGTERM ask the loop to finish its step, log and checkpoint; a second Ctrl-C exits at once (a
    repeated SIGTERM does not: a scheduler may send it to the process and its group both). An exception out of the
    loop lets go of the run folders (for a caller of main() that goes on)."""

    def __enter__(self):
        self.signal, self.previous = None, {s: signal.signal(s, self.handle) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def handle(self, signum, frame):
        if self.signal is None:
            self.signal = signal.Signals(signum).name
            print(f"\n{self.signal}: finishing this step, then saving and exiting (again to quit at once)", flush=True)
        elif signum == signal.SIGINT:
            raise KeyboardInterrupt

    def __exit__(self, error, *_):
        for s, handler in self.previous.items():
            signal.signal(s, handler)
        if error is not None:
            release([path.parent for path in HELD])


# --eval-only and video.
def evaluate_checkpoint(args, agent, eval_envs, seeds, obs_dim, act_dim):
    """--eval-only: the deterministic evaluation of one checkpoint's actor (and its GIF, if asked), its episodes
    seeded as in its run (from the checkpoint's seed) unless --seed is given."""
    ckpt = load_checkpoint(args.checkpoint, args, obs_dim, act_dim)
    seeds = seeds if args.seed_given else [ckpt["seed"]]
    put_slice(agent.actor.named_parameters(), ckpt["actor"], 0)
    [(mean, std, success)] = evaluate(agent.actor, eval_envs, seeds, args.eval_episodes)
    print(f"eval return {mean:.2f} +- {std:.2f} over {args.eval_episodes} episodes"
          + ("" if math.isnan(success) else f", success rate {success:.2f}")
          + f" (step {ckpt['step']}, episodes of seed {seeds[0]})")
    if args.capture_video:
        record_video(agent.actor, args.env, seeds, [Path(args.checkpoint).parent], Path(args.checkpoint).stem)
    return {"eval_return": mean, "eval_std": std, "eval_success": success}


def record_video(actor, env_id, seeds, folders, name="eval", max_bytes=2_000_000):
    """The first episode of an evaluation of each seed (seeded seed + 100: its return is a logged one) as a GIF,
    folder/videos/<name>-seed<seed>.gif (--eval-only: the checkpoint's name), at half the render's size, 64 colours
    and about 20 frames a second, or every 2nd, 4th, ... of those frames, each shown longer, where it would pass
    max_bytes (a README's budget); says why not where it cannot."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import imageio.v3 as iio
        envs = [make_env(env_id, seed, render_mode="rgb_array_list") for seed in seeds]
        for env, seed, folder, (episode_return, *_) in zip(envs, seeds, folders, evaluate(actor, envs, seeds, 1)):
            fps, path = env.metadata.get("render_fps", 30), folder / "videos" / f"{name}-seed{seed}.gif"
            path.parent.mkdir(exist_ok=True)
            frames, skip = env.render(), max(1, round(fps / 20))
            while True:  # every skip-th frame, every 2nd pixel
                iio.imwrite(path, np.stack(frames[::skip])[:, ::2, ::2], duration=1000 * skip / fps, loop=0, bits=6)
                if path.stat().st_size <= max_bytes or 2 * skip >= len(frames):
                    break
                skip *= 2
            print(f"GIF of an episode of return {episode_return:.2f} written to {path}")
    except Exception as error:  # no EGL/OSMesa renderer on this machine
        print(f"no video: {type(error).__name__}: {error} (needs imageio and MUJOCO_GL=egl or osmesa)")


if __name__ == "__main__":
    main()
