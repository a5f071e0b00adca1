# After setup.sh, in one device call: generate the bin-sort data, then train, select and
# evaluate one table method (METHOD, default ptr) for SEEDS in one process (VMAP=True: the seeds
# as one seed-vmapped update). The workdir comes back as $OUT/table.tgz without checkpoints.
# Four processes sharing the card were no faster than one (H200, 2026-12-14).
D=/tmp/sim_data
python3 -m launch.generate_data --suite=bin_sort --size=full --out_dir=$D --workers=16 \
  2>&1 | grep '^{'
python3 -m launch.generate_data --suite=bin_sort --size=full --datasets=target --seed=1 \
  --out_dir=$D/heldout --workers=5 2>&1 | grep '^{'
date -u
STEP_FLAGS=${STEPS:+--config.pretrain_steps=${STEPS%+*} --config.finetune_steps=${STEPS#*+}}
timeout ${BUDGET:-480} python3 -m launch.reproduce \
  --config=experiments/configs/ptr_sim.py:table --workdir=/tmp/t --config.data_dir=$D \
  --config.num_episodes=${EPISODES:-50} --config.methods=${METHOD:-ptr} \
  --config.seeds="${SEEDS:-(0,1,2)}" --config.vmap_seeds=${VMAP:-True} $STEP_FLAGS \
  > /tmp/m.log 2>&1
echo "reproduce rc $?"; date -u
(cd /tmp/t && tar czf $OUT/table.tgz --exclude=checkpoints --exclude=tensorboard .)
cp /tmp/m.log $OUT/
F /tmp/m.log | tr '\r' '\n' | grep -v "it/s\]$\|s/it\]$" | tail -6 | cut -c1-300
find /tmp/t -name run.json; du -sh $OUT/*
