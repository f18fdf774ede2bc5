#!/usr/bin/env bash
# One-command device check for a short GPU window (issue 14 §2).
#
#   scripts/device-check.sh OUT.json [--quick]
#
# From a clean checkout, within a hard wall-clock budget (CFI2P_DEVICE_CHECK_BUDGET_S, default
# 600 s, the build included), for each of wgpu and cuda that builds and finds a device:
#   - the device (and `nvidia-smi -L` / `vulkaninfo --summary` where those exist);
#   - the flex-consistency test, at the official sizes (parity fixtures) unless --quick;
#   - the GPU training test (test-tiny coarse + fine on the GPU against flex);
#   - the model benchmark (eval forward + extraction at B = 1, coarse step + Adam at B = 8,
#     medians after a warm-up; skipped with --quick);
#   - 100 coarse steps of configs/kitti-seq04.toml through the trainer: samples/s, the loss
#     trend, device -> host reads per step, device memory (--quick: 4 steps of test-tiny);
#   - the data-parallel tests (tests/tests/data_parallel.rs): the one-device data-parallel path
#     against the plain loop on every backend; with >= 2 cuda devices, two replicas against one
#     device and a two-device run that checkpoints once and resumes.
# Everything it does is written to OUT.json, including what failed, timed out or was skipped
# and why; the script itself exits 0 unless it cannot write OUT.json. Nothing needs a GPU:
# on a machine without one, wgpu runs on lavapipe (apt-get install mesa-vulkan-drivers
# libvulkan1) and cuda records why it is unavailable. --quick is for lavapipe, where the
# official sizes take minutes.
set -uo pipefail

