"""DDPG, as the TD3 paper's "OurDDPG" baseline (not Lillicrap et al.'s original), the DDPG
baseline of the DDPG++ paper, in one file.

    python ddpg.py --env Hopper-v4

One critic and its target; target y = r + gamma (1-d) Q'(x', mu'(x')) with no target noise; the
actor updated at every step to maximise Q(x, mu(x)); Gaussian exploration noise.
Defaults are the DDPG++ paper's Appendix A (gamma, tau and buffer size are TD3's); run.sh applies
its per-env settings (learning starts 10000 on HalfCheetah and Ant, learning rate 1e-4 on Humanoid).
Departing from Algorithm 1: one update per env step after the burn-in, not T steps then T updates.
--num-seeds K trains K independent seeds in lockstep, every network with a leading seed axis.
It writes only into its run folders; it sets OMP_WAIT_POLICY=PASSIVE and TORCHINDUCTOR_CACHE_DIR (if
unset), torch's threads, flush-denormal, MuJoCo's warning callback, SIGINT/SIGTERM handlers while it
trains and, if flagged, torch's deterministic algorithms.
"""
import copy
import math
import os
from collections import namedtuple
from dataclasses import dataclass, field

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch starts: idle threads sleep
import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

ALGO = "ddpg"


# ---- Flags ----------------------------------------------------------------------------------
def flag(default, help, domain=None):
    """A flag's default, help and domain: an interval whose ends are numbers, inf or other flags."""
    return field(default=default, metadata={"help": help, "domain": domain})


@dataclass
class Args:  # every flag: the algorithm's, then the run's records' and the process's
    env: str = flag("Hopper-v4", "gymnasium env id with bounded Box actions, or module:Env-v0 for"
                                 " an env that importing module registers (also --env-id)")
    seed: int = flag(1, "first run's seed (--eval-only: the checkpoint's unless given)", "[0, 2e9]")
    num_seeds: int = flag(1, "train seeds --seed .. --seed+K-1 in lockstep, a run each", "[1, 1e6]")
    total_timesteps: int = flag(1_000_000, "environment steps to train for", "[1, inf)")
    learning_starts: int = flag(1000, "burn-in: uniform random actions", "[0, --total-timesteps)")
    batch_size: int = flag(100, "minibatch size", "[1, --buffer-size]")
    buffer_size: int = flag(1_000_000, "replay buffer capacity in transitions", "[1, inf)")
    learning_rate: float = flag(1e-3, "Adam learning rate of the actor and the critics", "(0, inf)")
    gamma: float = flag(0.99, "discount factor", "[0, 1)")
    tau: float = flag(0.005, "Polyak step of the targets towards the online networks", "(0, 1]")
    hidden_size: int = flag(256, "width of both hidden layers of every network", "[1, inf)")
    exploration_noise: float = flag(0.1, "exploration noise std, in (high-low)/2 units", "[0, inf)")
    policy_frequency: int = flag(1, "actor and target update every k-th critic update", "[1, inf)")
    eval_every: int = flag(5000, "steps between deterministic evaluations", "[1, inf)")
    eval_episodes: int = flag(10, "episodes of each evaluation, seeded seed + 100 + i", "[1, 1e6]")
    # The run's records: its folders, logs, checkpoints and mirrors (the plumbing below the fence)
    log_every: int = flag(1000, "steps between rows of metrics.csv and progress lines", "[1, inf)")
    output_dir: str = flag("runs", "folder that holds the run folders")
    run_name: str = flag("", "run folder name, {seed} filled in (default: env__algo__{seed}__time)")
    exp_name: str = flag(ALGO, "experiment of the run, to group in plots")
    checkpoint_every: int = flag(0, "steps between rolling checkpoints (0: at the end)", "[0, inf)")
    save_model: bool = flag(True, "write model.pt at the end of the run and when stopped")
    resume: str = flag("", "continue this model.pt's run with its flags ({seed} in it: its group)")
    stop_after_step: int = flag(0, "stop cleanly after this step, with a checkpoint (0: never)",
                                "[0, --total-timesteps]")
    eval_only: bool = flag(False, "evaluate --checkpoint and exit")
    checkpoint: str = flag("", "model.pt to load for --eval-only")
    tensorboard: bool = flag(False, "also log to tensorboard (needs tensorboard)")
    track: bool = flag(False, "also log to Weights & Biases (needs wandb)")
    wandb_project: str = flag("ddpgpp-kit", "Weights & Biases project for --track")
    # The process: device and threads
    device: str = flag("auto", "auto, cpu, cuda or cuda:N")
    threads: int = flag(0, "torch CPU threads (0: one a seed, at most one a core)", "[0, 1024]")
    torch_deterministic: bool = flag(False, "torch.use_deterministic_algorithms (CPU: not needed)")


# ---- Networks: the actor mu_theta and the critics Q_phi, 256-256 MLPs (Appendix A) ----------
# Every weight has a leading seed axis: one batched matmul per layer runs all S seeds at once.
def stacked_layers(sizes, rngs, n=None):  # like [nn.Linear(i, o) for i, o in zip(sizes, sizes[1:])]
    """An MLP's layers per seed (n copies if n), nn.Linear's init from the seed's own generator."""
    weights, biases = nn.ParameterList(), nn.ParameterList()
    copies = () if n is None else (n,)  # weights (S, [n,] in, out), biases (S, [n,] 1, out)
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        bound = 1 / math.sqrt(fan_in)  # nn.Linear's U(-bound, bound), weights then biases
        weights.append(nn.Parameter(uniform(rngs, bound, *copies, fan_in, fan_out)))
        biases.append(nn.Parameter(uniform(rngs, bound, *copies, 1, fan_out)))
    return weights, biases


