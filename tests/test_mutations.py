"""Mutation check: break one line of an algorithm file on purpose, in a copy of the three files, and assert
that every fast test written for that line fails against the copy (KIT_DIR) on an assertion: not on an
error, a crash, a time limit or a skip, which a broken setup gives as readily as a caught bug. Each listed
test runs (no -x); its outcome is read from pytest's junit report."""
import os
import shutil
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from algo_helpers import run_child

ROOT = Path(__file__).resolve().parents[1]
SOURCE = Path(os.environ.get("KIT_DIR", ROOT))
FILES = ("ddpg.py", "td3.py", "ddpgpp.py")
ALG, PROP = "tests/test_algorithms.py::", "tests/test_propensity.py::"
CLI, SEEDS, RES = "tests/test_cli.py::", "tests/test_seeds.py::", "tests/test_resilience.py::"
RESOURCES = "tests/test_resources.py::"
LOOP = ALG + "test_loop_stores_real_final_observations_and_termination_only"
TERMINAL = ALG + "test_terminal_transitions_do_not_bootstrap_and_the_others_do"
DELAY = ALG + "test_actor_and_targets_change_only_on_every_policy_frequency_th_update"
TAU = ALG + "test_targets_move_exactly_tau_towards_the_online_networks"
TD3_NOISE = ALG + "test_td3_target_noise_stays_within_the_clip_and_the_action_bounds"
DDPGPP_ACTOR = ALG + "test_ddpgpp_actor_gradient_comes_from_min_q_or_q1_weighted_by_beta"
DDPGPP_TARGET = ALG + "test_ddpgpp_target_is_the_min_of_twin_critics_at_the_noiseless_target_action"
SEED_ALONE = SEEDS + "test_a_seed_in_a_group_starts_and_draws_as_it_does_alone"
REGRESS = ALG + "test_every_critic_regresses_y_by_its_mean_squared_error"
INIT = ALG + "test_the_targets_start_as_copies_and_adam_steps_at_the_learning_rate"
EXPLORE = ALG + "test_exploration_noise_is_gaussian_in_units_of_half_the_action_range_and_clipped"
BURN_IN = ALG + "test_the_loop_explores_uniformly_for_learning_starts_steps_then_with_the_files_noise"
EVAL = ALG + "test_evaluation_is_noiseless_and_seeds_episode_i_with_seed_plus_100_plus_i"
SUCCESS = ALG + "test_evaluation_success_rate_is_the_share_of_episodes_whose_last_step_succeeds"
OBJECTIVE = ALG + "test_main_actor_objective_follows_the_flags"
DEFAULTS = CLI + "test_defaults_are_the_papers"
FIT = PROP + "test_fit_minimises_the_mean_log_loss_plus_l2_on_w_with_a_free_intercept"
IN_UPDATE = PROP + "test_update_fits_on_actions_over_the_action_scale_and_logs_the_fits_statistics"
INIT_BOUND = ALG + "test_every_layer_starts_as_nn_linears_uniform_within_one_over_sqrt_fan_in"
TRAIN_COLUMNS = CLI + "test_train_columns_are_the_mean_return_and_length_and_count_of_the_episodes_ended_in_the_row"
TORCH_SET = CLI + "test_main_sets_torchs_threads_determinism_and_flushes_denormals_as_flagged"
DEFAULT_THREADS = CLI + "test_the_default_threads_are_one_a_seed_and_at_most_the_cores_the_process_may_use"
MIRRORS = CLI + "test_tensorboard_and_track_mirror_every_finite_scalar_of_each_row_into_each_seeds_run"
SHORT_RUN = CLI + "test_short_run_writes_config_metrics_and_model"
STAT_COLUMNS = CLI + "test_each_statistic_update_returns_is_the_mean_of_its_values_in_its_own_column"
NO_COLUMN = CLI + "test_a_statistic_without_a_column_stops_the_run_in_one_line_naming_it"
RESUMED = RES + "test_stop_and_resume_equals_an_uninterrupted_run"
GROUP_RESUMED = SEEDS + "test_a_group_stops_and_resumes_exactly"
GROUP_SIZE = SEEDS + "test_a_group_resumes_under_another_group_size"
HELD_ELSEWHERE = SEEDS + "test_a_group_one_of_whose_folders_another_run_holds_is_refused_leaving_every_folder_as_it_was"
SYNCED = SEEDS + "test_each_file_is_synced_aside_then_renamed_over_its_name_a_groups_checkpoints_all_synced_first"
GROUP_MEMORY = SEEDS + "test_a_groups_replay_buffers_over_nine_tenths_of_the_available_memory_are_refused"
NON_FINITE = SEEDS + "test_a_seed_whose_loss_goes_non_finite_stops_the_run_in_one_line_naming_that_seed"

