# After setup.sh: one device call that spends WINDOW seconds (default 480: the call's timeout
# less setup and a margin) on what is still missing, in this order, whichever card came:
#   1. with B_ROWS=1, on an H100 that has not run them yet (runs/b_done, kept by a warm
#      machine): the learner rows of setting (b) (learner_rows.sh; measured on 2026-12-21,
#      BENCHMARKS.md, so off by default);
#   2. with at least MIN_TABLE seconds left (default 380): the table methods METHODS (default
#      ptr,bc_finetune) at STEPS (default 4000+2000), with the rest of the window as their
#      budget (table.sh: a warm machine resumes them in the next call);
#   3. else the learner's next measurement: on an H100 the simulated table's step with 3
#      vmapped seeds (fp32 vs bf16), on an H200 the bf16 kernel profile.
# Sessions whose device time goes to refused starts size the call from what is left:
#   source benchmarks/device/setup.sh; WINDOW=300 source benchmarks/device/window.sh
START=$SECONDS
left() { echo $((${WINDOW:-480} - (SECONDS - START))); }
CARD=$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null)
echo "card: ${CARD:-none}, window ${WINDOW:-480} s"
if [ "${B_ROWS:-0}" = 1 ] && echo "$CARD" | grep -q H100 && [ ! -f runs/b_done ]; then
  ROWS=b source benchmarks/device/learner_rows.sh
  mkdir -p runs && touch runs/b_done
fi
if [ $(left) -ge ${MIN_TABLE:-380} ]; then
  (source benchmarks/device/sim_data.sh)
  METHODS=${METHODS:-ptr,bc_finetune} STEPS=${STEPS:-4000+2000} BUDGET=$(($(left) - 30)) \
    source benchmarks/device/table.sh
elif [ $(left) -lt 60 ]; then
  echo "$(left) s left: nothing more fits this call"
elif echo "$CARD" | grep -q H100; then
  ROWS=sim SIM_LIMIT=$(($(left) - 10)) source benchmarks/device/learner_rows.sh
else
  timeout $(($(left) - 10)) python3 -m benchmarks.profile --settings=paper_shared_bf16 --steps=5 \
    --repeats=3 --json_out=$OUT/profile_bf16.json 2>&1 | F | tee $OUT/profile_bf16.txt | tail -30
fi
date -u