def mlp(weights, biases, h):  # one seed: nn.Sequential(Linear, ReLU, Linear, ReLU, Linear)(h)
    """h (stack, B, in) through the layers, ReLU between, for every member of the stack at once."""
    for i, (w, b) in enumerate(zip(weights, biases)):
        h = torch.baddbmm(b, h, w)  # b + h @ w: (stack, B, out); w is nn.Linear's weight transposed
        if i < len(weights) - 1:
            h = torch.relu(h)
    return h


class Actor(nn.Module):
    """mu_theta(x) per seed, tanh squashed into [low, high]: (S, B, obs_dim) -> (S, B, act_dim)."""

    def __init__(self, obs_dim, act_dim, hidden, low, high, rngs):
        super().__init__()
        self.weights, self.biases = stacked_layers([obs_dim, hidden, hidden, act_dim], rngs)
        low, high = (torch.as_tensor(b, dtype=torch.float32, device=rngs[0].device) for b in (low, high))
        self.register_buffer("low", low, persistent=False)  # the env's bounds: not in a checkpoint
        self.register_buffer("high", high, persistent=False)
        self.register_buffer("scale", (high - low) / 2, persistent=False)

    def forward(self, obs):
        return self.low + (torch.tanh(mlp(self.weights, self.biases, obs)) + 1) * self.scale


class Critic(nn.Module):
    """N = n independent Q-networks Q_1..Q_N(x, u) per seed, each an MLP on [x, u]: (S, N, B)."""

    def __init__(self, obs_dim, act_dim, hidden, n, rngs):
        super().__init__()
        self.weights, self.biases = stacked_layers([obs_dim + act_dim, hidden, hidden, 1], rngs, n)

    def forward(self, obs, action, first=None):  # one seed: [q(torch.cat([x, u], -1)) for q in qs]
        """Q_1..Q_N(x, u) (first=k: Q_1..Q_k), a stack of S * N MLPs, seed s's Q_i at s * N + i."""
        seeds, n = obs.shape[0], first or self.weights[0].shape[1]
        h = torch.cat([obs, action], -1)  # [x, u]: (S, B, in)
        h = h.repeat_interleave(n, dim=0)  # each seed's [x, u] once per critic: (S * N, B, in)
        weights = [w[:, :n].flatten(0, 1) for w in self.weights]  # -> (S * N, in, out)
        biases = [b[:, :n].flatten(0, 1) for b in self.biases]  # -> (S * N, 1, out)
        return mlp(weights, biases, h).view(seeds, n, -1)  # (S * N, B, 1) -> (S, N, B)


# Algorithm 1's networks: the actor, the critics, their targets, and their optimizers
Agent = namedtuple("Agent", "actor critic actor_target critic_target actor_opt critic_opt")


def make_agent(args, obs_dim, act_dim, low, high, rngs):
    """The actor mu_theta, the N critics Q_phi_i, their frozen target copies, and an Adam each."""
    actor = Actor(obs_dim, act_dim, args.hidden_size, low, high, rngs)
    critic = Critic(obs_dim, act_dim, args.hidden_size, 1, rngs)  # N = 1: one critic
    actor_target, critic_target = (copy.deepcopy(m).requires_grad_(False) for m in (actor, critic))
    fused = {"fused": True} if rngs[0].device.type in ("cpu", "cuda") else {"foreach": True}
    return Agent(actor, critic, actor_target, critic_target,
                 torch.optim.Adam(actor.parameters(), lr=args.learning_rate, **fused),
                 torch.optim.Adam(critic.parameters(), lr=args.learning_rate, **fused))


def uniform(rngs, bound, *shape):
    """A U(-bound, bound) draw of `shape` for each seed from its own generator: (S, *shape)."""
    draws = [torch.empty(shape, device=g.device).uniform_(-bound, bound, generator=g) for g in rngs]
    return torch.stack(draws)


def randn(rngs, *shape):
    """A standard normal draw of `shape` for each seed from its own generator: (S, *shape)."""
    return torch.stack([torch.randn(shape, generator=g, device=g.device) for g in rngs])


# ---- Replay buffer D of each seed: preallocated on the device, sampled with one gather ---------
Batch = namedtuple("Batch", "obs actions rewards dones next_obs")  # (S, B, ...) each


class ReplayBuffer:
    """Each seed's last `capacity` transitions (x, u, r, d, x'), the t-th in row t % capacity."""

    def __init__(self, seeds, capacity, obs_dim, act_dim, device):
        self.capacity, self.obs_dim, self.act_dim = capacity, obs_dim, act_dim
        shape = (seeds, capacity, 2 * obs_dim + act_dim + 2)  # a row: x, u, r, d, x'
        self.data = torch.empty(shape, dtype=torch.float, device=device)
        self.seed_index = torch.arange(seeds, device=device)[:, None]
        self.added = 0  # transitions added per seed, ever

    @property
    def size(self):
        return min(self.added, self.capacity)

    def add(self, obs, action, reward, terminated, next_obs):
        """One transition of each seed: arrays with a leading seed axis."""
        rows = np.column_stack([obs, action, reward, terminated, next_obs]).astype(np.float32)
        self.data[:, self.added % self.capacity] = torch.from_numpy(rows).to(self.data.device)
        self.added += 1

    def sample(self, batch_size, rngs):
        """A minibatch of each seed's own transitions, its indices drawn from its own generator."""
        idx = [torch.randint(self.size, (batch_size,), generator=g, device=g.device) for g in rngs]
        rows = self.data[self.seed_index, torch.stack(idx)]
        x, u, r, d, x_next = rows.split([self.obs_dim, self.act_dim, 1, 1, self.obs_dim], -1)
        return Batch(x, u, r[..., 0], d[..., 0], x_next)


