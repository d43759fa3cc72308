#!/usr/bin/env bash
# Builds the Flotilla container image from `scratch`, with no registry: the release
# binaries of every service plus the shared libraries `ldd` says they need.
#
#   scripts/build-images.sh                 # cargo build --release, then image flotilla:local
#   scripts/build-images.sh --tag NAME:TAG  # another tag (the compose file reads FLOTILLA_IMAGE)
#   scripts/build-images.sh --no-build      # use the binaries already in target/release
#   scripts/build-images.sh --profile debug # the debug binaries instead (the test script's
#                                           # image: the same code, one profile to build)
#
# One image holds every service; docker-compose picks the binary per container.
set -euo pipefail
cd "$(dirname "$0")/.."

tag=flotilla:local
build=1
profile=release
while [[ $# -gt 0 ]]; do
    case "$1" in
        --tag) tag="${2:?--tag needs NAME:TAG}"; shift 2 ;;
        --no-build) build=0; shift ;;
        --profile)
            profile="${2:?--profile needs release or debug}"; shift 2
            [[ $profile == release || $profile == debug ]] || {
                echo "build-images.sh: --profile is release or debug, not '$profile'" >&2
                exit 2
            } ;;
        -h|--help) sed -n '2,12p' "$0"; exit 0 ;;
        *) echo "build-images.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
done

binaries=(flotilla flotilla-plant flotilla-leader flotilla-follower flotilla-recorder flotilla-analysis flotilla-live)
target_dir="${CARGO_TARGET_DIR:-target}"
if [[ $build == 1 ]]; then
    # The same commands as scripts/up.sh and the tests, so each profile is built once.
    if [[ $profile == release ]]; then
        cargo build --release --workspace --bins --locked
    else
        cargo build --workspace --bins --locked
    fi
fi
for b in "${binaries[@]}"; do
    [[ -x "$target_dir/$profile/$b" ]] || {
        echo "build-images.sh: $target_dir/$profile/$b is missing: run without --no-build" >&2
        exit 1
    }
done

context="$target_dir/docker-context"
rm -rf "$context"
mkdir -p "$context/rootfs/usr/local/bin" "$context/rootfs/recordings" "$context/rootfs/tmp" \
    "$context/rootfs/etc/flotilla/scenarios"
cp deploy/docker/Dockerfile "$context/"
for b in "${binaries[@]}"; do
    # Stripped: the image carries no debug info (the host's target/ keeps it).
    strip -o "$context/rootfs/usr/local/bin/$b" "$target_dir/$profile/$b"
done
cp scenarios/*.toml "$context/rootfs/etc/flotilla/scenarios/"
# Every library a binary links, at the path the dynamic loader looks for it.
libraries=$(for b in "${binaries[@]}"; do ldd "$target_dir/$profile/$b"; done \
    | grep -o '/[^ ]*' | sort -u)
for lib in $libraries; do
    mkdir -p "$context/rootfs$(dirname "$lib")"
    cp -L "$lib" "$context/rootfs$lib"
done
# Name resolution inside the container (Docker's DNS for service names) and a user table.
printf 'hosts: files dns\n' > "$context/rootfs/etc/nsswitch.conf"
printf 'root:x:0:0:root:/:/usr/local/bin/flotilla\n' > "$context/rootfs/etc/passwd"
chmod 1777 "$context/rootfs/tmp"

revision=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)
log="$context/docker-build.log"
# The classic builder needs nothing from a registry for a `FROM scratch` image.
if ! DOCKER_BUILDKIT=0 docker build --label "org.opencontainers.image.revision=$revision" \
    --label "org.opencontainers.image.title=flotilla" -t "$tag" "$context" >"$log" 2>&1; then
    cat "$log" >&2
    echo "build-images.sh: docker build failed" >&2
    exit 1
fi
echo "built $tag ($(docker image inspect -f '{{.Size}}' "$tag" | awk '{printf "%.1f MB", $1/1e6}'), revision $revision)"
