# After setup.sh, in one device call: the simulator's MJX throughput and parity, then the
# learner's kernel profile and throughput rows (results under $OUT).
timeout 150 python3 -m benchmarks.sim --backend=mjx --batch_size=100 --parity_episodes=100 \
  > $OUT/sim.txt 2>&1
echo "sim rc $?"; date -u
timeout 130 python3 -m benchmarks.profile --settings=paper_shared_fp32 --steps=5 --repeats=3 \
  --top=25 --json_out=$OUT/profile.json > $OUT/profile.txt 2>&1
echo "profile rc $?"; date -u
timeout 160 python3 -m benchmarks.update_step \
  --settings=${SETTINGS:-paper_shared_bf16,sim_resnet18_fp32,b256_shared_bf16} \
  --steps=20 --repeats=3 --json_out=$OUT/update_step.json 2>&1 | F | tail -6
date -u
F $OUT/sim.txt | tail -4
F $OUT/profile.txt | grep -v "^|---" | head -48 | cut -c1-150