# ---- Algorithm 1, steps 2-6: target, actor objective, target update, and the update ------------
@torch.no_grad()
def td_target(batch, actor_target, critic_target, gamma):
    """Step 2: y = r + gamma (1 - d) Q'(x', mu'(x')), one target critic, no target noise. (S, B)."""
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
    """Algorithm 1, steps 2-6, on a minibatch of each seed: its statistics, as device tensors."""
    actor, critic, actor_target, critic_target, actor_opt, critic_opt = agent
    # Step 2: the target y
    y = td_target(batch, actor_target, critic_target, args.gamma)
    # Step 3: the critic regresses y, (1/|B|) sum (y - Q(x, u))^2
    q = critic(batch.obs, batch.actions)
    critic_loss = ((q - y[:, None]) ** 2).mean(2).sum(1)  # q (S, N, B): mean over B, sum over N
    critic_opt.zero_grad(set_to_none=True)
    critic_loss.sum().backward()  # the seeds' sum; nothing may mix seeds here (a global clip, say)
    critic_opt.step()
    stats = {"critic_loss": critic_loss.detach(), "q_mean": q.detach().mean((1, 2))}  # (S,) each
    if not update_actor:
        return stats
    action = actor(batch.obs)
    # Step 5: the actor ascends Q at its own action
    loss = actor_loss(batch.obs, action, critic)
    actor_opt.zero_grad(set_to_none=True)
    loss.sum().backward(inputs=list(actor.parameters()))
    actor_opt.step()
    # Step 6: Polyak averaging of all targets
    soft_update(critic_target, critic, args.tau)
    soft_update(actor_target, actor, args.tau)
    return {**stats, "actor_loss": loss.detach()}


# ---- Acting, and evaluation: noiseless episodes on a separate env per seed, reseeded each time
@torch.no_grad()
def act(actor, obs, noise=0.0, rngs=None):
    """mu(x) + N(0, (noise scale)^2), each seed's noise its own, clipped to [low, high]: numpy."""
    obs = torch.as_tensor(obs, dtype=torch.float32, device=actor.low.device)
    action = actor(obs.unsqueeze(1)).squeeze(1)  # each seed's x as a batch of one: (S, act_dim)
    if noise > 0:
        action = action + randn(rngs, action.shape[-1]) * noise * actor.scale
        action = action.clamp(actor.low, actor.high)
    return action.cpu().numpy()


def evaluate(actor, envs, seeds, episodes):
    """(mean, std, success rate) of each seed's returns in `episodes` noiseless episodes, episode i
    seeded seed + 100 + i; success: of the last step, where info has it (else nan)."""
    returns, successes, current = [[] for _ in envs], [[] for _ in envs], np.zeros(len(envs))
    obs = np.stack([env.reset(seed=seed + 100)[0] for env, seed in zip(envs, seeds)])
    while any(len(r) < episodes for r in returns):
        actions = act(actor, obs)
        for k in [k for k, r in enumerate(returns) if len(r) < episodes]:  # the seeds not done
            obs[k], reward, terminated, truncated, info = envs[k].step(actions[k])
            current[k] += float(reward)
            if terminated or truncated:
                returns[k].append(current[k])
                successes[k] += [float(info["success"])] if "success" in info else []
                current[k] = 0.0
                if len(returns[k]) < episodes:
                    obs[k] = envs[k].reset(seed=seeds[k] + 100 + len(returns[k]))[0]
    return [(float(np.mean(r)), float(np.std(r)), float(np.mean(s)) if s else math.nan)
            for r, s in zip(returns, successes)]


