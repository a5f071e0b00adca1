# Here, after table calls: keep every <method>.tgz that the calls brought back (the folders given
# as arguments, e.g. each reply's files_at) in the tracked benchmarks/results/gpu_table, unpack
# all the kept ones into W (default runs/gpu_table) and write the table's report from the
# finished runs (a copy of it and its figures goes to the kept folder). SUITE and TABLE as in
# table.sh: another suite than bin_sort keeps its own folders (gpu_table_<SUITE>). The report is
# written by the repository's .venv if there is one (make test builds it), else by `python`.
#   bash benchmarks/device/collect.sh /work/.device/12 /work/.device/13
#   SUITE=retarget bash benchmarks/device/collect.sh /work/.device/4
#   W=runs/gpu_table_full KEPT=benchmarks/results/gpu_table_full bash \
#     benchmarks/device/collect.sh /work/.device/1 /work/.device/2  # the configs' 12k + 6k rows
# The reply folders do not outlive a session, so commit benchmarks/results/gpu_table: a later
# session's calls add the methods still missing (a later <method>.tgz replaces an earlier one,
# so give the arguments oldest first) and the report covers them all.
# (awbc needs the ptr checkpoints, which stay on the device machine: run it in the session that
# trains ptr.)
SUITE=${SUITE:-bin_sort}
SUFFIX=$([ $SUITE = bin_sort ] || echo _$SUITE)
W=${W:-runs/gpu_table$SUFFIX}
KEPT=${KEPT:-benchmarks/results/gpu_table$SUFFIX}
PYTHON=$([ -x .venv/bin/python ] && echo .venv/bin/python || echo python)
mkdir -p $W $KEPT
for dir in "$@"; do
  for f in $dir/*.tgz; do [ -f "$f" ] && cp "$f" $KEPT/; done
done
for f in $KEPT/*.tgz; do [ -f "$f" ] && tar xzf "$f" -C $W; done
$PYTHON -m launch.reproduce --config=experiments/configs/ptr_sim.py:${TABLE:-table},$SUITE \
  --workdir=$W \
  --report_only ${REPORT_FLAGS:-} 2>&1 | grep '^{\|Error'
# The report and its figures are kept beside the runs, for the README to show.
cp $W/report.md $W/*.png $KEPT/
echo "report: $W/report.md (and in $KEPT)"
