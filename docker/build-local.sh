#!/usr/bin/env bash
# Builds the CPML images without any registry: release binaries on the host (or the ones in
# BIN_DIR), the shared libraries they load (from ldd), an empty base (docker/Dockerfile.local).
#   docker/build-local.sh            # cargo build --release, then the images cpml/<target>:local
#   docker/build-local.sh BIN_DIR    # use binaries built elsewhere (e.g. target/debug)
# CPML_IMAGE_TAG sets the tag (default: local), as docker-compose.yml reads it.
set -euo pipefail
tag="${CPML_IMAGE_TAG:-local}"
root="$(cd "$(dirname "$0")/.." && pwd)"
bins=(cpml fusion-server robot-agent netem)
if [ $# -ge 1 ]; then
  bin_dir="$(cd "$1" && pwd)"
else
  (cd "$root" && cargo build --release --locked -p cpml -p fusion-server -p robot-agent -p netem-node --bins)
  bin_dir="$root/target/release"
fi
ctx="$(mktemp -d)"
trap 'rm -rf "$ctx"' EXIT
mkdir -p "$ctx/rootfs/usr/local/bin" "$ctx/rootfs/tmp" "$ctx/rootfs/data" "$ctx/rootfs/etc/cpml"
chmod 1777 "$ctx/rootfs/tmp"
for b in "${bins[@]}"; do
  [ -x "$bin_dir/$b" ] || { echo "build-local.sh: $bin_dir/$b is missing" >&2; exit 2; }
  cp "$bin_dir/$b" "$ctx/rootfs/usr/local/bin/"
done
# glibc ≥ 2.34 resolves host names without NSS plug-ins, so ldd's list is all they load
for b in "${bins[@]}"; do ldd "$bin_dir/$b"; done | awk '/=> \//{print $3} /^[[:space:]]*\//{print $1}' | sort -u |
  while read -r lib; do
    mkdir -p "$ctx/rootfs$(dirname "$lib")"
    cp -L "$lib" "$ctx/rootfs$lib"
  done
printf 'hosts: files dns\n' > "$ctx/rootfs/etc/nsswitch.conf"
cp "$root/docker/Dockerfile.local" "$ctx/Dockerfile"
for target in router fusion-server robot-agent netem; do
  docker build --quiet --target "$target" -t "cpml/$target:$tag" "$ctx" > /dev/null
  echo "built cpml/$target:$tag ($(docker image inspect --format '{{.Size}}' "cpml/$target:$tag" | awk '{printf "%.1f MB", $1/1e6}'))"
done
