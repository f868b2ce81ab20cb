"""DDPG++ (Fakoor, Chaudhari, Smola: "DDPG++: Striving for Simplicity in Continuous-control
Off-Policy Reinforcement Learning"), Algorithm 1, in one file.

    python ddpgpp.py --env Hopper-v4 --propensity

Twin critics and their targets; target y = r + gamma (1-d) min(Q1', Q2') at the target actor's
action, with no target noise; the actor updated at every step, with no delay, to maximise
beta~(x) min(Q1, Q2); with --propensity, beta~ comes from a logistic classifier that tells the
buffer's actions from the actor's (Algorithm 1, step 4).
Defaults are the DDPG++ paper's Appendix A; gamma, tau and the buffer size are TD3's.
"""
import argparse
import dataclasses
import hashlib
import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn

ALGO = "ddpgpp"


# ---------------------------------------------------------------------------------------------
# Flags
# ---------------------------------------------------------------------------------------------
def flag(default, help):
    return field(default=default, metadata={"help": help})


@dataclass
class Args:
    env: str = flag("Hopper-v4", "gymnasium env id with a bounded Box action space (also --env-id)")
    seed: int = flag(1, "seed of python, numpy, torch, the envs and their action spaces")
    total_timesteps: int = flag(1_000_000, "environment steps to train for")
    learning_starts: int = flag(1000, "steps of uniform random actions before the first update (burn-in)")
    batch_size: int = flag(100, "minibatch size")
    buffer_size: int = flag(1_000_000, "replay buffer capacity in transitions")
    learning_rate: float = flag(3e-4, "Adam learning rate of the actor and the critics")
    gamma: float = flag(0.99, "discount factor")
    tau: float = flag(0.005, "Polyak step of the targets towards the online networks")
    hidden_size: int = flag(256, "width of both hidden layers of every network")
    exploration_noise: float = flag(0.2, "std of the Gaussian exploration noise, in units of (high-low)/2")
    policy_frequency: int = flag(1, "update the actor and all targets on every k-th critic update")
    policy_noise: float = flag(0.0, "std of the target policy smoothing noise, in units of (high-low)/2 (0: none)")
    noise_clip: float = flag(0.5, "clip of the target policy smoothing noise, in units of (high-low)/2")
    actor_min_q: bool = flag(True, "actor maximises min(Q1, Q2); off: Q1 alone, as TD3")
    propensity: bool = flag(False, "weight the actor's objective by the propensity beta~ (Algorithm 1, step 4)")
    propensity_l2: float = flag(0.005, "L2 penalty c of the propensity classifier (mean loss + c |w|^2)")
    propensity_steps: int = flag(4, "Newton steps of the propensity classifier on each minibatch")
    eval_every: int = flag(5000, "steps between deterministic evaluations")
    eval_episodes: int = flag(10, "episodes of each evaluation, episode i seeded seed + 100 + i")
    log_every: int = flag(1000, "steps between rows of metrics.csv and progress lines")
    device: str = flag("auto", "auto, cpu or cuda")
    threads: int = flag(0, "torch CPU threads (0: torch's default)")
    torch_deterministic: bool = flag(False, "torch.use_deterministic_algorithms (CPU runs are deterministic without it)")
    output_dir: str = flag("runs", "folder that holds the run folders")
    run_name: str = flag("", "name of this run's folder (default: env__algo__seed__time)")
    exp_name: str = flag("", "experiment this run belongs to, for grouping in plots (default: the algorithm)")
    save_model: bool = flag(True, "write model.pt at the end of the run and when stopped")
    checkpoint_every: int = flag(0, "steps between rolling checkpoints (0: only at the end)")
    save_buffer: bool = flag(False, "put the replay buffer into checkpoints, for an exact resume (large)")
    resume: str = flag("", "continue the run of this checkpoint, appending to its metrics.csv")
    stop_after_step: int = flag(0, "stop cleanly after this step, with a checkpoint (0: never)")
    checkpoint: str = flag("", "model.pt to load for --eval-only")
    eval_only: bool = flag(False, "evaluate --checkpoint and exit")
    capture_video: bool = flag(False, "write an mp4 of one deterministic episode at the end (needs moviepy and a renderer)")
    tensorboard: bool = flag(False, "also log to tensorboard (needs tensorboard)")
    track: bool = flag(False, "also log to Weights & Biases (needs wandb)")
    wandb_project: str = flag("ddpgpp-kit", "Weights & Biases project for --track")
    compile: bool = flag(False, "torch.compile the update and the policy (experimental)")
    cudagraphs: bool = flag(False, "with --compile on CUDA, capture the update in CUDA graphs (experimental)")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in dataclasses.fields(Args):
        names = ["--" + f.name.replace("_", "-")] + (["--env-id"] if f.name == "env" else [])
        if f.type is bool:
            parser.add_argument(*names, action=argparse.BooleanOptionalAction, default=f.default, help=f.metadata["help"])
        else:
            parser.add_argument(*names, type=f.type, default=f.default, help=f.metadata["help"])
    return Args(**vars(parser.parse_args(argv)))