def set_up_torch(args):
    """The device; torch's threads, --torch-deterministic, and denormals flushed to zero."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    torch.set_num_threads(args.threads or min(args.num_seeds, cores))  # docs/speed.md
    if args.torch_deterministic:  # (imports torch's compiler stack, about 3 s, so only when asked)
        torch.use_deterministic_algorithms(True)
    torch.set_flush_denormal(True)  # dead ReLUs' Adam moments decay into them: slow on CPUs
    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", os.getcwd())  # else one in the temp folder
    auto = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(auto if args.device == "auto" else args.device)


def make_env(env_id):
    """The env of env_id; one line and exit if it cannot be made or has no bounded Box actions."""
    if importlib.util.find_spec("mujoco"):  # its warnings as Python's, not a MUJOCO_LOG.TXT file
        import mujoco
        mujoco.set_mju_user_warning(lambda text: warnings.warn(f"MuJoCo: {text}"))
    try:
        if env_id not in gym.registry and importlib.util.find_spec("gymnasium_robotics"):
            gym.register_envs(importlib.import_module("gymnasium_robotics"))  # Adroit's envs
        env = gym.make(env_id)
    except Exception as error:  # noqa: BLE001 (an unknown id, a bad one, a missing dependency)
        fail(f"unknown env {env_id!r} or one it cannot make here ({type(error).__name__}: {error})")
    if isinstance(env.observation_space, gym.spaces.Dict):
        env = gym.wrappers.FlattenObservation(env)
    space = env.action_space
    if not isinstance(space, gym.spaces.Box) or not np.isfinite([space.low, space.high]).all():
        fail(f"{env_id} has a {type(space).__name__} action space, not a Box with finite bounds")
    return env


# ---- Training loop --------------------------------------------------------------------------
def main(argv=None):
    args = parse_args(argv)  # every flag in its domain (a --resume's from its checkpoint)
    seeds = list(range(args.seed, args.seed + args.num_seeds))
    device = set_up_torch(args)  # the device; torch's threads, determinism, denormals
    envs = [make_env(args.env) for _ in seeds]  # one env per seed to train on (the loop resets it)
    eval_envs = [make_env(args.env) for _ in seeds]  # and one to evaluate on
    for env, seed in [*zip(envs, seeds), *zip(eval_envs, [seed + 100 for seed in seeds])]:
        env.reset(seed=seed), env.action_space.seed(seed), env.observation_space.seed(seed)
    space = envs[0].action_space
    obs_dim, act_dim = envs[0].observation_space.shape[0], space.shape[0]
    rngs = [torch.Generator(device).manual_seed(seed) for seed in seeds]  # each seed's own stream
    agent = make_agent(args, obs_dim, act_dim, space.low, space.high, rngs)
    if args.eval_only:
        return evaluate_checkpoint(args, agent, eval_envs)
    # Initialise D = {}: the replay buffer, at most --total-timesteps rows (it never wraps sooner)
    capacity = min(args.buffer_size, args.total_timesteps)
    check_memory(len(seeds) * capacity * 4 * (2 * obs_dim + act_dim + 2), device)
    buffer = ReplayBuffer(len(seeds), capacity, obs_dim, act_dim, device)
    start, updates = restore(args, seeds, agent, buffer, rngs, envs) if args.resume else (0, 0)

    obs = np.zeros((len(seeds), obs_dim))
    done = np.ones(len(seeds), dtype=bool)  # each seed's episode ended: its env resets first
    returns, lengths = np.zeros(len(seeds)), np.zeros(len(seeds), dtype=int)
    episodes, sums, counts = [[] for _ in seeds], {}, {}  # since the last row: episodes, statistics
    with run_folders(args, seeds, device, start) as run:  # until the loop ends; Ctrl-C: run.signal
        for step in range(start + 1, args.total_timesteps + 1):
            for k in np.flatnonzero(done):  # a new episode for each seed whose last one ended
                obs[k], _ = envs[k].reset()
            returns[done], lengths[done], done[:] = 0.0, 0, False
            # Collect: burn-in uniform actions, then mu(x) + exploration noise; one step of each env
            if step <= args.learning_starts:
                action = np.stack([env.action_space.sample() for env in envs])
            else:
                action = act(agent.actor, obs, args.exploration_noise, rngs)
            next_obs, reward, terminated = obs.copy(), np.zeros(len(seeds)), np.zeros_like(done)
            for k, env in enumerate(envs):
                next_obs[k], reward[k], terminated[k], truncated, _ = env.step(action[k])
                done[k] = terminated[k] or truncated
            # Store (x, u, r, d, x'): d = terminated; a truncated transition keeps its real final x'
            buffer.add(obs, action, reward, terminated, next_obs)
            returns, lengths, obs = returns + reward, lengths + 1, next_obs
            for k in np.flatnonzero(done):
                episodes[k].append((returns[k], lengths[k]))

            # One update per env step after the burn-in; actor and targets every k-th update
            if step > args.learning_starts:
                updates += 1
                batch = buffer.sample(args.batch_size, rngs)
                stats = update(agent, batch, updates % args.policy_frequency == 0, args, rngs)
                for key, value in stats.items():
                    sums[key], counts[key] = sums.get(key, 0) + value, counts.get(key, 0) + 1

            evaluation = None
            if step % args.eval_every == 0 or step == args.total_timesteps:
                evaluation = evaluate(agent.actor, eval_envs, seeds, args.eval_episodes)
            last = run.signal or step in (args.stop_after_step, args.total_timesteps)
            if evaluation is not None or step % args.log_every == 0 or last:  # a row a seed
                log(run, step, episodes, sums, counts, evaluation)  # (non-finite numbers stop it)
                episodes, sums, counts = [[] for _ in seeds], {}, {}
            if args.checkpoint_every and step % args.checkpoint_every == 0 or last and args.save_model:
                save(run, step, updates, agent, buffer, rngs, envs, done)
            if last:
                break
    return finish(run, step)


# =============================================================================================
# Plumbing: the flags' checks, run folders (logs, checkpoints, resume), --eval-only; none of it the algorithm.
# =============================================================================================
import argparse, contextlib, dataclasses, functools, glob, hashlib, importlib.metadata, json  # noqa: E401, E402
import platform, re, signal, shutil, sys, time, types, warnings  # noqa: E401, E402 (the algorithm needs none)
from pathlib import Path  # noqa: E402

COLUMNS = ["step", "time", "sps", "train_return", "train_length", "train_episodes", "eval_return", "eval_std",
           "eval_success", "critic_loss", "actor_loss", "q_mean", "propensity_accuracy", "beta_mean",
           "beta_tilde_mean", "ess"]  # metrics.csv's: a statistic that update returns needs its column here
NETWORKS, OPTIMIZERS = ("actor", "critic", "actor_target", "critic_target"), ("actor_opt", "critic_opt")
CHANGEABLE = {"total_timesteps", "stop_after_step", "checkpoint_every", "log_every", "save_model", "tensorboard",
              "track", "wandb_project", "device", "threads", "torch_deterministic", "seed", "num_seeds", "resume"}
START, HELD = int(time.time()), []  # the start, in default run names; the run folders' .lock files, held open


def parse_args(argv=None):
    """The flags, each in its domain, none that cannot go together, else one line and exit status 1; --resume PATH
    takes its checkpoint's flags, and a flag given beside it may differ only if it is CHANGEABLE."""
    parser = argparse.ArgumentParser(prog=Path(__file__).name, description=__doc__.split("\n\n")[0])
    parser.error = lambda message: fail(f"{message} (usage: {parser.prog} [flags]; see --help)")  # one line
    for f in dataclasses.fields(Args):
        kind = {"action": argparse.BooleanOptionalAction} if f.type is bool else {"type": f.type}
        domain = f" (in {f.metadata['domain']})" * bool(f.metadata["domain"])
        parser.add_argument("--" + f.name.replace("_", "-"), *["--env-id"] * (f.name == "env"), **kind,
                            default=argparse.SUPPRESS, help=f"{f.metadata['help']}{domain} (default: {f.default})")
    given, saved = vars(parser.parse_args(argv)), {}
    path = given.get("resume") or given.get("eval_only") and given.get("checkpoint")  # its flags: the defaults
    if path:  # (with {seed} and no --seed: any seed's checkpoint, each holds its group's flags)
        path = path.replace("{seed}", str(given.get("seed", "{seed}")))
        ckpt = load_checkpoint(min(glob.glob(glob.escape(path).replace("{seed}", "*")), default=path))
        keep = Args.__dataclass_fields__ if given.get("resume") else ("env", "hidden_size")  # (--eval-only's)
        saved = {**{k: v for k, v in ckpt.get("args", {}).items() if k in keep}, "stop_after_step": 0}
        saved.update({} if "{seed}" in given.get("resume", "") else {"seed": ckpt["seed"], "num_seeds": 1})
    for key in sorted(k for k in set(given) & set(saved) - CHANGEABLE if given[k] != saved[k]):
        fail(f"--{key.replace('_', '-')} {given[key]!r} is not its checkpoint's {saved[key]!r}: a checkpoint keeps "
             "its run's flags; a resume may change --" + ", --".join(sorted(k.replace("_", "-") for k in CHANGEABLE)))
    a = Args(**{**saved, **given})
    for f in (f for f in dataclasses.fields(Args) if f.metadata["domain"]):
        value, domain = getattr(a, f.name), f.metadata["domain"]
        lo, hi = (float(getattr(a, e[2:].replace("-", "_")) if e[:2] == "--" else e) for e in domain[1:-1].split(", "))
        above, below = lo < value if domain[0] == "(" else lo <= value, value < hi if domain[-1] == ")" else value <= hi
        if not (above and below):
            fail(f"--{f.name.replace('_', '-')} must be in {domain}, got {value!r}")  # (nan lies in none)
    for bad, message in [  # the flags cannot work together when ...
        (not re.fullmatch(r"auto|cpu|cuda(:\d+)?", a.device), f"--device is auto, cpu or cuda[:N], not {a.device!r}"),
        (a.device[:4] == "cuda" and not torch.cuda.is_available(), f"--device {a.device} but CUDA is not available"),
        ("/" in a.run_name or a.run_name in (".", ".."), f"--run-name must be a folder name, without /: {a.run_name}"),
        (a.eval_only != bool(a.checkpoint) or a.eval_only and (a.resume or a.num_seeds > 1), "--eval-only "
         "evaluates one --checkpoint PATH, read by it alone: no --resume (which continues a run), no --num-seeds"),
        (a.num_seeds > 1 and "{seed}" not in (a.resume or "{seed}"), "--resume of several seeds needs {seed} in it"),
        (a.tensorboard and not importlib.util.find_spec("tensorboard"), "--tensorboard needs: pip install tensorboard"),
        (a.track and not importlib.util.find_spec("wandb"), "--track needs wandb: pip install wandb")]:
        if bad:
            fail(message)
    return a


