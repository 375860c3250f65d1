#!/usr/bin/env bash
# The recipe of the shipped DARE files, from the authors' train maps to the two .npz files:
# the teacher (data/dare_cpu.npz: 10 DDIM steps) and its distilled one-step student
# (data/dare_cpu_1step.npz, the onboard default).
#
#   experiments/recipes/dare_cpu.sh FOLDER
#
# FOLDER holds everything the recipe writes (corpora/, runs/, weights/, eval/); keep it outside the
# repository. The steps run inside it: the paths of the commands (and of the dry run's print) are
# relative to FOLDER. The recipe is resumable: run the same line again after a stop and it skips the
# steps that finished and continues the one that stopped (corpora and trainings resume
# exactly where they were saved). Each run of a step, finished or stopped, appends its wall
# time to FOLDER/times.tsv; the last line printed is their total. A step cut off with the
# host (power, reboot) writes no row itself: its heartbeat (FOLDER/running/, every
# DARE_RECIPE_BEAT seconds, default 60) becomes its row, "cut off", when the recipe resumes.
#
# The settings are those the studies in docs/experiments measured (diffusion-batch.md,
# hop-loss.md, dagger.md, distillation.md). The corpora leave out the first 200 train maps: the stand-ins
# (maps 1-100) and the tuning maps (101-200) stay unseen.
#
# Environment: DARE_MAPS_DIR the folder of the authors' maps (default
# ../shared/dare_maps/train); DARE_JAX the command (default dare-jax);
# DARE_RECIPE_DRY_RUN=1 prints the commands instead of running them;
# DARE_RECIPE_SMOKE=1 runs the same steps at a toy scale (the `test` preset, a few episodes
# and steps: a few minutes) to check the chain before the hours of the real one.
set -euo pipefail

R=${1:?usage: experiments/recipes/dare_cpu.sh FOLDER (rerun the same line to resume)}
M=${DARE_MAPS_DIR:-../shared/dare_maps/train}
DARE=${DARE_JAX:-dare-jax}
DRY=${DARE_RECIPE_DRY_RUN:-}
BEAT=${DARE_RECIPE_BEAT:-60}

