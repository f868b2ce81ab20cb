"""DDPG++'s propensity_weights (Algorithm 1, step 4): a logistic classifier between the buffer's and
the actor's actions, and beta~ = min-max normalised P(actor | u) / P(buffer | u) at the buffer's; and what
update gives it and logs of it. One seed's actions in the classifier's tests (a stack of one, `fit`);
tests/test_seeds.py fits several at once."""
import inspect
import math

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode

from algo_helpers import generators, make_batch

DIM, N = 3, 256


def fit(ddpgpp, buffer, policy, **kwargs):
    """propensity_weights of one seed's (batch, dim) actions, as a stack of one: beta~ (batch,), accuracy, mean beta."""
    return tuple(out[0] for out in ddpgpp.propensity_weights(buffer[None], policy[None], **kwargs))
# Tensor methods and functions that read device values back to the host
HOST_SYNCS = {"item", "tolist", "numpy", "cpu", "__bool__", "__float__", "__int__", "__index__", "nonzero",
              "argwhere", "masked_select", "unique", "unique_consecutive", "equal", "allclose"}


def bayes_accuracy(distance):
    """Accuracy of the best classifier between N(0, I) and N(m, I), |m| = distance: Phi(|m| / 2)."""
    return 0.5 * (1 + math.erf(distance / 2 / math.sqrt(2)))


def rank_correlation(a, b):
    """Spearman's rho (no ties)."""
    ra, rb = (v.argsort().argsort().double() for v in (a, b))
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra * rb).sum() / (ra.norm() * rb.norm()))


@pytest.fixture
def shifted():
    """Buffer actions N(0, I), actor actions N(m, I), |m| = 1, dimension 3, batch 256, fixed seed."""
    g = torch.Generator().manual_seed(0)
    m = torch.ones(DIM) / math.sqrt(DIM)
    return torch.randn(N, DIM, generator=g), torch.randn(N, DIM, generator=g) + m, m


def test_accuracy_is_near_the_bayes_accuracy(ddpgpp, shifted):
    """On N(0, I) against N(m, I) the classifier's accuracy is within 0.05 of Phi(|m| / 2)."""
    buffer, policy, m = shifted
    _, accuracy, _ = fit(ddpgpp, buffer, policy)
    assert abs(float(accuracy) - bayes_accuracy(float(m.norm()))) <= 0.05


def test_weights_rank_the_buffer_actions_like_the_true_density_ratio(ddpgpp, shifted):
    """beta~ orders the buffer's actions like N(m, I) / N(0, I) = exp(m.u - |m|^2 / 2) (rho >= 0.95):
    highest where the actor's actions are likeliest."""
    buffer, policy, m = shifted
    beta, _, _ = fit(ddpgpp, buffer, policy)
    true_ratio = torch.exp(buffer @ m - m.dot(m) / 2)
    assert rank_correlation(beta, true_ratio) >= 0.95


def test_mean_beta_estimates_the_unit_mean_of_the_density_ratio(ddpgpp, shifted):
    """The mean raw beta over the buffer's actions estimates E_buffer[p_actor / p_buffer] = 1, from weights that
    do vary (a classifier left unfitted, w = 0, gives every action the same beta, of mean 1 too)."""
    buffer, policy, m = shifted
    beta, _, beta_mean = fit(ddpgpp, buffer, policy)
    assert abs(float(beta_mean) - 1) <= 0.15
    true = torch.exp(buffer @ m)  # the density ratio up to a constant; min-max normalised, its std here is 0.096
    assert float(beta.std()) >= 0.5 * float(((true - true.min()) / (true.max() - true.min())).std())


def test_fit_minimises_the_mean_log_loss_plus_l2_on_w_with_a_free_intercept(ddpgpp, shifted):
    """The classifier is the minimiser of the mean log-loss (buffer z = 1, actor z = 0) + l2 |w|^2, its intercept
    b not penalised: found here independently, by L-BFGS in float64 on that objective. With Newton steps enough
    to converge (12), the fit's beta~ = minmax exp(-(w.u + b)), mean raw beta = mean exp(-(w.u + b)) over the
    buffer's actions, and accuracy are those of the optimum. (l2 = 0.05, so that the penalty moves it.)"""
    buffer, policy, _ = shifted
    l2, x = 0.05, torch.cat([buffer, policy]).double()
    z = torch.cat([torch.ones(N), torch.zeros(N)]).double()
    w, b = (torch.zeros(size, dtype=torch.float64, requires_grad=True) for size in (DIM, 1))
    lbfgs = torch.optim.LBFGS([w, b], max_iter=1000, tolerance_grad=1e-12, tolerance_change=1e-14,
                              line_search_fn="strong_wolfe")

    def objective():
        lbfgs.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(x @ w + b, z) + l2 * (w ** 2).sum()
        loss.backward()
        return loss

    lbfgs.step(objective)
    with torch.no_grad():
        raw = torch.exp(-(buffer.double() @ w + b))
        accuracy = float((((x @ w + b) > 0) == (z > 0)).double().mean())
    assert float(w.detach().norm()) > 0.3  # the two sets differ: a real fit
    beta, got_accuracy, beta_mean = fit(ddpgpp, buffer, policy, l2=l2, steps=12)
    assert torch.allclose(beta.double(), (raw - raw.min()) / (raw.max() - raw.min()), atol=1e-4)
    assert float(beta_mean) == pytest.approx(float(raw.mean()), rel=1e-4)
    assert abs(float(got_accuracy) - accuracy) <= 1 / (2 * N)


