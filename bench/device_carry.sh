#!/usr/bin/env bash
# Builds, once per checkout, the git-ignored files every device call carries: .whl (cp312
# wheels of what the device image lacks, ~38 MB) and .gl (the GL loaders for EGL rendering).
# Then name both in a run's carry: [".whl", ".gl"] (bench/device_env.sh installs them there).
# The packages this project pins in pyproject.toml travel at those pins, so the device runs
# the versions tested here; the rest (mujoco-mjx's and brax's needs) at the versions below.
# imageio-ffmpeg (68 MB) would push the carry past the 64-MiB limit, so evals there write GIFs.
# Usage: bash bench/device_carry.sh         (--list prints the wheels' pins and does nothing)
set -euo pipefail
cd "$(dirname "$0")/.."
PINNED="mujoco mujoco-mjx brax ml-collections tensorboardX tyro"
EXTRA="trimesh==5.2.5 jaxopt==0.8.5 glfw==2.11.1 pyopengl==4.0.0 docstring_parser==0.18.0 typeguard==4.7.0"
# shellcheck disable=SC2086
pins=$(python3 scripts/pins.py $PINNED)
if [[ ${1:-} == --list ]]; then
  printf '%s\n' $pins $EXTRA
  exit 0
fi
exclude=$(git rev-parse --git-path info/exclude)
mkdir -p "$(dirname "$exclude")"
for d in /.whl/ /.gl/; do grep -qxF "$d" "$exclude" 2>/dev/null || echo "$d" >> "$exclude"; done

plat=()
for n in 17 24 27 28 31 34 35; do plat+=(--platform "manylinux_2_${n}_x86_64"); done
rm -rf .whl.tmp && mkdir .whl.tmp
# shellcheck disable=SC2086
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  "${plat[@]}" --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl.tmp $pins $EXTRA
rm -rf .whl && mv .whl.tmp .whl

o=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64)
mkdir -p /tmp/amd64/partial && apt-get "${o[@]}" update -qq
rm -rf .gl.tmp && mkdir .gl.tmp
(cd .gl.tmp && apt-get "${o[@]}" download -qq libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
rm -rf .gl && mv .gl.tmp .gl

mib=$(du -sm .whl .gl | awk '{s += $1} END {print s}')
echo "[device_carry] .whl: $(find .whl -type f -name '*.whl' | wc -l) wheels, .gl: $(find .gl -type f -name '*.deb' | wc -l) debs, ${mib} MiB (the carry's limit is 64 MiB with the working tree)"
(( mib < 60 )) || { echo "[device_carry] ${mib} MiB leaves no room for the working tree" >&2; exit 1; }
