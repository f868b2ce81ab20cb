#!/usr/bin/env bash
# run.sh: the paper's experiments as grids of runs of ddpg.py, td3.py and ddpgpp.py, run here
# (a few at once) or submitted as one SLURM job array. `./run.sh --help` lists everything.
set -euo pipefail

KIT=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
((BASH_VERSINFO[0] * 100 + BASH_VERSINFO[1] >= 403)) ||
  { echo "run.sh needs bash >= 4.3 (macOS: brew install bash)" >&2; exit 1; }
# The Python that runs the files: $PYTHON, else an active venv's or conda env's, else the checkout's .venv,
# else python3; as an absolute path, so that SLURM array tasks run the same interpreter
if [[ -n ${PYTHON:-} ]]; then PY=$PYTHON
elif [[ -n ${VIRTUAL_ENV:-} && -x $VIRTUAL_ENV/bin/python ]]; then PY=$VIRTUAL_ENV/bin/python
elif [[ -n ${CONDA_PREFIX:-} && -x $CONDA_PREFIX/bin/python ]]; then PY=$CONDA_PREFIX/bin/python
elif [[ -x $KIT/.venv/bin/python ]]; then PY=$KIT/.venv/bin/python
else PY=python3
fi
if [[ $PY != */* ]]; then PY=$(command -v "$PY" || echo "$PY"); elif [[ $PY != /* ]]; then PY=$PWD/$PY; fi

# The help text: the lines that start with "#:", printed by usage
#: usage: ./run.sh EXPERIMENT [options] [-- extra flags for every run]      ./run.sh gpu-check [--budget S] [--out DIR]
#:        ./run.sh test [pytest args]    ./run.sh publish RUN_DIR ... RESULTS_DIR    ./run.sh bench [options] [-- FLAGS]
#:
#: Experiments (seeds 1..N; MuJoCo envs are -v4 unless --env-version 5):
#:   table1      HalfCheetah Walker2d Hopper Humanoid Ant Swimmer x ddpg td3 ddpgpp, 10 seeds (Table 1)
#:   delay       td3 --policy-frequency 1 2 8 16 on HalfCheetah and Hopper, 10 seeds (the delay figure)
#:   propensity  Humanoid: td3, ddpgpp, ddpgpp --propensity, 10 seeds (Fig. 4)
#:   adroit      AdroitHandDoor-v1 (needs gymnasium-robotics): td3, ddpgpp, 10 seeds, 3M steps (the paper gives no
#:               budget: ours); plot.py reports the success rate
#:   ablation    Hopper, 10 seeds: ddpgpp, and --policy-frequency 2, --policy-noise 0.2, --no-actor-min-q, --propensity
#:   quick       Hopper and HalfCheetah at 100k steps, 3 seeds, ddpg td3 ddpgpp; ddpgpp --propensity on Hopper
#:   mid         HalfCheetah and Walker2d at 300k, 3 seeds, ddpg td3 ddpgpp; on HalfCheetah at 100k, ddpgpp with
#:               TD3's learning rate (1e-3), exploration noise (0.1), and both
#:   hopper      Hopper at 1M (CleanRL's budget), 3 seeds: ddpgpp --propensity, td3, ddpgpp; at 300k the ablation
#:               (--policy-frequency 2, --policy-noise 0.2, --no-actor-min-q) and ddpgpp --learning-rate 1e-3
#:   mujoco1m    at 1M, 3 seeds: HalfCheetah and Walker2d x ddpgpp --propensity, td3, ddpgpp; Humanoid x those and
#:               ddpg; ddpg on HalfCheetah, Walker2d, Hopper; td3 on HalfCheetah at CleanRL's settings (diagnostic);
#:               Ant and Swimmer x ddpg td3 ddpgpp, then ddpgpp --propensity (Table 1's other rows)
#:   smoke       Pendulum-v1, ddpgpp, 2 seeds, 2000 steps: a check of the pipeline (a minute)
#: Other commands: test (python -m pytest -n 2 --dist loadgroup -q [pytest args]); publish (each finished run as the
#: repository keeps it: RESULTS_DIR/runs/<run>/ its config.json, paths relative, and metrics.csv;
#: RESULTS_DIR/policies/<run>.pt what --eval-only needs, small enough to commit, tools/publish.py); gpu-check (the CUDA
#: path in about 6 minutes, tests/gpu_check.py; without CUDA its CPU half); bench (seed-steps per second of each file at
#: K = 1 2 4 8 16 seeds in one process, tools/bench.py: --env --rounds --steps --learning-starts --ks --batches
#: --cleanrl DIR --against DIR, the files of another checkout timed in the same rounds).
#: Per-env settings (Appendix A): learning starts 10000 for HalfCheetah and Ant, else 1000; learning rate 1e-4
#: for Humanoid; 3M steps for Hopper, 10M for the rest. Every run gets learning starts min(paper, steps/10),
#: --eval-every min(5000, steps/10), --log-every min(1000, eval every), --checkpoint-every min(10000, steps/10)
#: (Humanoid: min(50000, steps/10), as its checkpoint holds a 5-10x larger buffer).
#:
#: Options:
#:   --seeds N          seeds 1..N (default: the experiment's)
#:   --steps N          every run's budget (default: the experiment's or the paper's per env)
#:   --env ENV          the experiment's methods on ENV instead of its envs (a name without -vN gets --env-version)
#:   --env-version 4|5  MuJoCo env version (default 4)
#:   --only REGEX       only the grid's cells whose run name, less its __s<seed>, matches REGEX (bash's =~): e.g.
#:                      'Hopper-v4__ddpg$' (with --seeds-per-process 1 and --jobs 2, two seeds at once)
#:   --jobs N           processes at once here (default 1), each with --threads nproc/N (>= 1); with --slurm, at
#:                      most N array tasks at once (default: no limit)
#:   --seeds-per-process K   K seeds of a grid cell in one process (--num-seeds K; default 5): seeds 1-5, 6-10, ...
#:   --output-dir DIR   folder of the run folders (default runs)
#:   --dry-run          print the commands (--slurm: the sbatch script), each process's peak memory and disk, what
#:                      it would skip, resume or move aside; run nothing; exit as the run would (1: it would refuse)
#:   --slurm            submit one SLURM job array, a task per process (its script: DIR/sbatch-EXPERIMENT-TIME.sh)
#:   --partition P, --time T, --mem M, --account A, --cpus-per-task N (also each task's --threads; default 1)
#:                      #SBATCH lines (with --slurm); without --mem, the largest task's peak memory + 20 % + 1 GiB,
#:                      and a --mem below that is refused
#:   --no-plan          run the grid unsized, without tools/plan.py (which imports each file and makes its env):
#:                      --jobs processes at once, and with --slurm no #SBATCH --mem but one given; each run still
#:                      refuses a replay buffer over 90 % of the memory available
#:   -- FLAGS           appended to every run's command (e.g. -- --device cuda --buffer-size 200000)
#: Python: $PYTHON, else the active venv's or conda env's python, else this checkout's .venv, else python3
#: (an absolute path, also in the SLURM script).
#:
#: Runs: DIR/<experiment>__<env>__<method>[__<flag-tag>]__s<seed>, output in each one's run.log, each process's after
#: a line "# kit commit SHA" (the kit's git commit as the process starts, else unknown). A rerun skips finished
#: seeds, resumes those with a checkpoint (so a larger --steps extends a run), moves the others aside (DIR.stale-TIME)
#: and starts them; Ctrl-C or SIGTERM checkpoints every run. A second run.sh of this experiment and DIR is refused, and
#: so is a folder whose .lock a run holds. Sized first: as many processes at once as fit in 90 % of the free memory,
#: the checkpoints in 90 % of the free disk (--no-plan skips it). More, and SLURM: docs/running.md.
#: Tables and plots: python plot.py [--runs DIR] [EXPERIMENT ...].
usage() { sed -n 's/^#: \{0,1\}//p' "${BASH_SOURCE[0]}"; }

die() { echo "run.sh: error: $*" >&2; exit 1; }

# ---------------------------------------------------------------------------------------------
# The experiments, as data: one or more lines each of
#   name  seeds  steps (paper: the per-env budget)  envs ... | methods ...
# a method is an algorithm file, or file:--flag[=value][,--flag[=value]...] (the flags also name the run)
# ---------------------------------------------------------------------------------------------
GRIDS="
table1      10  paper    HalfCheetah Walker2d Hopper Humanoid Ant Swimmer | ddpg td3 ddpgpp
delay       10  paper    HalfCheetah Hopper | td3:--policy-frequency=1 td3:--policy-frequency=2
delay       10  paper    HalfCheetah Hopper | td3:--policy-frequency=8 td3:--policy-frequency=16
propensity  10  paper    Humanoid | td3 ddpgpp ddpgpp:--propensity
adroit      10  3000000  AdroitHandDoor-v1 | td3 ddpgpp
ablation    10  paper    Hopper | ddpgpp ddpgpp:--policy-frequency=2 ddpgpp:--policy-noise=0.2
ablation    10  paper    Hopper | ddpgpp:--no-actor-min-q ddpgpp:--propensity
quick       3   100000   Hopper HalfCheetah | ddpg td3 ddpgpp
quick       3   100000   Hopper | ddpgpp:--propensity
mid         3   300000   HalfCheetah Walker2d | ddpg td3 ddpgpp
mid         3   100000   HalfCheetah | ddpgpp:--learning-rate=1e-3 ddpgpp:--exploration-noise=0.1
mid         3   100000   HalfCheetah | ddpgpp:--learning-rate=1e-3,--exploration-noise=0.1
hopper      3   1000000  Hopper | ddpgpp:--propensity td3 ddpgpp
hopper      3   300000   Hopper | ddpgpp:--policy-frequency=2 ddpgpp:--policy-noise=0.2 ddpgpp:--no-actor-min-q
hopper      3   300000   Hopper | ddpgpp:--learning-rate=1e-3
mujoco1m    3   1000000  HalfCheetah Walker2d | ddpgpp:--propensity td3 ddpgpp
mujoco1m    3   1000000  Humanoid | ddpgpp:--propensity ddpgpp td3 ddpg
mujoco1m    3   1000000  HalfCheetah Walker2d Hopper | ddpg
mujoco1m    3   1000000  HalfCheetah | td3:--learning-rate=3e-4,--batch-size=256,--learning-starts=25000
mujoco1m    3   1000000  Ant Swimmer | ddpg td3 ddpgpp
mujoco1m    3   1000000  Ant Swimmer | ddpgpp:--propensity
smoke       2   2000     Pendulum-v1 | ddpgpp
"

# The paper's per-env settings (Appendix A, Table 1): burn-in, budget, learning rate (empty: the file's)
paper_settings() {
  case $1 in HalfCheetah-*|Ant-*) paper_learning_starts=10000 ;; *) paper_learning_starts=1000 ;; esac
  case $1 in Hopper-*) paper_steps=3000000 ;; *) paper_steps=10000000 ;; esac
  case $1 in Humanoid-*) paper_learning_rate=1e-4 ;; *) paper_learning_rate="" ;; esac
  # the kit's, not the paper's: model.pt holds the buffer, whose rows are 5-10x larger on Humanoid (docs/running.md)
  case $1 in Humanoid-*) checkpoint_every=50000 ;; *) checkpoint_every=10000 ;; esac
}

# Options
EXPERIMENT="" SEEDS="" STEPS="" ENV_ID="" ENV_VERSION=4 JOBS=1 JOBS_SET="" PACK=5 OUT=runs DRY_RUN="" SLURM="" ONLY=""
NO_PLAN=""
PARTITION="" TIME="" MEM="" ACCOUNT="" CPUS=1 EXTRA=()
parse_options() {
  while (($#)); do
    case $1 in
      -h|--help) usage; exit 0 ;;
      --seeds|--steps|--env|--env-version|--jobs|--seeds-per-process|--output-dir|--partition|--time|--mem|--account\
      |--cpus-per-task|--only)
        (($# >= 2)) || die "$1 needs a value"
        [[ ! $1 =~ ^--(seeds|steps|jobs|seeds-per-process|cpus-per-task)$ || $2 =~ ^[1-9][0-9]*$ ]] ||
          die "$1 takes a positive integer, got $2"
        case $1 in
          --seeds) SEEDS=$2 ;; --steps) STEPS=$2 ;; --env) ENV_ID=$2 ;; --env-version) ENV_VERSION=$2 ;;
          --jobs) JOBS=$2 JOBS_SET=1 ;; --seeds-per-process) PACK=$2 ;; --output-dir) OUT=$2 ;;
          --partition) PARTITION=$2 ;; --time) TIME=$2 ;; --mem) MEM=$2 ;; --account) ACCOUNT=$2 ;;
          --cpus-per-task) CPUS=$2 ;; --only) ONLY=$2 ;;
        esac
        shift ;;
      --dry-run) DRY_RUN=1 ;;
      --no-plan) NO_PLAN=1 ;;
      --slurm) SLURM=1 ;;
      --) shift; EXTRA=("$@"); break ;;
      -*) die "unknown option $1 (see --help)" ;;
      *) [[ -z $EXPERIMENT ]] || die "one experiment at a time (got $EXPERIMENT and $1)"; EXPERIMENT=$1 ;;
    esac
    shift
  done
  [[ -n $EXPERIMENT ]] || { usage >&2; exit 1; }
  [[ $ENV_VERSION == 4 || $ENV_VERSION == 5 ]] || die "--env-version must be 4 or 5, got $ENV_VERSION"
  grep -q "^$EXPERIMENT " <<<"$GRIDS" || die "unknown experiment $EXPERIMENT (see --help)"
  # shellcheck disable=SC2319  # ($? is the match's own status: 1 no match, 2 a regex it cannot compile)
  [[ "" =~ $ONLY ]] || (($? == 1)) || die "--only takes a regular expression (bash's =~), got $ONLY"
  [[ $OUT == /* ]] || OUT=$PWD/$OUT
}

# ---------------------------------------------------------------------------------------------
# The grid: fills TEMPLATES (each process's run folder, {seed} for the seed), TOTALS, FIRSTS and COUNTS
# (its seeds) and CMDS (its shell-quoted command, without the seed flags) for $EXPERIMENT
# ---------------------------------------------------------------------------------------------
build_grid() {
  local threads=$CPUS cpus exp seeds steps rest env method algo flags name first total tenth eval_every quoted
  local paper_learning_starts paper_steps paper_learning_rate checkpoint_every
  cpus=$(nproc 2>/dev/null || getconf _NPROCESSORS_ONLN)
  [[ -n $SLURM ]] || threads=$((cpus / JOBS > 0 ? cpus / JOBS : 1))
  local -a envs methods cmd method_flags
  TEMPLATES=() TOTALS=() FIRSTS=() COUNTS=() CMDS=()
  while read -r exp seeds steps rest; do
    [[ $exp == "$EXPERIMENT" ]] || continue
    read -ra envs <<<"${ENV_ID:-${rest%%|*}}"
    read -ra methods <<<"${rest#*|}"
    seeds=${SEEDS:-$seeds}
    for ((first = 1; first <= seeds; first += PACK)); do
      for env in "${envs[@]}"; do
        [[ $env == *-v[0-9]* ]] || env=$env-v$ENV_VERSION
        paper_settings "$env"
        total=${STEPS:-$steps}
        [[ $total == paper ]] && total=$paper_steps
        tenth=$((total / 10 > 0 ? total / 10 : 1))
        eval_every=$((tenth < 5000 ? tenth : 5000))
        for method in "${methods[@]}"; do
          algo=${method%%:*} flags=${method#"$algo"} flags=${flags#:}
          IFS=, read -ra method_flags <<<"$flags"
          name=${EXPERIMENT}__${env}__${algo}${flags:+__${flags//--/}}'__s{seed}'
          name=${name//=/-} name=${name//,/__}
          [[ ${name%__s\{seed\}} =~ $ONLY ]] || continue
          cmd=("$PY" "$KIT/$algo.py" --env "$env" --total-timesteps "$total"
            --learning-starts $((tenth < paper_learning_starts ? tenth : paper_learning_starts))
            --eval-every "$eval_every" --log-every $((eval_every < 1000 ? eval_every : 1000))
            --checkpoint-every $((tenth < checkpoint_every ? tenth : checkpoint_every)) --threads "$threads"
            --exp-name "$EXPERIMENT" --output-dir "$OUT"
            ${paper_learning_rate:+--learning-rate "$paper_learning_rate"} "${method_flags[@]}" "${EXTRA[@]}")
          printf -v quoted '%q ' "${cmd[@]}"
          TEMPLATES+=("$OUT/$name") TOTALS+=("$total") FIRSTS+=("$first")
          COUNTS+=($((seeds - first + 1 < PACK ? seeds - first + 1 : PACK))) CMDS+=("$quoted")
        done
      done
    done
  done <<<"$GRIDS"
}

# ---------------------------------------------------------------------------------------------
# The plan (tools/plan.py): each process sized by its file's plan(argv), beside what is free here; fills MEMS
# (its peak memory), DISKS (the disk its checkpoints keep) and DEVICES, and for a run here FITS (processes at
# once), NOTES and REFUSAL. Skipped (PLANNED empty) with --no-plan. Any failure is one line.
# ---------------------------------------------------------------------------------------------
MEMS=() DISKS=() DEVICES=() NOTES=() FITS="" PLANNED="" REFUSAL=""
plan() {
  local i line lines=() out=() words=()
  FITS=$JOBS  # (unplanned: the --jobs asked for)
  [[ -z $NO_PLAN ]] || return 0
  [[ -x $PY ]] || die "cannot plan the grid: no Python at $PY: set PYTHON to one with the kit's packages"
  for i in "${!TEMPLATES[@]}"; do
    lines+=("${CMDS[i]} --seed ${FIRSTS[i]} --num-seeds ${COUNTS[i]} --run-name $(printf %q "${TEMPLATES[i]##*/}")")
  done
  mapfile -t out < <("$PY" "$KIT/tools/plan.py" "$OUT" "$JOBS" "${lines[@]}")
  for line in "${out[@]}"; do
    case ${line%% *} in
      error) die "cannot plan the grid: ${line#* }" ;;
      jobs) FITS=${line#* } PLANNED=1 ;;
      note) NOTES+=("${line#* }") ;;
      refuse) REFUSAL=${line#* } ;;
      *) read -ra words <<<"$line"; MEMS+=("${words[0]}") DISKS+=("${words[1]}") DEVICES+=("${words[2]}") ;;
    esac
  done
  [[ -n $PLANNED && ${#MEMS[@]} == "${#TEMPLATES[@]}" ]] ||
    die "cannot plan the grid: its planner ($PY $KIT/tools/plan.py) stopped without an answer"
}

gb() { awk -v n="$1" 'BEGIN { printf "%.2f GB", n / 1e9 }'; }

# fit_jobs: for a run here, the planner's notes and processes at once (JOBS); status 1 where it refuses the grid
fit_jobs() {
  ((${#NOTES[@]} == 0)) || printf 'run.sh: %s\n' "${NOTES[@]}"
  JOBS=$FITS
  [[ -z $REFUSAL ]]
}

# ---------------------------------------------------------------------------------------------
# One process of the grid: its seeds' states, whether a run holds their folders' .lock (flock(1); none is tested
# where it is missing, as on macOS), and their launch: also written into the SLURM script, so keep them plain
# ---------------------------------------------------------------------------------------------
# finished (metrics.csv ends at step TOTAL with an eval return), resume (a checkpoint), stale, new
run_state() {
  local dir=$1 total=$2
  if [[ -f $dir/metrics.csv ]] && awk -F, -v total="$total" '
      NR == 1 { for (i = 1; i <= NF; i++) if ($i == "eval_return") col = i; next }
      { step = $1; ev = $col }
      END { exit !(col && step == total && ev != "") }' "$dir/metrics.csv"; then
    echo finished
  elif [[ -f $dir/model.pt ]]; then echo resume
  elif [[ -e $dir ]]; then echo stale
  else echo new
  fi
}

# lock_holder FILE: "pid N on HOST" (as FILE says) where a process holds FILE's lock now; else status 1
lock_holder() {
  local rc=0 pid="" host=""
  [[ -f $1 ]] || return 1
  flock -n -E 75 "$1" true 2>/dev/null || rc=$?
  ((rc == 75)) || return 1
  read -r pid host <"$1" || true
  echo "pid ${pid:-?} on ${host:-?}"
}

# kit_commit: the git commit of the kit (KIT), where it is a git checkout of its own; else unknown
kit_commit() {
  local top
  if top=$(git -C "$KIT" rev-parse --show-toplevel 2>/dev/null) && [[ $top -ef $KIT ]] &&
    git -C "$KIT" rev-parse --verify -q HEAD 2>/dev/null; then return 0; fi
  echo unknown
}

# in_use TEMPLATE FIRST COUNT: whether a run holds one of these seeds' folders (each said in one line)
in_use() {
  local seed holder found=1
  for ((seed = $2; seed < $2 + $3; seed++)); do
    holder=$(lock_holder "${1//\{seed\}/$seed}/.lock") || continue
    echo "run.sh: error: ${1//\{seed\}/$seed} is in use: its .lock is held by $holder; left as it is" >&2
    found=0
  done
  return "$found"
}

# launch_pack TOTAL TEMPLATE FIRST COUNT COMMAND...: seeds FIRST..FIRST+COUNT-1 of one grid cell (TEMPLATE
# is their run folder, {seed} for the seed): skip the finished ones, move the stale ones aside, then run
# each group of consecutive seeds in the same state (new, or a checkpoint at the same step) as one
# process, its output in each of its seeds' run.log after a line "# kit commit SHA"; none of it where a run holds
# one of their folders (unless SKIP_LOCKS is set). With DRY_RUN set, print what it would do.
launch_pack() {
  local total=$1 template=$2 first=$3 count=$4 i j dir stopping="" child rc=0
  shift 4
  local -a states=() resumes=() at=() logs=() group
  if [[ -z ${SKIP_LOCKS:-} ]] && in_use "$template" "$first" "$count"; then return 1; fi
  for ((i = 0; i < count; i++)); do
    dir=${template//\{seed\}/$((first + i))}
    states[i]=$(run_state "$dir" "$total")
    case ${states[i]} in
      finished) echo "# skip $dir: finished" ;;
      resume) resumes+=("$i") ;;
      stale) echo "# move aside $dir: unfinished, no checkpoint"
             [[ -n $DRY_RUN ]] || mv "$dir" "$dir.stale-$(date +%Y%m%d-%H%M%S)"; states[i]=new ;;
    esac
  done
  if ((${#resumes[@]} > 1)); then  # seeds resume together only from checkpoints at one step
    for i in "${resumes[@]}"; do at+=("${template//\{seed\}/$((first + i))}/model.pt"); done
    read -ra at < <("$1" -c 'import sys, torch
print(*(torch.load(p, map_location="cpu", weights_only=False, mmap=True)["step"] for p in sys.argv[1:]))' \
      "${at[@]}" 2>/dev/null) || true
    for i in "${!resumes[@]}"; do states[resumes[i]]=resume@${at[i]:-$i}; done
  fi
  trap 'stopping=1; [[ -n ${child:-} ]] && kill -TERM "$child" 2>/dev/null' TERM
  for ((i = 0; i < count && ! ${#stopping}; i = j)); do
    for ((j = i + 1; j < count; j++)); do [[ ${states[j]} == "${states[i]}" ]] || break; done
    [[ ${states[i]} == finished ]] && continue
    group=("$@" --seed $((first + i)) --num-seeds $((j - i)) --run-name "${template##*/}")
    [[ ${states[i]} == resume* ]] && group+=(--resume "$template/model.pt")
    if [[ -n $DRY_RUN ]]; then
      [[ ${states[i]} == resume* ]] && echo "# resume ${template//\{seed\}/$((first + i))-$((first + j - 1))}"
      printf '%q ' "${group[@]}"; echo; continue
    fi
    logs=()
    for ((dir = first + i; dir < first + j; dir++)); do
      mkdir -p "${template//\{seed\}/$dir}"; logs+=("${template//\{seed\}/$dir}/run.log")
    done
    printf '# kit commit %s\n' "$(kit_commit)" | tee -a "${logs[@]}" >/dev/null
    # (tee ignores INT and TERM: a signal to the whole process group finds it still writing the run's last words)
    "${group[@]}" > >(trap '' TERM; exec tee -ia "${logs[@]}" >/dev/null) 2>&1 &
    child=$!
    wait "$child" && rc=0 || rc=$?
    while kill -0 "$child" 2>/dev/null; do wait "$child" && rc=0 || rc=$?; done  # a TERM interrupted the wait
    child=""
    ((rc == 0)) || break
  done
  return "$rc"
}

# ---------------------------------------------------------------------------------------------
# The three ways to run a grid: print it, run it here, submit it to SLURM
# ---------------------------------------------------------------------------------------------
# print_grid: the dry run; what the run would refuse is refused after the grid is printed, with its status
print_grid() {
  local i cmd status=0
  { fit_jobs && grid_lock; } || SKIP_LOCKS=1  # (a grid refused as a whole never reaches its folders)
  build_grid  # (again: each process's --threads follows the number at once, as in run_local)
  for i in "${!TEMPLATES[@]}"; do
    eval "cmd=(${CMDS[i]})"
    [[ -z $PLANNED ]] ||
      echo "# peak memory $(gb "${MEMS[i]}") (${DEVICES[i]}), checkpoints $(gb "${DISKS[i]}") of disk"
    launch_pack "${TOTALS[i]}" "${TEMPLATES[i]}" "${FIRSTS[i]}" "${COUNTS[i]}" "${cmd[@]}" || status=1
  done
  [[ -z $REFUSAL ]] || die "$REFUSAL"
  return "$status"
}

# unfinished TOTAL TEMPLATE FIRST COUNT: how many of these seeds are not finished
unfinished() {
  local n=0 seed
  for ((seed = $3; seed < $3 + $4; seed++)); do
    [[ $(run_state "${2//\{seed\}/$seed}" "$1") == finished ]] || n=$((n + 1))
  done
  echo "$n"
}

# grid_lock: take this grid's lock for run.sh's life (a dry run only tests it); held by another: REFUSAL
grid_lock() {
  local file=$OUT/.run.sh-$EXPERIMENT.lock holder
  command -v flock >/dev/null || return 0
  if [[ -z $DRY_RUN ]]; then
    mkdir -p "$OUT" && exec {GRID_LOCK}<>"$file"
    flock -n "$GRID_LOCK" && { echo "$$ $HOSTNAME" >"$file"; return 0; }
  fi
  holder=$(lock_holder "$file") || { [[ -z $DRY_RUN ]] || return 0; holder="another process"; }
  REFUSAL="another run.sh $EXPERIMENT runs into $OUT: its lock $file is held by $holder; wait for it, or stop it"
  return 1
}

run_local() {
  local i n=${#TEMPLATES[@]} seeds=0 running=0 failed=0 ran=0 before=0 refused=0 todo note=""
  local -a pids=() cmd
  local again="stopped: the runs checkpointed; run the same command again to go on"
  trap 'wait; echo "$again"; exit 130' INT                                 # the runs got Ctrl-C too
  trap 'kill -TERM "${pids[@]}" 2>/dev/null; wait; echo "$again"; exit 143' TERM
  { fit_jobs && grid_lock; } || die "$REFUSAL"
  build_grid  # (again: each process's --threads follows the number at once)
  for i in "${!TEMPLATES[@]}"; do
    seeds=$((seeds + COUNTS[i]))
    if in_use "${TEMPLATES[i]}" "${FIRSTS[i]}" "${COUNTS[i]}"; then refused=$((refused + 1)); continue; fi
    todo=$(unfinished "${TOTALS[i]}" "${TEMPLATES[i]}" "${FIRSTS[i]}" "${COUNTS[i]}")
    before=$((before + COUNTS[i] - todo))
    ((todo > 0)) || continue
    if ((running >= JOBS)); then wait -n || failed=$((failed + 1)); running=$((running - 1)); fi
    eval "cmd=(${CMDS[i]})"
    (launch_pack "${TOTALS[i]}" "${TEMPLATES[i]}" "${FIRSTS[i]}" "${COUNTS[i]}" "${cmd[@]}" >/dev/null) &
    pids+=($!) running=$((running + 1)) ran=$((ran + todo))
    echo "[$((i + 1))/$n] $(date +%H:%M:%S) ${TEMPLATES[i]}, seeds ${FIRSTS[i]}-$((FIRSTS[i] + COUNTS[i] - 1)):" \
      "$todo to run (log: run.log)"
  done
  while ((running > 0)); do wait -n || failed=$((failed + 1)); running=$((running - 1)); done
  ((refused == 0)) || note="; $refused processes refused, their folders in use (see above)"
  echo "$EXPERIMENT: $seeds runs in $n processes: $before finished before, $ran started," \
    "$failed processes failed or stopped (see their run.log)$note"
  ((failed == 0 && refused == 0))
}

# slurm_mem: the #SBATCH --mem of the largest task, in MB: its host memory at its peak (the buffer, where it is
# on the CPU; a requeued task resumes from its model.pt, which torch maps from the file) plus 20 % and 1 GiB for the
# Python process, torch and MuJoCo; a --mem given below that is refused
slurm_mem() {
  local i need=0 n unit given
  for i in "${!MEMS[@]}"; do [[ ${DEVICES[i]} == cpu ]] && ((MEMS[i] > need)) && need=${MEMS[i]}; done
  need=$((need * 12 / 10 / 2**20 + 1024))
  [[ -n $MEM ]] || { echo "${need}M"; return; }
  n=${MEM%[KkMmGgTt]} unit=${MEM#"$n"}
  [[ $n =~ ^[0-9]+$ ]] || die "--mem takes a number of MB, or one with K, M, G or T (SLURM's form), got $MEM"
  case ${unit^^} in
    K) given=$((n / 1024)) ;; ""|M) given=$n ;; G) given=$((n * 1024)) ;; T) given=$((n * 2**20)) ;;
  esac
  ((given >= need)) ||
    die "--mem $MEM is below the ${need} MB the largest task needs (its peak memory, plus 20 % and 1 GiB)"
  echo "$MEM"
}

slurm_script() {
  local i n=${#TEMPLATES[@]} option mem=$MEM
  [[ -z $PLANNED ]] || mem=$(slurm_mem) || exit  # (also where errexit is off, as in $(slurm_script))
  printf '%s\n' "#!/usr/bin/env bash" "# run.sh $EXPERIMENT: $n array tasks, one process of up to $PACK seeds each" \
    "#SBATCH --job-name=ddpgpp-$EXPERIMENT" "#SBATCH --array=0-$((n - 1))${JOBS_SET:+%$JOBS}" \
    "#SBATCH --cpus-per-task=$CPUS" "#SBATCH --output=$OUT/slurm-%A_%a.out" "#SBATCH --signal=B:TERM@300" \
    "#SBATCH --requeue"
  for option in partition="$PARTITION" time="$TIME" mem="$mem" account="$ACCOUNT"; do
    [[ -z ${option#*=} ]] || echo "#SBATCH --$option"
  done
  printf '%s\n' "set -euo pipefail" "DRY_RUN="
  printf 'KIT=%q\n' "$KIT"
  declare -f run_state lock_holder kit_commit in_use launch_pack
  # shellcheck disable=SC2016  # expanded by the array task
  echo 'case $SLURM_ARRAY_TASK_ID in'
  for i in "${!TEMPLATES[@]}"; do
    printf '  %s) launch_pack %q %q %q %q %s;;\n' "$i" "${TOTALS[i]}" "${TEMPLATES[i]}" "${FIRSTS[i]}" "${COUNTS[i]}" \
      "${CMDS[i]}"
  done
  # shellcheck disable=SC2016
  printf '%s\n' '  *) echo "no run for array task $SLURM_ARRAY_TASK_ID" >&2; exit 1 ;;' 'esac'
}

submit_slurm() {
  command -v sbatch >/dev/null || die "--slurm needs sbatch (SLURM's client) on this machine"
  local script job text
  text=$(slurm_script)  # (first: a --mem it refuses leaves no script behind)
  mkdir -p "$OUT"
  script=$OUT/sbatch-$EXPERIMENT-$(date +%Y%m%d-%H%M%S).sh
  echo "$text" >"$script"
  job=$(sbatch --parsable "$script")
  echo "submitted array job ${job%%;*} ($script): ${#TEMPLATES[@]} tasks, logs in $OUT/*/run.log"
}

# ---------------------------------------------------------------------------------------------
# Dispatch
# ---------------------------------------------------------------------------------------------
case ${1:-} in
  test) shift; cd "$KIT"; exec "$PY" -m pytest -n 2 --dist loadgroup -q "$@" ;;
  bench) shift; cd "$KIT"; exec "$PY" tools/bench.py "$@" ;;
  gpu-check) shift; cd "$KIT"; exec "$PY" tests/gpu_check.py "$@" ;;
  publish) shift; (($# >= 2)) || die "publish takes RUN_DIR ... RESULTS_DIR"; exec "$PY" "$KIT/tools/publish.py" "$@" ;;
esac
parse_options "$@"
build_grid
((${#TEMPLATES[@]})) || die "--only $ONLY matches no run of $EXPERIMENT"
plan
if [[ -n $SLURM && -n $DRY_RUN ]]; then slurm_script
elif [[ -n $SLURM ]]; then submit_slurm
elif [[ -n $DRY_RUN ]]; then print_grid
else run_local
fi; exit  # (parsed with the if: a run.sh edited or pulled while its grid runs reads no further)
