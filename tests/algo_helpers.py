"""Shared helpers of the algorithm tests: short in-process runs of main(), stand-in networks
whose outputs the tests control, tiny gymnasium envs whose observations encode the step, and child
processes under time limits that one setting scales. Tensors of the algorithm carry a leading seed axis:
(seeds, batch, ...)."""
import contextlib
import csv
import functools
import os
import signal
import subprocess
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn

# Every time limit of the tests is its seconds on the reference machine (an idle 2-core machine of the faster kind
# seen: a 3-seed td3.py Hopper process updates at 82 steps/s there) times slowness(), this machine's time on a fixed
# workload over the reference machine's (at least 1), times KIT_TIMEOUT_SCALE (default 1; e.g. 3 beside a sweep)
TIMEOUT_SCALE = float(os.environ.get("KIT_TIMEOUT_SCALE", "1"))
# A cheap Pendulum-v1 configuration; callers add the budget flags
FAST = ["--env", "Pendulum-v1", "--hidden-size", "32", "--batch-size", "32", "--threads", "1"]
# Twin critics where the algorithm says so
N_CRITICS = {"ddpg": 1, "td3": 2, "ddpgpp": 2}
# The README's Defaults table, per file (None: the file has no such flag), written from its sources: the DDPG++
# paper's Appendix A (hidden size, batch, burn-in, exploration noise, Adam learning rate, policy noise and update
# frequency: "N/A" for DDPG and DDPG++, that is every step and no target noise), TD3's code (noise clip 0.5,
# gamma, tau, buffer, evaluation every 5000 steps over 10 episodes) and the README (the propensity's settings)
PAPER_DEFAULTS = {
    "hidden_size": {"ddpg": 256, "td3": 256, "ddpgpp": 256},
    "batch_size": {"ddpg": 100, "td3": 100, "ddpgpp": 100},
    "learning_starts": {"ddpg": 1000, "td3": 1000, "ddpgpp": 1000},
    "exploration_noise": {"ddpg": 0.1, "td3": 0.1, "ddpgpp": 0.2},
    "learning_rate": {"ddpg": 0.001, "td3": 0.001, "ddpgpp": 0.0003},
    "policy_noise": {"ddpg": None, "td3": 0.2, "ddpgpp": 0.0},
    "noise_clip": {"ddpg": None, "td3": 0.5, "ddpgpp": 0.5},
    "policy_frequency": {"ddpg": 1, "td3": 2, "ddpgpp": 1},
    "gamma": {"ddpg": 0.99, "td3": 0.99, "ddpgpp": 0.99},
    "tau": {"ddpg": 0.005, "td3": 0.005, "ddpgpp": 0.005},
    "buffer_size": {"ddpg": 1_000_000, "td3": 1_000_000, "ddpgpp": 1_000_000},
    "eval_every": {"ddpg": 5000, "td3": 5000, "ddpgpp": 5000},
    "eval_episodes": {"ddpg": 10, "td3": 10, "ddpgpp": 10},
    "actor_min_q": {"ddpg": None, "td3": None, "ddpgpp": True},
    "propensity": {"ddpg": None, "td3": None, "ddpgpp": False},
    "propensity_l2": {"ddpg": None, "td3": None, "ddpgpp": 0.005},
    "propensity_steps": {"ddpg": None, "td3": None, "ddpgpp": 4},
}


def run_main(module, out_dir, *argv, name="run"):
    """module.main(argv) writing into out_dir/name; returns (main's result, the run folder)."""
    result = module.main([*argv, "--output-dir", str(out_dir), "--run-name", name])
    return result, Path(out_dir) / name


