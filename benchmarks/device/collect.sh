# Here, after table calls: unpack every <method>.tgz that the calls brought back (the folders
# given as arguments, e.g. each reply's files_at) into W (default runs/gpu_table) and write the
# table's report from the finished runs. TABLE as in table.sh.
#   bash benchmarks/device/collect.sh /work/.device/12 /work/.device/13
W=${W:-runs/gpu_table}
mkdir -p $W
for dir in "$@"; do
  for f in $dir/*.tgz; do tar xzf $f -C $W; done
done
python -m launch.reproduce --config=experiments/configs/ptr_sim.py:${TABLE:-table} --workdir=$W \
  --report_only ${REPORT_FLAGS:-} 2>&1 | grep '^{'
echo "report: $W/report.md"
