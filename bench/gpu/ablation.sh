# bash bench/gpu/ablation.sh END_S STAGES... : the `base` vs `forewam` ablation (issue #7) on ONE machine's
# demos. `data` and `cache` run once, in /tmp/proof (forewam's folder; /tmp/proof_base links to them);
# `train` trains both arms at the same time on the one GPU (two processes, each resuming its own run)
# until END_S seconds into the call; `eval` evaluates both, one after the other (they share Warp's kernel
# cache). Every stage resumes, so the ablation spreads over several calls. STEPS (default 1500) sets both
# arms' optimizer steps; EXTRA adds learning_proof flags to both.
export PYTHONUNBUFFERED=1
END=$1; shift
export EXTRA="--steps ${STEPS:-1500} ${EXTRA:-}"  # both arms, every stage
mkdir -p /tmp/proof_base
ln -sfn /tmp/proof/data /tmp/proof_base/data
ln -sfn /tmp/proof/cache /tmp/proof_base/cache
for st in "$@"; do
  case $st in
    data|cache)
      bash bench/gpu/proof.sh $((END - SECONDS)) "$st" ;;
    train)
      L=$((END - SECONDS))
      bash bench/gpu/proof.sh $L train > /tmp/train_forewam.log 2>&1 &
      ABLATION=base bash bench/gpu/proof.sh $L train > /tmp/train_base.log 2>&1 &
      wait
      for a in forewam base; do echo "== train $a"; tail -n 8 /tmp/train_$a.log; done ;;
    eval)
      for a in forewam base; do
        echo "== eval $a"
        ABLATION=$a bash bench/gpu/proof.sh $((END - SECONDS)) eval
      done ;;
    *) echo "[ablation] unknown stage $st (data, cache, train, eval)"; exit 2 ;;
  esac
  echo "[ablation] after $st: ${SECONDS}s"
done