def test_identical_sets_give_chance_accuracy_and_unit_weights(ddpgpp, shifted):
    """The same actions on both sides: nothing to tell apart, accuracy 0.5, every beta~ (and beta) 1."""
    buffer, _, _ = shifted
    beta, accuracy, beta_mean = fit(ddpgpp, buffer, buffer.clone())
    assert abs(float(accuracy) - 0.5) <= 0.05
    assert torch.allclose(beta, torch.ones(N)) and abs(float(beta_mean) - 1) < 1e-3


def test_weights_are_min_max_normalised_into_0_1_and_carry_no_gradient(ddpgpp, shifted):
    """beta~ spans exactly [0, 1] on a non-degenerate batch; no output carries gradient back to
    the actor's actions even when they require it (beta~ weights the actor loss as a constant)."""
    buffer, policy, _ = shifted
    policy = policy.clone().requires_grad_()
    outputs = ddpgpp.propensity_weights(buffer[None], policy[None])
    for output in outputs:
        assert not output.requires_grad and output.grad_fn is None
    beta = outputs[0][0]
    assert beta.shape == (N,) and float(beta.min()) == 0 and float(beta.max()) == 1


def edge_cases():
    g = torch.Generator().manual_seed(1)
    uniform = lambda lo, hi: lo + (hi - lo) * torch.rand(N, DIM, generator=g)
    return {
        "constant-same": (torch.full((N, DIM), 0.3), torch.full((N, DIM), 0.3)),
        "constant-different": (torch.full((N, DIM), 0.3), torch.full((N, DIM), -0.7)),
        "zeros": (torch.zeros(N, DIM), torch.zeros(N, DIM)),
        "duplicated": (torch.randn(1, DIM, generator=g).expand(N, -1).clone(), torch.randn(N, DIM, generator=g)),
        "separable": (uniform(-1.0, -0.5), uniform(0.5, 1.0)),
        "at-the-bounds": (-torch.ones(N, DIM), torch.ones(N, DIM)),
        "far-apart": (uniform(-2.0, -1.9), uniform(1.9, 2.0)),
        "one-sample": (torch.randn(1, DIM, generator=g), torch.randn(1, DIM, generator=g)),
    }


@pytest.mark.parametrize("case", list(edge_cases()))
def test_degenerate_actions_give_finite_weights(ddpgpp, case):
    """Constant, duplicated and perfectly separable actions: finite accuracy, beta~ in [0, 1] and a
    finite positive mean beta, and separable sets are told apart."""
    buffer, policy = edge_cases()[case]
    beta, accuracy, beta_mean = fit(ddpgpp, buffer, policy)
    assert torch.isfinite(beta).all() and ((beta >= 0) & (beta <= 1)).all()
    assert 0 <= float(accuracy) <= 1 and math.isfinite(float(beta_mean)) and float(beta_mean) > 0
    if case in ("separable", "at-the-bounds", "far-apart", "constant-different"):
        assert float(accuracy) == 1


def test_a_hessian_whose_factor_fails_leaves_that_seeds_classifier_where_it_was(ddpgpp, monkeypatch):
    """Where rounding made a seed's Hessian not positive definite (torch.linalg.cholesky_ex's info > 0, faked here for
    seed 1 at every step), that seed's weights stay where they were (w = 0: chance accuracy, beta~ = 1), not a
    partial factor's garbage; seed 0 fits as it does alone."""
    g = torch.Generator().manual_seed(0)
    buffer, policy = torch.randn(2, N, DIM, generator=g), torch.randn(2, N, DIM, generator=g) + 1.0
    alone = ddpgpp.propensity_weights(buffer[:1], policy[:1])
    real = torch.linalg.cholesky_ex

    def failing_for_seed_1(hess):
        factor, info = real(hess)
        return factor, info + torch.tensor([0, 1])
    monkeypatch.setattr(torch.linalg, "cholesky_ex", failing_for_seed_1)
    beta, accuracy, _ = ddpgpp.propensity_weights(buffer, policy)
    assert torch.equal(beta[1], torch.ones(N)) and float(accuracy[1]) == 0.5
    assert torch.allclose(beta[0], alone[0][0], atol=1e-5) and float(accuracy[0]) == float(alone[1][0]) > 0.6