def fail(message):
    """Bad input: one line on stderr, exit status 1, no traceback."""
    raise SystemExit(f"{Path(__file__).name}: error: {message}")


def check_args(args):
    if args.total_timesteps <= 0: fail(f"--total-timesteps must be positive, got {args.total_timesteps}")
    if args.batch_size <= 0: fail(f"--batch-size must be positive, got {args.batch_size}")
    if args.buffer_size <= 0: fail(f"--buffer-size must be positive, got {args.buffer_size}")
    if not 0 < args.tau <= 1: fail(f"--tau must be in (0, 1], got {args.tau}")
    if not 0 <= args.gamma < 1: fail(f"--gamma must be in [0, 1), got {args.gamma}")
    if args.policy_frequency < 1: fail(f"--policy-frequency must be at least 1, got {args.policy_frequency}")
    if args.eval_every <= 0 or args.eval_episodes <= 0 or args.log_every <= 0:
        fail("--eval-every, --eval-episodes and --log-every must be positive")
    if args.device not in ("auto", "cpu", "cuda") and not args.device.startswith("cuda:"):
        fail(f"--device must be auto, cpu or cuda, got {args.device!r}")
    if args.device.startswith("cuda") and not torch.cuda.is_available(): fail("--device cuda but CUDA is not available")
    if args.cudagraphs and not (args.compile and args.device.startswith("cuda")): fail("--cudagraphs needs --compile and --device cuda")
    if args.eval_only and not args.checkpoint: fail("--eval-only needs --checkpoint PATH")
    for path in (args.checkpoint, args.resume):
        if path and not Path(path).is_file(): fail(f"checkpoint {path} does not exist")
    if not args.eval_only and args.learning_starts >= args.total_timesteps:
        fail(f"--learning-starts ({args.learning_starts}) must be below --total-timesteps ({args.total_timesteps})")


# ---------------------------------------------------------------------------------------------
# Environment: one plain env, reset by the loop, so no final -> reset transition is ever stored
# ---------------------------------------------------------------------------------------------
def make_env(env_id, seed, render_mode=None):
    try:
        env = gym.make(env_id, render_mode=render_mode)
    except gym.error.Error as error:
        try:  # gymnasium-robotics envs (AdroitHandDoor-v1, ...) register on import
            import gymnasium_robotics
            gym.register_envs(gymnasium_robotics)
            env = gym.make(env_id, render_mode=render_mode)
        except ImportError:
            fail(f"unknown env {env_id!r} ({error}; gymnasium-robotics is not installed)")
        except gym.error.Error as error:
            fail(f"unknown env {env_id!r} ({error})")
    if isinstance(env.observation_space, gym.spaces.Dict):
        env = gym.wrappers.FlattenObservation(env)
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        fail(f"{env_id} has a {type(space).__name__} action space; these algorithms need a Box")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        fail(f"{env_id} has an unbounded Box action space; these algorithms need finite low and high")
    env.action_space.seed(seed)
    env.observation_space.seed(seed)
    return env


# ---------------------------------------------------------------------------------------------
# Networks: the actor mu_theta and the critics Q_phi, 256-256 MLPs (Appendix A)
# ---------------------------------------------------------------------------------------------
class Actor(nn.Module):
    """mu_theta(x): a deterministic policy, tanh squashed into [low, high]."""

    def __init__(self, obs_dim, act_dim, hidden, low, high):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, act_dim), nn.Tanh())
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))
        self.register_buffer("scale", (self.high - self.low) / 2)

    def forward(self, obs):
        return self.low + (self.net(obs) + 1) * self.scale