MIN_TARGET = "q_next = torch.min(q1, q2)"
DONE_TARGET = "gamma * (1 - batch.dones) * q_next"
STORE = "buffer.add(obs, action, reward, terminated, next_obs)"
CRITIC_LOSS = "critic_loss = ((q - y[:, None]) ** 2).mean(2).sum(1)"
ACTOR_STEP = "loss = actor_loss(batch.obs, action, critic)"
EXPLORATION = "action = action.clamp(actor.low, actor.high)"
RATIO = "ratio = torch.exp(logit.min(-1, keepdim=True).values - logit)"
MUTATIONS = {  # name: (file, original text, broken text, the tests that must catch it, each one test case)
    # Step 2: the target
    "td3-target-without-min": (
        "td3.py", MIN_TARGET, "q_next = q1",
        [ALG + "test_td3_target_is_the_min_of_twin_critics_at_the_smoothed_action"]),
    "ddpgpp-target-without-min": (
        "ddpgpp.py", MIN_TARGET, "q_next = q1",
        [DDPGPP_TARGET]),
    "ddpgpp-target-noise": (
        "ddpgpp.py", "policy_noise: float = flag(0.0,", "policy_noise: float = flag(0.2,",
        [DDPGPP_TARGET, ALG + "test_main_target_is_noisy_only_in_td3[ddpgpp]", DEFAULTS + "[ddpgpp]"]),
    "td3-target-noise-off-in-loop": (
        "td3.py", "args.gamma, args.policy_noise, args.noise_clip, rngs)", "args.gamma)",
        [ALG + "test_main_target_is_noisy_only_in_td3[td3]"]),
    "td3-noise-unclipped": (
        "td3.py", "(randn(rngs, *next_action.shape[1:]) * policy_noise).clamp(-noise_clip, noise_clip)",
        "randn(rngs, *next_action.shape[1:]) * policy_noise",
        [TD3_NOISE + "[5.0]"]),
    "td3-noise-not-in-action-units": (
        "td3.py", "next_action + noise * actor_target.scale", "next_action + noise",
        [TD3_NOISE + "[0.2]", TD3_NOISE + "[5.0]"]),
    "ddpg-target-from-online-critic": (
        "ddpg.py", "td_target(batch, actor_target, critic_target, args.gamma)",
        "td_target(batch, actor_target, critic, args.gamma)",
        [ALG + "test_main_target_uses_the_target_networks[ddpg]"]),
    "td3-target-from-online-actor": (
        "td3.py", "y = td_target(batch, actor_target, critic_target,", "y = td_target(batch, actor, critic_target,",
        [ALG + "test_main_target_uses_the_target_networks[td3]"]),
    "ddpg-target-without-done": ("ddpg.py", DONE_TARGET, "gamma * q_next", [TERMINAL + "[ddpg]"]),
    "td3-target-without-done": ("td3.py", DONE_TARGET, "gamma * q_next", [TERMINAL + "[td3]"]),
    "ddpgpp-target-without-done": ("ddpgpp.py", DONE_TARGET, "gamma * q_next", [TERMINAL + "[ddpgpp]"]),
    # Step 3: the critics' regression
    "ddpg-critic-loss-absolute": (
        "ddpg.py", CRITIC_LOSS, "critic_loss = (q - y[:, None]).abs().mean(2).sum(1)",
        [REGRESS + "[ddpg]"]),
    "td3-critic-loss-on-q1-alone": (
        "td3.py", CRITIC_LOSS, "critic_loss = ((q[:, :1] - y[:, None]) ** 2).mean(2).sum(1)",
        [REGRESS + "[td3]"]),
    "ddpgpp-critics-regress-their-min": (
        "ddpgpp.py", CRITIC_LOSS, "critic_loss = ((q.min(1, keepdim=True).values - y[:, None]) ** 2).mean(2).sum(1)",
        [REGRESS + "[ddpgpp]"]),
    "ddpg-critic-at-the-actors-action": (
        "ddpg.py", "q = critic(batch.obs, batch.actions)", "q = critic(batch.obs, actor(batch.obs).detach())",
        [REGRESS + "[ddpg]"]),
    # Delays (TD3's policy frequency)
    "td3-no-delay": (
        "td3.py", "policy_frequency: int = flag(2,", "policy_frequency: int = flag(1,",
        [DELAY + "[td3]", DEFAULTS + "[td3]"]),
    "td3-delay-ignored-in-loop": (
        "td3.py", "updates % args.policy_frequency == 0, args, rngs)", "True, args, rngs)",
        [DELAY + "[td3]", DELAY + "[td3-frequency-3]"]),
    "ddpgpp-delayed": (
        "ddpgpp.py", "policy_frequency: int = flag(1,", "policy_frequency: int = flag(2,",
        [DELAY + "[ddpgpp]", DEFAULTS + "[ddpgpp]"]),
    # Step 5: the actor's objective
    "td3-actor-from-min-q": (
        "td3.py", "q1 = critic(obs, action, first=1)[:, 0]", "q1 = critic(obs, action).min(1).values",
        [ALG + "test_td3_actor_gradient_comes_from_q1"]),
    "ddpgpp-actor-from-q1": (
        "ddpgpp.py", "q = critic(obs, action).min(1).values if min_q",
        "q = critic(obs, action, first=1)[:, 0] if min_q",
        [DDPGPP_ACTOR + "[unweighted-min_q]", DDPGPP_ACTOR + "[beta-min_q]"]),
    "ddpgpp-actor-ignores-beta": (
        "ddpgpp.py", "return -(q if beta_tilde is None else beta_tilde * q).mean(-1)", "return -q.mean(-1)",
        [DDPGPP_ACTOR + "[beta-min_q]", DDPGPP_ACTOR + "[beta-q1]"]),
    "ddpgpp-loop-drops-beta": (
        "ddpgpp.py", "actor_loss(batch.obs, action, critic, beta_tilde, args.actor_min_q)",
        "actor_loss(batch.obs, action, critic, None, args.actor_min_q)",
        [OBJECTIVE + "[ddpgpp-propensity]", IN_UPDATE]),
    "td3-actor-against-the-target-critic": (
        "td3.py", ACTOR_STEP, "loss = actor_loss(batch.obs, action, critic_target)",
        [OBJECTIVE + "[td3]"]),
    "ddpg-actor-on-the-next-states": (
        "ddpg.py", ACTOR_STEP, "loss = actor_loss(batch.next_obs, action, critic)",
        [OBJECTIVE + "[ddpg]"]),
    # Step 4: the propensity
    "ddpgpp-beta-with-gradient": (
        "ddpgpp.py", "torch.cat([buffer_actions, policy_actions], -2).detach()",
        "torch.cat([buffer_actions, policy_actions], -2)",
        [PROP + "test_weights_are_min_max_normalised_into_0_1_and_carry_no_gradient"]),
    "ddpgpp-beta-inverted": (
        "ddpgpp.py", RATIO, "ratio = torch.exp(logit - logit.max(-1, keepdim=True).values)",
        [PROP + "test_weights_rank_the_buffer_actions_like_the_true_density_ratio"]),
    "ddpgpp-propensity-min-over-all-seeds": (
        "ddpgpp.py", RATIO, "ratio = torch.exp(logit.min() - logit)",
        [SEEDS + "test_propensity_fit_of_a_stack_is_each_seeds_own_fit",
         SEEDS + "test_changing_one_seeds_minibatch_changes_no_other_seed[ddpgpp-propensity]"]),
    "ddpgpp-propensity-early-stop": (
        "ddpgpp.py", "for _ in range(steps):", "for _ in range(steps if float(policy_actions.std()) > 0 else 1):",
        [PROP + "test_fit_is_a_fixed_number_of_newton_steps_without_host_syncs[4]"]),
    "ddpgpp-propensity-intercept-penalised": (
        "ddpgpp.py", "u.new_full((1, 1), 1e-6)", "u.new_full((1, 1), 2 * l2)", [FIT]),
    "ddpgpp-propensity-half-the-l2": (
        "ddpgpp.py", "u.new_full((dim, 1), 2 * l2)", "u.new_full((dim, 1), l2)",
        [FIT]),
    "ddpgpp-mean-beta-of-the-normalised-ratio": (
        "ddpgpp.py", "beta_mean = torch.exp((-logit).clamp(max=80)).mean(-1)", "beta_mean = ratio.mean(-1)",
        [FIT, PROP + "test_mean_beta_estimates_the_unit_mean_of_the_density_ratio"]),
    "ddpgpp-propensity-on-raw-actions": (
        "ddpgpp.py", "batch.actions / scale, action / scale,",
        "batch.actions, action,",
        [IN_UPDATE]),
    "ddpgpp-propensity-l2-flag-ignored": (
        "ddpgpp.py", "args.propensity_l2, args.propensity_steps)", "0.005, args.propensity_steps)",
        [IN_UPDATE]),
    "ddpgpp-ess-without-n": (
        "ddpgpp.py", "beta_tilde.sum(-1) ** 2 / (beta_tilde.shape[-1] * (beta_tilde ** 2).sum(-1))",
        "beta_tilde.sum(-1) ** 2 / (beta_tilde ** 2).sum(-1)",
        [IN_UPDATE]),
    # Many seeds in one process
    "td3-one-minibatch-stream-for-all-seeds": (
        "td3.py", "torch.randint(self.size, (batch_size,), generator=g,",
        "torch.randint(self.size, (batch_size,), generator=rngs[0],",
        [SEED_ALONE + "[td3]"]),
    "td3-one-noise-stream-for-all-seeds": (
        "td3.py", "torch.randn(shape, generator=g, device=g.device) for g in rngs",
        "torch.randn(shape, generator=rngs[0], device=g.device) for g in rngs",
        [SEED_ALONE + "[td3]"]),
    "td3-q-mean-over-all-seeds": (
        "td3.py", "q.detach().mean((1, 2))", "q.detach().mean().expand(len(q))",
        [SEEDS + "test_a_stacked_update_equals_single_seed_updates[td3]", REGRESS + "[td3]"]),
    # Resume (networks, Adam, random streams and the buffer's rows and count from model.pt), the run folders' lock,
    # writes (aside, synced, renamed; one that fails), sizing, signals, a seed gone non-finite
    "ddpgpp-resume-without-the-random-stream": (
        "ddpgpp.py", 'rngs[k].set_state(ckpt["rng"]["torch"])', "rngs[k].get_state()",
        [RESUMED + "[ddpgpp]", GROUP_RESUMED]),
    "ddpgpp-resume-with-a-fresh-adam": (
        "ddpgpp.py", 'opt.load_state_dict({**opt.state_dict(), "state": stacked([c[name] for c in loaded])})',
        "opt.state_dict()",
        [RESUMED + "[ddpgpp]", RES + "test_resume_restores_exactly_what_was_saved", GROUP_RESUMED]),
    "ddpgpp-buffer-rows-restored-into-the-first-seed": (
        "ddpgpp.py", 'buffer.data[k, :len(ckpt["buffer"]["rows"])]', 'buffer.data[0, :len(ckpt["buffer"]["rows"])]',
        [GROUP_RESUMED]),
    "td3-resume-without-the-random-streams": (
        "td3.py", 'rngs[k].set_state(ckpt["rng"]["torch"])', "rngs[k].get_state()",
        [GROUP_SIZE]),
    "td3-resume-without-the-buffer-rows": (
        "td3.py", 'buffer.data[k, :len(ckpt["buffer"]["rows"])] = ckpt["buffer"]["rows"].to(buffer.data.device)',
        "pass",
        [GROUP_SIZE]),
    "td3-resume-without-the-buffer-count": (
        "td3.py", 'buffer.added = loaded[0]["buffer"]["added"]', "buffer.added = 0",
        [GROUP_SIZE]),
    "td3-group-resume-at-the-default-seed": (
        "td3.py", 'str(given.get("seed", "{seed}"))', 'str(given.get("seed", 1))',
        [RES + "test_the_printed_resume_alone_continues_the_run_as_unbroken[sigterm-group-named]"]),
    "td3-no-lock": (
        "td3.py", "fcntl.flock(HELD[-1], fcntl.LOCK_EX | fcntl.LOCK_NB)", "HELD[-1].seek(0)",
        [RES + "test_a_run_folder_has_one_writer_at_a_time", HELD_ELSEWHERE + "[new]", HELD_ELSEWHERE + "[resume]"]),
    "td3-write-unsynced": (
        "td3.py", "f.flush(), os.fsync(f.fileno())", "f.flush()",
        [SYNCED]),
    "td3-write-in-place": (
        "td3.py", 'tmp = Path(f"{path}.tmp")', "tmp = Path(path)",
        [SYNCED]),
    "ddpgpp-failed-write-leaves-its-file": (
        "ddpgpp.py", "other.unlink(missing_ok=True)", "other.exists()",
        [RESOURCES + "test_a_failed_checkpoint_stops_the_run_at_once_leaving_no_file_that_no_checkpoint_names[800]"]),
    "td3-memory-unchecked": (
        "td3.py", "if free and need > 0.9 * free:", "if free and need > 10 * free:",
        [GROUP_MEMORY]),
    "ddpgpp-sigterm-not-caught": (
        "ddpgpp.py", "for s in (signal.SIGINT, signal.SIGTERM)]", "for s in (signal.SIGINT,)]",
        [RES + "test_a_signal_leaves_a_checkpoint_and_a_valid_csv[15]"]),
    "ddpg-non-finite-names-the-first-seed": (
        "ddpg.py", 'fail(f"seed {run.seeds[k]}: non-finite', 'fail(f"seed {run.seeds[0]}: non-finite',
        [NON_FINITE]),
    # Step 6, and the networks and their initialisation
    "ddpg-soft-update-under-autograd": (
        "ddpg.py", "@torch.no_grad()  # else each in-place step is recorded by autograd", "#",
        [ALG + "test_soft_update_is_an_exact_polyak_step_outside_autograd[ddpg]",
         ALG + "test_target_networks_stay_out_of_autograd_during_training[ddpg]"]),
    "soft-update-reversed": (
        "ddpgpp.py", "list(online.parameters()), tau)", "list(online.parameters()), 1 - tau)",
        [TAU + "[ddpgpp]"]),
    "ddpg-actor-ignores-low": (
        "ddpg.py", "return self.low + (torch.tanh(mlp(self.weights, self.biases, obs)) + 1) * self.scale",
        "return (torch.tanh(mlp(self.weights, self.biases, obs)) + 1) * self.scale",
        [ALG + "test_actor_maps_into_the_action_bounds[ddpg]"]),
    "td3-target-actor-not-a-copy": (
        "td3.py", "(copy.deepcopy(m).requires_grad_(False) for m in (actor, critic))",
        "(copy.deepcopy(m).requires_grad_(False) for m in "
        "(Actor(obs_dim, act_dim, args.hidden_size, low, high, rngs), critic))",
        [INIT + "[td3]"]),
    "ddpg-critic-adam-at-a-fixed-rate": (
        "ddpg.py", "torch.optim.Adam(critic.parameters(), lr=args.learning_rate, **fused))",
        "torch.optim.Adam(critic.parameters(), lr=1e-3, **fused))",
        [INIT + "[ddpg]"]),
    "td3-init-bound-one-over-fan-in": (
        "td3.py", "bound = 1 / math.sqrt(fan_in)", "bound = 1 / fan_in",
        [INIT_BOUND + "[td3]"]),
    "ddpgpp-learning-rate-of-td3": (
        "ddpgpp.py", "learning_rate: float = flag(3e-4,", "learning_rate: float = flag(1e-3,",
        [DEFAULTS + "[ddpgpp]", ALG + "test_adam_steps_at_the_papers_learning_rate_by_default[ddpgpp]"]),
    # The replay buffer and what the loop stores
    "ddpg-stores-truncation-as-done": (
        "ddpg.py", STORE, "buffer.add(obs, action, reward, terminated | done, next_obs)",
        [LOOP + "[ddpg]"]),
    "td3-stores-reset-observation": (
        "td3.py", STORE, "buffer.add(obs, action, reward, terminated, "
                         "np.stack([envs[k].reset()[0] if done[k] else next_obs[k] for k in range(len(envs))]))",
        [LOOP + "[td3]"]),
    "ddpgpp-buffer-never-wraps": (
        "ddpgpp.py", "self.data[:, self.added % self.capacity] = ",
        "self.data[:, min(self.added, self.capacity - 1)] = ",
        [ALG + "test_buffer_wraps_around_at_capacity[ddpgpp]"]),
    # Exploration
    "td3-exploration-noise-not-in-action-units": (
        "td3.py", "randn(rngs, action.shape[-1]) * noise * actor.scale", "randn(rngs, action.shape[-1]) * noise",
        [EXPLORE + "[td3]"]),
    "ddpg-exploration-unclipped": (
        "ddpg.py", EXPLORATION, "action = action",
        [EXPLORE + "[ddpg]"]),
    "td3-exploration-noise-of-ddpgpp": (
        "td3.py", "exploration_noise: float = flag(0.1,", "exploration_noise: float = flag(0.2,",
        [DEFAULTS + "[td3]", BURN_IN + "[td3]"]),
    "ddpg-loop-explores-at-a-fixed-noise": (
        "ddpg.py", "action = act(agent.actor, obs, args.exploration_noise, rngs)",
        "action = act(agent.actor, obs, 0.2, rngs)",
        [BURN_IN + "[ddpg]"]),
    "ddpgpp-burn-in-from-the-policy": (
        "ddpgpp.py", "action = np.stack([env.action_space.sample() for env in envs])",
        "action = act(agent.actor, obs, args.exploration_noise, rngs)",
        [BURN_IN + "[ddpgpp]"]),
    "td3-burn-in-one-step-short": (
        "td3.py", "if step <= args.learning_starts:", "if step < args.learning_starts:",
        [BURN_IN + "[td3]"]),
    # Evaluation
    "ddpg-eval-episodes-unseeded": (
        "ddpg.py", "obs[k] = envs[k].reset(seed=seeds[k] + 100 + len(returns[k]))[0]", "obs[k] = envs[k].reset()[0]",
        [EVAL + "[ddpg]"]),
    "td3-eval-seeded-with-the-seed": (
        "td3.py", "env.reset(seed=seed + 100)[0] for env, seed in zip(envs, seeds)",
        "env.reset(seed=seed)[0] for env, seed in zip(envs, seeds)",
        [EVAL + "[td3]"]),
    "ddpgpp-eval-with-exploration-noise": (
        "ddpgpp.py", "actions = act(actor, obs)",
        "actions = act(actor, obs, 0.1, [torch.Generator().manual_seed(0) for _ in envs])",
        [EVAL + "[ddpgpp]"]),
    "ddpg-success-if-any-episode-succeeds": (
        "ddpg.py", "float(np.mean(s)) if s else math.nan", "float(np.max(s)) if s else math.nan",
        [SUCCESS + "[ddpg-3-episodes]", SUCCESS + "[ddpg-4-episodes]",
         ALG + "test_the_runs_evaluations_log_the_success_rate[ddpg]"]),
    # The command line
    "td3-accepts-tau-0": (
        "td3.py", '"Polyak step of the targets towards the online networks", "(0, 1]")',
        '"Polyak step of the targets towards the online networks", "[0, 1]")',
        [CLI + "test_bad_input_gives_a_one_line_error_before_anything_is_made[td3-tau=0.0]",
         CLI + "test_a_value_past_a_meaningful_end_is_refused[td3-tau-0]"]),
    "ddpgpp-accepts-gamma-1": (
        "ddpgpp.py", '"discount factor", "[0, 1)")', '"discount factor", "[0, 1]")',
        [CLI + "test_a_value_past_a_meaningful_end_is_refused[ddpgpp-gamma-1]"]),
    "td3-help-without-domains": (
        "td3.py", "{f.metadata['help']}{domain} (default", "{f.metadata['help']} (default",
        [CLI + "test_help_lists_every_flag_with_its_help_default_and_domain[td3]"]),
    # What a run logs, sets in torch and records: update's statistics each under its own column, the training-return
    # columns, threads, determinism, denormals, the tensorboard and W&B mirrors of the rows, config.json's versions
    # and CPU
    "td3-statistics-under-other-columns": (
        "td3.py", "**{key: v[k] for key, v in means.items()},",
        "**dict(zip(sorted(means), [v[k] for v in means.values()])),",
        [STAT_COLUMNS + "[td3]"]),
    "td3-statistic-without-a-column-dropped": (
        "td3.py", "if set(means) - set(COLUMNS):", "if False:",
        [NO_COLUMN + "[td3]"]),
    "ddpg-train-return-summed": (
        "ddpg.py", "[*np.mean(episodes[k], 0), len(episodes[k])]", "[*np.sum(episodes[k], 0), len(episodes[k])]",
        [TRAIN_COLUMNS + "[ddpg]"]),
    "td3-train-episodes-never-cleared": (
        "td3.py", "                episodes, sums, counts = [[] for _ in seeds], {}, {}",
        "                sums, counts = {}, {}",
        [TRAIN_COLUMNS + "[td3]"]),
    "td3-threads-flag-ignored": (
        "td3.py", "torch.set_num_threads(args.threads or min(args.num_seeds, cores))",
        "torch.set_num_threads(min(args.num_seeds, cores))",
        [TORCH_SET + "[td3]"]),
    "ddpg-threads-of-the-machine-not-the-affinity": (
        "ddpg.py", 'cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()',
        "cores = os.cpu_count()",
        [DEFAULT_THREADS + "[ddpg-3-seeds-1-core]", DEFAULT_THREADS + "[ddpg-6-seeds-4-cores]"]),
    "ddpg-torch-deterministic-ignored": (
        "ddpg.py", "if args.torch_deterministic:", "if False:",
        [TORCH_SET + "[ddpg]"]),
    "ddpgpp-denormals-kept": (
        "ddpgpp.py", "torch.set_flush_denormal(True)", "torch.set_flush_denormal(False)",
        [TORCH_SET + "[ddpgpp]", DEFAULT_THREADS + "[ddpgpp-1-seed-4-cores]"]),
    "td3-tensorboard-rows-all-to-the-first-seeds-writer": (
        "td3.py", "[writers[k].add_scalar(key, v, step)", "[writers[0].add_scalar(key, v, step)",
        [MIRRORS + "[td3]"]),
    "td3-tensorboard-writer-left-open": (
        "td3.py", "closers += [writer.close for writer in writers]", "closers += [writer.flush for writer in writers]",
        [MIRRORS + "[td3]"]),
    "ddpgpp-wandb-log-without-its-step": (
        "ddpgpp.py", "tracked[k].log(row, step=step)", "tracked[k].log(row)",
        [MIRRORS + "[ddpgpp]"]),
    "ddpgpp-wandb-run-left-unfinished": (
        "ddpgpp.py", "closers += [tracker.finish for tracker in tracked]", "closers += []",
        [MIRRORS + "[ddpgpp]"]),
    "ddpg-config-without-mujoco": (
        "ddpg.py", 'for p in ("torch", "gymnasium", "mujoco", "numpy")}', 'for p in ("torch", "gymnasium", "numpy")}',
        [SHORT_RUN + "[ddpg]"]),
    "td3-config-cpu-of-the-platform": (
        "td3.py", '"threads": torch.get_num_threads(), "cpu": cpu_kind(),',
        '"threads": torch.get_num_threads(), "cpu": platform.processor(),',
        [SHORT_RUN + "[td3]"]),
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


def junit_name(node):
    """A node id as pytest's junit report names its test case: (classname, name)."""
    path, name = node.split("::")
    return path.removesuffix(".py").replace("/", "."), name


def outcome(case):
    """A junit test case's outcome: passed, assertion (failed on an assert or an AssertionError), failed (on any
    other exception), error (in a fixture or at collection), or skipped."""
    for kind in ("error", "skipped", "failure"):
        found = case.find(kind)
        if found is not None:
            message = found.get("message", "")
            if kind != "failure":
                return kind
            return "assertion" if message.startswith(("assert ", "AssertionError")) else "failed"
    return "passed"


def run_tests(kit_dir, nodes, report, limit):
    """pytest on `nodes` with KIT_DIR=kit_dir, in a child process under a limit of `limit` seconds (idle, scaled),
    every node run: {node: its outcome, or "not run"}, and pytest's output."""
    env = {k: v for k, v in os.environ.items() if k != "PYTEST_ADDOPTS"}
    env["KIT_DIR"] = str(kit_dir)
    proc = run_child([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
                      f"--junitxml={report}", *nodes], limit, cwd=ROOT, env=env)
    cases = {(case.get("classname"), case.get("name")): case
             for case in (ET.parse(report).iter("testcase") if report.exists() else ())}
    return {node: outcome(cases[junit_name(node)]) if junit_name(node) in cases else "not run" for node in nodes}, \
        proc.stdout + proc.stderr


def test_every_mutation_breaks_its_own_file_once_and_names_distinct_test_cases():
    """Each mutation's text is in the file it names exactly once (else kit_copy refuses it) and changes it;
    its catching tests are listed once each (that each is one test case that runs: the baseline below)."""
    for name, (file, original, broken, tests) in MUTATIONS.items():
        assert (SOURCE / file).read_text().count(original) == 1 and original != broken, name
        assert tests and len(set(tests)) == len(tests), name


@pytest.mark.slow
def test_the_catching_tests_pass_on_an_unbroken_copy(tmp_path):
    """The baseline: every test case named below runs and passes against a plain copy, so a failure is the
    mutation's."""
    nodes = sorted({node for *_, tests in MUTATIONS.values() for node in tests})
    outcomes, output = run_tests(kit_copy(tmp_path / "kit"), nodes, tmp_path / "report.xml", 900)
    assert {node: o for node, o in outcomes.items() if o != "passed"} == {}, output[-3000:]


@pytest.mark.slow
@pytest.mark.parametrize("name", list(MUTATIONS))
def test_the_matching_tests_fail_on_a_broken_copy(name, tmp_path):
    """With the mutation applied, each of its catching tests runs and fails on an assertion."""
    kit = kit_copy(tmp_path / "kit", MUTATIONS[name])
    outcomes, output = run_tests(kit, MUTATIONS[name][3], tmp_path / "report.xml", 300)
    assert {node: o for node, o in outcomes.items() if o != "assertion"} == {}, \
        f"mutation {name} not caught by an assertion of each of its tests:\n{output[-3000:]}"
