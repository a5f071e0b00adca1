# After setup.sh, in one device call: generate the bin-sort data, then train, select and
# evaluate the table methods in METHODS (default ptr) for SEEDS, one process per method running
# at the same time on the card, each with its seeds as one seed-vmapped update (VMAP=True).
# EXTRA: more --config flags for every process; SIZE=smoke with TABLE=table,smoke checks the
# script on a CPU. Each method's workdir comes back as
# $OUT/<method>.tgz without checkpoints, and its log as $OUT/<method>.log.
source benchmarks/device/sim_data.sh
STEP_FLAGS=${STEPS:+--config.pretrain_steps=${STEPS%+*} --config.finetune_steps=${STEPS#*+}}
METHOD_LIST=$(echo ${METHODS:-ptr} | tr ',' ' ')
N=$(echo $METHOD_LIST | wc -w)
export XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.9 / $N, 2))")
for M in $METHOD_LIST; do
  timeout ${BUDGET:-480} python3 -m launch.reproduce \
    --config=experiments/configs/ptr_sim.py:${TABLE:-table} --workdir=/tmp/t_$M --config.data_dir=$D \
    --config.num_episodes=${EPISODES:-50} --config.methods=$M \
    --config.seeds="${SEEDS:-(0,1,2)}" --config.vmap_seeds=${VMAP:-True} $STEP_FLAGS $EXTRA \
    > /tmp/$M.log 2>&1 &
done
wait; date -u
for M in $METHOD_LIST; do
  (cd /tmp/t_$M && tar czf $OUT/$M.tgz --exclude=checkpoints --exclude=tensorboard .)
  cp /tmp/$M.log $OUT/
  echo "== $M"; F /tmp/$M.log | tr '\r' '\n' | grep -v "it/s\]$\|s/it\]$" | tail -5 | cut -c1-300
done
find /tmp/t_* -name run.json; du -sh $OUT/*