class Critic(nn.Module):
    """n independent Q-networks Q_1..Q_n(x, u), each an MLP on [x, u]; their weights are stacked so
    that one batched matmul per layer evaluates all n. Returns an (n, batch) tensor."""

    def __init__(self, obs_dim, act_dim, hidden, n):
        super().__init__()
        sizes = [obs_dim + act_dim, hidden, hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1 / math.sqrt(fan_in)  # nn.Linear's default initialisation, per critic
            self.weights.append(nn.Parameter(torch.empty(n, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, obs, action, first=None):
        """Q_1..Q_n(x, u); first=k evaluates only Q_1..Q_k."""
        weights, biases = (self.weights, self.biases) if first is None else \
            ([w[:first] for w in self.weights], [b[:first] for b in self.biases])
        h = torch.cat([obs, action], -1).expand(len(biases[0]), -1, -1)
        for i, (w, b) in enumerate(zip(weights, biases)):
            h = torch.baddbmm(b, h, w)
            if i < len(self.weights) - 1:
                h = torch.relu(h)
        return h.squeeze(-1)


# ---------------------------------------------------------------------------------------------
# Replay buffer D: preallocated on the training device, sampled with one gather
# ---------------------------------------------------------------------------------------------
class Batch(NamedTuple):
    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    dones: torch.Tensor
    next_obs: torch.Tensor


class ReplayBuffer:
    """The last `capacity` transitions (x, u, r, d, x'), one row each; d marks termination only."""

    def __init__(self, capacity, obs_dim, act_dim, device):
        self.capacity, self.obs_dim, self.act_dim = capacity, obs_dim, act_dim
        self.data = torch.empty((capacity, 2 * obs_dim + act_dim + 2), dtype=torch.float32, device=device)
        self.ptr = self.size = 0

    def add(self, obs, action, reward, terminated, next_obs):
        row = np.concatenate([obs, action, [reward, terminated], next_obs]).astype(np.float32)
        self.data[self.ptr] = torch.from_numpy(row)
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size):
        rows = self.data[torch.randint(self.size, (batch_size,), device=self.data.device)]
        o, a = self.obs_dim, self.act_dim
        return Batch(rows[:, :o], rows[:, o:o + a], rows[:, o + a], rows[:, o + a + 1], rows[:, o + a + 2:])

    def state_dict(self):
        return {"data": self.data[:self.size].cpu(), "ptr": self.ptr, "capacity": self.capacity}

    def load_state_dict(self, state):
        """The saved rows as they were; under another capacity, the newest ones, oldest first."""
        data, self.ptr = state["data"], state["ptr"]
        if state["capacity"] != self.capacity:
            data = torch.cat([data[self.ptr:], data[:self.ptr]])[-self.capacity:]
            self.ptr = len(data) % self.capacity
        self.size = len(data)
        self.data[:self.size] = data.to(self.data.device)


# ---------------------------------------------------------------------------------------------
# Algorithm 1, step 4: propensity beta~ of each buffer action under the current actor
# ---------------------------------------------------------------------------------------------
def propensity_weights(buffer_actions, policy_actions, l2=0.005, steps=4):
    """Fit an L2-regularised logistic classifier, buffer actions z = 1, actor actions z = 0, with
    `steps` Newton steps from w = 0 (mean log-loss + l2 |w|^2, intercept not penalised); then
    beta = P(z=0|u) / P(z=1|u) = exp(-(w.u + b)) at each buffer action, min-max normalised over
    the batch. Returns (beta~, classifier accuracy, mean raw beta), all without gradient."""
    n, dim = buffer_actions.shape
    x = nn.functional.pad(torch.cat([buffer_actions, policy_actions]).detach(), (0, 1), value=1.0)  # [u, 1]
    z = x.new_zeros(2 * n)
    z[:n] = 1  # 1: buffer, 0: actor
    penalty = x.new_full((dim + 1,), 2 * l2)
    penalty[-1] = 1e-6
    w, ridge, xt = x.new_zeros(dim + 1), torch.diag(penalty), x.T / (2 * n)
    for _ in range(steps):  # Newton (IRLS): w <- w - H^-1 g
        p = torch.sigmoid(x @ w)
        grad = torch.addmv(penalty * w, xt, p - z)  # (1/2n) X^T (p - z) + 2 l2 w
        hess = torch.addmm(ridge, xt * (p * (1 - p)), x)  # (1/2n) X^T diag(p (1-p)) X + 2 l2 I
        w = w - torch.linalg.solve_ex(hess, grad).result
    logits = x @ w
    accuracy = ((logits > 0) == (z > 0)).float().mean()
    logit = logits[:n]
    # min-max normalisation is scale invariant: exp(min l - l) = beta / max beta never overflows
    ratio = torch.exp(logit.min() - logit)
    lowest = ratio.min()
    spread = 1 - lowest
    beta_tilde = torch.where(spread > 1e-6, (ratio - lowest) / spread.clamp(min=1e-6), torch.ones_like(ratio))
    beta_mean = torch.exp((-logit).clamp(max=80)).mean()
    return beta_tilde, accuracy, beta_mean


# ---------------------------------------------------------------------------------------------
# Algorithm 1, steps 2, 5 and 6: target, actor objective, target update
# ---------------------------------------------------------------------------------------------
def td_target(batch, actor_target, critic_target, gamma, policy_noise=0.0, noise_clip=0.5):
    """Step 2: y = r + gamma (1 - d) min(Q1'(x', u'), Q2'(x', u')) at u' = mu'(x'), plus clipped noise where
    policy_noise > 0 (target policy smoothing). d is termination only: a time-limit truncation bootstraps."""
    with torch.no_grad():
        next_action = actor_target(batch.next_obs)
        if policy_noise > 0:  # target policy smoothing (TD3)
            noise = (torch.randn_like(next_action) * policy_noise).clamp(-noise_clip, noise_clip)
            next_action = (next_action + noise * actor_target.scale).clamp(actor_target.low, actor_target.high)
        q_next = critic_target(batch.next_obs, next_action).min(0).values
        return batch.rewards + gamma * (1 - batch.dones) * q_next


def actor_loss(obs, action, critic, beta_tilde=None, min_q=True):
    """Step 5: minus the batch mean of beta~(x) min(Q1(x, mu(x)), Q2(x, mu(x))) (Q1 alone without min_q);
    beta~ = 1 without propensity."""
    q = critic(obs, action).min(0).values if min_q else critic(obs, action, first=1)[0]
    return -(q if beta_tilde is None else beta_tilde * q).mean()


@torch.no_grad()  # else each in-place step is recorded by autograd, and the graph grows without end
def soft_update(target, online, tau):
    """Step 6: target <- (1 - tau) target + tau online, for every parameter."""
    torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)


# ---------------------------------------------------------------------------------------------
# Evaluation: deterministic episodes on a separate env, reseeded at every evaluation
# ---------------------------------------------------------------------------------------------
@torch.no_grad()
def act(actor, obs, noise=0.0):
    """mu(x) + N(0, (noise * scale)^2), clipped to [low, high]; noise=0 is the deterministic policy."""
    action = actor(torch.as_tensor(obs, dtype=torch.float32, device=actor.low.device))
    if noise > 0:
        action = (action + torch.randn_like(action) * noise * actor.scale).clamp(actor.low, actor.high)
    return action.cpu().numpy()


def evaluate(actor, env, seed, episodes):
    """Mean and std of the return of `episodes` noiseless episodes, and the success rate where the
    env's info has "success" (an episode succeeds when its last step does), else nan."""
    returns, successes = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + 100 + i)
        done, episode_return, info = False, 0.0, {}
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(actor, obs))
            episode_return += float(reward)
            done = terminated or truncated
        returns.append(episode_return)
        if "success" in info:
            successes.append(float(info["success"]))
    return float(np.mean(returns)), float(np.std(returns)), float(np.mean(successes)) if successes else math.nan


