# After setup.sh, in one device call: the image-BC calibration (issue 45, docs/simulator.md) at
# the table's scale: by default BC target-only from 100 demos (pick_place) and from 10
# (pick_place_10), the suites' processes at the same time on the card, each with its SEEDS
# trained together. METHOD (default bc_target_only) runs another BC method, e.g.
# METHOD=bc_finetune SUITES=bin_sort STEPS=5000+2500 for the bin-sort's calibration (two suites'
# BC finetune, 5,000 + 2,500 steps, took two calls at once: 21.4 steps/s each on the H200,
# 2026-12-24). For target-only BC only the target datasets are generated (sim_data.sh with
# DATASETS=target: it reads no prior; a warm machine's copy is reused). STEPS
# (default 4000+1000: a single-phase method trains for the sum), BUDGET (seconds for the whole
# call from here, default 540), EXTRA (more --config flags for both).
# Each suite's workdir comes back as $OUT/<suite>.tgz without checkpoints, its log as
# $OUT/<suite>.log. SUITES (default "pick_place pick_place_10") picks the suites. With
# EXTRA="--config.runs.bc_target_only.eval.every_checkpoint=True" every scored checkpoint is
# evaluated too (learning curves; an 80-step evaluation of 50 episodes took 8-18 s per
# checkpoint and seed on the H200, 2026-12-24).
# IMAGE_SIZE (default 128, the table's) trains and evaluates on frames of that size (rendered
# so; its own data and workdirs, runs/calibrate_<size>px). At 128 the two suites' processes ran
# at 11.2 steps/s each (3 seeds, H200, 2026-12-24): 5,000 steps took 450 s, so with BUDGET=530
# a call ends in training; a second call at once (the warm machine keeps runs/) resumes from the
# last checkpoint, selects and evaluates (130 s). SIZE=smoke with TABLE=table,smoke checks the
# script on a CPU. Evaluation
# results are in <suite>/<METHOD>/seed_*/<last phase>/eval.json.
START=$SECONDS
METHOD=${METHOD:-bc_target_only}
[ $METHOD = bc_target_only ] && DATASETS=target
for S in ${SUITES:-pick_place pick_place_10}; do
  SUITE=$S
  source benchmarks/device/sim_data.sh
done
unset DATASETS SUITE  # a table.sh later in this shell makes its suite's prior too
LEFT=$(( ${BUDGET:-540} - (SECONDS - START) ))
STEPS=${STEPS:-4000+1000}
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.45
for S in ${SUITES:-pick_place pick_place_10}; do
  launch_run $S $LEFT $S $PWD/runs/calibrate$PX/$S \
    $PWD/runs/device_sim_data$([ $S = bin_sort ] || echo _$S)$PX $METHOD \
    --config.pretrain_steps=${STEPS%+*} --config.finetune_steps=${STEPS#*+} \
    --config.runs.$METHOD.data.image_size=${IMAGE_SIZE:-128}
done
wait
date -u
for S in ${SUITES:-pick_place pick_place_10}; do
  pack $S runs/calibrate$PX
done
find runs/calibrate$PX -name eval.json