def read_metrics(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def load_ckpt(path):
    return torch.load(path, map_location="cpu", weights_only=False)


def assert_rounding_close(got, want, scale, where="the values", ulps=4):
    """got equals want up to the rounding of their dtype where both compute the same sums in another order (a
    stacked kernel against a per-seed matmul, another CPU's vector width or kernel): |got - want| <= ulps eps scale,
    elementwise, eps the dtype's machine epsilon and scale the magnitude of the sums the values went through (the
    sum of the absolute terms), not of the values, which cancellation can make small. Measured on torch 2.13's CPU
    kernels (MKL's AVX-512, AVX2 and SSE4.2 paths, ATen's AVX-512, AVX2 and default ones, 300 seeded cases each, in
    the tests that use it): at most 0.6 eps of that scale in an MLP (the standard bound of one dot product of n
    terms is n eps / 2 of it), 1.0 in a Polyak step taken by lerp. `where` names the values in the message."""
    allowed = ulps * torch.finfo(want.dtype).eps * torch.as_tensor(scale, dtype=want.dtype)
    error = (got - want).abs()
    assert (error <= allowed).all(), (f"{where} differ by up to {float(error.max()):.3g}, "
                                      f"{float((error / allowed).max()):.1f} times the {ulps} eps of their scale")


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
    """TINY_ENV registered for the test that calls this (conftest's fresh_process_state removes what a test
    registered once it ends)."""
    if TINY_ENV not in gym.registry:
        gym.register(id=TINY_ENV, entry_point=TinyStepEnv, max_episode_steps=TINY_LIMIT)
    return TINY_ENV


class TinySuccessEnv(TinyStepEnv):
    """TinyStepEnv whose info has "success": true at the first step of every episode, and at its last step (t = 3
    or t = 5) exactly when the episode was reset with an odd seed; so an episode succeeds by its last step when
    its seed is odd."""

    def reset(self, *, seed=None, options=None):
        self.odd = seed is not None and seed % 2 == 1
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        last = self.t == (TINY_TERMINAL_AT if self.episode % 2 == 0 else TINY_LIMIT)
        return obs, reward, terminated, truncated, {"success": self.t == 1 or (last and self.odd)}


TINY_SUCCESS_ENV = "KitTinySuccess-v0"


def register_tiny_success_env():
    """TINY_SUCCESS_ENV registered for the test that calls this (as register_tiny_env)."""
    if TINY_SUCCESS_ENV not in gym.registry:
        gym.register(id=TINY_SUCCESS_ENV, entry_point=TinySuccessEnv, max_episode_steps=TINY_LIMIT)
    return TINY_SUCCESS_ENV


# ---------------------------------------------------------------------------------------------
# Child processes: every time limit is seconds(its idle-machine value); a child that runs past it is
# killed with its whole process group, so that nothing it started outlives the test
# ---------------------------------------------------------------------------------------------
def workload():
    """Seconds of a small fixed piece of the kit's kind of work on one torch thread: Adam steps of a 256-256 MLP at
    batch 100 and a Python loop (the best of 3, so that a moment's hiccup does not count). torch's global generator
    is left as it was, so that a test draws the same numbers whether or not it is the one that first measures."""
    threads, generator = torch.get_num_threads(), torch.Generator().manual_seed(0)
    torch.set_num_threads(1)
    try:
        with torch.random.fork_rng(devices=[]):  # (nn.Linear initialises from the global generator)
            times = []
            for _ in range(3):
                net = nn.Sequential(nn.Linear(20, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 1))
                opt, x = torch.optim.Adam(net.parameters()), torch.randn(100, 20, generator=generator)
                start = time.perf_counter()
                for _ in range(20):
                    opt.zero_grad()
                    net(x).square().mean().backward()
                    opt.step()
                sum(i * i for i in range(50_000))
                times.append(time.perf_counter() - start)
            return min(times)
    finally:
        torch.set_num_threads(threads)


# workload()'s seconds on the reference machine: 0.025 s on an idle 2-core Intel Xeon (family 6 model 207), where the
# td3.py Hopper process above updates at 110 steps/s, scaled by 110 / 82
REFERENCE = 0.034


@functools.cache
def measured():
    """workload() here, measured once per process."""
    return workload()


def slowness():
    """This machine's time on the workload over the reference machine's, at least 1."""
    return max(1.0, measured() / REFERENCE)


def seconds(idle):
    """A limit of `idle` seconds on the reference machine, scaled by this machine's slowness and KIT_TIMEOUT_SCALE."""
    return idle * slowness() * TIMEOUT_SCALE


def limit(timeout):
    """A limit of seconds(timeout), in words: what a test that ran past it says."""
    return (f"{seconds(timeout):.0f} s limit ({timeout} s x slowness {slowness():.2f} x "
            f"KIT_TIMEOUT_SCALE={TIMEOUT_SCALE:g})")


def kill_group(proc):
    """SIGKILL the process group of a child started with start_new_session=True (gone already: nothing)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


class Child(subprocess.Popen):
    """subprocess.Popen(cmd, **kwargs) in a process group of its own (start_new_session), for the length of a with
    block: however the block is left (its end, a failed assertion, a limit run past, an interrupt) the child's whole
    group is killed (SIGKILL) and the child reaped, so that nothing it started outlives the test. stop: a signal
    sent to the child first, and seconds(grace) for it to exit by itself (its output still read meanwhile): for a
    child that ends what it moved into groups of its own on that signal, as tests/gpu_check.py does on SIGTERM."""

    def __init__(self, cmd, stop=None, grace=10, **kwargs):
        self.stop, self.grace = stop, grace
        super().__init__(cmd, start_new_session=True, **kwargs)

    def __exit__(self, *exc):
        self.end()
        return super().__exit__(*exc)  # (closes its pipes; the child is reaped already)

    def end(self):
        """stop (if any) and its grace, then SIGKILL to the whole group, and the child reaped."""
        if self.stop is not None and self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.send_signal(self.stop)
            with contextlib.suppress(subprocess.TimeoutExpired, ValueError):  # (ValueError: its pipes closed)
                self.communicate(timeout=seconds(self.grace))  # (reading its output: a full pipe blocks no exit)
        kill_group(self)
        self.wait()

    def rest(self):
        """What the ended child wrote to its pipes, (stdout, stderr) as text ("" for one not piped): seconds(5) at
        most, as a descendant that left the group may hold them open."""
        try:
            out, err = self.communicate(timeout=seconds(5))
        except subprocess.TimeoutExpired as held:
            out, err = held.stdout, held.stderr
        except ValueError:  # (its pipes closed)
            out, err = "", ""
        return tuple(t.decode(errors="replace") if isinstance(t, bytes) else t or "" for t in (out, err))

    def failure(self, why):
        """End the child and fail the test: why, the command, its exit status and the end of its output."""
        self.end()
        out, err = self.rest()
        pytest.fail(f"{' '.join(map(str, self.args[:4]))} ...: {why} (exit status {self.returncode})\n--- stdout:\n"
                    f"{out[-3000:]}\n--- stderr:\n{err[-3000:]}")

    def collect(self, timeout, input=None):
        """communicate(input) under a limit of seconds(timeout): the child's (stdout, stderr). Past it the child
        and its group are killed and the test fails with the output so far."""
        try:
            return self.communicate(input, timeout=seconds(timeout))
        except subprocess.TimeoutExpired:
            self.failure(f"ran past its {limit(timeout)} and was killed")


def wait_until(condition, timeout, what, child=None):
    """Return once condition() holds (polled every 50 ms); fail the test, naming `what` was awaited, past
    seconds(timeout), or as soon as `child` (a Child) exits without it (that child ended, its output said)."""
    deadline = time.time() + seconds(timeout)
    while not condition():
        if child is not None and child.poll() is not None and not condition():
            child.failure(f"exited before {what}")
        if time.time() > deadline:
            message = f"no {what} within the {limit(timeout)}"
            if child is not None:
                child.failure(message)
            pytest.fail(message)
        time.sleep(0.05)


def run_child(cmd, timeout, input=None, **kwargs):
    """subprocess.run(cmd) with its output captured as text, a Child (a process group of its own, killed with
    whatever the child left running however it ends), under a limit of seconds(timeout): past it the group is
    killed and the test fails with the output so far."""
    with Child(cmd, stdin=subprocess.PIPE if input is not None else None, stdout=subprocess.PIPE,
               stderr=subprocess.PIPE, text=True, **kwargs) as child:
        out, err = child.collect(timeout, input)
    return subprocess.CompletedProcess(cmd, child.returncode, out, err)