out=${1:?usage: scripts/device-check.sh OUT.json [--quick]}
quick=false
[[ ${2:-} == --quick ]] && quick=true
[[ $# -le 2 && ( -z ${2:-} || ${2:-} == --quick ) ]] || { echo "usage: scripts/device-check.sh OUT.json [--quick]" >&2; exit 2; }
case $out in /*) ;; *) out=$PWD/$out ;; esac
: > "$out" || { echo "cannot write $out" >&2; exit 1; }

cd "$(dirname "$0")/.."
budget=${CFI2P_DEVICE_CHECK_BUDGET_S:-600}
t0=$(date +%s)
left() { echo $(( budget - ($(date +%s) - t0) )); }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

# JSON string of a text (quotes, backslashes, control characters escaped)
jstr() {
    printf '%s' "$1" | sed -e 's/\\/\\\\/g' -e 's/"/\\"/g' -e 's/\t/\\t/g' -e 's/\r//g' \
        | awk 'BEGIN { printf "\"" } NR > 1 { printf "\\n" } { printf "%s", $0 } END { printf "\"" }'
}
# JSON array of a file's lines
jlines() {
    local first=true
    printf '['
    while IFS= read -r line; do
        $first || printf ','
        first=false
        jstr "$line"
    done < "$1"
    printf ']'
}

# Runs a step under the remaining budget (at most $2 seconds of the default 600 s budget,
# scaled with the budget: a machine given longer, such as lavapipe on 2 cores, gives every step
# proportionally longer). Sets step_status (ok, failed, timeout, skipped) and step_seconds; the
# output is in $work/$1.log.
run_step() {
    local name=$1 cap=$(( $2 * budget / 600 ))
    shift 2
    local limit
    limit=$(left)
    (( limit > cap )) && limit=$cap
    if (( limit < 20 )); then
        step_status=skipped
        step_seconds=0
        echo "budget spent" > "$work/$name.log"
        return
    fi
    local s=$(date +%s)
    timeout --kill-after=10 "$limit" "$@" > "$work/$name.log" 2>&1
    local rc=$?
    step_seconds=$(( $(date +%s) - s ))
    case $rc in
        0) step_status=ok ;;
        124 | 137) step_status=timeout ;;
        *) step_status=failed ;;
    esac
    echo "[$name] $step_status in ${step_seconds}s"
}

# a record of one step: name, status, seconds, the last lines of its output
record() {
    local name=$1
    printf '{"name":%s,"status":"%s","seconds":%s,"tail":' "$(jstr "$name")" "$step_status" "$step_seconds"
    tail -n 15 "$work/$name.log" > "$work/$name.tail"
    jlines "$work/$name.tail"
    printf '}'
}

# --- the machine --------------------------------------------------------------------------
tool() { command -v "$1" > /dev/null && "$@" 2>&1 | head -n 40 || echo "$1: not found"; }
tool nvidia-smi -L > "$work/nvidia-smi.txt"
tool vulkaninfo --summary > "$work/vulkaninfo.txt"
n_cuda_devices=$(grep -c '^GPU [0-9]' "$work/nvidia-smi.txt" || true)

export CFI2P_SHARED=${CFI2P_SHARED:-$(cd .. && pwd)/shared}
steps_json=()
backends_json=()
dp_json=()

# CFI2P_DEVICE_CHECK_BACKENDS narrows the list (e.g. "wgpu" where cuda is known not to build).
# CFI2P_DEVICE_CHECK_TARGET (default target-device) prefixes the build folders, <prefix>-wgpu
# and <prefix>-cuda: pointing it at an earlier build's prefix reuses its compiled Burn crates.
for backend in ${CFI2P_DEVICE_CHECK_BACKENDS:-wgpu cuda}; do
    case $backend in wgpu | cuda) ;; *) echo "unknown backend $backend (wgpu, cuda)" >&2; exit 2 ;; esac
    # one target folder per backend: the feature sets differ, and they would rebuild each other
    export CARGO_TARGET_DIR=${CFI2P_DEVICE_CHECK_TARGET:-target-device}-$backend
    # the same packages and features in every cargo call, so none of them rebuilds
    base=(cargo test --release -p cfi2p-model -p cfi2p-train -p cfi2p-tests
          --features "cfi2p-model/$backend,cfi2p-train/$backend,cfi2p-tests/$backend")
    run_step "build-$backend" 480 "${base[@]}" --no-run
    steps_json+=("$(record "build-$backend")")
    if [[ $step_status != ok ]]; then
        backends_json+=("$(printf '"%s":{"built":false}' "$backend")")
        continue
    fi
    export CFI2P_GPU_BACKEND=$backend
    examples=$CARGO_TARGET_DIR/release/examples

    if $quick; then
        run_step "train-$backend" 240 "$examples/device_check" --backend "$backend" \
            --config configs/test-tiny.toml --steps 4 --out "$work/train-$backend.json"
    else
        run_step "train-$backend" 240 "$examples/device_check" --backend "$backend" \
            --config configs/kitti-seq04.toml --steps 100 --out "$work/train-$backend.json"
    fi
    steps_json+=("$(record "train-$backend")")
    train=$(cat "$work/train-$backend.json" 2>/dev/null || echo null)
    [[ -n $train ]] || train=null
    # no device: nothing else can run. A training run that failed or ran out of time says
    # nothing about the other checks, which still run.
    if grep -q '"available": false' <<< "$train"; then
        backends_json+=("$(printf '"%s":{"built":true,"train":%s}' "$backend" "$train")")
        continue
    fi

    consistency=("${base[@]}" --test gpu_consistency)
    $quick || consistency+=(-- --include-ignored)
    run_step "consistency-$backend" 240 "${consistency[@]}"
    steps_json+=("$(record "consistency-$backend")")

    run_step "training-test-$backend" 180 "${base[@]}" --test gpu_training
    steps_json+=("$(record "training-test-$backend")")

    # the data-parallel path with one device against the plain loop; with >= 2 cuda
    # devices also the two-replica step against one device, and a two-device run + resume
    run_step "data-parallel-$backend" 180 "${base[@]}" --test data_parallel -- --nocapture
    steps_json+=("$(record "data-parallel-$backend")")
    dp_json+=("$(printf '"%s":{"status":"%s","seconds":%s}' "$backend" "$step_status" "$step_seconds")")

    bench=null
    if ! $quick; then
        run_step "bench-$backend" 240 "$examples/bench" --backend "$backend" --train-batches 1,8 --runs 3
        steps_json+=("$(record "bench-$backend")")
        bench=$(jlines "$work/bench-$backend.log")
    fi
    backends_json+=("$(printf '"%s":{"built":true,"train":%s,"bench":%s}' "$backend" "$train" "$bench")")
done

# which tests of data_parallel.rs ran on the hardware: the two-device ones need >= 2 cuda
# devices and skip (one line in the step's tail) otherwise
dp='{"cuda_devices":'$n_cuda_devices',"two_device_tests":"'$( (( n_cuda_devices >= 2 )) && echo run || echo "skipped: fewer than 2 cuda devices")'","by_backend":{'$(IFS=,; echo "${dp_json[*]}")'}}'

join() { local IFS=,; echo "$*"; }
{
    printf '{\n"script":"scripts/device-check.sh","quick":%s,"budget_s":%s,"elapsed_s":%s,\n' \
        "$quick" "$budget" $(( $(date +%s) - t0 ))
    printf '"commit":%s,"host":%s,"cores":%s,\n' "$(jstr "$(git rev-parse HEAD 2>/dev/null || echo unknown)")" \
        "$(jstr "$(uname -srm)")" "$(nproc)"
    printf '"nvidia_smi":%s,\n"vulkaninfo":%s,\n' "$(jlines "$work/nvidia-smi.txt")" "$(jlines "$work/vulkaninfo.txt")"
    printf '"backends":{%s},\n' "$(join "${backends_json[@]}")"
    printf '"data_parallel":%s,\n' "$dp"
    printf '"steps":[\n%s\n]\n}\n' "$(join "${steps_json[@]}")"
} > "$out"
echo "device check written to $out ($(( $(date +%s) - t0 )) s)"
