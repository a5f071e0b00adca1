# After setup.sh, in one device call: the learner rows of setting (b) (batch 256/512, bf16) and
# the simulated table's learner step with 3 seeds as one seed-vmapped update (what
# `--config.vmap_seeds=True` trains), independent vs shared encoders, fp32 vs bf16.
timeout ${B_LIMIT:-200} python3 -m benchmarks.update_step --settings=b256_shared_bf16,b512_independent_bf16 \
  --steps=20 --repeats=3 --json_out=$OUT/update_step_b.json 2>&1 | F | tee $OUT/update_step_b.txt | tail -4
date -u
timeout ${SIM_LIMIT:-170} python3 -m benchmarks.update_step \
  --settings=${SIM_SETTINGS:-sim_resnet18_shared_fp32,sim_resnet18_shared_bf16} --seeds=3 \
  --steps=20 --repeats=3 --json_out=$OUT/update_step_sim.json 2>&1 | F | tee $OUT/update_step_sim.txt | tail -5
date -u
