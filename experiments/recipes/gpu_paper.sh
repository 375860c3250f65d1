#!/usr/bin/env bash
# The `paper` preset trained on one GPU for a fixed wall-clock budget, and what comes back
# to a CPU-only machine: the exported weights (in parts of at most 15 MiB: a device call
# returns at most 8 files of 16 MiB), the run's metrics and model card, its log, and
# summary.json (the device, the step's throughput on it, the training's status, the
# weights' SHA-256). The GPU image's JAX may be newer than the project's pin; `run` uses it
# as it is, and the log shows where it differs.
#
#   experiments/recipes/gpu_paper.sh pack CORPUS     # here: .gpu/ <- the corpus + the wheels the GPU machine lacks
#   experiments/recipes/gpu_paper.sh run OUT         # there, in the repository's root, with .gpu/ beside it
#   experiments/recipes/gpu_paper.sh unpack DIR W.npz   # here: join DIR's parts into W.npz (+ W.md), checked
#
# `run` measures the train step (`bench train`, synthetic data), sizes the schedule to the
# budget from it (steps = GPU_TRAIN_S x samples/s / batch, or GPU_STEPS), trains with the settings of the
# `cpu` recipe (x0 prediction, symmetry augmentation, four diffusion draws a sample; no
# closed-loop checks: the GPU machine has no maps), and exports the latest checkpoint with
# the shipped files' sampler. A stop at the budget's guard (SIGINT) saves a checkpoint first,
# so the export still has one. `run` needs nothing from the network: dare-jax comes from
# the repository (PYTHONPATH), the packages the machine lacks from .gpu/wheels/. At the
# defaults it takes about 8 minutes (the bench and two compiles, 240 s of training at most
# 360 s, the export), inside one 10-minute device call; summary.json says whether the
# guard stopped the training (train_status 124) and metrics.jsonl holds its real samples/s.
#
# The corpus: any `demos` output, e.g. the `cpu` recipe's ground-truth corpus
# (experiments/recipes/dare_cpu.sh FOLDER makes FOLDER/corpora/expert, 2400 episodes,
# 12 MB). `.gpu/` is ignored by git; a device run carries it.
#
# Environment: GPU_TRAIN_S training seconds (default 240); GPU_STEPS the schedule's steps
# (default: from the bench); GPU_BATCH samples a step (256);
# GPU_SEED (0); GPU_PYTHON the interpreter (python3); GPU_SMOKE=1 the same chain at toy
# scale (the `test` preset, 20 s, on any machine); GPU_DRY_RUN=1 prints the dare-jax
# commands of `run` (the step count from GPU_SPS samples/s, default 1000) instead of
# running them.
set -euo pipefail

