# After setup.sh, in one device call: generate the data of SUITE (default bin_sort; e.g.
# bin_sort_100), then train, select and evaluate the table methods in METHODS (default ptr) for
# SEEDS, one process per method running at the same time on the card, each with its seeds as one
# update (VMAP=True; the config's seed_batching says how).
# BUDGET: seconds for the whole call from here (default 480), the data generation included: the
# training processes get what the generation leaves, so that the archives below still come back.
# EXTRA: more --config flags for every process (with TABLE_DIR, another folder than
# runs/device_table, for a variant outside the table); SIZE=smoke with TABLE=table,smoke checks the
# script on a CPU. Each method's workdir comes back as
# $OUT/<method>.tgz without checkpoints, and its log as $OUT/<method>.log.
# The workdirs live in the git-ignored runs/device_table (runs/device_table_<SUITE> for another
# suite), which a warm machine keeps: a later call resumes a method that ran out of time from
# the step it reached (an interim checkpoint), reads finished method-seeds instead of training
# them again, and gives awbc the PTR runs it needs (run awbc in a call after the one that
# trained ptr). The disk (64 GiB) holds about four methods' checkpoints (a CQL
# checkpoint is ~340 MiB; 3 seeds keep 12 each): once all seeds of a method have finished, its
# checkpoints are deleted, except those of the methods in KEEP (default "ptr bc_finetune": AW-BC
# reads PTR's, and the every-checkpoint evaluation of the selection score reads both).
START=$SECONDS
source benchmarks/device/sim_data.sh
LEFT=$(( ${BUDGET:-480} - (SECONDS - START) ))
if [ $LEFT -lt 30 ]; then  # resume in the next call: the data is kept on the warm machine
  echo "table.sh: the data generation used the budget (${BUDGET:-480} s); call again"; LEFT=1
fi
STEP_FLAGS=${STEPS:+--config.pretrain_steps=${STEPS%+*} --config.finetune_steps=${STEPS#*+}}
METHOD_LIST=$(echo ${METHODS:-ptr} | tr ',' ' ')
N=$(echo $METHOD_LIST | wc -w)
export XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.9 / $N, 2))")
W=$(realpath -m ${TABLE_DIR:-runs/device_table$([ $SUITE = bin_sort ] || echo _$SUITE)})
for M in $METHOD_LIST; do
  mkdir -p $W/$M
  [ $M = awbc ] && ln -sfn ../ptr/ptr $W/awbc/ptr
  launch_run $M $LEFT $SUITE $W/$M $D $M $STEP_FLAGS
done
wait; date -u
for M in $METHOD_LIST; do
  pack $M $W/$M
done
NSEEDS=$(echo "${SEEDS:-(0,1,2)}" | tr -cd '0-9,' | tr ',' '\n' | grep -c .)
for M in $METHOD_LIST; do
  DONE=$(find $W/$M -name run.json | wc -l)
  if [ $DONE -ge $NSEEDS ] && ! echo " ${KEEP:-ptr bc_finetune} " | grep -q " $M "; then
    find $W/$M -type d -name checkpoints -prune -exec rm -rf {} + && echo "$M: checkpoints deleted"
  fi
done
find $W -name run.json
df -h $W | tail -1
du -sh $OUT/*  # one command per line: see sim_data.sh
