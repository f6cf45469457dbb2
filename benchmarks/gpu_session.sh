#!/usr/bin/env bash
# One device call: throughput table (paper protocol), then an Ant learning run until the time is up.
# Usage (after the install line): bash benchmarks/gpu_session.sh $OUT 540
set -u
out=$1; budget=${2:-540}; t0=$(date +%s)
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$out/device.txt"
python3 -c "import jax; print(jax.__version__, jax.devices())" | tee -a "$out/device.txt"
timeout $((budget * 55 / 100)) python3 -m benchmarks.throughput --env ant --settings paper \
  --out "$out/throughput.jsonl" 2>&1 | grep -v -i "warp\|warning" | tee "$out/throughput.log"
left=$((budget - ($(date +%s) - t0) - 15))
echo "learning run with ${left}s left"
[ "$left" -gt 60 ] && timeout "$left" python3 -m esac_mjx.cli --env ant --preset esac_flow \
  --num-timesteps 200000 --num-seeds 3 --num-envs 5 --num-evals 20 --num-eval-envs 10 \
  --no-checkpoint --logdir "$out/ant_esac_flow" 2>&1 | grep -v -i "warp\|warning" | tail -30
cp "$out/ant_esac_flow/metrics.jsonl" "$out/ant_metrics.jsonl" 2>/dev/null
rm -rf "$out/ant_esac_flow"
echo "total $(( $(date +%s) - t0 ))s"
