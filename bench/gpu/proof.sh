# bash .gpu/proof.sh END_S STAGES... : run learning_proof stages on the device; the train stage gets
# the seconds left until END_S (from the call's start) minus what the later stages need (RESERVE_S).
# EXTRA='--eval-2step ...' adds learning_proof flags. ABLATION=base runs the `base` ablation in /tmp/proof_base (default: forewam in /tmp/proof);
# WORK=DIR and TAG=NAME override the work folder and the names of the files copied to $OUT.
source bench/gpu/setup.sh >/dev/null
export PYTHONUNBUFFERED=1
END=$1; shift
A=${ABLATION:-forewam}; W=/tmp/proof; [ "$A" = forewam ] || W=/tmp/proof_$A
W=${WORK:-$W}; T=${TAG:-$A}  # WORK: another work folder (ablation.sh seeds); TAG: names of the files in $OUT
P=(python3 bench/learning_proof.py --work $W --ablation $A --preset small --suite libero_object --task 0 --demos 50
   --demo-worlds 50 --steps 2500 --batch-size 32 --lr 2e-4 --warmup-steps 150 --teacher-steps 300 --bf16
   --bundle /tmp/bundle --baselines "" --eval-worlds 50 --episodes 50 ${EXTRA:-})
for st in "$@"; do
  if [ "$st" = train ]; then
    S=$((END - SECONDS - ${RESERVE_S:-0})); echo "[gpu] train seconds $S"
    [ $S -gt 40 ] || continue
    "${P[@]}" --stages train --train-seconds $S 2>&1 | grep -v -i "warn\|cuda_timer\|absl"  | tail -30
  else
    "${P[@]}" --stages $st 2>&1 | grep -v -i "warn\|cuda_timer\|absl" | tail -20
  fi
  echo "[gpu] after $st: ${SECONDS}s"
done
cp $W/proof.json $OUT/proof_$T.json 2>/dev/null; cp $W/ckpt/metrics.jsonl $OUT/metrics_$T.jsonl 2>/dev/null
for d in $W/eval_*; do [ -f $d/results.json ] && cp $d/results.json $OUT/${T}_$(basename $d).json; done
du -sh $W/* 2>/dev/null