def record_video(actor, env_id, seed, folder):
    """One deterministic episode as an mp4 in `folder`; says why not where it cannot."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        from gymnasium.utils.save_video import save_video
        env = make_env(env_id, seed, render_mode="rgb_array_list")
        obs, _ = env.reset(seed=seed + 100)
        done = False
        while not done:
            obs, _, terminated, truncated, _ = env.step(act(actor, obs))
            done = terminated or truncated
        save_video(env.render(), str(folder), fps=env.metadata.get("render_fps", 30), name_prefix="eval")
        print(f"video written to {folder}")
    except Exception as error:  # no moviepy, or no EGL/OSMesa renderer on this machine
        print(f"no video: {type(error).__name__}: {error} (needs moviepy and MUJOCO_GL=egl or osmesa)")


# ---------------------------------------------------------------------------------------------
# Checkpoints and logging
# ---------------------------------------------------------------------------------------------
COLUMNS = ["step", "time", "sps", "train_return", "train_length", "train_episodes", "eval_return", "eval_std",
           "eval_success", "critic_loss", "actor_loss", "q_mean", "propensity_accuracy", "beta_mean",
           "beta_tilde_mean", "ess"]


def save_atomic(obj, path):
    """torch.save to a temporary file, then rename: a kill at any moment leaves the old file whole."""
    tmp = Path(str(path) + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path, args, obs_dim, act_dim):
    """The checkpoint at `path`, refused with one line if it is from another algorithm, env or network."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:
        fail(f"cannot read checkpoint {path}: {error}")
    found = {k: ckpt.get(k) for k in ("algo", "env", "hidden_size", "obs_dim", "act_dim")}
    wanted = {"algo": ALGO, "env": args.env, "hidden_size": args.hidden_size, "obs_dim": obs_dim, "act_dim": act_dim}
    for key in wanted:
        if found[key] != wanted[key]:
            fail(f"checkpoint {path} is for {key} {found[key]!r}, this run has {wanted[key]!r}")
    return ckpt