[[ $BEAT =~ ^[1-9][0-9]*$ ]] || { echo "dare_cpu.sh: DARE_RECIPE_BEAT $BEAT is not a whole number of seconds" >&2; exit 1; }
if [[ -z $DRY ]]; then
    [[ -d $M ]] || { echo "dare_cpu.sh: DARE_MAPS_DIR $M is not a folder of maps" >&2; exit 1; }
    mkdir -p "$R/done" "$R/weights"
    # the steps run inside FOLDER, on paths relative to it (so the cards name no folder of this
    # machine); the maps by their absolute path, which tables and cards print as $DARE_MAPS_DIR
    M=$(cd "$M" && pwd)
    export DARE_MAPS_DIR=$M
    [[ $DARE == */* ]] && DARE=$(cd "$(dirname "$DARE")" && pwd)/$(basename "$DARE")
    R=$(cd "$R" && pwd)
    cd "$R"
fi

# a stop signal waits for the running command (which saves and exits), so its row is written
trap 'echo "recipe: stop signal; the running step records its time and stops" >&2' TERM HUP INT

# step NAME ARGS...: `dare-jax ARGS...` once; a rerun skips it when FOLDER/done/NAME exists.
step() {
    local name=$1 t0=$SECONDS
    shift
    if [[ -n $DRY ]]; then
        echo "dare-jax $*"
        return
    fi
    if [[ -e $R/done/$name ]]; then
        echo "recipe: $name already done"
        return
    fi
    # a run of this step cut off with the host (no row written) left its last heartbeat: its row
    if [[ -s $R/running/$name ]]; then
        printf '%s\t%d\t%s\n' "$name" "$(< "$R/running/$name")" "cut off" >> "$R/times.tsv"
    fi
    mkdir -p "$R/running"
    echo 0 > "$R/running/$name"
    # the heartbeat: the step's time so far, every BEAT seconds, while the recipe lives
    (while sleep "$BEAT" && kill -0 $$ 2> /dev/null; do
        echo $((SECONDS - t0)) > "$R/running/$name.new" && mv "$R/running/$name.new" "$R/running/$name"
    done) &
    local beat=$!
    echo "recipe: $name: dare-jax $*"
    local rc=0
    "$DARE" "$@" || rc=$?
    kill $beat 2> /dev/null || true
    wait $beat 2> /dev/null || true
    printf '%s\t%d\t%s\n' "$name" $((SECONDS - t0)) "$([[ $rc == 0 ]] && echo done || echo "stopped ($rc)")" \
        >> "$R/times.tsv"
    rm -f "$R/running/$name"
    [[ $rc == 0 ]] || exit "$rc"
    touch "$R/done/$name"
}

CONFIG=cpu EPISODES=2400 BC_STEPS=16000 DAGGER_EPISODES=640 FT_STEPS=4000 DISTILL_STEPS=4000
BC_CHECKS=4000 FT_CHECKS=2000 WORKERS=2 STUDENT_ENC=2 EVAL_MAPS=100
if [[ -n ${DARE_RECIPE_SMOKE:-} ]]; then
    CONFIG=test EPISODES=8 BC_STEPS=20 DAGGER_EPISODES=4 FT_STEPS=10 DISTILL_STEPS=10 BC_CHECKS=0 FT_CHECKS=0 STUDENT_ENC=1
    EVAL_MAPS=2
fi

# the sampler the shipped files plan with: of 5 samples, the hop the hop head scores highest
# (hop-pick.md), initial noise x 0.5, temperature 1 from a node's 3rd visit
SAMPLER="--votes 5 --temperature 0.5 --hot-after 3 --pick head"
# plus a cross-entropy on the expert's current hop from the encoder's belief feature (hop-loss.md)
TRAIN_SET="prediction=sample augment=true diffusion_batch=4 hop_loss=0.1"

# 1. the ground-truth corpus: 2400 episodes on train maps 201-4000, random starts
step corpus demos --maps "$M" --skip-maps 200 --episodes $EPISODES --seed 0 --max-steps 256 --workers $WORKERS \
    --out "corpora/expert"
# 2. behaviour cloning from scratch: 16000 steps of 64 samples, four diffusion draws a sample,
#    the hop head's cross-entropy at weight 0.1
step bc train --data "corpora/expert" --out "runs/bc" --config $CONFIG --seed 0 --steps $BC_STEPS \
    --rollout-every $BC_CHECKS --resume --set $TRAIN_SET
step bc-export export "runs/bc" --out "weights/bc.npz" --which latest $SAMPLER
# 3. one DAgger round: the cloned policy drives 1..96 steps, the ground-truth planner finishes
#    each episode and only its steps are stored; fine-tune on both corpora
step dagger-corpus demos --maps "$M" --skip-maps 200 --episodes $DAGGER_EPISODES --seed 1 --max-steps 256 --workers $WORKERS \
    --first-episode 100000 --takeover "weights/bc.npz" --takeover-max 96 --out "corpora/dagger"
step dagger train --data "corpora/expert" "corpora/dagger" --out "runs/dagger" --config $CONFIG --seed 0 \
    --steps $FT_STEPS --lr 0.00025 --rollout-every $FT_CHECKS --init "weights/bc.npz" --resume \
    --set $TRAIN_SET warmup_steps=50
# 4. the teacher file, with the sampler defaults
step teacher-export export "runs/dagger" --out "weights/dare_cpu.npz" --which latest $SAMPLER
# 5. the one-step student: two of the teacher's four encoder layers (trained to its features)
#    and one of its four noise-model layers
step distill distill "weights/dare_cpu.npz" --ddim-steps 1 --teacher-steps 10 --noise-layers 1 --encoder-layers $STUDENT_ENC \
    --data "corpora/expert" --out "runs/student" --config $CONFIG --seed 0 --steps $DISTILL_STEPS --resume
step student-export export "runs/student" --out "weights/dare_cpu_1step.npz" --which latest $SAMPLER
# 6. the model cards: each file on the stand-ins (train maps 1-100, seed 0) beside the
#    weight-free planners, and this recipe, with its total time so far, as their Reproduce section
for who in teacher student; do
    w=weights/dare_cpu.npz
    [[ $who == student ]] && w=weights/dare_cpu_1step.npz
    step $who-eval evaluate --planners dare,tare,utility,optimal --weights "dare=$w" --maps "$M" --limit $EVAL_MAPS \
        --max-steps 256 --batch 50 --seed 0 --out "eval/$who" --resume
done
if [[ -z $DRY && ! -e $R/done/student-card ]]; then
    awk -F'\t' -v folder="$R" '{s += $2} END {
        printf "The output of the recipe `experiments/recipes/dare_cpu.sh`, from the authors'"'"' train maps (its one\n"
        printf "input) to this file: %.2f h on this machine before this card, the sum of its steps'"'"' times in\n", s / 3600
        printf "its `times.tsv`. Rerunning the same line resumes it after a stop.\n\n```bash\n"
        printf "DARE_MAPS_DIR=<the authors'"'"' train maps> experiments/recipes/dare_cpu.sh FOLDER\n```\n"
    }' "$R/times.tsv" > "$R/reproduce.md"
fi
step teacher-card export "runs/dagger" --out "weights/dare_cpu.npz" --which latest $SAMPLER \
    --eval-results "eval/teacher/results.json" --reproduce "reproduce.md"
step student-card export "runs/student" --out "weights/dare_cpu_1step.npz" --which latest $SAMPLER \
    --eval-results "eval/student/results.json" --reproduce "reproduce.md"

if [[ -z $DRY ]]; then
    awk -F'\t' '{s += $2} END {printf "recipe: done; %.2f h in all (times.tsv)\n", s / 3600}' \
        "$R/times.tsv"
fi