def fail(message):
    """Bad input, or a run that cannot go on: one line on stderr, exit status 1, no traceback; its folders let go."""
    while HELD:
        HELD.pop().close()
    raise SystemExit(f"{Path(__file__).name}: error: " + " ".join(str(message).split()))


def check_memory(need, device):
    """A replay buffer over 90 % of the memory available (the GPU's free, else the host's MemAvailable) refused."""
    info = Path("/proc/meminfo").read_text() if Path("/proc/meminfo").is_file() else ""
    free = re.search(r"^MemAvailable:\s*(\d+)", info, re.M)
    free = torch.cuda.mem_get_info(device)[0] if device.type == "cuda" else free and 1024 * int(free[1])
    if free and need > 0.9 * free:
        fail(f"the replay buffer needs {need / 1e9:.2f} GB, over 90 % of the {free / 1e9:.2f} GB available: use fewer "
             "--num-seeds or a smaller --buffer-size (tools/plan.py sizes a run with cgroups and SLURM)")


def run_dirs(args, seeds):
    """Each seed's run folder: its --resume checkpoint's, else --output-dir/--run-name with {seed} filled in (without
    {seed} in it, __s<seed> added where there are several seeds); odd characters of an env id become -."""
    if args.resume:
        return [Path(args.resume.replace("{seed}", str(seed))).parent for seed in seeds]
    name = args.run_name or f"{re.sub(r'[^A-Za-z0-9_.-]', '-', args.env)}__{ALGO}__{{seed}}__{START}"
    name += "__s{seed}" * ("{seed}" not in name and len(seeds) > 1)
    return [Path(args.output_dir) / name.replace("{seed}", str(seed)) for seed in seeds]