usage() {
    echo "usage: experiments/recipes/gpu_paper.sh pack CORPUS | run OUT | unpack DIR WEIGHTS.npz" >&2
    exit 2
}
[[ $# -ge 2 ]] || usage
cmd=$1
PY=${GPU_PYTHON:-python3}
CONFIG=paper BATCH=${GPU_BATCH:-256} TRAIN_S=${GPU_TRAIN_S:-240} SEED=${GPU_SEED:-0} BENCH_STEPS=5
if [[ -n ${GPU_SMOKE:-} ]]; then
    CONFIG=test BATCH=${GPU_BATCH:-8} TRAIN_S=${GPU_TRAIN_S:-20} BENCH_STEPS=2
fi
# the settings of the `cpu` recipe's behaviour cloning (dare_cpu.sh) and the shipped sampler
TRAIN_SET="prediction=sample augment=true diffusion_batch=4 hop_loss=0.1"
BENCH_SET="--diffusion-batch 4 --hop-loss 0.1"  # the same draws and head, for `bench train`
SAMPLER="--votes 5 --temperature 0.5 --hot-after 3 --pick head"
WHEELS="tyro docstring-parser typeguard"  # the dependencies a JAX GPU image usually lacks

case $cmd in
pack)
    corpus=$2
    [[ -f $corpus/manifest.json ]] || { echo "gpu_paper.sh: $corpus is not a corpus folder (no manifest.json)" >&2; exit 1; }
    rm -rf .gpu
    mkdir -p .gpu/wheels
    cp -r "$corpus" .gpu/corpus
    pins=()
    for name in $WHEELS; do
        version=$("$PY" -m pip show "$name" 2>/dev/null | awk '/^Version:/ {print $2}')
        pins+=("$name${version:+==$version}")
    done
    "$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation py \
        -d .gpu/wheels "${pins[@]}"
    echo "gpu_paper.sh: .gpu/ holds the corpus ($(du -sh .gpu/corpus | cut -f1)) and ${pins[*]}"
    echo "gpu_paper.sh: on the GPU machine, carrying .gpu: experiments/recipes/gpu_paper.sh run \$OUT"
    ;;
run)
    out=$2
    if [[ -z ${GPU_DRY_RUN:-} && -z ${GPU_LOGGED:-} ]]; then
        [[ -f .gpu/corpus/manifest.json ]] || { echo "gpu_paper.sh: no .gpu/corpus here (run 'pack' first and carry .gpu)" >&2; exit 1; }
        mkdir -p "$out"
        # the whole run's output comes back too: the same run, its output through tee
        GPU_LOGGED=1 bash "$0" run "$out" 2>&1 | tee "$out/run.log"
        exit "${PIPESTATUS[0]}"
    fi
    run=${TMPDIR:-/tmp}/dare-gpu-run
    dare() {
        if [[ -n ${GPU_DRY_RUN:-} ]]; then
            echo "dare-jax $*"
        else
            echo "gpu_paper.sh: dare-jax $*" >&2
            "$PY" -m dare_jax "$@"
        fi
    }
    if [[ -z ${GPU_DRY_RUN:-} ]]; then
        export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
        if compgen -G ".gpu/wheels/*.whl" > /dev/null; then
            site=${TMPDIR:-/tmp}/dare-gpu-site
            "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$site" \
                .gpu/wheels/*.whl
            export PYTHONPATH="$PYTHONPATH:$site"
        fi
        work=${TMPDIR:-/tmp}/dare-gpu-work
        rm -rf "$run" "$work"
        mkdir -p "$work"
        { nvidia-smi -L 2>&1 || true; "$PY" -c "import jax; print('jax', jax.__version__, jax.devices())"; } \
            > "$work/device.txt" 2>&1
    fi
    # throughput of the full train step at this batch, compile excluded
    if [[ -n ${GPU_DRY_RUN:-} ]]; then
        sps=${GPU_SPS:-1000}
        dare bench train --config $CONFIG --batch "$BATCH" --steps $BENCH_STEPS $BENCH_SET --seed "$SEED" --json
    else
        dare bench train --config $CONFIG --batch "$BATCH" --steps $BENCH_STEPS $BENCH_SET --seed "$SEED" --json \
            > "$work/bench_train.json"
        sps=$("$PY" -c "import json, sys; print(json.load(open(sys.argv[1]))['samples_per_s'])" "$work/bench_train.json")
    fi
    steps=${GPU_STEPS:-$("$PY" -c "import sys; print(max(1, int(float(sys.argv[1]) * float(sys.argv[2]) / float(sys.argv[3]))))" \
        "$TRAIN_S" "$sps" "$BATCH")}
    # a schedule of this length: warm-up over its first 5% (the preset's 2000 steps are for
    # 150 000), validation and a checkpoint every quarter
    quarter=$(( steps / 4 > 0 ? steps / 4 : 1 ))
    TRAIN_SET="$TRAIN_SET warmup_steps=$(( steps / 20 > 0 ? steps / 20 : 1 )) val_every=$quarter ckpt_every=$quarter"
    rc=0
    if [[ -n ${GPU_DRY_RUN:-} ]]; then
        dare train --data .gpu/corpus --out "$run" --config $CONFIG --batch "$BATCH" --steps "$steps" --seed "$SEED" \
            --rollout-every 0 --set $TRAIN_SET
    else
        # the guard: the budget plus the compile and a margin; SIGINT makes the run save and
        # stop (a minute later, SIGKILL: the export then reads the last quarter's checkpoint)
        timeout -s INT -k 60 $((TRAIN_S + 120)) \
            "$PY" -m dare_jax train --data .gpu/corpus --out "$run" --config $CONFIG --batch "$BATCH" --steps "$steps" \
            --seed "$SEED" --rollout-every 0 --set $TRAIN_SET || rc=$?
        echo "gpu_paper.sh: train ended with status $rc ($steps steps planned at $sps samples/s)" >&2
    fi
    dare export "$run" --out "$run/paper.npz" --which latest $SAMPLER
    if [[ -z ${GPU_DRY_RUN:-} ]]; then
        split -b 15M -d "$run/paper.npz" "$out/paper.npz.part-"
        cp "$run/paper.md" "$out/paper.md"
        cp "$run/metrics.jsonl" "$out/metrics.jsonl"
        "$PY" - "$work" "$run/paper.npz" "$rc" "$steps" "$TRAIN_S" "$BATCH" > "$out/summary.json" <<'PY'
import hashlib, json, sys
work, weights, rc, steps, train_s, batch = sys.argv[1:]
print(json.dumps({"train_status": int(rc), "planned_steps": int(steps), "train_s": int(train_s), "batch": int(batch),
                  "bench": json.load(open(f"{work}/bench_train.json")),
                  "device": open(f"{work}/device.txt").read().splitlines(),
                  "sha256": hashlib.sha256(open(weights, "rb").read()).hexdigest()}, indent=1))
PY
        ls -l "$out"
    fi
    ;;
unpack)
    dir=$2 weights=$3
    compgen -G "$dir/paper.npz.part-*" > /dev/null || { echo "gpu_paper.sh: $dir holds no paper.npz.part-* files" >&2; exit 1; }
    [[ -f $dir/summary.json ]] || { echo "gpu_paper.sh: $dir has no summary.json (its checksum)" >&2; exit 1; }
    cat "$dir"/paper.npz.part-* > "$weights"
    want=$("$PY" -c "import json, sys; print(json.load(open(sys.argv[1])).get('sha256', ''))" "$dir/summary.json")
    got=$(sha256sum "$weights" | cut -d' ' -f1)
    if [[ $want != "$got" ]]; then
        rm -f "$weights"
        echo "gpu_paper.sh: the joined parts do not match the checksum in $dir/summary.json (a part is missing or cut short)" >&2
        exit 1
    fi
    [[ -f $dir/paper.md ]] && cp "$dir/paper.md" "${weights%.npz}.md"
    echo "gpu_paper.sh: $weights ($(du -h "$weights" | cut -f1)), checksum matches"
    ;;
*)
    usage
    ;;
esac
