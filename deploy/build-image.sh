#!/usr/bin/env bash
# Build the `rci:local` image with no registry: the project's release binaries and exactly the
# shared libraries they load (found with ldd, libtorch included), copied into a bare image
# (FROM scratch). Libraries keep their absolute paths, so the binaries' baked-in rpath to the
# libtorch cache works unchanged inside the container. libtorch_cuda is not copied: the image
# runs on the CPU (rci-nn loads CUDA only where it is present).
set -euo pipefail
cd "$(dirname "$0")/.."

read -r -a BINS <<< "${RCI_IMAGE_BINS:-rci rci-coordinator rci-actor rci-redistributor rci-learner rci-probe}"
TAG=${RCI_IMAGE:-rci:local}
# release (default) or dev: `make test` uses the dev binaries it builds anyway.
PROFILE=${RCI_IMAGE_PROFILE:-release}
STAGE=${RCI_IMAGE_STAGE:-$HOME/.cache/rci/image-stage}

bash scripts/setup.sh
# Only the services this checkout has.
present=()
for b in "${BINS[@]}"; do [ -d "services/$b" ] && present+=("$b"); done
BINS=("${present[@]}")
# `--bin` without `-p`: features resolved over the whole workspace, the same build other
# scripts (fuzz seeds) reuse
pkgs=()
for b in "${BINS[@]}"; do pkgs+=(--bin "$b"); done
target=${CARGO_TARGET_DIR:-target}
if [ "$PROFILE" = dev ]; then
  cargo build "${pkgs[@]}"
  out="$target/debug"
else
  cargo build --release "${pkgs[@]}"
  out="$target/release"
fi

rm -rf "$STAGE"
mkdir -p "$STAGE/rootfs/usr/local/bin" "$STAGE/rootfs/tmp" "$STAGE/rootfs/data" "$STAGE/rootfs/etc"
chmod 1777 "$STAGE/rootfs/tmp"
for b in "${BINS[@]}"; do
  cp "$out/$b" "$STAGE/rootfs/usr/local/bin/"
  # Debug info is most of a binary's size and nothing a container needs.
  if command -v strip >/dev/null; then strip --strip-debug "$STAGE/rootfs/usr/local/bin/$b"; fi
done
# The merged-/usr symlinks of a Debian userland (/lib -> usr/lib, ...), so both spellings of
# a library path resolve.
for l in /lib64 /lib /bin /sbin; do
  if [ -L "$l" ]; then
    mkdir -p "$STAGE/rootfs/usr/$(basename "$(readlink "$l")")"
    ln -sfn "$(readlink "$l")" "$STAGE/rootfs$l"
  fi
done
# Every library any binary loads, at its real path; plus the dynamic loader.
for b in "${BINS[@]}"; do
  ldd "$out/$b" | awk '$3 ~ /^\// {print $3} $1 ~ /^\// {print $1}'
done | sort -u | while read -r lib; do
  real=$(realpath "$lib")
  cp --parents "$real" "$STAGE/rootfs/"
  # Keep the soname the loader asks for, next to the real file.
  if [ "$(dirname "$real")/$(basename "$lib")" != "$real" ]; then
    ln -sf "$(basename "$real")" "$STAGE/rootfs$(dirname "$real")/$(basename "$lib")"
  fi
  # And the path ldd printed, when it differs (e.g. /lib vs /usr/lib, or ../ components).
  norm=$(realpath -s "$lib")
  if [ "$norm" != "$real" ] && [ ! -e "$STAGE/rootfs$norm" ]; then
    mkdir -p "$STAGE/rootfs$(dirname "$norm")"
    ln -sf "$real" "$STAGE/rootfs$norm"
  fi
done
echo "root:x:0:0:root:/root:/nonexistent" > "$STAGE/rootfs/etc/passwd"
echo "root:x:0:" > "$STAGE/rootfs/etc/group"
cat > "$STAGE/Dockerfile" <<'DOCKER'
FROM scratch
COPY rootfs/ /
ENV RUST_LOG=info
WORKDIR /data
ENTRYPOINT ["/usr/local/bin/rci"]
DOCKER
docker build -q -t "$TAG" "$STAGE"
echo "built $TAG ($(docker image inspect "$TAG" --format '{{.Size}}' | awk '{printf "%.0f MB", $1/1e6}'))"