class OpRecorder(TorchFunctionMode):
    """The names of the torch functions and Tensor methods called inside the block."""

    def __init__(self):
        super().__init__()
        self.names = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        self.names.append(getattr(func, "__name__", str(func)))
        return func(*args, **(kwargs or {}))


def recorded_ops(ddpgpp, buffer, policy, steps):
    with OpRecorder() as recorder:
        ddpgpp.propensity_weights(buffer[None], policy[None], steps=steps)
    return recorder.names


@pytest.mark.parametrize("steps", [1, 4, 8])
def test_fit_is_a_fixed_number_of_newton_steps_without_host_syncs(ddpgpp, shifted, steps):
    """Counted, not timed: `steps` linear solves, none of the calls reads values back to the host, and
    the same sequence of operations whatever the data or the batch size (no data-dependent iteration)."""
    buffer, policy, _ = shifted
    runs = [recorded_ops(ddpgpp, b, p, steps) for b, p in
            [(buffer, policy), (buffer, buffer.clone()), (buffer - 3, policy + 3), (buffer[:32], policy[:32])]]
    assert all(ops == runs[0] for ops in runs)
    assert sum("solve" in name for name in runs[0]) == steps
    assert not HOST_SYNCS & set(runs[0])


def test_fit_runs_on_the_meta_device(ddpgpp):
    """Meta tensors hold no values: a host sync or a data-dependent branch would raise here."""
    beta, accuracy, beta_mean = ddpgpp.propensity_weights(torch.empty(3, N, DIM, device="meta"),
                                                          torch.empty(3, N, DIM, device="meta"))
    assert beta.shape == (3, N) and accuracy.shape == (3,) and beta_mean.shape == (3,)


# The stub fit's statistics and those of its weights beta~ = (1, 0, 0, 0), (1, 1, 0.5, 0.5), as update names them
FIT_STATISTICS = {"propensity_accuracy": [0.6, 0.7], "beta_mean": [1.5, 2.5], "beta_tilde_mean": [0.25, 0.75],
                  "ess": [0.25, 0.9]}


def test_update_fits_on_actions_over_the_action_scale_and_logs_the_fits_statistics(ddpgpp, monkeypatch):
    """Step 4 in update: the classifier is given the buffer's actions u / scale and the actor's mu(x) / scale at the
    same states (scale = (high - low) / 2, the README's features), --propensity-l2 and --propensity-steps; the
    actor's loss is -mean(beta~ min(Q1, Q2)) with the beta~ it returns; its statistics, by name, hold that loss
    (actor_loss), the fit's accuracy and mean raw beta, the mean of beta~ and its effective sample size
    (sum beta~)^2 / (n sum beta~^2): by hand 1 / 4 for weights (1, 0, 0, 0), 9 / 10 for (1, 1, 0.5, 0.5)."""
    args = ddpgpp.parse_args(["--propensity", "--hidden-size", "16", "--propensity-l2", "0.02",
                              "--propensity-steps", "3"])
    agent = ddpgpp.make_agent(args, 3, 2, np.array([-2.0, 0.0]), np.array([2.0, 1.0]), generators(2))
    scale, batch = torch.tensor([2.0, 0.5]), make_batch(ddpgpp, 4, 3, 2)
    beta = torch.tensor([[1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.5, 0.5]])
    calls, real = [], ddpgpp.propensity_weights

    def stub(*a, **k):
        calls.append(inspect.signature(real).bind(*a, **k).arguments)
        return beta, *(torch.tensor(FIT_STATISTICS[name]) for name in ("propensity_accuracy", "beta_mean"))

    monkeypatch.setattr(ddpgpp, "propensity_weights", stub)
    mu = agent.actor(batch.obs).detach()
    stats = ddpgpp.update(agent, batch, True, args, generators(2))
    [call] = calls
    assert torch.allclose(call["buffer_actions"], batch.actions / scale)
    assert torch.allclose(call["policy_actions"], mu / scale)
    assert (call["l2"], call["steps"]) == (0.02, 3)
    loss = -(beta * agent.critic(batch.obs, mu).min(1).values).mean(-1)  # the critics after their step, as update's
    assert set(stats) == {"critic_loss", "q_mean", "actor_loss", *FIT_STATISTICS}
    assert torch.allclose(stats["actor_loss"], loss.detach(), rtol=1e-5)
    for name, want in FIT_STATISTICS.items():
        assert torch.allclose(stats[name], torch.tensor(want)), name
