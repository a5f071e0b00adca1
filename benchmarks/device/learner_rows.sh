# After setup.sh, in one device call: the learner rows of setting (b) (batch 256/512, bf16), one
# process per setting so that a cut-off call keeps the first, and the simulated table's learner
# step with 3 seeds as one seed-vmapped update (what `--config.vmap_seeds=True` trains), shared
# encoders, fp32 vs bf16. ROWS picks the parts (default "b sim"); B_LIMIT is each (b) row's time
# limit, SIM_LIMIT the sim rows'.
for PART in ${ROWS:-b sim}; do
  if [ $PART = b ]; then
    for SETTING in b256_shared_bf16 b512_independent_bf16; do
      timeout ${B_LIMIT:-120} python3 -m benchmarks.update_step --settings=$SETTING --steps=20 \
        --repeats=3 --json_out=$OUT/update_step_$SETTING.json 2>&1 | F \
        | tee $OUT/update_step_$SETTING.txt | tail -3
    done
  else
    timeout ${SIM_LIMIT:-170} python3 -m benchmarks.update_step --seeds=3 --steps=20 --repeats=3 \
      --settings=${SIM_SETTINGS:-sim_resnet18_shared_fp32,sim_resnet18_shared_bf16} \
      --json_out=$OUT/update_step_sim.json 2>&1 | F | tee $OUT/update_step_sim.txt | tail -5
  fi
  date -u
done
