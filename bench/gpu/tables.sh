# bash bench/gpu/tables.sh END_S STAGES... : the GPU tables of the env (#3), evaluation (#5) and expert (#6)
# benchmarks in time-limited stages, after the three bring-up calls (README.md). Each stage gets the
# seconds left until END_S (counted from the call's start); its JSON stays in /tmp/res (where
# --resume finds it in the next call) and is copied to $OUT after every stage.
# A row whose JSON is already in /tmp/res is skipped (REDO=1 runs it again), so the same line can be
# repeated in the next call after a call ended mid-stage.
#   expert : bench/expert_success.py at 50 worlds, --resume (call again to go on); EXPERT_SUITES, JOBS
#   env    : bench/env_throughput.py at 4096 worlds (render rows at 1024), one process per suite
#            (ENV_SUITES); contact and constraint buffers from LIBERO's peaks (NACON, NJMAX; mjx_envs/env.py), CCD
#            slots NACCD (96) per world: at the default (as many as contacts) 2,048 worlds ran out of memory
#   eval   : bench/eval_throughput.py on the full LIBERO (EVAL_SUITE: all, 2,000 episodes) in one run with
#            --jobs EVAL_JOBS (4) workers, one per merged env (4, one per suite; 6 before the seventeenth session, 2026-12-23), EVAL_WORLDS (500) worlds per batch: what
#            `evaluate.py --suite all --jobs 4 --num-worlds 500` costs (its row is written when it ends: keep it to one call);
#            EVAL_RENDER (always; replan: the cameras only on the steps a policy replanning every 5 reads);
#            EVAL_NACCD: CCD slots per world (set 96-128 with EVAL_WORLDS of ~2,000 and more); EVAL_CHECK: the
#            host reads the done flags every K steps (--check-done-every; default every --replan-steps, 5);
#            EVAL_UNROLL: the control step's substeps per scan iteration (--substep-unroll; default 1, rolled);
#            EVAL_GRAPH: MJX-warp's graph mode (--warp-graph-mode: WARP, WARP_STAGED, WARP_STAGED_EX).
#            EVAL_REFRESH (and PLUS_REFRESH for plus): the controller's kinematics refresh (--osc-refresh: robot, kinematics).
#            A run stopped by the limit still writes its row, with the episodes done and the finished workers
#   evalm  : bench/eval_throughput.py on all 10 tasks of EVALM_SUITES (libero_object, libero_goal, libero_spatial,
#            libero_10), tasks of one scene or one union scene merged (one env per suite; libero_10 three
#            before the seventeenth session, five before the sixteenth), EVALM_WORLDS (500) worlds per batch, one process per suite;
#            EVALM_CHECK="1 5": one row per done-check interval (1: the host waits for every step, as before)
#   plus   : bench/eval_throughput.py --suites libero_plus on the LIBERO-Plus tasks of PLUS_SUITES (libero_spatial)
#            whose base task is in PLUS_TASKS (0 1 2: 696 of its 2,402, one call's worth), all categories,
#            PLUS_WORLDS (500) worlds per batch, merged, --jobs PLUS_JOBS (1), PLUS_MAX_STEPS (the suite's), PLUS_NACCD
#            (CCD slots per world, as EVAL_NACCD); projects all 10,030. Each suite's row is written when it ends, so
#            PLUS_SUITES="libero_spatial libero_object libero_goal libero_10" over two calls runs the whole list
#            (needs .gpu/lp, the LIBERO-Plus wheel, carried in an earlier call)
#   warpcache: Warp's kernel cache (~/.cache/warp, ~19 MB as xz) to $OUT as warpcache_aa, _ab (15 MiB parts);
#            copied into .gpu/wk here, setup.sh unpacks it on the next fresh machine (run it last: it
#            holds the kernels of every scene this machine compiled)
# Device machine only: after each stage it kills every process of the machine whose command line
# holds `--_child` or `mjx_envs.evaluation /` (the stage's orphans), so run elsewhere it kills other
# evaluations too (2026-12-21: a local check of `plus` killed a test's --jobs worker in a CI run beside it).
source bench/gpu/setup.sh >/dev/null
export PYTHONUNBUFFERED=1
END=$1; shift
mkdir -p /tmp/res
quiet() { grep -v -i "warn\|cuda_timer\|absl\|^\[forewam.sources\]   [0-9]"; }
# the children's flags through a variable: a literal pattern would match this call's own command line
kill_children() { local p=--_chil m=mjx_envs.evaluatio; pkill -f -- "${p}d"; pkill -f -- "${m}n /"; }
# a per-suite row already in /tmp/res (an earlier call on this warm machine) is not measured again, so a
# call cut off mid-stage goes on where it stopped when repeated; REDO=1 measures it anew
have() { [ -z "$REDO" ] && [ -f "$1" ] && echo "[gpu] $1 present: skipped"; }
for st in "$@"; do
  L=$((END - SECONDS)); echo "[gpu] $st: $L s left"; [ $L -gt 30 ] || break
  case $st in
    expert)
      timeout $L python3 bench/expert_success.py --bundle /tmp/bundle --worlds 50 --jobs ${JOBS:-7} --resume \
        --suites ${EXPERT_SUITES:-libero_goal libero_spatial libero_object} --out /tmp/res/expert_success.json 2>&1 | quiet
      kill_children ;;
    env)
      for s in ${ENV_SUITES:-libero_object libero_10 libero_spatial libero_goal}; do
        L=$((END - SECONDS)); [ $L -gt 30 ] || break; have /tmp/res/env_throughput_4096_$s.json && continue
        timeout $L python3 bench/env_throughput.py --bundle /tmp/bundle --suites $s --worlds 4096 --render-worlds 1024 \
          --steps 10 --image-size 224 --naconmax-per-world ${NACON:-320} --njmax ${NJMAX:-1024} --naccdmax-per-world ${NACCD:-96} \
          --out /tmp/res/env_throughput_4096_$s.json 2>&1 | quiet
      done ;;
    eval)  # the full LIBERO in one --jobs run (the merged envs of the four suites spread over the workers)
      j=/tmp/res/eval_throughput_full_jobs${EVAL_JOBS:+$EVAL_JOBS}${EVAL_RENDER:+_$EVAL_RENDER}${EVAL_WORLDS:+_w$EVAL_WORLDS}${EVAL_CHECK:+_c$EVAL_CHECK}${EVAL_UNROLL:+_u$EVAL_UNROLL}${EVAL_GRAPH:+_$EVAL_GRAPH}${EVAL_REFRESH:+_$EVAL_REFRESH}.json
      have $j ||
      timeout $L python3 bench/eval_throughput.py --bundle /tmp/bundle --suites ${EVAL_SUITE:-all} \
        --tasks 0 1 2 3 4 5 6 7 8 9 --worlds ${EVAL_WORLDS:-500} --jobs ${EVAL_JOBS:-4} --merge on \
        --render ${EVAL_RENDER:-always} ${EVAL_NACCD:+--naccdmax-per-world $EVAL_NACCD} \
        ${EVAL_CHECK:+--check-done-every $EVAL_CHECK} ${EVAL_UNROLL:+--substep-unroll $EVAL_UNROLL} ${EVAL_GRAPH:+--warp-graph-mode $EVAL_GRAPH} ${EVAL_REFRESH:+--osc-refresh $EVAL_REFRESH} --json $j 2>&1 | quiet
      kill_children ;;
    evalm)  # tasks of one scene in one env (evaluate.py's default): all 10 tasks' 500 episodes in one batch
      for s in ${EVALM_SUITES:-libero_object libero_goal libero_spatial libero_10}; do
        L=$((END - SECONDS)); [ $L -gt 30 ] || break; j=/tmp/res/eval_throughput_merged_$s${EVALM_JOBS:+_j$EVALM_JOBS}${EVALM_RENDER:+_$EVALM_RENDER}${EVALM_CHECK:+_c${EVALM_CHECK// /}}.json
        have $j && continue
        timeout $L python3 bench/eval_throughput.py --bundle /tmp/bundle --suites $s --tasks 0 1 2 3 4 5 6 7 8 9 \
          --worlds ${EVALM_WORLDS:-500} --render ${EVALM_RENDER:-always} --merge on --jobs ${EVALM_JOBS:-1} \
          ${EVALM_CHECK:+--check-done-every $EVALM_CHECK} \
          --json $j 2>&1 | quiet
        kill_children
      done ;;
    plus)  # LIBERO-Plus's own task list, one base suite at a time (its envs merged as evaluate.py does)
      for s in ${PLUS_SUITES:-libero_spatial}; do
        L=$((END - SECONDS)); [ $L -gt 30 ] || break; j=/tmp/res/eval_throughput_plus_$s${PLUS_TASKS:+_t${PLUS_TASKS// /}}${PLUS_RENDER:+_$PLUS_RENDER}${PLUS_WORLDS:+_w$PLUS_WORLDS}${PLUS_REFRESH:+_$PLUS_REFRESH}.json
        have $j && continue
        timeout $L python3 bench/eval_throughput.py --bundle /tmp/bundle --suites libero_plus --plus-suites $s \
          --tasks ${PLUS_TASKS:-0 1 2} --worlds ${PLUS_WORLDS:-500} --render ${PLUS_RENDER:-always} --merge on \
          --jobs ${PLUS_JOBS:-1} ${PLUS_MAX_STEPS:+--max-steps $PLUS_MAX_STEPS} ${PLUS_NACCD:+--naccdmax-per-world $PLUS_NACCD} \
          ${PLUS_REFRESH:+--osc-refresh $PLUS_REFRESH} --json $j 2>&1 | quiet
        kill_children
      done ;;
    warpcache)
      (cd $HOME/.cache && tar -cf - warp | xz -T8 -6) > /tmp/warpcache.tar.xz && split -b 15m /tmp/warpcache.tar.xz $OUT/warpcache_
      ls -l /tmp/warpcache.tar.xz $OUT/warpcache_* ;;
    *) echo "[gpu] unknown stage $st (expert, env, eval, evalm, plus, warpcache)" ;;
  esac
  cp /tmp/res/*.json $OUT/ 2>/dev/null; echo "[gpu] after $st: ${SECONDS}s"
done
