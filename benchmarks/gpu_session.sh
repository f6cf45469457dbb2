#!/usr/bin/env bash
# Device call 1: throughput tables (paper protocol, then 1024 envs) and the per-part profile.
# Usage (after the install line): bash benchmarks/gpu_session.sh $OUT 570
# Every stage has its own time limit, so a slow or broken stage leaves the later ones their time.
set -u
out=$1; budget=${2:-570}; t0=$(date +%s)
left() { echo $((budget - ($(date +%s) - t0) - 10)); }
quiet() { grep -v -i "warp\|warning\|warn(" ; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$out/device.txt"
python3 -c "import jax, mujoco, brax; print(jax.__version__, mujoco.__version__, brax.__version__, jax.devices())" | tee -a "$out/device.txt"
M=sac,sdac,esac_flow_tide,esac_flow_best_of_n,esac_flow_tide_bf16,esac_flow_tide_fused_bf16,esac_flow_tide_float32
timeout $(( $(left) * 45 / 100 )) python3 -m benchmarks.throughput --env ant --settings paper \
  --methods $M --out "$out/throughput.jsonl" 2>&1 | quiet | tee "$out/throughput_paper.log"
timeout $(( $(left) * 50 / 100 )) python3 -m benchmarks.profile --env ant --precision tf32,bf16 \
  --out "$out/profile.jsonl" 2>&1 | quiet | tee "$out/profile.log"
timeout $(left) python3 -m benchmarks.throughput --env ant --settings parallel \
  --methods sac,esac_flow_tide,esac_flow_tide_bf16,esac_flow_tide_fused_bf16,sac_bf16 --out "$out/throughput.jsonl" 2>&1 | quiet \
  | tee "$out/throughput_parallel.log"
echo "total $(( $(date +%s) - t0 ))s"
