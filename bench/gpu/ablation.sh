# bash bench/gpu/ablation.sh END_S STAGES... : the `base` vs `forewam` ablation (issue #7) on ONE machine's
# demos. `data` and `cache` run once per seed, in forewam's folder (/tmp/proof; base's links to them);
# `train` trains both arms at the same time on the one GPU (two processes, each resuming its own run)
# until END_S seconds into the call; `eval` evaluates both, one after the other (they share Warp's kernel
# cache). Every stage resumes, so the ablation spreads over several calls. STEPS (default 1500) sets both
# arms' optimizer steps; EXTRA adds learning_proof flags to both; MIN_TRAIN_S (default 200) skips a
# train stage that would start with fewer seconds left in the call.
export PYTHONUNBUFFERED=1
END=$1; shift
# SEED=k (default 0): the model seed of both arms (initialisation, the random VAE, data order). Every
# seed trains on the one recording in /tmp/proof/data (the `data` stage always runs there, seed 0);
# seed k>0 works in /tmp/proof_sk and /tmp/proof_base_sk and needs its own `cache` stage (the latents
# come from that seed's VAE), shared by both arms.
SEED=${SEED:-0}; S=""; [ "$SEED" = 0 ] || S=_s$SEED
FW=/tmp/proof$S; BW=/tmp/proof_base$S
export EXTRA="--steps ${STEPS:-1500} ${EXTRA:-}"  # both arms, every stage
mkdir -p $FW $BW
[ -z "$S" ] || ln -sfn /tmp/proof/data $FW/data
ln -sfn /tmp/proof/data $BW/data
ln -sfn $FW/cache $BW/cache
arm() {  # arm forewam|base END STAGE: one arm's stage of this seed
  local w=$FW; [ "$1" = forewam ] || w=$BW
  ABLATION=$1 WORK=$w TAG=$1$S EXTRA="$EXTRA --seed $SEED" bash bench/gpu/proof.sh $2 $3
}
for st in "$@"; do
  case $st in
    data)
      bash bench/gpu/proof.sh $((END - SECONDS)) data ;;  # seed 0's folder; a finished recording is kept
    cache)
      arm forewam $((END - SECONDS)) cache ;;
    train)
      L=$((END - SECONDS))
      # Start-up (imports, loading, forewam's 300 teacher steps, two compiles) takes minutes and the
      # train seconds are checked only in the training loop: with less left, the call's limit would
      # kill both arms before their first checkpoint (2026-12-19: 100 s left, base lost 74 steps).
      if [ $L -lt ${MIN_TRAIN_S:-200} ]; then
        echo "[ablation] train skipped: ${L}s left, less than MIN_TRAIN_S=${MIN_TRAIN_S:-200}; run it in the next call"
        continue
      fi
      arm forewam $L train > /tmp/train_forewam$S.log 2>&1 &
      arm base $L train > /tmp/train_base$S.log 2>&1 &
      wait
      for a in forewam base; do echo "== train $a (seed $SEED)"; tail -n 8 /tmp/train_$a$S.log; done ;;
    eval)
      for a in forewam base; do
        echo "== eval $a (seed $SEED)"
        arm $a $((END - SECONDS)) eval
      done ;;
    *) echo "[ablation] unknown stage $st (data, cache, train, eval)"; exit 2 ;;
  esac
  echo "[ablation] after $st: ${SECONDS}s"
done