@contextlib.contextmanager
def run_folders(args, seeds, device, step):
    """Each seed's run folder made and held (flock on its .lock), its config.json and metrics.csv written (a resume's
    cut back to its step), its mirrors opened; until the block ends, SIGINT or SIGTERM sets run.signal."""
    run = types.SimpleNamespace(args=args, seeds=seeds, folders=run_dirs(args, seeds), signal=None, step=step or None,
                                started=time.time(), since=time.time(), since_step=step, last=[{} for _ in seeds])
    import fcntl
    for folder in sorted(run.folders, key=lambda f: not f.is_dir()):  # those there held first, then the new made
        try:
            folder.mkdir(parents=True, exist_ok=True)
            HELD.append(open(folder / ".lock", "a+"))
            fcntl.flock(HELD[-1], fcntl.LOCK_EX | fcntl.LOCK_NB)  # one writer a folder; the OS lets go at the end
        except BlockingIOError:
            fail(f"{folder} is in use by process {(folder / '.lock').read_text().strip()}: one writer a run folder")
        except OSError as error:
            fail(f"cannot make the run folder {folder}: {error.strerror}")
        HELD[-1].truncate(0), HELD[-1].write(f"{os.getpid()} {os.uname().nodename}\n"), HELD[-1].flush()
        if not args.resume and (folder / "metrics.csv").exists():
            fail(f"{folder} already holds a run: pass a new --run-name" + f", or --resume {folder / 'model.pt'}"
                 * (folder / "model.pt").exists())
    for folder, seed in zip(run.folders, seeds):
        config, old = run_config(args, device, seed), json.loads((folder / "config.json").read_text()) if step else {}
        rows = [row for row in (folder / "metrics.csv").read_text().splitlines(True)[1:] if row.endswith("\n") and len(
            row.split(",")) == len(COLUMNS) and int(row.split(",")[0]) <= step] if step else []  # (whole, to step)
        write(folder / "metrics.csv", "".join([",".join(COLUMNS) + "\n", *rows]).encode(), run)
        write(folder / "config.json", json.dumps({**old, "resumes": [*old.get("resumes", []), config]} if step
                                                 else config, indent=2).encode(), run)
    run.mirrors, closers = [], []  # tensorboard's and wandb's: f(seed's index, row, step), each given every row
    if args.tensorboard:
        from torch.utils.tensorboard import SummaryWriter
        writers = [SummaryWriter(str(folder)) for folder in run.folders]
        run.mirrors += [lambda k, row, step: [writers[k].add_scalar(key, v, step) for key, v in row.items()]]
        closers += [writer.close for writer in writers]
    if args.track:
        import wandb
        tracked = [wandb.init(project=args.wandb_project, name=folder.name, dir=str(folder), resume="allow",
                              config={**dataclasses.asdict(args), "seed": seed}, reinit="create_new")
                   for folder, seed in zip(run.folders, seeds)]
        run.mirrors += [lambda k, row, step: tracked[k].log(row, step=step)]
        closers += [tracker.finish for tracker in tracked]

    def catch(signum, frame):  # the step finishes, is saved, and the run ends; a second Ctrl-C quits at once
        run.signal = run.signal or signal.Signals(signum).name
        print(f"\n{run.signal}: finishing this step, then saving and exiting (again to quit at once)", flush=True)
        signal.signal(signal.SIGINT, signal.default_int_handler)
    closers += [functools.partial(signal.signal, s, signal.signal(s, catch)) for s in (signal.SIGINT, signal.SIGTERM)]
    try:
        yield run
    finally:
        for close in closers:
            close()
        while HELD:
            HELD.pop().close()


def write(path, data, run, step=0, rename=True, append=False):
    """data (bytes, or a function writing to a file; with append, after path's bytes) into path.tmp, synced, then
    renamed over path (unless not rename), so that a kill leaves the old file whole; a failed write stops the run in
    one line saying what, why and where."""
    tmp = Path(f"{path}.tmp")
    try:
        data = path.read_bytes() + data if append else data
        with open(tmp, "wb") as f:
            data(f) if callable(data) else f.write(data)
            f.flush(), os.fsync(f.fileno())
        return os.replace(tmp, path) if rename else tmp
    except (OSError, RuntimeError) as error:  # (torch.save reports a failed write as a RuntimeError naming no disk)
        size, there = tmp.stat().st_size if tmp.exists() else 0, next(p for p in tmp.parents if p.exists())
        full = shutil.disk_usage(there).free <= size + 2**20  # (there: the folder itself may be gone)
        for other in (folder / f"{path.name}.tmp" for folder in run.folders):  # (a group's all: none was renamed)
            other.unlink(missing_ok=True)
        fail(f"cannot write {path} ({'the disk is full' if full else getattr(error, 'strerror', None) or error}) at "
             f"step {step}: the run stops; {kept(run)}")


