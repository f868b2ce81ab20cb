"""Shared helpers of the algorithm tests: short in-process runs of main(), stand-in networks
whose outputs the tests control, and a tiny gymnasium env whose observations encode the step.
Tensors of the algorithm carry a leading seed axis: (seeds, batch, ...)."""
import csv
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn

# A cheap Pendulum-v1 configuration; callers add the budget flags
FAST = ["--env", "Pendulum-v1", "--hidden-size", "32", "--batch-size", "32", "--threads", "1"]
# Twin critics where the algorithm says so
N_CRITICS = {"ddpg": 1, "td3": 2, "ddpgpp": 2}


def run_main(module, out_dir, *argv, name="run"):
    """module.main(argv) writing into out_dir/name; returns (main's result, the run folder)."""
    result = module.main([*argv, "--output-dir", str(out_dir), "--run-name", name])
    return result, Path(out_dir) / name


def read_metrics(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def load_ckpt(path):
    return torch.load(path, map_location="cpu", weights_only=False)


def error_of(module, argv):
    """The SystemExit message main(argv) ends with (fails the test if main returns)."""
    try:
        module.main(argv)
    except SystemExit as exit:
        return exit.code
    raise AssertionError(f"main({argv}) accepted its input")


# ---------------------------------------------------------------------------------------------
# Stand-in networks with the interface of Actor and Critic
# ---------------------------------------------------------------------------------------------
class ClipActor(nn.Module):
    """mu(x) = the first act_dim entries of x, clipped to [low, high]; Actor's low/high/scale buffers.
    Works on any leading axes, (seeds, batch, obs_dim) among them."""

    def __init__(self, low, high):
        super().__init__()
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))
        self.register_buffer("scale", (self.high - self.low) / 2)

    def forward(self, obs):
        return torch.maximum(torch.minimum(obs[..., :len(self.low)], self.high), self.low)


class LinearCritic(nn.Module):
    """Q_i(x, u) = x . A_i + u . C_i + d_i for heads i = 1..n, the same for every seed, returned
    (seeds, n, batch) like Critic (first=k: heads 1..k only); remembers every action it was evaluated at."""

    def __init__(self, A, C, d):
        super().__init__()
        self.A, self.C, self.d = (torch.as_tensor(v, dtype=torch.float32) for v in (A, C, d))
        self.actions = []

    def heads(self, obs, action):
        """All n heads, (seeds, n, batch), without recording: the tests' own computation of Q."""
        return (torch.einsum("sbo,no->snb", obs, self.A) + torch.einsum("sba,na->snb", action, self.C)
                + self.d[:, None])

    def forward(self, obs, action, first=None):
        self.actions.append(action.detach().clone())
        return self.heads(obs, action)[:, :first]


def linear_critic(n, obs_dim, act_dim, seed=0):
    """A LinearCritic with n heads whose minimum switches between heads across typical inputs."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n, obs_dim, generator=g)
    C = torch.randn(n, act_dim, generator=g) * 3
    return LinearCritic(A, C, torch.arange(n, dtype=torch.float32))


def make_batch(module, n, obs_dim, act_dim, seed=0, dones=None, seeds=2):
    """A module.Batch of n random transitions for each of `seeds` seeds, half of them terminal unless
    `dones` is given."""
    g = torch.Generator().manual_seed(seed)
    dones = (torch.arange(n) + torch.arange(seeds)[:, None]) % 2 if dones is None else torch.as_tensor(dones)
    return module.Batch(obs=torch.randn(seeds, n, obs_dim, generator=g),
                        actions=torch.rand(seeds, n, act_dim, generator=g) * 2 - 1,
                        rewards=torch.randn(seeds, n, generator=g), dones=dones.float().expand(seeds, n),
                        next_obs=torch.randn(seeds, n, obs_dim, generator=g))


def generators(n, first=0):
    """One torch.Generator per seed, seeded first, first + 1, ..."""
    return [torch.Generator().manual_seed(first + k) for k in range(n)]


def noise_kwargs(module, seeds=2):
    """The target-noise arguments update passes to td_target, at the file's defaults (none for DDPG)."""
    args = module.parse_args([])
    return ({"policy_noise": args.policy_noise, "noise_clip": args.noise_clip, "rngs": generators(seeds)}
            if hasattr(args, "policy_noise") else {})


# ---------------------------------------------------------------------------------------------
# A tiny env: observations [episode, t]; even episodes terminate at t = 3, odd ones are truncated by
# the TimeLimit at t = 5
# ---------------------------------------------------------------------------------------------
TINY_ENV, TINY_TERMINAL_AT, TINY_LIMIT = "KitTinyStep-v0", 3, 5


class TinyStepEnv(gym.Env):
    observation_space = gym.spaces.Box(0.0, 1000.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, render_mode=None):
        self.render_mode, self.episode, self.t = render_mode, -1, 0

    def _obs(self):
        return np.array([self.episode, self.t], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        terminated = self.episode % 2 == 0 and self.t == TINY_TERMINAL_AT
        return self._obs(), float(self.t), terminated, False, {}


def register_tiny_env():
    if TINY_ENV not in gym.registry:
        gym.register(id=TINY_ENV, entry_point=TinyStepEnv, max_episode_steps=TINY_LIMIT)
    return TINY_ENV
