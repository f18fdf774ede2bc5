#!/usr/bin/env bash
# The long fuzz campaign (issue 13 §2): builds the workspace in release, runs `cfi2p-fuzz` on
# every target (one process each, so that an input that aborts the process, e.g. a refused
# multi-GiB allocation, costs only its own target's row), and prints one table: cases, ok,
# errors, crashes, hangs, over-allocations, peak allocation and the slowest case per target,
# then every finding with its replay command.
#
#   scripts/fuzz-campaign.sh                        # 20 000 mutated cases per target
#   CASES=5000 scripts/fuzz-campaign.sh --target npy --target png
#   SECONDS_PER_TARGET=60 scripts/fuzz-campaign.sh  # time-bounded instead
#   SEED=0x1234 CRASH_DIR=/tmp/crashes scripts/fuzz-campaign.sh
#
# Findings are written to $CRASH_DIR/<target>/<seed>/ (default target/fuzz-crashes); replay one
# with `target/release/cfi2p-fuzz --target <target> --replay <seed>` (or --replay-dir <folder>).
set -euo pipefail
cd "$(dirname "$0")/.."

# the whole workspace: building one package alone resolves other features and rebuilds Burn
cargo build --release --workspace --all-targets

fuzz=target/release/cfi2p-fuzz
crash_dir=${CRASH_DIR:-target/fuzz-crashes}
args=(--seed "${SEED:-0x13f022}" --crash-dir "$crash_dir")
if [[ -n "${SECONDS_PER_TARGET:-}" ]]; then
    args+=(--seconds "$SECONDS_PER_TARGET")
    [[ -n "${CASES:-}" ]] && args+=(--cases "$CASES")
else
    args+=(--cases "${CASES:-20000}")
fi

# targets: the --target arguments given, else all
targets=()
while [[ $# -gt 0 ]]; do
    case "$1" in
        --target) targets+=("$2"); shift 2 ;;
        *) echo "unknown argument $1 (only --target NAME)" >&2; exit 2 ;;
    esac
done
if [[ ${#targets[@]} -eq 0 ]]; then
    mapfile -t targets < <("$fuzz" --list | grep -v '^ ' | cut -d: -f1)
fi

out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
failed=0
for t in "${targets[@]}"; do
    echo "fuzzing $t ..." >&2
    if ! "$fuzz" --target "$t" "${args[@]}" >"$out/$t.out" 2>"$out/$t.err"; then
        failed=1
        if ! grep -q "^| $t" "$out/$t.out"; then
            # the process died (abort, stack overflow): its stderr names the case
            echo "| $t | aborted: $(grep -m1 -E 'cfi2p-fuzz: refused|overflowed its stack|memory allocation' "$out/$t.err" || tail -n1 "$out/$t.err") |" >"$out/$t.out"
        fi
    fi
done

echo
echo "| target | cases | ok | errors | crashes | hangs | over-alloc | broken | peak alloc (input) | slowest ms | slowest seed | s |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|"
for t in "${targets[@]}"; do grep -E "^\| $t( |\()" "$out/$t.out" || true; done
echo
for t in "${targets[@]}"; do grep -E '^- ' "$out/$t.out" || true; done
if [[ $failed -ne 0 ]]; then
    echo "findings: inputs under $crash_dir" >&2
    exit 1
fi