def kept(run):
    """Where the last whole checkpoints are, and the --resume path that goes on (a group's with {seed})."""
    path = run_dirs(run.args, ["{seed}"] * len(run.seeds))[0] / "model.pt" if len(run.seeds) > 1 else (
        run.folders[0] / "model.pt")
    return f"its checkpoints of step {run.step} are whole: continue with --resume {path}" if run.step else (
        "it has no checkpoint yet")


def log(run, step, episodes, sums, counts, evaluation):
    """A row of each seed's means since the last into its metrics.csv and mirrors, and a progress line; a non-finite
    statistic stops the run in one line naming the seed and its last checkpoint."""
    now, means = time.time(), {key: (sums[key] / counts[key]).tolist() for key in sums}
    sps = (step - run.since_step) / max(now - run.since, 1e-9)
    if set(means) - set(COLUMNS):
        fail(f"update returns {', '.join(sorted(set(means) - set(COLUMNS)))}, for which COLUMNS has no column")
    for k, folder in enumerate(run.folders):
        row = {"step": step, "time": round(now - run.started, 2), "sps": round(sps, 1),
               **dict(zip(("train_return", "train_length", "train_episodes"),
                          [*np.mean(episodes[k], 0), len(episodes[k])] if episodes[k] else [])),
               **{key: v[k] for key, v in means.items()},
               **dict(zip(("eval_return", "eval_std", "eval_success"), evaluation[k] if evaluation else []))}
        text = ",".join("" if row.get(c) is None or math.isnan(row[c]) else str(row[c]) if isinstance(row[c], int)
                        else f"{row[c]:.6g}" for c in COLUMNS) + "\n"
        write(folder / "metrics.csv", text.encode(), run, step, append=True)
        for mirror in run.mirrors:
            mirror(k, {key: v for key, v in row.items() if math.isfinite(v)}, step)
        run.last[k].update({key: row[key] for key in ("train_return", "eval_return") if key in row})
        for key in (key for key in means if not math.isfinite(row[key])):
            fail(f"seed {run.seeds[k]}: non-finite {key} in steps {run.since_step + 1}-{step}; logs in {folder}; "
                 + kept(run))
    print(f"{step}/{run.args.total_timesteps} | {sps:.0f} SPS" + f" x {len(run.seeds)} seeds" * (len(run.seeds) > 1)
          + f" | ETA {(run.args.total_timesteps - step) / max(sps, 1e-9) / 60:.0f} min" + "".join(
              f" | {key.replace('_', ' ')} " + " ".join(f"{last.get(key, math.nan):.1f}" for last in run.last)
              for key in ("train_return", "eval_return")), flush=True)
    run.since, run.since_step = time.time(), step


def save(run, step, updates, agent, buffer, rngs, envs, episode_ended):
    """Each seed's checkpoint, its model.pt: networks, targets, Adam's state, random streams, update count, step, the
    run's flags and its replay buffer's filled rows; every seed's written aside and synced before any is renamed."""
    def part(state, k):  # seed k's part of a state (nested dicts of tensors); a 0-dim tensor (Adam's step) whole
        if isinstance(state, dict):
            return {key: part(v, k) for key, v in state.items()}
        return (state.detach()[k] if state.dim() else state).cpu().clone()
    temps = []
    for k, (folder, seed) in enumerate(zip(run.folders, run.seeds)):
        state = {"algo": ALGO, "env": run.args.env, "hidden_size": run.args.hidden_size, "seed": seed,
                 "obs_dim": buffer.obs_dim, "act_dim": buffer.act_dim, "step": step, "updates": updates,
                 "episode_boundary": bool(episode_ended[k]), "cpu": cpu_kind(), "args": dataclasses.asdict(run.args),
                 **{net: part(dict(getattr(agent, net).named_parameters()), k) for net in NETWORKS},
                 **{opt: part(getattr(agent, opt).state_dict()["state"], k) for opt in OPTIMIZERS},
                 "rng": {"torch": rngs[k].get_state(), "env": envs[k].unwrapped.np_random.bit_generator.state,
                         "action_space": envs[k].action_space.np_random.bit_generator.state},
                 "buffer": {"rows": buffer.data[k, :buffer.size].cpu().clone(), "added": buffer.added}}
        temps.append(write(folder / "model.pt", functools.partial(torch.save, state), run, step, rename=False))
    for tmp in temps:
        os.replace(tmp, tmp.with_suffix(""))
    run.step = step


