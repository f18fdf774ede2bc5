#!/usr/bin/env bash
# Builds the `cuda` feature where GitHub is unreachable (issue 14 §1), as root.
#
#   scripts/build-cuda-offline.sh [CARGO ARGS...]   (default: the device check's packages, --no-run)
#
# cubecl-cuda 0.11 always links cubecl-llvm, whose build script downloads the tracel LLVM 23.1
# bundle from GitHub. The bundler skips the download when its install folder
# (~/.local/share/tracel/tracel-llvm-23.1.0-4) holds a `.tracel-llvm-installed` sentinel, and
# then only runs that folder's bin/llvm-config. Debian sid packages LLVM 23.1 (llvm-23-dev, with
# static libraries), but for sid's glibc, so this script:
#   1. bootstraps a Debian sid chroot (debootstrap, from deb.debian.org) outside the checkout,
#      at $CFI2P_SID_ROOT (default ../sid-root);
#   2. installs llvm-23-dev, libpolly-23-dev (llvm-config lists Polly), the -dev packages of its
#      system libraries and a C/C++ compiler;
#   3. points the tracel folder at /usr/lib/llvm-23 and writes the sentinel;
#   4. links liblibz3.so -> libz3.so: llvm-config names z3 by path, which the bundler turns into
#      the library name `libz3`;
#   5. bind-mounts this checkout and the host's rustup and cargo folders, and runs cargo inside
#      the chroot (target folder: target-cuda-offline).
# The binaries it builds are for sid's glibc, so they run in the chroot (or on a newer host).
set -euo pipefail
[[ $(id -u) == 0 ]] || { echo "needs root (debootstrap, chroot, mount)" >&2; exit 2; }
cd "$(dirname "$0")/.."
repo=$PWD
root=${CFI2P_SID_ROOT:-$repo/../sid-root}
root=$(mkdir -p "$root" && cd "$root" && pwd)
apt_opts=(-o Acquire::Check-Valid-Until=false)

if [[ ! -x $root/usr/bin/apt-get ]]; then
    command -v debootstrap > /dev/null || apt-get install -y --no-install-recommends debootstrap
    debootstrap --variant=minbase --include=ca-certificates sid "$root" http://deb.debian.org/debian
fi
cp /etc/resolv.conf "$root/etc/resolv.conf"
mounted=()
bind() {
    mkdir -p "$root$2"
    mountpoint -q "$root$2" || { mount --bind "$1" "$root$2"; mounted+=("$root$2"); }
}
cleanup() { for m in "${mounted[@]}"; do umount "$m" || true; done; }
trap cleanup EXIT
bind /dev /dev
mountpoint -q "$root/proc" || { mount -t proc proc "$root/proc"; mounted+=("$root/proc"); }
bind "$HOME/.rustup" /root/.rustup
bind "$HOME/.cargo" /root/.cargo
bind "$repo" /src

if [[ ! -x $root/usr/lib/llvm-23/bin/llvm-config || ! -f $root/usr/lib/llvm-23/lib/libPolly.a ]]; then
    chroot "$root" apt-get "${apt_opts[@]}" update
    chroot "$root" env DEBIAN_FRONTEND=noninteractive apt-get "${apt_opts[@]}" install -y \
        --no-install-recommends llvm-23-dev libpolly-23-dev libzstd-dev zlib1g-dev libxml2-dev \
        gcc g++ libc6-dev pkg-config make
fi
mkdir -p "$root/root/.local/share/tracel"
ln -sfn /usr/lib/llvm-23 "$root/root/.local/share/tracel/tracel-llvm-23.1.0-4"
# only when missing: the bundler's build script reruns whenever the sentinel's mtime changes,
# and with it cubecl-llvm and everything above it (over an hour here)
sentinel=$root/usr/lib/llvm-23/.tracel-llvm-installed
[[ -f $sentinel ]] || touch "$sentinel"
ln -sfn libz3.so "$root/usr/lib/x86_64-linux-gnu/liblibz3.so"

args=("$@")
if (( ${#args[@]} == 0 )); then
    args=(test --release -p cfi2p-model -p cfi2p-train -p cfi2p-tests
          --features cfi2p-model/cuda,cfi2p-train/cuda,cfi2p-tests/cuda --no-run)
fi
chroot "$root" /usr/bin/env PATH=/root/.cargo/bin:/usr/bin:/bin HOME=/root \
    CARGO_TARGET_DIR=/src/target-cuda-offline bash -c 'cd /src && cargo "$@"' cargo "${args[@]}"
