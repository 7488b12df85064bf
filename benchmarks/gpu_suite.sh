#!/usr/bin/env bash
# Runs the benchmark scripts on a GPU machine in one call and writes each
# table under $OUT (or ./out/gpu). Sections keep one call under 10 minutes:
#   bash benchmarks/gpu_suite.sh core    # sim, render, train, latency
#   bash benchmarks/gpu_suite.sh tasks   # expert bar, demo generation, evaluation
#   bash benchmarks/gpu_suite.sh SECTION # the others: see the case below (unknown prints the list)
# Each benchmark has its own time limit so one slow piece cannot eat the call.
set -u
out=${OUT:-out/gpu}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
export NCCL_NVLS_ENABLE=0
run() {  # run NAME SECONDS CMD...
  local name=$1 secs=$2; shift 2
  if [ "$secs" -le 0 ]; then echo "=== $name skipped (0 s)"; return; fi
  echo "=== $name ($(date -u +%FT%TZ)): $*" | tee -a "$out/$name.txt"
  # timeout makes itself a process-group leader (without --foreground): the row's command and all
  # it starts share the group id = timeout's pid. Once it exits, what is left of that group
  # (torch.compile's inductor workers outlive their parent, load the host for the next row and
  # hold the pipe open) is killed, and nothing else.
  sh -c 'timeout "$@" & t=$!; wait $t; rc=$?; kill -9 "-$t" 2>/dev/null; exit $rc' sh "$secs" "$@" 2>&1 \
      | grep -v -E "Failed to import (warp|mujoco_warp)" | tee -a "$out/$name.txt"
  echo "=== $name exit ${PIPESTATUS[0]}" | tee -a "$out/$name.txt"
}
render_sweep() {  # render_sweep "W:B[:split] ..." SECONDS: times each 1,024-world camera call and sets
                  # $camera_args to the benchmarks/evaluate.py flags of the fastest
  local cfg w b g best
  for cfg in $1; do
    IFS=: read -r w b g <<< "$cfg"
    run "render_${w}x${b}${g:+_$g}" "$2" python3 benchmarks/render.py --res 256 --batch 1024 --iters 2 \
        --worlds-per-call "$w" --block-size "$b" "$([ "$g" = split ] && echo --split-groups || echo --no-split-groups)"
  done
  # CAMERA_BEST="W B fused|split" skips the parsing (a later call on the same machine, rows given 0 s)
  best=${CAMERA_BEST:-$(python3 - "$out" <<'PY'
import glob, re, sys
rows = []
for f in glob.glob(sys.argv[1] + "/render_*x*.txt"):
    m = re.search(r"batch 1024: compile ([0-9.]+)s, .*?([0-9,]+) frames/s", open(f).read())
    if m:
        w, b, g = re.search(r"render_(\d+)x(\d+)(_split)?", f).groups()
        rows.append((float(m.group(2).replace(",", "")), w, b, "split" if g else "fused"))
print(" ".join(max(rows)[1:]) if rows else "32 4096 fused")
PY
)}
  echo "best camera call (worlds rays groups): $best" | tee -a "$out/device.txt"
  read -r w b g <<< "$best"
  camera_args="--render-worlds $w --render-block $b $([ "$g" = split ] && echo --render-split || echo --no-render-split)"
}
score() {  # score NAME RUN: RUN's latest checkpoint closed loop on the 256 Pick positions (sampler seed
          # 1000) into $w/eval/NAME, and a line to $final/summary.txt
  run "eval_$1" 90 python3 -m experiments.evaluate --checkpoint "$2" --task pick --which latest \
      --initial-positions random --seed 1000 --num-episodes 256 --out "$w/eval/$1" --no-progress
  python3 - "$w/eval/$1/results.json" "$1" >> "$final/summary.txt" <<'PY'
import json, os, sys
path, name = sys.argv[1:]
if not os.path.exists(path):
  print(f"{name}: no results"); sys.exit()
r = json.load(open(path))
print(name, " ".join(f"{k} {v['success_rate'] * 100:.1f}% [{v['ci95'][0] * 100:.1f},{v['ci95'][1] * 100:.1f}]"
                     for k, v in r["subtasks"].items()))
PY
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/device.txt"
python3 -c "import jax, mujoco; print('jax', jax.__version__, 'mujoco', mujoco.__version__, jax.devices())" | tee -a "$out/device.txt"
case "${1:-core}" in
  core)
    run sim 200 python3 benchmarks/sim.py --batch 1,256,4096 --control-steps 5 --cpu-worlds 4096 --threads 16
    run render 150 python3 benchmarks/render.py --res 64,256 --batch 1,64,256,1024 --worlds-per-call 32
    run train 150 python3 benchmarks/train.py --batch 64 --steps 30
    run train_tf32 120 python3 benchmarks/train.py --batch 64 --steps 30 --models transformer --matmul-precision tf32
    run latency 90 python3 benchmarks/latency.py --formats stablehlo
    ;;
  tasks)
    run expert_bar 150 python3 benchmarks/expert_bar.py --task pick --num 1000 --batch-size 1000
    run generate 200 python3 benchmarks/generate.py --task pick --num 1030 --image-size 256 --batch-size 256
    run evaluate 200 python3 benchmarks/evaluate.py --sizes 64,1024,4096 --cpu-worlds 256 --workers 16
    ;;
  all)  # everything once, trimmed to fit one 10-minute call
    run sim 110 python3 benchmarks/sim.py --batch 1,4096 --control-steps 5 --cpu-worlds 4096 --threads 16
    run render 90 python3 benchmarks/render.py --res 256 --batch 64,1024 --worlds-per-call 32
    run train 100 python3 benchmarks/train.py --batch 64 --steps 30 --models transformer,baseline
    run evaluate 110 python3 benchmarks/evaluate.py --sizes 1024 --cpu-worlds 256 --workers 16 --no-components
    run expert_bar 90 python3 benchmarks/expert_bar.py --task pick --num 1000 --batch-size 1000
    run latency 60 python3 benchmarks/latency.py --formats stablehlo
    ;;
  formats)  # the train step at float32 vs tf32 matmuls, Policy.act latency of the StableHLO and ONNX
            # artifacts in $ARTIFACTS, with the 1,024-world closed loop and camera (64-world calls)
    python3 -c "import onnxruntime as o; print('onnxruntime', o.__version__, o.get_available_providers())" | tee -a "$out/device.txt"
    run evaluate 270 python3 benchmarks/evaluate.py --sizes 1024 --cpu-worlds 256 --workers 16 --reps 1
    run render 75 python3 benchmarks/render.py --res 256 --batch 1024 --worlds-per-call 64
    run train_fp32 80 python3 benchmarks/train.py --batch 64 --steps 30 --models transformer --matmul-precision float32
    run latency 45 python3 benchmarks/latency.py --artifacts "${ARTIFACTS:-out/lat_art/stablehlo,out/lat_art/onnx}"
    run train_tf32 60 python3 benchmarks/train.py --batch 64 --steps 30 --models transformer --matmul-precision tf32
    ;;
  short)  # the 1,030-demo generation timed through the CLI, then reproduce --scale short (Pick, one
          # seed, 2,000 steps) in the same call; results (no data, no checkpoints) under $out/short
    w=${SHORT_WORK:-/tmp/repro_short}
    run short_demos 200 python3 -m experiments.generate_demos --task pick --out "$w/data/pick.h5" \
        --batch-size 256 --compression none --no-progress
    run short 380 python3 -m experiments.reproduce --scale short --out "$w" --results "$out/short/RESULTS.md" \
        --max-seconds 240 --no-progress
    mkdir -p "$out/short/work"
    (cd "$w" && find eval attention runs \( -name '*.json' -o -name '*.png' -o -name '*.md' -o -name '*.jsonl' \) \
        -not -path '*/checkpoints/*' | tar cf - -T - | tar xf - -C "$out/short/work")
    ;;
  camera_sweep)  # the camera's GPU compile grows with worlds x rays per call (docs/RENDER.md): three
                 # call shapes at 1,024 worlds, the fp32 train step, then the closed loop with the
                 # fastest shape in what is left of CAMERA_SWEEP_BUDGET
    render_sweep "${CAMERA_SWEEP_CFGS:-32:4096 64:2048 128:1024}" "${CAMERA_SWEEP_RENDER_S:-40}"
    run train_fp32 "${CAMERA_SWEEP_TRAIN_S:-100}" python3 benchmarks/train.py --batch 64 --steps 30 --models transformer --no-full \
        --matmul-precision float32
    left=$(( ${CAMERA_SWEEP_BUDGET:-500} - SECONDS ))
    [ "$left" -gt 20 ] && run evaluate "$left" python3 benchmarks/evaluate.py --sizes 1024 --cpu-worlds 256 --workers 16 --reps 1 \
        --no-components $camera_args
    ;;
  closed_loop)  # the camera at 1,024 worlds (three call shapes), 1,024 closed-loop episodes with the
                # fastest, then the loop's parts and the CPU peer, the 1,030-demo generation through
                # the CLI, the fp32 train step; CLOSED_LOOP_*_S=0 skips a row
    render_sweep "${CLOSED_LOOP_CFGS:-32:4096 32:4096:split 128:1024}" "${CLOSED_LOOP_RENDER_S:-35}"
    # the closed loop and its parts in separate rows, so a slow full compile cannot also take the
    # parts and the CPU peer
    # (JAX_LOG_COMPILES: trace, lowering and XLA compile times are printed as each ends)
    run evaluate "${CLOSED_LOOP_EVAL_S:-110}" env JAX_LOG_COMPILES=1 python3 benchmarks/evaluate.py --sizes 1024 --cpu-worlds '' \
        --reps 1 --no-components $camera_args
    run evaluate_parts "${CLOSED_LOOP_PARTS_S:-110}" python3 benchmarks/evaluate.py --sizes 1024 --cpu-worlds 256 --workers 16 \
        --reps 1 --no-full $camera_args
    run short_demos "${CLOSED_LOOP_DEMO_S:-130}" python3 -m experiments.generate_demos --task pick --out /tmp/demos/pick.h5 \
        --batch-size 256 --compression none --no-progress
    rm -rf /tmp/demos
    run train_fp32 "${CLOSED_LOOP_TRAIN_S:-90}" python3 benchmarks/train.py --batch 64 --steps 30 --models transformer --no-full \
        --matmul-precision float32
    ;;
  camera_cull)  # the tile-culled camera vs the dense one at 1,024 worlds, 256x256, 32-world calls
                # (docs/RENDER.md "Tile culling"): the two called in turns in one process, then
                # 8x8 tiles; CAMERA_CULL_S=0 skips a row
    run render_cull16 "${CAMERA_CULL_S:-60}" python3 benchmarks/render.py --res 256 --batch 1024 --iters 3 \
        --worlds-per-call 32 --block-size 4096 --cull-tile 16 --cull-k 4 --cull-spill 16 --vs-dense
    run render_cull8 "${CAMERA_CULL_S:-60}" python3 benchmarks/render.py --res 256 --batch 1024 --iters 3 \
        --worlds-per-call 32 --block-size 4096 --cull-tile 8 --cull-k 4 --cull-spill 32
    ;;
  speed)  # where the closed loop's time goes, in one call of <= 9 min (docs/EVALUATION.md): the
          # tile-culled vs the dense camera at 1,024 worlds (camera_cull's first row), the Pick
          # closed loop at 1,024 worlds x 300 steps with the dense and the culled camera (full rows
          # only; on an H200 on 2026-12-25 a row compiled in 34 s and ran 30 s), then
          # each part of the step alone (camera, mdn, crop+policy, controller, substeps, detectors
          # and the two composites) at 256 and 1,024 worlds; SPEED_*_S=0 skips a row
    run render_cull16 "${SPEED_CAMERA_S:-120}" python3 benchmarks/render.py --res 256 --batch 1024 --iters 3 \
        --worlds-per-call 32 --block-size 4096 --cull-tile 16 --cull-k 4 --cull-spill 16 --vs-dense
    run evaluate_dense "${SPEED_FULL_S:-150}" python3 benchmarks/evaluate.py --sizes 1024 --cpu-worlds '' --reps 1 \
        --no-components
    run evaluate_culled "${SPEED_FULL_S:-150}" python3 benchmarks/evaluate.py --sizes 1024 --cpu-worlds '' --reps 1 \
        --no-components --render-cull 16
    run evaluate_parts "${SPEED_PARTS_S:-300}" python3 benchmarks/evaluate.py --sizes 256,1024 --cpu-worlds '' \
        --reps 1 --no-full
    ;;
  command_buffers)  # XLA:GPU command buffers (CUDA graphs) for the loops too: at 1,024 worlds the
                    # physics substeps take ~2 ms per MJX step, far from the card's arithmetic, so
                    # kernel launches may set the pace. The full 1,024 x 300 closed loop without and
                    # with XLA_FLAGS=$CMDBUF_FLAGS, then the parts at 1,024 worlds x 100 steps
                    # without and with (8 compiles each: 90 s was too short on an H200);
                    # CMDBUF_*_S=0 skips a row
    flags=${CMDBUF_FLAGS:---xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL}
    run full_plain "${CMDBUF_FULL_S:-130}" python3 benchmarks/evaluate.py --sizes 1024 --cpu-worlds '' --reps 1 \
        --no-components
    run full_cmdbuf "${CMDBUF_FULL_S:-130}" env XLA_FLAGS="$flags" python3 benchmarks/evaluate.py --sizes 1024 \
        --cpu-worlds '' --reps 1 --no-components
    run parts_plain "${CMDBUF_PARTS_S:-200}" python3 benchmarks/evaluate.py --sizes 1024 --steps 100 --cpu-worlds '' \
        --reps 1 --no-full
    run parts_cmdbuf "${CMDBUF_PARTS_S:-200}" env XLA_FLAGS="$flags" python3 benchmarks/evaluate.py --sizes 1024 \
        --steps 100 --cpu-worlds '' --reps 1 --no-full
    ;;
  trace)  # one closed-loop step op by op (benchmarks/trace_step.py): a profiler trace of the
          # 1,024-world Pick loop over 3 control steps, each kernel attributed to its part; the
          # trace and the loop's HLO kept under $out/trace (python3 benchmarks/trace_step.py --load)
    run trace_step "${TRACE_S:-150}" python3 benchmarks/trace_step.py --worlds 1024 --steps 3 \
        --json "$out/trace_step.json" --save "$out/trace"
    ;;
  camera_calls)  # fewer, larger camera calls: in 32-world calls of 4,096 rays the 1,024-world camera
                # ran ~10,000 kernels a control step of ~3.3 us each (H200 trace, docs/EVALUATION.md),
                # launch-bound; 32, 128, 256 and 1,024 worlds per call (split geom groups), then the
                # 1,024 x 300 closed loop with the fastest, and the same with 4 line-search steps (the
                # physics setting 23 % faster alone). CAMERA_CALLS_S per camera row (60 s),
                # CAMERA_CALLS_FULL_S per loop (130 s)
    render_sweep "32:4096:split 128:4096:split 256:4096:split 1024:1024:split" "${CAMERA_CALLS_S:-60}"
    # shellcheck disable=SC2086  # camera_args is several flags
    run evaluate_camera "${CAMERA_CALLS_FULL_S:-130}" python3 benchmarks/evaluate.py --sizes 1024 --cpu-worlds '' \
        --reps 1 --no-components $camera_args
    # shellcheck disable=SC2086
    run evaluate_camera_ls4 "${CAMERA_CALLS_FULL_S:-130}" python3 benchmarks/evaluate.py --sizes 1024 --cpu-worlds '' \
        --reps 1 --no-components $camera_args --ls-iterations 4
    ;;
  physics)  # the MJX physics alone at 1,024 worlds (benchmarks/sim.py, 10 control steps, cold compile)
            # under the solver settings that set its kernel count: the XML's (Newton, 5 iterations,
            # 8 line-search steps), 3 iterations, 4 line-search steps, CG, and the XML's with
            # XLA_FLAGS=$CMDBUF_FLAGS (CUDA graphs); PHYSICS_S=0 skips the rows
    flags=${CMDBUF_FLAGS:---xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL}
    for row in xml: it3:--iterations=3 ls4:--ls-iterations=4 cg:--solver=cg; do
      run "physics_${row%%:*}" "${PHYSICS_S:-75}" python3 benchmarks/sim.py --batch 1024 --control-steps 10 \
          --reps 2 --cpu-worlds 0 ${row#*:}
    done
    run physics_cmdbuf "${PHYSICS_S:-75}" env XLA_FLAGS="$flags" python3 benchmarks/sim.py --batch 1024 \
        --control-steps 10 --reps 2 --cpu-worlds 0
    ;;
  camera_demos)  # the 1,024-world camera (32-world calls) and the 1,030 demos through the CLI
    run render "${CAMERA_DEMOS_RENDER_S:-45}" python3 benchmarks/render.py --res 256 --batch 1024 --iters 2 --worlds-per-call 32 --block-size 4096
    run short_demos "${CAMERA_DEMOS_DEMO_S:-130}" python3 -m experiments.generate_demos --task pick --out /tmp/demos/pick.h5 \
        --batch-size 256 --compression none --no-progress
    rm -rf /tmp/demos
    ;;
  compile_options)  # XLA compile options for the 1,024-world closed loop (cold, with its compile).
                    # One cold process per row: COMPILE_OPTIONS_ROWS="NAME:KEY=VALUE/KEY=VALUE ..."
                    # (none=0 = no options); a NAME with "cache" uses the persistent cache in a fresh
                    # directory shared by such rows (so a second one is the warm start). Row limit
                    # COMPILE_OPTIONS_ROW_S (130 s) each.
    export XDG_CACHE_HOME=/tmp/compile_options_cache; rm -rf "$XDG_CACHE_HOME"
    for row in ${COMPILE_OPTIONS_ROWS:-cold_cache:none=0 warm_cache:none=0 autotune0:xla_gpu_autotune_level=0 notriton:xla_gpu_enable_triton_gemm=false}; do
      name=${row%%:*}; opts=()
      IFS=/ read -ra kvs <<< "${row#*:}"
      for kv in "${kvs[@]}"; do opts+=(--xla-option "$kv"); done
      run "evaluate_$name" "${COMPILE_OPTIONS_ROW_S:-130}" env JAX_LOG_COMPILES=1 python3 benchmarks/evaluate.py --sizes 1024 \
          --cpu-worlds '' --reps 1 --no-components "${opts[@]}" $([[ $name == *cache* ]] && echo --cache)
    done
    ;;
  compile)  # what the 1,024-world closed-loop program costs to compile, on this tree, older trees and
            # other XLA options, one cold process each, on one machine. COMPILE_ROWS picks and orders
            # the rows; row limit COMPILE_ROW_S (110 s).
            #   plain      this tree, the headline command exactly (no cache, no XLA logging)
            #   new_cold   this tree, persistent cache on (empty), XLA's scoped timers and per-pass times on
            #   new_warm   this tree from new_cold's cache
            #   tree_NAME  the tree in .whl/NAME.tgz (git archive REV dail_jax benchmarks experiments assets
            #              pyproject.toml | gzip > .whl/NAME.tgz), no cache, XLA's timers as new_cold
            #   gemm_any   this tree + xla_gpu_triton_gemm_any;  nopar  this tree without forced parallelism
            #   opt:K=V[,K=V]  this tree, the default GPU options plus these (e.g. opt:xla_gpu_enable_triton_gemm=false,
            #              opt:xla_gpu_autotune_level=2), no cache, XLA's timers as new_cold
            #   fast_mjx   benchmarks/fast_mjx.py: MJX's stages vs ours, 1,024 Pick worlds, compile and ms/step
    eval_args=(--sizes 1024 --cpu-worlds '' --reps 1 --no-components)
    # XLA's scoped timers and per-pass times (benchmarks/xla_passes.py reads them)
    xla_log=(env TF_CPP_MIN_LOG_LEVEL=0
             TF_CPP_VMODULE=gpu_compiler=1,nvptx_compiler=1,gemm_fusion_autotuner=1,hlo_pass_pipeline=1)
    export JAX_LOG_COMPILES=1 XDG_CACHE_HOME=/tmp/compile_cache; rm -rf "$XDG_CACHE_HOME"
    par=$(nproc)
    # core.COMPILER_OPTIONS["gpu"] spelled out: --xla-option replaces the defaults, it does not add
    gpu_defaults=(--xla-option xla_llvm_disable_expensive_passes=true --xla-option xla_gpu_force_compilation_parallelism="$par")
    for row in ${COMPILE_ROWS:-new_cold new_warm gemm_any nopar}; do
      case $row in
        plain) run evaluate_plain "${COMPILE_ROW_S:-110}" python3 benchmarks/evaluate.py "${eval_args[@]}";;
        new_cold) run evaluate_new_cold "${COMPILE_ROW_S:-110}" "${xla_log[@]}" \
            python3 benchmarks/evaluate.py "${eval_args[@]}" --cache;;
        new_warm) run evaluate_new_warm "${COMPILE_ROW_S:-110}" python3 benchmarks/evaluate.py "${eval_args[@]}" --cache;;
        tree_*) t=${row#tree_}; [ -f ".whl/$t.tgz" ] || { echo "=== $row: no .whl/$t.tgz"; continue; }
          rm -rf "/tmp/$t" && mkdir -p "/tmp/$t" && tar xzf ".whl/$t.tgz" -C "/tmp/$t"
          (cd "/tmp/$t" && PYTHONPATH="/tmp/site:/tmp/$t" run "evaluate_$row" "${COMPILE_ROW_S:-110}" \
              "${xla_log[@]}" python3 benchmarks/evaluate.py "${eval_args[@]}");;
        gemm_any) run evaluate_gemm_any "${COMPILE_ROW_S:-110}" python3 benchmarks/evaluate.py "${eval_args[@]}" \
            "${gpu_defaults[@]}" --xla-option xla_gpu_triton_gemm_any=true;;
        fast_mjx) run fast_mjx "${COMPILE_ROW_S:-110}" python3 benchmarks/fast_mjx.py --scenes pick --batch 1024 \
            --steps 20 --reps 2;;
        opt:*) extra=(); IFS=, read -ra kvs <<< "${row#opt:}"
          for kv in "${kvs[@]}"; do extra+=(--xla-option "$kv"); done
          run "evaluate_opt_$(echo "${row#opt:}" | tr -c 'A-Za-z0-9_\n' _)" "${COMPILE_ROW_S:-110}" "${xla_log[@]}" \
              python3 benchmarks/evaluate.py "${eval_args[@]}" "${gpu_defaults[@]}" "${extra[@]}";;
        nopar) run evaluate_nopar "${COMPILE_ROW_S:-110}" python3 benchmarks/evaluate.py "${eval_args[@]}" \
            --xla-option xla_llvm_disable_expensive_passes=true;;
        *) echo "=== unknown compile row $row";;
      esac
    done
    # the per-pass logs are too large to come back as they are: a summary beside each, the log gzipped
    for f in "$out"/evaluate_*.txt; do
      grep -q "HLO pass:" "$f" 2>/dev/null || continue
      python3 benchmarks/xla_passes.py "$f" > "${f%.txt}.passes.txt" 2>&1
      grep -v "gpu_compiler.cc:678\]" "$f" | gzip > "$f.gz" && rm -f "$f"
    done
    ;;
  mini)  # the three headline tables, for a short device budget
    run render 90 python3 benchmarks/render.py --res 256 --batch 64,1024 --worlds-per-call 32
    run sim 90 python3 benchmarks/sim.py --batch 4096 --control-steps 5 --cpu-worlds 4096 --threads 16
    run train 80 python3 benchmarks/train.py --batch 64 --steps 30 --models transformer --no-full
    ;;
  pick_transformer)  # in one call: the full train step fed by the HDF5 loader vs from device memory
          # (batch 64, 512), then the paper-scale Pick Transformer end to end (1,030 demos at 256 px,
          # global batch 512, a learning curve, 1,024 evaluation positions); back under $out: the logs,
          # the float16 pretrained copy, and the work directory without data (for --resume-from).
          # PICK_T_S: the reproduce row's limit; PICK_T_ARGS: its extra arguments (--train-set ...,
          # --models transformer,baseline --resume-from DIR: DIR = a previous call's work tarball unpacked).
    run train_data "${PICK_T_BENCH_S:-100}" python3 benchmarks/train.py --models transformer --no-torch --no-policy \
        --no-full --data hdf5,device --data-batches "${PICK_T_BENCH_BATCHES:-64,512}" --steps "${PICK_T_BENCH_STEPS:-10}" --warmup 2
    w=${PICK_T_WORK:-/tmp/pick_transformer}
    # shellcheck disable=SC2086
    run pick_transformer "${PICK_T_S:-420}" python3 -m experiments.reproduce --scale full --tasks pick --models transformer \
        --seeds 0 --no-attention --out "$w" --results "$w/RESULTS.md" --no-progress ${PICK_T_ARGS:-}
    run pick_transformer_pretrained 60 python3 -m experiments.make_pretrained --run "$w/runs/pick/transformer_s0" \
        --out "$w/pretrained" --results "$w/eval/pick/transformer/results.json" --max-mb 8
    [ -d "$w/pretrained" ] && tar czf "$out/pick_transformer_pretrained.tgz" -C "$w" pretrained
    # the work directory for --resume-from: no data, no pretrained copy, no "best" (the latest suffices)
    (cd "$w" && tar czf - --exclude=./data --exclude=./pretrained --exclude='*/checkpoints/best' . | \
        split -b 15m - "$out/pick_transformer_work.tgz.part-")
    ;;
  memory)  # closed-loop memory in one call of <= 4 min: the Pick closed loop (256 px, MEMORY_STEPS = 100
          # steps) at 1,024 and 4,096 worlds in one chunk each (compile, run, env-steps/s, XLA's plan per
          # world, memory_stats peak: does 4,096 fit one card?); the policy over all worlds at once
          # (--policy-worlds 0) at 1,024 on the same card; XLA's largest buffers of the
          # 4,096-world loop; then the parts alone at 1,024 in what is left of MEMORY_BUDGET.
          # MEMORY_*_S=0 skips a row.
    st=${MEMORY_STEPS:-100}
    run evaluate_mem "${MEMORY_FULL_S:-130}" python3 benchmarks/evaluate.py --sizes 1024,4096 --steps "$st" \
        --cpu-worlds '' --reps 1 --no-components
    run evaluate_old "${MEMORY_OLD_S:-45}" python3 benchmarks/evaluate.py --sizes 1024 --steps "$st" \
        --cpu-worlds '' --reps 1 --no-components --policy-worlds 0
    run eval_memory "${MEMORY_BUF_S:-55}" python3 benchmarks/eval_memory.py --image 256 --worlds 4096 --steps "$st" --buffers 10
    left=$(( ${MEMORY_BUDGET:-235} - SECONDS ))
    [ "$left" -gt 20 ] && run evaluate_parts "$left" python3 benchmarks/evaluate.py --sizes 1024 --steps "$st" \
        --cpu-worlds '' --reps 1 --no-full
    ;;
  dagger)  # DAgger at the CPU learning scale (docs/TRAINING.md), one process at a time: 256 demos at
            # 64 px, the three-block Transformer (3,000 steps), two DAgger rounds of 256 closed-loop
            # episodes + 1,000 fine-tuning steps at lr 3e-4, and the control (1,000 steps from the same
            # start on the demos alone); each evaluated closed loop on 256 fresh positions (seed 1000).
            # Back under $out: summary.txt (a line per evaluation, as each ends) and dagger_logs.tgz.
    final=$out; w=${DAGGER_WORK:-/tmp/dagger}; out=$w/logs; mkdir -p "$out"
    export JAX_COMPILATION_CACHE_DIR=$w/jax_cache
    tune="--train-set train.max_steps=1000 --train-set optim.lr=3e-4 --train-set optim.warmup_steps=50"
    pack() { tar czf "$w/logs.tgz" -C "$w" logs $(cd "$w" && ls eval/*/episodes.jsonl dagger/*.json \
        dagger/iter_*/iteration.json 2>/dev/null) && mv "$w/logs.tgz" "$final/dagger_logs.tgz"; }
    { while [ "$SECONDS" -lt "${DAGGER_DEADLINE:-540}" ]; do sleep 5; done; pack; } >/dev/null 2>&1 &
    watchdog=$!
    run demos 120 python3 -m experiments.generate_demos --task pick --num 256 --image-size 64 --seed 0 \
        --batch-size 256 --out "$w/pick.h5" --no-progress
    run train_base 150 python3 -m experiments.train --config experiments/configs/pick.py:cpu,transformer \
        --config.dataset.path="$w/pick.h5" "--config.model.conv_channels=(8,16,32)" --config.train.eval_every=0 \
        --config.train.progress=False --workdir "$w/base"
    score base "$w/base"
    run dagger 300 python3 -m experiments.dagger --task pick --checkpoint "$w/base" --demos "$w/pick.h5" \
        --out "$w/dagger" --iterations 2 --episodes 256 $tune
    score dagger1 "$w/dagger/iter_1/run"
    score dagger2 "$w/dagger/iter_2/run"
    run control 90 python3 -m experiments.train --config experiments/configs/pick.py:cpu,transformer \
        --config.dataset.path="$w/pick.h5" "--config.model.conv_channels=(8,16,32)" --config.train.eval_every=0 \
        --config.train.progress=False --config.train.init_from="$w/base" --config.train.max_steps=1000 \
        --config.optim.lr=3e-4 --config.optim.warmup_steps=50 --workdir "$w/control"
    score control "$w/control"
    kill "$watchdog" 2>/dev/null; pack
    out=$final
    ;;
  steps)  # the CPU learning scale's step count: the three-block Transformer of `dagger` trained for
           # STEPS_N steps (default 6,000, cosine over them) with a learning curve every STEPS_N/4 on 64
           # positions (sampler seed 2000), then scored on the 256 positions (seed 1000); one process.
           # Back under $out: summary.txt and steps_logs.tgz.
    final=$out; w=${DAGGER_WORK:-/tmp/steps}; out=$w/logs; mkdir -p "$out"
    export JAX_COMPILATION_CACHE_DIR=$w/jax_cache
    n=${STEPS_N:-6000}
    run demos 120 python3 -m experiments.generate_demos --task pick --num 256 --image-size 64 --seed 0 \
        --batch-size 256 --out "$w/pick.h5" --no-progress
    run train 260 python3 -m experiments.train --config experiments/configs/pick.py:cpu,transformer \
        --config.dataset.path="$w/pick.h5" "--config.model.conv_channels=(8,16,32)" --config.train.max_steps="$n" \
        --config.train.eval_every=$((n / 4)) --config.train.eval_episodes=64 --config.train.max_seconds=230 \
        --config.train.progress=False --workdir "$w/run"
    run eval 90 python3 -m experiments.evaluate --checkpoint "$w/run" --task pick --which latest \
        --initial-positions random --seed 1000 --num-episodes 256 --out "$w/eval" --no-progress
    grep -h "(model)\|max_seconds\|done:" "$out/train.txt" "$out/eval.txt" > "$final/summary.txt"
    cp "$w/run/learning_curve.json" "$final/" 2>/dev/null
    tar czf "$final/steps_logs.tgz" -C "$w" logs eval/episodes.jsonl 2>/dev/null
    out=$final
    ;;
  budget)  # the CPU learning scale's two budgets apart (train.parts, docs/TRAINING.md): BUDGET_DEMOS
          # (256) demos at 64 px; gaze networks and Transformer policies trained in separate runs,
          # one GAZE:POLICY step pair per BUDGET_PAIRS entry (each gaze network once; no training
          # starts after BUDGET_TRAIN_UNTIL s, nor the data rows after BUDGET_DATA_UNTIL s); the
          # baseline's policy after the first pair, on its gaze network; then all of them closed
          # loop on the 256 positions (seed 1000) in one process, and the train step's samples/s at
          # batch 512 (256 px) from the HDF5 loader and from device memory. One process at a time.
          # Back under $out: summary.txt, train_data.txt, budget_logs.tgz.
    final=$out; w=${BUDGET_WORK:-/tmp/budget}; out=$w/logs; mkdir -p "$out"
    export JAX_COMPILATION_CACHE_DIR=$w/jax_cache
    run demos 120 python3 -m experiments.generate_demos --task pick --num "${BUDGET_DEMOS:-256}" --image-size 64 \
        --seed 0 --batch-size 256 --out "$w/pick.h5" --no-progress
    cfg=(--config experiments/configs/pick.py:cpu,transformer --config.dataset.path="$w/pick.h5"
         --config.train.progress=False --config.train.eval_every=0)
    until=${BUDGET_TRAIN_UNTIL:-300}; runs=()
    for pair in ${BUDGET_PAIRS:-6000:6000 6000:12000 12000:12000}; do
      g=${pair%%:*}; p=${pair#*:}
      [ "$SECONDS" -lt "$until" ] || break
      [ -f "$w/gaze$g/config.json" ] || run "gaze$g" 200 python3 -m experiments.train "${cfg[@]}" \
          --config.train.parts=gaze --config.train.max_steps="$g" --config.train.max_seconds=170 --workdir "$w/gaze$g"
      [ "$SECONDS" -lt "$until" ] || break
      run "transformer_g${g}_p$p" 150 python3 -m experiments.train "${cfg[@]}" --config.train.parts=policy \
          --config.train.gaze_from="$w/gaze$g" --config.train.max_steps="$p" --config.train.max_seconds=120 \
          --workdir "$w/transformer_g${g}_p$p"
      runs+=(--checkpoint "$w/transformer_g${g}_p$p")
      if [ ${#runs[@]} -eq 2 ]; then  # the baseline after the first pair
        run "baseline_g${g}_p$p" 120 python3 -m experiments.train "${cfg[@]}" --config.model.name=baseline \
            --config.train.parts=policy --config.train.gaze_from="$w/gaze$g" --config.train.max_steps="$p" \
            --config.train.max_seconds=100 --workdir "$w/baseline_g${g}_p$p"
        runs+=(--checkpoint "$w/baseline_g${g}_p$p")
      fi
    done
    run eval 150 python3 -m experiments.evaluate "${runs[@]}" --task pick --which latest \
        --initial-positions random --seed 1000 --num-episodes 256 --out "$w/eval" --no-progress
    python3 - "$w/eval/results.json" > "$final/summary.txt" <<'PY'
import json, os, sys
if not os.path.exists(sys.argv[1]):
  print("no results"); sys.exit()
for m in json.load(open(sys.argv[1]))["models"]:
  print(m["label"], m["checkpoint_step"], " ".join(
      f"{k} {v['success_rate'] * 100:.1f}% [{v['ci95'][0] * 100:.1f},{v['ci95'][1] * 100:.1f}]"
      for k, v in m["subtasks"].items()))
PY
    tar czf "$final/budget_logs.tgz" -C "$w" logs eval/episodes.jsonl eval/results.json 2>/dev/null
    [ "$SECONDS" -lt "${BUDGET_DATA_UNTIL:-430}" ] && run train_data 150 python3 benchmarks/train.py --no-torch \
        --models transformer --no-full --no-policy --data hdf5,device --data-batches 512 --steps 20 --warmup 2
    cp "$out/train_data.txt" "$final/" 2>/dev/null
    tar czf "$final/budget_logs.tgz" -C "$w" logs eval/episodes.jsonl eval/results.json 2>/dev/null
    out=$final
    ;;
  pick_models)  # the paper-scale Pick experiment in one call: 1,030 demos at 256 px, ONE gaze network
                # (PICK_GAZE_STEPS, 2,000; stopped by PICK_GAZE_S of wall), the three models' policies on it
                # (PICK_POLICY_STEPS, 4,000, each stopped by PICK_POLICY_S; global batch 512, lr 1e-3 cosine,
                # validation every 1,000 steps choosing "best"), the three on the same 1,024 positions (seed
                # 1000) in one evaluation program, RESULTS.md. PICK_CURVE_EVERY=N adds a learning curve every N
                # steps on 32 positions (seed 2000) that chooses "best" instead (an estimated ~25 s a model, mostly its compile).
                # Back under $out: pick_models.txt (the log), pick_models_results.tgz (RESULTS.md/.json,
                # figures, stage outputs, no checkpoints) and pick_models_pretrained.tgz (each model's
                # evaluated checkpoint in float16, for experiments.evaluate / experiments.distraction).
    w=${PICK_WORK:-/tmp/pick_models}
    curve=(--train-set train.eval_every="${PICK_CURVE_EVERY:-0}")
    [ "${PICK_CURVE_EVERY:-0}" -gt 0 ] && curve+=(--train-set train.eval_episodes=32 --train-set train.best_by=success)
    run pick_models "${PICK_S:-572}" python3 -m experiments.reproduce --scale full --tasks pick --seeds 0 \
        --no-attention --eval-groups shared --out "$w" --results "$w/RESULTS.md" --no-progress \
        --train-set train.max_steps="${PICK_POLICY_STEPS:-4000}" --train-set train.max_seconds="${PICK_POLICY_S:-100}" \
        --train-set optim.lr=1e-3 --train-set optim.schedule=cosine --train-set optim.warmup_steps=100 \
        --train-set train.gaze_aug_px=4 --train-set train.val_every=1000 --train-set train.keep_latest=1 "${curve[@]}" \
        --gaze-set train.max_steps="${PICK_GAZE_STEPS:-2000}" --gaze-set train.max_seconds="${PICK_GAZE_S:-130}"
    (cd "$w" && tar czf "$out/pick_models_results.tgz" --exclude='*/checkpoints' --exclude=./data \
        RESULTS.md RESULTS.json RESULTS_figures runs eval 2>/dev/null)
    run pick_models_pretrained "${PICK_PRETRAINED_S:-20}" python3 -c "from experiments.make_pretrained import main
for m in ('transformer', 'baseline', 'baseline_gap'):
    main(['--run', f'$w/runs/pick/{m}_s0', '--out', f'$w/pretrained/{m}_s0', '--max-mb', '8'])"
    [ -d "$w/pretrained" ] && tar czf "$out/pick_models_pretrained.tgz" -C "$w" pretrained
    ;;
  *) echo "unknown section $1 (core|tasks|all|mini|formats|short|camera_sweep|closed_loop|camera_cull|speed|command_buffers|trace|camera_demos|compile_options|compile|pick_transformer|memory|dagger|steps|budget|pick_models)"; exit 2;;
esac
