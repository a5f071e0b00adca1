# After setup.sh, in one device call: the training loop's rate (benchmarks/train_loop.py) for each
# of ROWS ("setting:seeds:K[:xla[:batching]]" entries, space separated; xla=graphs adds XLA's
# command buffers over whole while loops, so a scan of K updates replays as one CUDA graph;
# batching=unroll writes each seed's update out instead of vmapping it, e.g.
# sim_resnet18_shared_bf16:3:10::unroll), each row a process of
# its own with LIMIT seconds, so that a cut-off call keeps the rows before it (a cut-off row prints
# its stage times and its last logged step). STEPS updates per phase, logged every 50, a checkpoint
# every 150. The paper setting's first row and the 12-seed row need one call each (LIMIT=540): in
# 170 s none of them reached the end of its pre-training (H200, 2026-12-24). PROCESSES=N runs each
# row as N processes at once on the card (each with 0.9 / N of its memory) and reports their
# summed rate inside the window that they all trained in (benchmarks/card_share.py).
GRAPHS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
for ROW in ${ROWS:-sim_resnet18_shared_bf16:3:10 sim_resnet18_shared_bf16:12:10}; do
  IFS=: read -r SETTING SEEDS K XLA BATCHING <<< "$ROW"
  NAME=loop_${SETTING}_s${SEEDS}_k${K}${XLA:+_$XLA}${BATCHING:+_$BATCHING}
  ARGS="--setting=$SETTING --seeds=$SEEDS --updates_per_dispatch=$K --steps=${STEPS:-300} \
    --seed_batching=${BATCHING:-vmap} --log_every=50 --checkpoint_every=150"
  if [ ${PROCESSES:-1} -gt 1 ]; then
    NAME=${NAME}_x$PROCESSES
    DIRS=$(for P in $(seq $PROCESSES); do echo /tmp/${NAME}_p$P; done)
    rm -rf $DIRS
    for D in $DIRS; do  # the card shared: each takes its part of the memory, no update alone
      XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(0.9 / $PROCESSES)") \
        XLA_FLAGS="${XLA:+$GRAPHS}" timeout ${LIMIT:-200} python3 -m benchmarks.train_loop $ARGS \
        --noupdate_alone --workdir=$D > $D.txt 2>&1 &
    done
    wait
    F /tmp/${NAME}_p1.txt | tail -3
    python3 -m benchmarks.card_share --seeds=$SEEDS --json_out=$OUT/$NAME.json $DIRS 2>&1 \
      | F | tee $OUT/$NAME.txt
    date -u
    continue
  fi
  rm -rf /tmp/$NAME  # a row starts fresh (a warm machine keeps /tmp; the loop would resume)
  XLA_FLAGS="${XLA:+$GRAPHS}" timeout ${LIMIT:-200} python3 -m benchmarks.train_loop $ARGS \
    --json_out=$OUT/$NAME.json --workdir=/tmp/$NAME 2>&1 | F | tee $OUT/$NAME.txt | tail -4
  if [ ! -f $OUT/$NAME.json ]; then  # cut off: how far each phase of seed 0 got
    for P in pretrain finetune; do
      M=/tmp/$NAME/seed_0/$P/metrics.jsonl
      LAST=$([ -s $M ] && tail -1 $M | python3 -c "import json, sys; r = json.load(sys.stdin); \
print('step', r['step'], 'steps/s', round(r['timer/steps_per_second'], 1))")
      [ -d $(dirname $M) ] && echo "$NAME cut off; $P's last log: ${LAST:-none yet (compiling)}" \
        | tee -a $OUT/$NAME.txt
    done
  fi
  date -u
done
