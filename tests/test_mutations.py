"""Mutation check: break one line of an algorithm file on purpose, in a copy of the three files,
and assert that the fast tests written for that line fail against the copy (KIT_DIR)."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCE = Path(os.environ.get("KIT_DIR", ROOT))
FILES = ("ddpg.py", "td3.py", "ddpgpp.py")
ALG, PROP = "tests/test_algorithms.py::", "tests/test_propensity.py::"
CLI, SEEDS, RES = "tests/test_cli.py::", "tests/test_seeds.py::", "tests/test_resilience.py::"
LOOP = ALG + "test_loop_stores_real_final_observations_and_termination_only"
TERMINAL = ALG + "test_terminal_transitions_do_not_bootstrap_and_the_others_do"
DELAY = ALG + "test_actor_and_targets_change_only_on_every_policy_frequency_th_update"
TAU = ALG + "test_targets_move_exactly_tau_towards_the_online_networks"
TD3_NOISE = ALG + "test_td3_target_noise_stays_within_the_clip_and_the_action_bounds"
DDPGPP_ACTOR = ALG + "test_ddpgpp_actor_gradient_comes_from_min_q_or_q1_weighted_by_beta"

MIN_TARGET = "critic_target(batch.next_obs, next_action).min(1).values"
DONE_TARGET = "gamma * (1 - batch.dones) * q_next"
STORE = "buffer.add(obs, action, reward, terminated, next_obs)"
MUTATIONS = {  # name: (file, original text, broken text, the tests that must catch it)
    "td3-target-without-min": ("td3.py", MIN_TARGET, "critic_target(batch.next_obs, next_action)[:, 0]",
                               [ALG + "test_td3_target_is_the_min_of_twin_critics_at_the_smoothed_action"]),
    "ddpgpp-target-without-min": ("ddpgpp.py", MIN_TARGET, "critic_target(batch.next_obs, next_action)[:, 0]",
                                  [ALG + "test_ddpgpp_target_is_the_min_of_twin_critics_at_the_noiseless_target_action"]),
    "ddpgpp-target-noise": ("ddpgpp.py", 'policy_noise: float = flag(0.0,', 'policy_noise: float = flag(0.2,',
                            [ALG + "test_ddpgpp_target_is_the_min_of_twin_critics_at_the_noiseless_target_action",
                             ALG + "test_main_target_is_noisy_only_in_td3[ddpgpp]"]),
    "td3-target-noise-off-in-loop": ("td3.py", "args.gamma, args.policy_noise, args.noise_clip, rngs)", "args.gamma)",
                                     [ALG + "test_main_target_is_noisy_only_in_td3[td3]"]),
    "td3-noise-unclipped": ("td3.py", "(randn(rngs, *next_action.shape[1:]) * policy_noise).clamp(-noise_clip, noise_clip)",
                            "randn(rngs, *next_action.shape[1:]) * policy_noise", [TD3_NOISE]),
    "td3-noise-not-in-action-units": ("td3.py", "next_action + noise * actor_target.scale", "next_action + noise",
                                      [TD3_NOISE]),
    "td3-no-delay": ("td3.py", "policy_frequency: int = flag(2,", "policy_frequency: int = flag(1,", [DELAY + "[td3]"]),
    "td3-delay-ignored-in-loop": ("td3.py", "updates % args.policy_frequency == 0, args, rngs)", "True, args, rngs)",
                                  [DELAY + "[td3]", DELAY + "[td3-frequency-3]"]),
    "ddpgpp-delayed": ("ddpgpp.py", "policy_frequency: int = flag(1,", "policy_frequency: int = flag(2,",
                       [DELAY + "[ddpgpp]"]),
    "ddpg-target-from-online-critic": ("ddpg.py", "td_target(batch, actor_target, critic_target, args.gamma)",
                                       "td_target(batch, actor_target, critic, args.gamma)",
                                       [ALG + "test_main_target_uses_the_target_networks[ddpg]"]),
    "td3-target-from-online-actor": ("td3.py", "y = td_target(batch, actor_target, critic_target,",
                                     "y = td_target(batch, actor, critic_target,",
                                     [ALG + "test_main_target_uses_the_target_networks[td3]"]),
    "ddpg-target-without-done": ("ddpg.py", DONE_TARGET, "gamma * q_next", [TERMINAL + "[ddpg]"]),
    "td3-target-without-done": ("td3.py", DONE_TARGET, "gamma * q_next", [TERMINAL + "[td3]"]),
    "ddpgpp-target-without-done": ("ddpgpp.py", DONE_TARGET, "gamma * q_next", [TERMINAL + "[ddpgpp]"]),
    "td3-actor-from-min-q": ("td3.py", "return -critic(obs, action, first=1)[:, 0].mean(-1)",
                             "return -critic(obs, action).min(1).values.mean(-1)",
                             [ALG + "test_td3_actor_gradient_comes_from_q1"]),
    "ddpgpp-actor-from-q1": ("ddpgpp.py", "q = critic(obs, action).min(1).values if min_q",
                             "q = critic(obs, action, first=1)[:, 0] if min_q", [DDPGPP_ACTOR]),
    "ddpgpp-actor-ignores-beta": ("ddpgpp.py", "return -(q if beta_tilde is None else beta_tilde * q).mean(-1)",
                                  "return -q.mean(-1)", [DDPGPP_ACTOR]),
    "ddpgpp-loop-drops-beta": ("ddpgpp.py", "actor_loss(batch.obs, action, critic, beta_tilde, args.actor_min_q)",
                               "actor_loss(batch.obs, action, critic, None, args.actor_min_q)",
                               [ALG + "test_main_actor_objective_follows_the_flags[ddpgpp-propensity]"]),
    "ddpgpp-beta-with-gradient": ("ddpgpp.py",
                                  "torch.cat([buffer_actions, policy_actions], -2).detach()",
                                  "torch.cat([buffer_actions, policy_actions], -2)", [PROP + "test_weights_are_min_max_normalised_into_0_1_and_carry_no_gradient"]),
    "ddpgpp-beta-inverted": ("ddpgpp.py", "ratio = torch.exp(logit.min(-1, keepdim=True).values - logit)",
                             "ratio = torch.exp(logit - logit.max(-1, keepdim=True).values)",
                             [PROP + "test_weights_rank_the_buffer_actions_like_the_true_density_ratio"]),
    "ddpgpp-propensity-min-over-all-seeds": ("ddpgpp.py", "ratio = torch.exp(logit.min(-1, keepdim=True).values - logit)",
                                             "ratio = torch.exp(logit.min() - logit)",
                                             [SEEDS + "test_propensity_fit_of_a_stack_is_each_seeds_own_fit",
                                              SEEDS + "test_changing_one_seeds_minibatch_changes_no_other_seed[ddpgpp-propensity]"]),
    "td3-one-minibatch-stream-for-all-seeds": ("td3.py", "torch.randint(self.size, (batch_size,), generator=g,",
                                               "torch.randint(self.size, (batch_size,), generator=rngs[0],",
                                               [SEEDS + "test_a_seed_in_a_group_starts_and_draws_as_it_does_alone[td3]"]),
    "td3-one-noise-stream-for-all-seeds": ("td3.py", "torch.randn(shape, generator=g, device=g.device) for g in rngs",
                                           "torch.randn(shape, generator=rngs[0], device=g.device) for g in rngs",
                                           [SEEDS + "test_a_seed_in_a_group_starts_and_draws_as_it_does_alone[td3]"]),
    "td3-q-mean-over-all-seeds": ("td3.py", "q.detach().mean((1, 2))", "q.detach().mean().expand(len(q))",
                                  [SEEDS + "test_a_stacked_update_equals_single_seed_updates[td3]"]),
    "ddpgpp-rewrites-the-whole-buffer": ("ddpgpp.py", "first, last = max(saved_rows, buffer.added - buffer.capacity), buffer.added",
                                         "first, last = max(0, buffer.added - buffer.capacity), buffer.added",
                                         [RES + "test_stop_and_resume_equals_an_uninterrupted_run[ddpgpp]"]),
    "ddpg-no-refill": ("ddpg.py", "update_after = start_step + args.learning_starts if refill else args.learning_starts",
                       "update_after = args.learning_starts",
                       [RES + "test_resume_without_a_buffer_refills_it_before_the_next_update"]),
    "ddpgpp-propensity-early-stop": ("ddpgpp.py", "for _ in range(steps):",
                                     "for _ in range(steps if float(policy_actions.std()) > 0 else 1):",
                                     [PROP + "test_fit_is_a_fixed_number_of_newton_steps_without_host_syncs"]),
    "ddpg-soft-update-under-autograd": ("ddpg.py", "@torch.no_grad()  # else each in-place step is recorded by autograd", "#",
                                        [ALG + "test_soft_update_is_an_exact_polyak_step_outside_autograd[ddpg]",
                                         ALG + "test_target_networks_stay_out_of_autograd_during_training[ddpg]"]),
    "soft-update-reversed": ("ddpgpp.py", "list(online.parameters()), tau)", "list(online.parameters()), 1 - tau)",
                             [TAU + "[ddpgpp]"]),
    "ddpg-stores-truncation-as-done": ("ddpg.py", STORE, "buffer.add(obs, action, reward, terminated or truncated, next_obs)",
                                       [LOOP + "[ddpg]"]),
    "td3-stores-reset-observation": ("td3.py", STORE,
                                     "buffer.add(obs, action, reward, terminated, env.reset()[0] if terminated or truncated else next_obs)",
                                     [LOOP + "[td3]"]),
    "ddpgpp-buffer-never-wraps": ("ddpgpp.py", "self.data[:, self.added % self.capacity] = ",
                                  "self.data[:, min(self.added, self.capacity - 1)] = ",
                                  [ALG + "test_buffer_wraps_around_at_capacity[ddpgpp]"]),
    "td3-accepts-tau-0": ("td3.py", '"Polyak step of the targets towards the online networks", "(0, 1]")',
                          '"Polyak step of the targets towards the online networks", "[0, 1]")',
                          [CLI + "test_bad_input_gives_a_one_line_error_before_anything_is_made[td3-tau=0.0]"]),
}


def kit_copy(folder, mutation=None):
    """The three files copied into folder, with one replacement applied (its original text found once)."""
    folder.mkdir()
    for name in FILES:
        shutil.copy(SOURCE / name, folder / name)
    if mutation is not None:
        file, original, broken, _ = mutation
        text = (folder / file).read_text()
        assert text.count(original) == 1, f"{file} no longer holds {original!r} once: update the mutation"
        (folder / file).write_text(text.replace(original, broken))
    return folder


def run_tests(kit_dir, nodes):
    """pytest on `nodes` with KIT_DIR=kit_dir, in a subprocess: (exit status, output)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTEST_ADDOPTS"}
    env["KIT_DIR"] = str(kit_dir)
    proc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *nodes],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    return proc.returncode, proc.stdout + proc.stderr


@pytest.mark.slow
def test_the_catching_tests_pass_on_an_unbroken_copy(tmp_path):
    """The baseline: every test named below passes against a plain copy, so a failure is the mutation's."""
    nodes = sorted({node for *_, tests in MUTATIONS.values() for node in tests})
    status, output = run_tests(kit_copy(tmp_path / "kit"), nodes)
    assert status == 0, output[-3000:]


@pytest.mark.slow
@pytest.mark.parametrize("name", list(MUTATIONS))
def test_the_matching_tests_fail_on_a_broken_copy(name, tmp_path):
    """With the mutation applied, its catching tests run and fail (pytest exit 1, not an error)."""
    status, output = run_tests(kit_copy(tmp_path / "kit", MUTATIONS[name]), MUTATIONS[name][3])
    assert status == 1, f"mutation {name} not caught (pytest exit {status}):\n{output[-3000:]}"
