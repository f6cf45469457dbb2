#!/usr/bin/env bash
# One device call. Usage (after the install line): bash benchmarks/gpu_session.sh MODE $OUT SECONDS
#   core: throughput table (paper protocol, then 1024 envs), then a 3-seed esac_flow Ant learning run until the time is up
#   tp / learn: the two halves of core, each with the whole call (two warm calls back to back);
#        SETTINGS=parallel bash ... tp: only the 1024-env half of the table
#   parallel: the 1024-env table (core methods, sac_fresh_reset, bf16, Brax SAC), then 4096 envs x 64
#             updates per step (performance target 5) for esac_flow TIDE (tf32, bf16, fused bf16),
#             then the fused-kernel block-size sweep
#   kernels: the fused-kernel block-size sweep, then the per-part profile (tf32, bf16, fused) (a short call)
#   learnc: a 3-seed esac_flow Ant learning run (STEPS env steps, default 300000) that goes on across
#           calls on the same warm machine: it lives in runs/gpu_learn (git-ignored, so kept there
#           between warm calls), resumes from its last checkpoint, and copies its logs to $OUT
#   perf: env-step / update overheads, per-part profile (tf32, bf16, fused), then the 1024-env throughput table
#   table: the paper-protocol throughput table alone (for a short call)
#   profile: fused-kernel block-size sweep (benchmarks/kernel_sweep.py), per-part profile (tf32, bf16, fused), then the paper-protocol precision / fused /
#            unrolled variants of esac_flow TIDE beside the default (no Brax SAC: it alone takes ~170 s)
#   experiments: the exploration ablation (Ant, flow: tide, ucb, thompson, SDAC), collapse's shared arm (its
#             independent arm is the ablation's tide group) and the main table's Ant SAC row as six
#             concurrent processes (STEPS env steps, default 60000; 3 seeds; 20 envs x 4 updates),
#             resumed across warm calls from runs/exp
#   scaling: benchmarks.scaling (throughput vs seeds in one program, incl. 5 seeds in bf16 = target 1, then vs num_envs)
#   target1: 5 seeds in one program at the paper protocol, tf32 and bf16 (performance target 1)
#   followup: what session 8's changes need measured, in one call: the kernel compiled by jaxlib's
#             own Triton (checks benchmarks/triton_report.py's CPU figures), target1, then `sac` at 1024 envs
#             beside Brax SAC (updates without lax.cond), then SAC's per-part profile at 1024 envs
#   devices: benchmarks.devices, an 8-seed esac_flow Ant sweep on one GPU and on all GPUs (multi-GPU kinds)
#   flags: XLA GPU flag sets vs the default flags (benchmarks/xla_flags.py), esac_flow TIDE at the paper protocol
# Every stage has its own time limit, so a slow or broken stage leaves the later ones their time.
set -u
mode=$1; out=$2; budget=${3:-560}; t0=$(date +%s)
left() { echo $((budget - ($(date +%s) - t0) - 10)); }
quiet() { grep -v -i "warp\|warning\|warn(" ; }
# the stages several modes share; $1 = their time limit in seconds
kernel_sweep() { timeout $1 python3 -m benchmarks.kernel_sweep --out "$out/kernel_sweep.jsonl" 2>&1 | quiet | tee "$out/kernel_sweep.log"; }
# (tf32 and the fused rows were measured in session 8; bf16 is the same-run baseline of bf16_act)
profile() { timeout $1 python3 -m benchmarks.profile --env ant --precision bf16,bf16_act --no-fused --out "$out/profile.jsonl" 2>&1 | quiet | tee "$out/profile.log"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$out/device.txt"
python3 -c "import jax, mujoco, brax; print(jax.__version__, mujoco.__version__, brax.__version__, jax.devices())" | tee -a "$out/device.txt"
if [ "$mode" = table ]; then
  timeout $(left) python3 -m benchmarks.throughput --env ant --settings paper \
    --methods esac_flow_tide,esac_flow_tide_unrolled,esac_flow_tide_bf16,esac_flow_tide_fused_bf16,sac,sdac \
    --out "$out/throughput.jsonl" 2>&1 | quiet | tee "$out/throughput_paper.log"
elif [ "$mode" = profile ]; then
  kernel_sweep 100
  profile $(( $(left) * 55 / 100 ))
  timeout $(left) python3 -m benchmarks.throughput --env ant --settings paper --no-brax \
    --methods esac_flow_tide,esac_flow_tide_bf16,esac_flow_tide_bf16_act,esac_flow_tide_fused_bf16,esac_flow_tide_unrolled \
    --out "$out/throughput.jsonl" 2>&1 | quiet | tee "$out/throughput_paper.log"
elif [ "$mode" = parallel ]; then
  # SHORT=1 (a call of ~400 s): the four core methods and Brax SAC, then the kernel sweep
  if [ "${SHORT:-0}" = 1 ]; then M=sac,sdac,esac_flow_tide,esac_flow_best_of_n; share=85
  else M=sac,sac_fresh_reset,sdac,esac_flow_tide,esac_flow_best_of_n,esac_flow_tide_bf16; share=68; fi
  timeout $(( $(left) * share / 100 )) python3 -m benchmarks.throughput --env ant --settings parallel \
    --methods $M --out "$out/throughput.jsonl" 2>&1 | quiet | tee "$out/throughput.log"
  [ "${SHORT:-0}" = 1 ] || timeout $(( $(left) * 70 / 100 )) python3 -m benchmarks.throughput --env ant --settings massive --no-brax \
    --methods esac_flow_tide,esac_flow_tide_bf16,esac_flow_tide_fused_bf16 --out "$out/throughput.jsonl" 2>&1 | quiet | tee "$out/throughput_massive.log"
  kernel_sweep $(left)
elif [ "$mode" = kernels ]; then
  kernel_sweep $(( $(left) * 45 / 100 ))
  profile $(left)
elif [ "$mode" = learnc ]; then
  d=runs/gpu_learn
  if ls $d/checkpoints 2>/dev/null | grep -q -E '^[0-9]+$'; then args="--resume $d"; echo "resuming $d"
  else rm -rf $d; args="--env ${ENV:-ant} --preset ${PRESET:-esac_flow} --num-timesteps ${STEPS:-300000} --num-seeds 3
    --num-envs 20 --updates-per-step 4 --num-evals ${EVALS:-$(( ${STEPS:-300000} / 5000 ))} --num-eval-envs 5 --logdir $d"; fi
  # A persistent compile cache beside the run (also kept between warm calls): a resumed call
  # loads the epoch program instead of compiling it again (~100 s of each call otherwise).
  export JAX_COMPILATION_CACHE_DIR=$PWD/runs/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
  # SIGINT, not SIGTERM: the CLI then writes its summary; the last finished epoch's checkpoint stays.
  timeout -s INT $(left) python3 -m esac_mjx.cli $args --no-render ${OVERRIDES:-} 2>&1 | quiet | tail -30
  mkdir -p "$out/gpu_learn" && (cd $d && find . -path ./checkpoints -prune -o -path ./tb -prune -o -type f -print \
    | xargs -I{} cp --parents {} "$out/gpu_learn/")
elif [ "$mode" = experiments ]; then
  # Issue 3's two experiments and the main table's Ant SAC row, all at once (six JAX processes
  # on one GPU, 15% of its memory each), 20 envs x 4 updates per vectorised step (the paper's one
  # update per 5 env steps). The collapse experiment trains only its shared-critic arm: its
  # independent arm is the ablation's TIDE group (the same configuration), imported afterwards.
  # Everything lives in the git-ignored runs/exp, which the device keeps between warm calls:
  # each call continues every run from its last finished epoch (checkpoints) with the compile
  # cache beside it, then copies the logs and figures to $out.
  d=runs/exp; mkdir -p $d; S=${STEPS:-60000}; E=${EVALS:-24}
  export JAX_COMPILATION_CACHE_DIR=$PWD/runs/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1 XLA_PYTHON_CLIENT_MEM_FRACTION=0.15
  # XENV / XOVER (config fields for every ESAC run): a CPU smoke test of this mode at toy size
  common="--num-timesteps $S --num-seeds 3 --num-envs 20 --num-evals $E"; x=${XENV:-ant}; xo=${XOVER:-}
  timeout -s INT -k 20 $(( $(left) - 40 )) python3 -m experiments.collapse --env $x $common --override updates_per_step=4 --override "$xo" \
    --modes shared --out-dir $d/collapse --checkpoint-dir $d/ck_collapse > "$out/collapse_shared.log" 2>&1 &
  for r in tide ucb thompson sdac; do
    if [ $r = sdac ]; then sel="--backbones="; else sel="--backbones esac_flow --rules $r --no-sdac"; fi
    timeout -s INT -k 20 $(( $(left) - 40 )) python3 -m experiments.exploration_ablation --envs $x $sel $common \
      --override updates_per_step=4 --override "$xo" --checkpoint-dir $d/ck_ablation --out $d/ablation.jsonl > "$out/ablation_$r.log" 2>&1 &
  done
  timeout -s INT -k 20 $(( $(left) - 40 )) python3 -m experiments.main_table --envs $x --presets sac $common --override updates_per_step=4 --override "$xo" \
    --checkpoint-dir $d/ck_main --out $d/main.jsonl > "$out/main_sac.log" 2>&1 &
  wait
  g=$(grep -l '"exploration": "tide"' $d/ck_ablation/*/group.json 2>/dev/null | head -1)
  if [ -n "$g" ]; then imp="--independent-from $d/ablation.jsonl $(dirname $g)"; else imp=""; fi
  python3 -m experiments.collapse --plot-only --out-dir $d/collapse $imp 2>&1 | quiet | tail -8
  python3 -m experiments.report $d/ablation.jsonl --out-dir $d/ablation --with-paper table3 2>&1 | quiet | tail -12
  tail -n 4 "$out"/*.log | quiet
  cp -r $d/collapse $d/ablation $d/*.jsonl "$out/" 2>/dev/null
elif [ "$mode" = scaling ]; then
  # 5 seeds is performance target 1 (tf32, the default, and bf16); 5 envs on the num_envs axis
  # would repeat the 1-seed row, so that axis starts at 64
  timeout $(left) python3 -m benchmarks.scaling --env ant --seeds ${SEEDS:-1,2,4,5,8,16,32} --num-envs ${ENVS:-64,256,1024,4096} \
    --precision default,bf16@5 --compile-workers ${WORKERS:-6} --out "$out/scaling.jsonl" 2>&1 | quiet | tee "$out/scaling.log"
elif [ "$mode" = target1 ]; then
  timeout $(left) python3 -m benchmarks.scaling --env ant --seeds 5 --num-envs "" --precision tf32,bf16 \
    --out "$out/scaling.jsonl" 2>&1 | quiet | tee "$out/target1.log"
elif [ "$mode" = followup ]; then
  # jaxlib's own Triton compiles the kernel variants (shared memory, spills): checks the CPU report's figures
  timeout 60 python3 -m benchmarks.triton_report --jaxlib --block-rows 128,64 --num-warps 8 \
    --out "$out/triton_jaxlib.jsonl" 2>&1 | quiet | tail -12
  # shares of a 560 s call: ~190 s for the two 5-seed compiles and timings, ~230 s for sac and Brax
  # SAC (whose warm-up alone took 130 s in session 8), the rest for SAC's profile
  timeout $(( $(left) * 40 / 100 )) python3 -m benchmarks.scaling --env ant --seeds 5 --num-envs "" --precision tf32,bf16 \
    --out "$out/scaling.jsonl" 2>&1 | quiet | tee "$out/target1.log"
  timeout $(( $(left) - 60 )) python3 -m benchmarks.throughput --env ant --settings parallel --methods sac \
    --out "$out/throughput.jsonl" 2>&1 | quiet | tee "$out/throughput.log"
  timeout $(left) python3 -m benchmarks.profile --env ant --preset sac --num-envs 1024 \
    --out "$out/profile_sac.jsonl" 2>&1 | quiet | tee "$out/profile_sac.log"
elif [ "$mode" = devices ]; then
  nvidia-smi -L | tee -a "$out/device.txt"
  timeout $(left) python3 -m benchmarks.devices --env ant --preset esac_flow --num-seeds ${SEEDS:-8} \
    --num-timesteps ${STEPS:-20000} --out "$out/devices.jsonl" 2>&1 | quiet | tee "$out/devices.log"
elif [ "$mode" = flags ]; then
  timeout $(left) python3 -m benchmarks.xla_flags --env ant --setting paper --methods esac_flow_tide \
    --timeout $(( $(left) / 6 )) --out "$out/xla_flags.jsonl" 2>&1 | quiet | tee "$out/xla_flags.log"
elif [ "$mode" = core ] || [ "$mode" = tp ] || [ "$mode" = learn ]; then
  M=sac,sdac,esac_flow_tide,esac_flow_best_of_n  # the core table; precision/fused variants: table, perf
  share=62; [ "$mode" = tp ] && share=100 && M=$M,sac_fresh_reset
  [ "$mode" = learn ] || timeout $(( $(left) * share / 100 )) python3 -m benchmarks.throughput --env ant \
    --settings ${SETTINGS:-paper,parallel} --methods $M --out "$out/throughput.jsonl" 2>&1 | quiet | tee "$out/throughput.log"
  if [ "$mode" != tp ]; then
    echo "learning run with $(left)s left"
    # 20 envs x 4 updates per vectorised step keeps the paper's 1 update per 5 env steps with a
    # quarter of its sequential acting steps; short epochs (5k env steps) so a run cut by the time
    # limit still leaves its curve.
    timeout $(left) python3 -m esac_mjx.cli --env ant --preset esac_flow --num-timesteps 1000000 \
      --num-seeds 3 --num-envs 20 --updates-per-step 4 --num-evals 200 --num-eval-envs 5 --no-checkpoint \
      --logdir "$out/ant_esac_flow" 2>&1 | quiet | tail -40
    rm -rf "$out/ant_esac_flow/tb"
  fi
else
  timeout $(( $(left) / 6 )) python3 -m benchmarks.overheads --env ant --out "$out/overheads.jsonl" 2>&1 | quiet | tail -3
  profile $(( $(left) * 55 / 100 ))
  timeout $(left) python3 -m benchmarks.throughput --env ant --settings parallel \
    --methods sac,sac_fresh_reset,esac_flow_tide,esac_flow_tide_unrolled,esac_flow_tide_bf16,esac_flow_tide_fused_bf16 \
    --out "$out/throughput.jsonl" 2>&1 | quiet | tee "$out/throughput_parallel.log"
fi
echo "total $(( $(date +%s) - t0 ))s"
