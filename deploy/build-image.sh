#!/usr/bin/env bash
# Build the comix container image in one command, from what is on this machine (no registry):
#
#   bash deploy/build-image.sh            # → image comix:local (or $COMIX_IMAGE)
#
# It reuses the release binary at $CARGO_TARGET_DIR/release/comix (what CI already built) and
# builds it only when it is missing or predates the `probe` command the health checks use.
# The image is FROM scratch: the binary (stripped of symbols and debug info), the shared
# libraries ldd lists for it (glibc, libgcc_s, and the fontconfig/freetype/png chain that
# `comix plot` links), a minimal /etc, and configs/ at /configs. See deploy/Dockerfile.
set -euo pipefail
cd "$(dirname "$0")/.."
IMAGE="${COMIX_IMAGE:-comix:local}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/comix/target}"
BIN="$CARGO_TARGET_DIR/release/comix"

if [ ! -x "$BIN" ] || ! "$BIN" probe --help >/dev/null 2>&1; then
  echo "build-image: building $BIN"
  cargo build --release -p comix-deploy --bin comix --locked
fi
command -v docker >/dev/null || { echo "build-image: no docker client" >&2; exit 1; }

ctx="$(mktemp -d "${TMPDIR:-/tmp}/comix-image.XXXXXX")"
trap 'rm -rf "$ctx"' EXIT
root="$ctx/rootfs"
mkdir -p "$root/usr/local/bin" "$root/etc" "$root/tmp" "$root/runs" "$root/configs"
chmod 1777 "$root/tmp"

# The binary, without symbols (≈25 MB instead of ≈250 MB with debug info).
strip -o "$root/usr/local/bin/comix" "$BIN" 2>/dev/null || cp "$BIN" "$root/usr/local/bin/comix"
chmod 755 "$root/usr/local/bin/comix"

# Every shared library the dynamic loader resolves for it, at the same path, plus the loader.
libs=$(ldd "$BIN" | awk '$2 == "=>" && $3 ~ /^\// {print $3} $1 ~ /^\// {print $1}' | sort -u)
[ -n "$libs" ] || { echo "build-image: ldd found no libraries for $BIN (static?)" >&2; }
for lib in $libs; do
  mkdir -p "$root$(dirname "$lib")"
  cp -L "$lib" "$root$lib"
done

# Name resolution (Docker bind-mounts /etc/hosts and /etc/resolv.conf; glibc ≥ 2.34 has the
# files and dns NSS modules built in) and a user table for tools that look one up.
printf 'hosts: files dns\n' >"$root/etc/nsswitch.conf"
printf 'root:x:0:0:root:/:/usr/local/bin/comix\n' >"$root/etc/passwd"
printf 'root:x:0:\n' >"$root/etc/group"

cp -r configs/. "$root/configs/"
cp deploy/Dockerfile "$ctx/Dockerfile"

echo "build-image: context $(du -sh "$ctx" | cut -f1) ($(echo "$libs" | wc -w) libraries)"
# The classic builder: this engine has no BuildKit/buildx plugin, and FROM scratch needs none.
if ! DOCKER_BUILDKIT=0 docker build -t "$IMAGE" \
  --label "org.opencontainers.image.title=comix" \
  --label "org.opencontainers.image.revision=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)" \
  "$ctx" >"$ctx/build.log" 2>&1; then
  cat "$ctx/build.log" >&2
  echo "build-image: docker build failed" >&2
  exit 1
fi
size=$(docker image inspect -f '{{.Size}}' "$IMAGE")
echo "build-image: $IMAGE built ($((size / 1000000)) MB): $(docker run --rm "$IMAGE" --version)"