def trim_metrics(path, last_step):
    """On resume: drop rows past the checkpoint's step and a partial last line, so no step repeats."""
    lines = path.read_text().splitlines(keepends=True) if path.exists() else []
    keep = [line for line in lines[1:] if line.endswith("\n") and len(line.split(",")) == len(COLUMNS)
            and int(line.split(",")[0]) <= last_step]
    path.write_text("".join(lines[:1] + keep) if lines else ",".join(COLUMNS) + "\n")


def run_config(args, device):
    """Every flag, the package versions and the hash of this file, so a result traces to its code."""
    source = Path(__file__).resolve()
    try:
        commit = subprocess.run(["git", "-C", str(source.parent), "rev-parse", "HEAD"], capture_output=True,
                                text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    try:
        import mujoco
        mujoco_version = mujoco.__version__
    except ImportError:
        mujoco_version = None
    return {"algo": ALGO, "args": dataclasses.asdict(args), "argv": sys.argv, "device": str(device),
            "threads": torch.get_num_threads(), "file_sha256": hashlib.sha256(source.read_bytes()).hexdigest(),
            "git_commit": commit, "python": sys.version.split()[0], "torch": torch.__version__,
            "gymnasium": gym.__version__, "mujoco": mujoco_version, "numpy": np.__version__,
            "started": time.strftime("%Y-%m-%d %H:%M:%S")}


def format_row(row):
    return ",".join("" if row.get(c) is None or (isinstance(row[c], float) and math.isnan(row[c]))
                    else f"{row[c]:.6g}" if isinstance(row[c], float) else str(row[c]) for c in COLUMNS) + "\n"


# ---------------------------------------------------------------------------------------------
# Training loop
# ---------------------------------------------------------------------------------------------
def main(argv=None):
    args = parse_args(argv)
    check_args(args)
    args.exp_name = args.exp_name or ALGO
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          "cpu" if args.device == "auto" else args.device)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.torch_deterministic:  # (imports torch's compiler stack, about 3 s, so only when asked)
        torch.use_deterministic_algorithms(True)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)

    env = make_env(args.env, args.seed)
    eval_env = make_env(args.env, args.seed + 100)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high

    # Initialise the actor mu_theta, the critics Q_phi1, Q_phi2 and their targets
    actor = Actor(obs_dim, act_dim, args.hidden_size, low, high).to(device)
    critic = Critic(obs_dim, act_dim, args.hidden_size, n=2).to(device)
    actor_target = Actor(obs_dim, act_dim, args.hidden_size, low, high).to(device)
    critic_target = Critic(obs_dim, act_dim, args.hidden_size, n=2).to(device)
    actor_target.load_state_dict(actor.state_dict())
    critic_target.load_state_dict(critic.state_dict())
    actor_target.requires_grad_(False)
    critic_target.requires_grad_(False)
    fused = {"fused": True} if device.type in ("cpu", "cuda") else {"foreach": True}
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, **fused)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, **fused)
    actor_params = list(actor.parameters())

    if args.eval_only:
        ckpt = load_checkpoint(args.checkpoint, args, obs_dim, act_dim)
        actor.load_state_dict(ckpt["actor"])
        mean, std, success = evaluate(actor, eval_env, args.seed, args.eval_episodes)
        print(f"eval return {mean:.2f} +- {std:.2f} over {args.eval_episodes} episodes"
              + ("" if math.isnan(success) else f", success rate {success:.2f}") + f" (step {ckpt['step']})")
        if args.capture_video:
            record_video(actor, args.env, args.seed, Path(args.checkpoint).parent / "videos")
        return {"eval_return": mean, "eval_std": std, "eval_success": success}

    # The run folder: never overwrite another run's files (a refused --resume leaves its run as it was)
    ckpt = load_checkpoint(args.resume, args, obs_dim, act_dim) if args.resume else None
    if args.resume:
        run_dir = Path(args.resume).parent
    else:
        run_name = args.run_name or f"{args.env}__{ALGO}__{args.seed}__{int(time.time())}"
        run_dir = Path(args.output_dir) / run_name
        if any((run_dir / name).exists() for name in ("config.json", "metrics.csv", "model.pt")):
            fail(f"{run_dir} already holds a run: pass a new --run-name, or --resume {run_dir / 'model.pt'}")
    run_dir.mkdir(parents=True, exist_ok=True)
    config = run_config(args, device)
    if args.resume:
        old = json.loads((run_dir / "config.json").read_text()) if (run_dir / "config.json").exists() else config
        config = {**old, "resumes": old.get("resumes", []) + [config]}
    (run_dir / "config.json").write_text(json.dumps(config, indent=2))
    checkpoint_path = run_dir / "model.pt"

    buffer = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device)  # torch.empty: pages are touched as it fills
    start_step, updates, obs = 0, 0, None
    env.reset(seed=args.seed)
    if args.resume:
        for name, net in (("actor", actor), ("critic", critic), ("actor_target", actor_target),
                          ("critic_target", critic_target), ("actor_opt", actor_opt), ("critic_opt", critic_opt)):
            net.load_state_dict(ckpt[name])
        start_step, updates, rng = ckpt["step"], ckpt["updates"], ckpt["rng"]
        random.setstate(rng["python"])
        np.random.set_state(rng["numpy"])
        torch.set_rng_state(rng["torch"])
        if device.type == "cuda" and rng["cuda"] is not None:
            torch.cuda.set_rng_state(rng["cuda"], device)
        env.unwrapped.np_random.bit_generator.state = rng["env"]
        env.action_space.np_random.bit_generator.state = rng["action_space"]
        if ckpt.get("buffer") is not None:
            buffer.load_state_dict(ckpt["buffer"])
        else:
            print("resuming without a saved buffer (--save-buffer): learning restarts from an empty buffer")
        if not ckpt["episode_boundary"]:
            print("the checkpoint fell mid-episode: the resumed run starts a new episode")
        trim_metrics(run_dir / "metrics.csv", start_step)
        print(f"resumed {run_dir} at step {start_step}")
    else:
        (run_dir / "metrics.csv").write_text(",".join(COLUMNS) + "\n")
    metrics = open(run_dir / "metrics.csv", "a")

    writer = wandb = None
    if args.tensorboard:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            fail("--tensorboard needs the tensorboard package: pip install tensorboard")
        writer = SummaryWriter(str(run_dir))
    if args.track:
        try:
            import wandb
        except ImportError:
            fail("--track needs the wandb package: pip install wandb")
        wandb.init(project=args.wandb_project, name=run_dir.name, config=dataclasses.asdict(args), resume="allow")

    def checkpoint_state(step):
        return {"algo": ALGO, "env": args.env, "hidden_size": args.hidden_size, "obs_dim": obs_dim,
                "act_dim": act_dim, "step": step, "updates": updates, "episode_boundary": obs is None,
                "actor": actor.state_dict(), "critic": critic.state_dict(), "actor_target": actor_target.state_dict(),
                "critic_target": critic_target.state_dict(), "actor_opt": actor_opt.state_dict(),
                "critic_opt": critic_opt.state_dict(), "args": dataclasses.asdict(args),
                "rng": {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
                        "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
                        "env": env.unwrapped.np_random.bit_generator.state,
                        "action_space": env.action_space.np_random.bit_generator.state},
                "buffer": buffer.state_dict() if args.save_buffer else None}

    def save_checkpoint(step):
        if args.save_buffer:
            print(f"writing checkpoint with a buffer of {buffer.size} transitions "
                  f"({buffer.size * buffer.data.shape[1] * 4 / 2**20:.0f} MiB)")
        save_atomic(checkpoint_state(step), checkpoint_path)

    def update(batch, update_actor):
        """Algorithm 1, steps 2-6, on one minibatch; returns device tensors only (no sync)."""
        # Step 2: the target y
        y = td_target(batch, actor_target, critic_target, args.gamma, args.policy_noise, args.noise_clip)
        # Step 3: both critics regress y, (1/|B|) sum (y - Q_i(x, u))^2 each
        q = critic(batch.obs, batch.actions)
        critic_loss = ((q - y) ** 2).mean(1).sum()
        critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_opt.step()
        critic_stats = torch.stack([critic_loss.detach(), q.detach().mean()])
        if not update_actor:
            return critic_stats, None
        action = actor(batch.obs)
        # Step 4: propensity beta~ of the buffer's actions under the current actor (1 without --propensity)
        beta_tilde, stats = None, []
        if args.propensity:
            beta_tilde, accuracy, beta_mean = propensity_weights(batch.actions / actor.scale, action / actor.scale,
                                                                 args.propensity_l2, args.propensity_steps)
            ess = beta_tilde.sum() ** 2 / (len(beta_tilde) * (beta_tilde ** 2).sum())
            stats = [accuracy, beta_mean, beta_tilde.mean(), ess]
        # Step 5: the actor ascends beta~ min(Q1, Q2) at its own action
        loss = actor_loss(batch.obs, action, critic, beta_tilde, args.actor_min_q)
        actor_opt.zero_grad(set_to_none=True)
        loss.backward(inputs=actor_params)
        actor_opt.step()
        # Step 6: Polyak averaging of all targets
        soft_update(critic_target, critic, args.tau)
        soft_update(actor_target, actor, args.tau)
        return critic_stats, torch.stack([loss.detach()] + stats)

    policy = actor
    if args.compile:  # opt-in; measured no faster on a 2-core CPU after a ~20 s compile (README, Speed)
        update = torch.compile(update, mode="reduce-overhead" if args.cudagraphs else None)
        policy = torch.compile(actor)
        print("--compile: the update and the policy compile on their first call (tens of seconds)")

    # Stop cleanly on SIGINT / SIGTERM: finish the step, flush the logs, checkpoint; twice: at once
    stop = {"signal": None}

    def on_signal(signum, frame):
        if stop["signal"] is not None:
            raise KeyboardInterrupt
        stop["signal"] = signal.Signals(signum).name
        print(f"\n{stop['signal']}: finishing this step, then saving and exiting (again to quit at once)", flush=True)

    previous_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    # Interval statistics, summed on the device and read once per --log-every steps
    sums = {"critic": None, "actor": None, "n_critic": 0, "n_actor": 0, "returns": [], "lengths": []}
    episode_return, episode_length, last_eval, last_train = 0.0, 0, math.nan, math.nan
    interval_start, interval_step, run_start = time.time(), start_step, time.time()

    def write_row(step, evaluation=None):
        nonlocal interval_start, interval_step, last_train
        now = time.time()
        row = {"step": step, "time": round(now - run_start, 2), "sps": round((step - interval_step) / max(now - interval_start, 1e-9), 1)}
        if sums["returns"]:
            last_train = float(np.mean(sums["returns"]))
            row.update(train_return=last_train, train_length=float(np.mean(sums["lengths"])), train_episodes=len(sums["returns"]))
        if sums["n_critic"]:
            row["critic_loss"], row["q_mean"] = (sums["critic"] / sums["n_critic"]).tolist()
        if sums["n_actor"]:
            values = (sums["actor"] / sums["n_actor"]).tolist()
            row.update(zip(["actor_loss", "propensity_accuracy", "beta_mean", "beta_tilde_mean", "ess"], values))
        if evaluation is not None:
            row["eval_return"], row["eval_std"], row["eval_success"] = evaluation
        metrics.write(format_row(row))
        metrics.flush()
        if writer is not None or wandb is not None:
            scalars = {k: v for k, v in row.items() if isinstance(v, (int, float)) and math.isfinite(v)}
            for key, value in scalars.items():
                if writer is not None:
                    writer.add_scalar(key, value, step)
            if wandb is not None:
                wandb.log(scalars, step=step)
        eta = (args.total_timesteps - step) / max(row["sps"], 1e-9)
        print(f"{step}/{args.total_timesteps} | {row['sps']:.0f} SPS | ETA {eta / 60:.0f} min | "
              f"train return {last_train:.1f} | eval return {last_eval:.1f}", flush=True)
        for key in ("critic_loss", "actor_loss", "q_mean"):
            if key in row and not math.isfinite(row[key]):
                fail(f"non-finite {key} in steps {interval_step + 1}-{step}; logs kept, last good checkpoint "
                     f"{checkpoint_path if checkpoint_path.exists() else '(none)'} left as it was")
        sums.update(critic=None, actor=None, n_critic=0, n_actor=0, returns=[], lengths=[])
        interval_start, interval_step = time.time(), step

    step = start_step
    try:
        for step in range(start_step + 1, args.total_timesteps + 1):
            if obs is None:
                obs, _ = env.reset()
                episode_return, episode_length = 0.0, 0
            # Collect: uniform actions during burn-in, then mu(x) + exploration noise
            if step <= args.learning_starts:
                action = env.action_space.sample()
            else:
                action = act(policy, obs, args.exploration_noise)
                if not np.all(np.isfinite(action)):
                    fail(f"non-finite actor output at step {step}; logs kept")
            next_obs, reward, terminated, truncated, info = env.step(action)
            # Store (x, u, r, d, x'): d = terminated; a truncated transition keeps its real final x'
            buffer.add(obs, action, reward, terminated, next_obs)
            episode_return += float(reward)
            episode_length += 1
            obs = next_obs
            if terminated or truncated:
                sums["returns"].append(episode_return)
                sums["lengths"].append(episode_length)
                obs = None

            # One update per env step after the burn-in; actor and targets every k-th update
            if step > args.learning_starts:
                updates += 1
                critic_stats, actor_stats = update(buffer.sample(args.batch_size), updates % args.policy_frequency == 0)
                sums["critic"] = critic_stats if sums["critic"] is None else sums["critic"] + critic_stats
                sums["n_critic"] += 1
                if actor_stats is not None:
                    sums["actor"] = actor_stats if sums["actor"] is None else sums["actor"] + actor_stats
                    sums["n_actor"] += 1

            evaluation = None
            if step % args.eval_every == 0 or step == args.total_timesteps:
                evaluation = evaluate(actor, eval_env, args.seed, args.eval_episodes)
                last_eval = evaluation[0]
            if evaluation is not None or step % args.log_every == 0:
                write_row(step, evaluation)
            elif stop["signal"] or step == args.stop_after_step:
                write_row(step)  # the partial interval, so a stop loses no logs
            if args.checkpoint_every and step % args.checkpoint_every == 0:
                save_checkpoint(step)
            if stop["signal"] or step == args.stop_after_step:
                break
    finally:
        for s, handler in previous_handlers.items():
            signal.signal(s, handler)
        metrics.close()
    # Reached only after the loop ended or stopped cleanly (a failure above leaves the last checkpoint)
    if args.save_model:
        save_checkpoint(step)
    if writer is not None:
        writer.close()
    if wandb is not None:
        wandb.finish()
    if stop["signal"]:
        raise SystemExit(f"stopped by {stop['signal']} at step {step}; logs in {run_dir}"
                         + (f", checkpoint {checkpoint_path}: continue with --resume {checkpoint_path}" if args.save_model else ""))
    if args.capture_video and step == args.total_timesteps:
        record_video(actor, args.env, args.seed, run_dir / "videos")
    print(f"{'done' if step == args.total_timesteps else 'stopped (--stop-after-step)'} at step {step}: "
          f"eval return {last_eval:.2f}; logs in {run_dir}")
    return {"run_dir": str(run_dir), "step": step, "eval_return": last_eval}


if __name__ == "__main__":
    main()
