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
# slim Meta-World: remove the textures no XML references, then repack (wheel regenerates RECORD)
$PY -m pip install -q wheel
TMP=$(mktemp -d); trap 'rm -rf "$TMP"' EXIT
# slim diffusers (6.5 -> 2.3 MB): the reference WAMs need ModelMixin / ConfigMixin and the quantizer hooks, not the
# model-specific pipeline packages; the pipelines' base modules stay, so imports resolve and only a concrete pipeline
# would fail (loading all three reference WAMs and tests/hf round-trips pass with it)
$PY -m wheel unpack .whl/diffusers-0.43.0-py3-none-any.whl -d "$TMP"
find "$TMP/diffusers-0.43.0/diffusers/pipelines" "$TMP/diffusers-0.43.0/diffusers/modular_pipelines" -mindepth 1 -maxdepth 1 \
  -type d -exec rm -rf {} +
mkdir -p "$TMP/dout" && $PY -m wheel pack "$TMP/diffusers-0.43.0" -d "$TMP/dout"
cp "$TMP/dout/diffusers-0.43.0-py3-none-any.whl" .whl/ && cp "$TMP/dout/diffusers-0.43.0-py3-none-any.whl" .whl_gpu/
$PY -m wheel unpack .whl/metaworld-3.1.1-py3-none-any.whl -d "$TMP"
A="$TMP/metaworld-3.1.1/metaworld/assets"
find "$A" \( -name '*.png' -o -name '*.jpeg' \) | while read -r f; do
  grep -rqF --include='*.xml' "$(basename "$f")" "$A" || rm "$f"
done
mkdir -p "$TMP/out" && $PY -m wheel pack "$TMP/metaworld-3.1.1" -d "$TMP/out"
mv "$TMP/out/metaworld-3.1.1-py3-none-any.whl" .whl/
# slim MuJoCo (6.6 -> 5.8 MB): drop the bundled engine plugins (sdf, elasticity, sensor, actuator); no Meta-World XML
# names a plugin, and mujoco/__init__.py loads them by os.walk over mujoco/plugin, which yields nothing when it is gone
# slim PyOpenGL (3.2 -> 2.5 MB): drop OpenGL/DLLS, the Windows-only freeglut/gle DLLs (Linux loads the system GL)
for w in mujoco-3.3.0 pyopengl-3.1.10; do
  f=$(ls .whl/"$w"-*.whl); $PY -m wheel unpack "$f" -d "$TMP/$w"
  rm -rf "$TMP/$w/$w/mujoco/plugin" "$TMP/$w/$w/OpenGL/DLLS"
  mkdir -p "$TMP/$w/out" && $PY -m wheel pack "$TMP/$w/$w" -d "$TMP/$w/out" && rm "$f" && mv "$TMP/$w/out/"*.whl .whl/
done
du -sh .whl .whl_gpu
# what a simulator call sends: the checkout (tracked files) + .whl + .gl, at most 64 MiB
total=$(( $(git ls-files -z | xargs -0 du -cb | tail -1 | cut -f1) + $(du -cb .whl $([ -d .gl ] && echo .gl) | tail -1 | cut -f1) ))
echo "checkout + .whl + .gl: $(( total / 1048576 )) MiB of 64"
[ "$total" -le 67108864 ] || echo "WARNING: over the GPU box's 64 MiB per call; the simulator calls will be refused" >&2
