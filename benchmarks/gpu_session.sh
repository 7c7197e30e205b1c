#!/usr/bin/env bash
# Everything that needs the GPU box, in one device call (H100: 16 cores + 1 GPU), each stage under a budget:
#   1. kernel correctness tests (GPU) while the CPU cores regenerate the Meta-World dev demos;
#   2. the reference WAMs in $MODELS trained side by side on the GPU (default `small deep`: Fast-WAM `small`
#      (6 blocks, 384 wide) and `deep` (the tiny width, 12 blocks: "many narrow blocks"); `imagewam` and
#      `lingbot` add those families' tiny presets);
#   3. the closed-loop dev tier of both (workers put the model on the GPU; W4A4 layers use the emulated
#      reference arithmetic, so the numbers are those of the CPU path);
#   4. the kernel benchmark with ahead-of-time tuning, on an otherwise idle GPU (it keeps 60 s a preset for the Fig. 5
#      blocks of all three full presets: BENCH_ARGS="--fig5 fastwam" or "--no-fig5" for a shorter call);
#   5. the kernel profile (benchmarks/kernels_profile.py: where each kernel's time goes).
# Brings back the EMA models in bf16 (<= 14 MB shards) and one tar of logs, result JSON/markdown and the
# tuning table (<= 8 files). Needs .whl (metaworld, mujoco, gymnasium, diffusers, ... for cp312; built by
# benchmarks/device_wheels.sh, Meta-World slimmed so checkout + wheels fit the 64 MiB per call) and .gl
# (EGL loader debs) carried:  run: bash benchmarks/gpu_session.sh   (carry .whl .gl)
# Stages can be skipped: STAGES="tests train eval bench profile" (default all; "ncu", not a default: Nsight Compute
# counters of each layer's launches, benchmarks/kernels_ncu.py with NCU_ARGS, NCU_SET the section set, default full;
# "timeline", not a default: per-program phases of one graphed layer, benchmarks/kernels_timeline.py with TIMELINE_ARGS,
# e.g. "--shapes 3072x12288 --ms 16,32"); TUNE_SECONDS=0 benchmarks with the
# shipped tuning table (no search); BENCH_ARGS go to kernels_bench.py (e.g. "--base-table kernels/tuning_h100.json
# --tune-ms 1024,256"); TESTS_K selects kernel tests (pytest -k), TESTS_WORKERS their processes; META names the
# tar (two runs in one call); TASKS=all trains and evaluates on the 50 tasks (headline tier; default the dev
# tier), DEMO_EPISODES demos per task, CONDITIONS and EVAL_ARGS (e.g. "--calib <file> --hadamard-cap 1") go to
# run_eval.py; SPLIT_METHODS=1 evaluates each method in its own process; NAME_SUFFIX tags the result files; without
# the train stage, eval takes the model a previous call left in .runs/ on the still-warm box, or one carried as
# .runs/<model> (checkout + wheels + a 38 MB `small` fit the 64 MiB only with the bundled tiny models and
# benchmarks/results moved out of the tree for that call); EVAL_ARGS="--device cpu --calib-device cuda" rolls out
# on the 16 CPU cores (the CPU path of this machine; faster there than GPU workers sharing one card) and calibrates on the GPU;
# PROFILE_ARGS go to kernels_profile.py (e.g. --quick); TRAIN_DTYPE bfloat16 (autocast, default) or float32 (TF32). All five do not fit one 10-minute call; the planned split is two calls:
#   STAGES="tests train eval" DEADLINE=560 BENCH_SECONDS=0 TRAIN_MINUTES=3 EPISODES=10  (carry .whl .gl)
#   STAGES="bench profile" DEADLINE=400 PROFILE_SECONDS=160                              (carry .whl_gpu)
set -uo pipefail
START=$(date +%s)
left() { echo $(( ${DEADLINE:-560} - ($(date +%s) - START) )); }
stamp() { echo "[session] $1 at $(( $(date +%s) - START )) s"; }
has() { [[ " ${STAGES:-tests train eval bench profile} " == *" $1 "* ]]; }
mkdir -p /tmp/logs /tmp/results
MODELS=${MODELS:-small deep}  # any of: small deep imagewam lingbot (the case in stage 2)
finish() {  # <= 8 files come back: the safetensors shards + one tar of logs, results and the tuning table
  # (kernel results are written straight into $OUT/kernels so that a call cut short still returns them)
  cd "$OUT" && cp -r /tmp/logs /tmp/results . && tar cf ${META:-meta}.tar logs results $(ls -d kernels */*.json 2>/dev/null)
  rm -rf logs results kernels */*.json; ls -la "$OUT" "$OUT"/* 2>/dev/null; }
trap finish EXIT
if ls .gl/*.deb >/dev/null 2>&1; then for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig; fi
W=$(ls .whl/*.whl .whl_gpu/*.whl 2>/dev/null | awk -F/ '!seen[$NF]++')  # .whl_gpu: diffusers alone, for kernel-only runs
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site $W || exit 1
# qwam_hf from the checkout without putting the repo root on sys.path (its kernels/ folder would shadow the
# HF `kernels` package that transformers probes for); kernels/ is exposed as qwam_hf._kernels
mkdir -p /tmp/pp && ln -sfn "$PWD/qwam_hf" /tmp/pp/qwam_hf && ln -sfn ../kernels qwam_hf/_kernels
export PYTHONPATH=/tmp/site:/tmp/pp MUJOCO_GL=egl PYOPENGL_PLATFORM=egl OMP_NUM_THREADS=1 PYTHONUNBUFFERED=1
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1
[ -f /usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json ] && export __EGL_VENDOR_LIBRARY_FILENAMES=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
python3 -c "import qwam_hf._kernels, qwam_hf.wams, transformers, diffusers" || exit 1
nvidia-smi --query-gpu=name,clocks.max.sm,clocks.max.mem --format=csv | tee /tmp/logs/card.txt
MIN=${TRAIN_MINUTES:-2.5}
EPISODES=${EPISODES:-10}
DEV=reach-v3,push-v3,pick-place-v3,door-open-v3,drawer-open-v3,drawer-close-v3,button-press-topdown-v3,reach-wall-v3,window-open-v3,window-close-v3
TASKS=${TASKS:-$DEV}  # demos, training and evaluation: the dev tier, or "all" (the 50 tasks of the headline tier)
TIER=$([ "$TASKS" = "$DEV" ] && echo dev || echo "$TASKS")
if has tests; then
  # -v: one line per test in the log, so a stage cut short by its timeout still says which tests passed
  timeout ${TESTS_SECONDS:-240} python3 -m pytest -v -n ${TESTS_WORKERS:-4} -p no:cacheprovider tests/kernels -m gpu --timeout 100 -rfE \
    ${TESTS_K:+-k "$TESTS_K"} > /tmp/logs/kernel_tests.log 2>&1 &
fi
if has train; then
  python3 benchmarks/metaworld/collect_demos.py --out /tmp/demos --tasks $TASKS --episodes ${DEMO_EPISODES:-60} --shard-size 10 --workers 12 > /tmp/logs/demos.log 2>&1
  stamp "demos done"
  T="python3 benchmarks/metaworld/train_wam.py --data /tmp/demos --device cuda --steps 1000000 --warmup 200 --save-every 100000 --log-every 200 --max-minutes $MIN --batch-size 256 --lr 5e-4 --dtype ${TRAIN_DTYPE:-bfloat16}"
  for m in $MODELS; do
    case $m in
      small) A="--family fastwam --preset small" ;;
      deep) A="--family fastwam --preset tiny --override num_layers=12" ;;  # "many narrow blocks"
      imagewam|lingbot) A="--family $m --preset tiny" ;;
      *) echo "unknown model $m"; continue ;;
    esac
    $T $A --out /tmp/run_$m --log /tmp/logs/train_$m.log > /tmp/logs/$m.out 2>&1 &
  done
fi
wait; stamp "tests + training done"
tail -n 3 /tmp/logs/kernel_tests.log 2>/dev/null
[ -f /tmp/logs/kernel_tests.log ] && echo "[tests] lines: $(grep -c ' PASSED' /tmp/logs/kernel_tests.log) PASSED, $(grep -c ' FAILED\| ERROR' /tmp/logs/kernel_tests.log) FAILED / ERROR"
for m in $MODELS; do
  tail -n 2 /tmp/logs/train_$m.log 2>/dev/null
  [ -f /tmp/run_$m/final/config.json ] || { tail -n 5 /tmp/logs/$m.out 2>/dev/null; continue; }
  python3 benchmarks/metaworld/export_checkpoint.py --src /tmp/run_$m/final --dst $OUT/$m --dtype bfloat16 --max-shard-size 14MB > /dev/null 2>&1
  # a copy in the checkout's ignored .runs/: a next call on the still-warm box evaluates it without training again
  mkdir -p .runs && rm -rf .runs/$m && cp -r $OUT/$m .runs/$m
done
if has eval; then
  E="python3 benchmarks/metaworld/run_eval.py --tasks $TIER --episodes $EPISODES --conditions ${CONDITIONS:-clean,randomized} --max-steps 150 --device cuda --kernels reference --out /tmp/results"
  BUDGET=$(( $(left) - ${BENCH_SECONDS:-200} - 10 ))
  model_dir() { [ -f $OUT/$1/config.json ] && echo $OUT/$1 || { [ -f .runs/$1/config.json ] && echo .runs/$1; }; }
  NM=$(for m in $MODELS; do model_dir $m; done | wc -l)
  METHODS=${METHODS:-bf16,rtn,qwam}
  # SPLIT_METHODS=1: one process per method (the cores split between them), so that Q-WAM's calibration
  # runs while the other methods' rollouts do, and each method's table is written as soon as it is done
  GROUPS_=$([ "${SPLIT_METHODS:-0}" = 1 ] && echo ${METHODS//,/ } || echo $METHODS)
  NG=$(echo $GROUPS_ | wc -w)
  for m in $MODELS; do
    md=$(model_dir $m); [ -n "$md" ] || continue
    name=$([ $m = small ] || [ $m = deep ] && echo fastwam_$m || echo ${m}_tiny)
    for g in $GROUPS_; do
      suffix=$([ $NG -gt 1 ] && echo _$g)
      OMP_NUM_THREADS=2 timeout $BUDGET $E --model $md --methods $g --workers ${WORKERS:-$(( 15 / (NM * NG) > 0 ? 15 / (NM * NG) : 1 ))} \
        ${EVAL_ARGS:-} --name metaworld_${name}_gpu_${TIER}${NAME_SUFFIX:-}$suffix > /tmp/logs/eval_$m$suffix.log 2>&1 &
    done
  done
  wait; stamp "eval done"
  grep -h "\[eval\]" /tmp/logs/eval_*.log 2>/dev/null
fi
if has bench; then
  mkdir -p "$OUT/kernels"
  B=$(( $(left) - 10 - $(has profile && echo ${PROFILE_SECONDS:-150} || echo 0) ))
  # straight into $OUT (what is there comes back even if the call is cut short)
  TUNE=${TUNE_SECONDS:-$(( B * 45 / 100 ))}  # 0: no search, the shipped table
  TUNE_ARGS=$([ "$TUNE" -gt 0 ] && echo "--tune --tune-seconds $TUNE")
  timeout $B python3 benchmarks/kernels_bench.py $TUNE_ARGS ${BENCH_ARGS:-} --deadline $(( B - 15 )) --out "$OUT/kernels" 2>&1 | tee "$OUT/kernels/bench.log" | tail -n 45
  stamp "bench done"
fi
if has ncu; then  # hardware counters of each layer's launches (benchmarks/kernels_ncu.py), e.g. NCU_ARGS="--ms 16,64"
  mkdir -p "$OUT/kernels"
  NCU=$(command -v ncu || ls /opt/nvidia/nsight-compute/*/ncu 2>/dev/null | tail -n 1)
  NCU_OPTS="--clock-control none --profile-from-start off --set ${NCU_SET:-full}"
  NCMD="ncu $NCU_OPTS python benchmarks/kernels_ncu.py ${NCU_ARGS:-}"
  if [ -z "$NCU" ]; then
    echo "[ncu] no ncu on this machine (PATH, /opt/nvidia/nsight-compute): the stage writes nothing"
  else
    echo "$NCMD" > /tmp/logs/ncu_driver.log
    timeout $(( $(left) - 40 )) "$NCU" $NCU_OPTS -o /tmp/qwam_ncu -f \
      python3 benchmarks/kernels_ncu.py ${NCU_ARGS:-} >> /tmp/logs/ncu_driver.log 2>&1
    "$NCU" --import /tmp/qwam_ncu.ncu-rep --page raw --csv --print-units base > /tmp/ncu_raw.csv 2>> /tmp/logs/ncu_driver.log
    gzip -c /tmp/ncu_raw.csv > "$OUT/kernels/ncu_raw.csv.gz"
    python3 benchmarks/kernels_ncu.py --summarize /tmp/ncu_raw.csv --cases /tmp/logs/ncu_driver.log \
      --card "$(tail -n 1 /tmp/logs/card.txt)" --command "$NCMD" --out "$OUT/kernels" --name ncu 2>&1 | tail -n 60
    tail -n 5 /tmp/logs/ncu_driver.log
    stamp "ncu done"
  fi
fi
if has timeline; then  # when each program of a layer starts, waits and ends (benchmarks/kernels_timeline.py)
  mkdir -p "$OUT/kernels"
  timeout $(( $(left) - 5 )) python3 benchmarks/kernels_timeline.py ${TIMELINE_ARGS:-} --out "$OUT/kernels" 2>&1 | tail -n 40
  stamp "timeline done"
fi
if has profile; then
  mkdir -p "$OUT/kernels"
  timeout $(( $(left) - 5 )) python3 benchmarks/kernels_profile.py ${PROFILE_ARGS:-} --deadline $(( $(left) - 20 )) --out "$OUT/kernels" 2>&1 | tail -n 60
  stamp "profile done"
fi