def restore(args, seeds, agent, buffer, rngs, envs):
    """Each seed's networks, Adam's state, random streams and replay buffer from its checkpoint; its step, updates.
    (A checkpoint that fell mid-episode resumes at a new episode: exact from an episode's end.)"""
    def stacked(parts):  # a group's state from its seeds' parts
        if isinstance(parts[0], dict):
            return {key: stacked([p[key] for p in parts]) for key in parts[0]}
        return torch.stack(parts) if parts[0].dim() else parts[0]
    paths = [Path(args.resume.replace("{seed}", str(seed))) for seed in seeds]
    loaded = [load_checkpoint(path, algo=ALGO, env=args.env, seed=seed, obs_dim=buffer.obs_dim, act_dim=buffer.act_dim)
              for path, seed in zip(paths, seeds)]  # (the sizes: an env of that id may have changed since)
    step = loaded[0]["step"]
    for bad, message in [
        (any(c["step"] != step for c in loaded), "its seeds' checkpoints are at different steps (" + ", ".join(
            f"seed {s}: {c['step']}" for s, c in zip(seeds, loaded)) + "): resume them in groups of one step each"),
        (any("rows" not in c.get("buffer", {}) for c in loaded), "it holds no replay buffer (a published policy, or "
         "a checkpoint of an older file); --eval-only reads it"),
        ((args.stop_after_step or args.total_timesteps) <= step, f"it is at step {step}; --total-timesteps "
         f"({args.total_timesteps}) and --stop-after-step ({args.stop_after_step}, 0: none) must lie past it (a "
         "larger --total-timesteps extends a finished run)")]:
        if bad:
            fail(f"{args.resume} cannot be resumed: {message}")
    for net in NETWORKS:
        getattr(agent, net).load_state_dict(stacked([c[net] for c in loaded]))
    for k, ckpt in enumerate(loaded):
        buffer.data[k, :len(ckpt["buffer"]["rows"])] = ckpt["buffer"]["rows"].to(buffer.data.device)
    buffer.added = loaded[0]["buffer"]["added"]
    for name, opt in ((name, getattr(agent, name)) for name in OPTIMIZERS):
        opt.load_state_dict({**opt.state_dict(), "state": stacked([c[name] for c in loaded])})
    for k, ckpt in enumerate(loaded):
        rngs[k].set_state(ckpt["rng"]["torch"])
        envs[k].unwrapped.np_random.bit_generator.state = ckpt["rng"]["env"]
        envs[k].action_space.np_random.bit_generator.state = ckpt["rng"]["action_space"]
    print(f"resumed {', '.join(str(path.parent) for path in paths)} at step {step}")
    return step, loaded[0]["updates"]


def finish(run, step):
    """The end in one line (exit status 1 if a signal stopped it); the run's folders, step and last evaluation."""
    folders, returns = ", ".join(map(str, run.folders)), [last.get("eval_return", math.nan) for last in run.last]
    if run.signal:  # (exit status 1, a line that is no error)
        raise SystemExit(f"stopped by {run.signal} at step {step}; logs in {folders}; {kept(run)}")
    print(f"{'done' if step == run.args.total_timesteps else 'stopped (--stop-after-step)'} at step {step}: eval "
          f"return {' '.join(f'{v:.2f}' for v in returns)}; logs in {folders}"
          + f"; {kept(run)}" * (step < run.args.total_timesteps))
    return {"run_dirs": [str(d) for d in run.folders], "run_dir": str(run.folders[0]), "step": step,
            "eval_returns": returns, "eval_return": returns[0]}


def load_checkpoint(path, **expected):
    """The checkpoint at path (its tensors mapped), or one line: unreadable, or not what is expected (algo, env ...)."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
        found = {k: ckpt.get(k) for k in expected}
    except Exception as error:  # noqa: BLE001 (a missing file, another format: either in one line)
        fail(f"cannot read checkpoint {path}: {type(error).__name__}: {error}")
    for key, value in expected.items():
        if found[key] != value:
            fail(f"checkpoint {path} is for {key} {found[key]!r}, this run has {value!r}")
    return ckpt


def cpu_kind():
    """What decides a CPU run's float rounding: the CPU's make and model, and the instruction set of torch's kernels."""
    text = Path("/proc/cpuinfo").read_text().split("\n\n")[0] if Path("/proc/cpuinfo").is_file() else ""
    info = dict(re.findall(r"^(vendor_id|cpu family|model|stepping|model name)\s*: *(.*?) *$", text, re.M))
    make = ("{vendor_id} family {cpu family} model {model} stepping {stepping} ({model name})".format_map(info)
            if len(info) == 5 else platform.processor())
    return f"{make}, torch {torch.backends.cpu.get_cpu_capability()}"


def run_config(args, device, seed):
    """Every flag, the versions, this file's hash and the CPU's kind (run.sh records the git commit)."""
    installed = {(d.metadata["Name"] or "").lower(): d.version for d in importlib.metadata.distributions()}
    return {"algo": ALGO, "args": {**dataclasses.asdict(args), "seed": seed, "group": [args.seed, args.num_seeds]},
            "argv": sys.argv, "device": str(device), "threads": torch.get_num_threads(), "cpu": cpu_kind(),
            "file_sha256": hashlib.sha256(Path(__file__).read_bytes()).hexdigest(), "python": sys.version.split()[0],
            **{p: installed.get(p) for p in ("torch", "gymnasium", "mujoco", "numpy")},
            "started": time.strftime("%Y-%m-%d %H:%M:%S")}


def evaluate_checkpoint(args, agent, eval_envs):
    """--eval-only: a checkpoint's deterministic evaluation, its episodes seeded as in its run (or from --seed)."""
    ckpt = load_checkpoint(args.checkpoint, algo=ALGO, obs_dim=agent.actor.weights[0].shape[1],
                           act_dim=len(agent.actor.low))  # (its env, width and seed: parse_args's, from it)
    agent.actor.load_state_dict({name: t[None] for name, t in ckpt["actor"].items()})  # (with the seed axis)
    [(mean, std, success)] = evaluate(agent.actor, eval_envs, [args.seed], args.eval_episodes)
    print(f"eval return {mean:.2f} +- {std:.2f} over {args.eval_episodes} episodes" + f", success rate {success:.2f}"
          * (not math.isnan(success)) + f" (step {ckpt['step']}, episodes of seed {args.seed})")
    return {"eval_return": mean, "eval_std": std, "eval_success": success}


if __name__ == "__main__":
    main()
