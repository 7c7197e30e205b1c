#!/usr/bin/env bash
# Builds the folders that benchmarks/gpu_session.sh carries to the GPU box (which has torch and Triton but not the
# simulator): .whl (Meta-World + MuJoCo + their pure-Python needs + diffusers, for CPython 3.12) and .whl_gpu
# (diffusers alone, for kernel-only calls). Both are ignored by git (.git/info/exclude).
#
# The box takes at most 64 MiB of working tree per call, checkout included (counted on disk: with ~300 small files
# the checkout weighs ~1 MB more there than its byte count). Meta-World's wheel is 37 MB, 34 MB
# of it PNG textures, and 28 MB of those are referenced by no XML of any task; the slim wheel built here drops
# exactly the unreferenced images (12.5 MB). Rendering is unchanged: every one of the 50 v3 tasks, clean and
# randomized, renders the same bytes (reset + one step, 64 px) with the full and the slim wheel.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
PLAT="--only-binary=:all: --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64"
mkdir -p .whl .whl_gpu
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo /.whl/ >> .git/info/exclude
grep -qx '/.whl_gpu/' .git/info/exclude 2>/dev/null || echo /.whl_gpu/ >> .git/info/exclude
$PY -m pip download -q --no-deps $PLAT -d .whl metaworld==3.1.1 mujoco==3.3.0 gymnasium==1.4.0 diffusers==0.43.0 \
  absl-py==2.5.1 cloudpickle==3.1.3 etils==1.15.0 farama-notifications==0.0.6 glfw==2.11.1 \
  importlib-metadata==10.2.0 packaging==26.4 pyopengl==3.1.10 zipp==4.1.2
$PY -m pip install -q wheel
TMP=$(mktemp -d); trap 'rm -rf "$TMP"' EXIT
# a wheel is slimmed by unpacking NAME-VERSION into $TMP, deleting files there, and repacking it over the downloaded
# one (wheel regenerates RECORD; the repacked file name may order its platform tags differently)
unpack() { $PY -m wheel unpack .whl/"$1"-*.whl -d "$TMP" >/dev/null; }
repack() { mkdir -p "$TMP/out.$1" && $PY -m wheel pack "$TMP/$1" -d "$TMP/out.$1" >/dev/null &&
  rm .whl/"$1"-*.whl && mv "$TMP/out.$1"/*.whl .whl/; }
# slim diffusers (6.5 -> 2.3 MB): the reference WAMs need ModelMixin / ConfigMixin and the quantizer hooks, not the
# model-specific pipeline packages; the pipelines' base modules stay, so imports resolve and only a concrete pipeline
# would fail (loading all three reference WAMs and tests/hf round-trips pass with it)
unpack diffusers-0.43.0
find "$TMP/diffusers-0.43.0/diffusers/pipelines" "$TMP/diffusers-0.43.0/diffusers/modular_pipelines" -mindepth 1 -maxdepth 1 \
  -type d -exec rm -rf {} +
repack diffusers-0.43.0 && cp .whl/diffusers-0.43.0-*.whl .whl_gpu/
# slim Meta-World: remove the textures no XML references
unpack metaworld-3.1.1
A="$TMP/metaworld-3.1.1/metaworld/assets"
find "$A" \( -name '*.png' -o -name '*.jpeg' \) | while read -r f; do
  grep -rqF --include='*.xml' "$(basename "$f")" "$A" || rm "$f"
done
repack metaworld-3.1.1
# slim MuJoCo (6.6 -> 5.8 MB): drop the bundled engine plugins (sdf, elasticity, sensor, actuator); no Meta-World XML
# names a plugin, and mujoco/__init__.py loads them by os.walk over mujoco/plugin, which yields nothing when it is gone
unpack mujoco-3.3.0 && rm -rf "$TMP/mujoco-3.3.0/mujoco/plugin" && repack mujoco-3.3.0
# slim PyOpenGL (3.2 -> 2.5 MB): drop OpenGL/DLLS, the Windows-only freeglut/gle DLLs (Linux loads the system GL)
unpack pyopengl-3.1.10 && rm -rf "$TMP/pyopengl-3.1.10/OpenGL/DLLS" && repack pyopengl-3.1.10
du -sh .whl .whl_gpu
# what a simulator call sends: the checkout (tracked files) + .whl + .gl, at most 64 MiB
total=$(( $(git ls-files -z | xargs -0 du -cb | tail -1 | cut -f1) + $(du -cb .whl $([ -d .gl ] && echo .gl) | tail -1 | cut -f1) ))
echo "checkout + .whl + .gl: $(( total / 1048576 )) MiB of 64"
[ "$total" -le 67108864 ] || echo "WARNING: over the GPU box's 64 MiB per call; the simulator calls will be refused" >&2
