# After setup.sh, in one device call: the training loop's rate (benchmarks/train_loop.py) for each
# of ROWS ("setting:seeds:K[:xla]" entries, space separated; xla=graphs adds XLA's command buffers
# over whole while loops, so a scan of K updates replays as one CUDA graph), each row a process of
# its own with LIMIT seconds, so that a cut-off call keeps the rows before it. STEPS updates per
# phase, logged every 50, a checkpoint every 150.
GRAPHS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
for ROW in ${ROWS:-sim_resnet18_shared_bf16:3:10 sim_resnet18_shared_bf16:12:10}; do
  IFS=: read -r SETTING SEEDS K XLA <<< "$ROW"
  NAME=loop_${SETTING}_s${SEEDS}_k${K}${XLA:+_$XLA}
  XLA_FLAGS="${XLA:+$GRAPHS}" timeout ${LIMIT:-200} python3 -m benchmarks.train_loop \
    --setting=$SETTING --seeds=$SEEDS --updates_per_dispatch=$K --steps=${STEPS:-300} \
    --log_every=50 --checkpoint_every=150 --json_out=$OUT/$NAME.json 2>&1 | F \
    | tee $OUT/$NAME.txt | tail -4
  date -u
done
