# bash bench/gpu/speed.sh [NAMES...] : the queued speed experiments of bench/NOTES.md (JAX only: a bare
# device machine runs them, no MuJoCo bring-up). Each variant is its own process (XLA_FLAGS are
# per process) with its own time limit, and writes $OUT/<name>.json (bench/latency.py writes after
# every row). No names: all, in the order below. Times include compilation: the first calls are slow.
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache PYTHONPATH=$PWD
O=${OUT:-bench/results}
CB=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL
CB_NOLOOP=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL  # graphs without the loop bodies
LAT=(python3 bench/latency.py --preset wan2.1-1.3b --batch 1 --dtype bfloat16 --repeats 20)
LAT64=(python3 bench/latency.py --preset wan2.1-1.3b --batch 64 --dtype bfloat16 --repeats 5)
# Limits include compilation: the unrolled variants compile for about 50-75 s per function (2026-12-19).
# The first variant on a fresh machine compiles slowest: lat_b1_cudnn_u30 ran into 300 s there (2026-12-25),
# the cmdbuf variant after it took 201 s.
declare -A T=([lat_b1_xla_u1]=150 [lat_b1_xla_u1_cmdbuf]=150 [train_wan_b4_blocks]=200 [lat_b1_cudnn_u30]=400
  [lat_b1_xla_u30]=300 [lat_b1_cudnn_u30_cmdbuf_noloop]=300 [lat_b64_cudnn_u30]=400 [train_wan_b8_blocks]=250
  [lat_b1_xla_u30_padded]=300 [lat_b64_cudnn_u30_padded]=400 [lat_b1_cudnn_u30_padded]=400 [lat_b1_cudnn_u30_trace]=400
  [lat_b1_cudnn_u30_kvslots]=590 [lat_b64_cudnn_u30_kvslots]=590)
declare -A C=(
  [lat_b1_xla_u1]="${LAT[*]} --attention xla --unroll 1"
  [lat_b1_xla_u1_cmdbuf]="env XLA_FLAGS=$CB ${LAT[*]} --attention xla --unroll 1"
  [train_wan_b4_blocks]="python3 bench/train_step.py --preset wan2.1-1.3b --batch 4 --bf16 --remat blocks --repeats 3"
  [lat_b1_cudnn_u30]="${LAT[*]} --attention cudnn --unroll 30"
  [lat_b1_xla_u30]="${LAT[*]} --attention xla --unroll 30"
  [lat_b1_cudnn_u30_cmdbuf_noloop]="env XLA_FLAGS=$CB_NOLOOP ${LAT[*]} --attention cudnn --unroll 30"
  [lat_b64_cudnn_u30]="${LAT64[*]} --attention cudnn --unroll 30"
  # The context as before 2026-12-25 (513 rows, no bias): the A/B of bench/NOTES.md section 9.
  [lat_b1_xla_u30_padded]="${LAT[*]} --attention xla --unroll 30 --context padded"
  [lat_b64_cudnn_u30_padded]="${LAT64[*]} --attention cudnn --unroll 30 --context padded"
  [lat_b1_cudnn_u30_padded]="${LAT[*]} --attention cudnn --unroll 30 --context padded"
  # The same with 3 policy calls under jax.profiler: per GPU stream busy time against span (NOTES section 10)
  [lat_b1_cudnn_u30_trace]="${LAT[*]} --attention cudnn --unroll 30 --trace 3 --trace-dir /tmp/lattrace"
  # The cache's action rows written in place (ForeWAMConfig.action_kv_layout) against the per-layer
  # concatenation, one process, both traced (NOTES section 11: memcpy128 was 23% of the GPU's time)
  [lat_b1_cudnn_u30_kvslots]="${LAT[*]} --attention cudnn --unroll 30 --action-kv concat slots --trace 3 --trace-dir /tmp/lattrace"
  [lat_b64_cudnn_u30_kvslots]="${LAT64[*]} --attention cudnn --unroll 30 --action-kv concat slots"
  [train_wan_b8_blocks]="python3 bench/train_step.py --preset wan2.1-1.3b --batch 8 --bf16 --remat blocks --repeats 3")
# No names: the ones not yet run (bench/NOTES.md, "Next experiments"), most informative first.
names=("$@"); [ ${#names[@]} -gt 0 ] || names=(lat_b1_cudnn_u30_kvslots lat_b64_cudnn_u30_kvslots
  lat_b1_cudnn_u30_padded lat_b64_cudnn_u30_padded train_wan_b8_blocks)
nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null
for n in "${names[@]}"; do
  [ -n "${C[$n]:-}" ] || { echo "[speed] unknown experiment $n (known: ${!C[*]})"; continue; }
  echo "[speed] $n (limit ${T[$n]} s): ${C[$n]}"
  timeout "${T[$n]}" ${C[$n]} --out "$O/$n.json" 2>&1 | grep -v -i "warn\|cuda_timer\|absl" | tail -5
  echo "[speed] $n ended at ${SECONDS}s"
done
