# The full bin-sort data in $D (git-ignored, so a warm machine keeps it between calls; the
# generation is deterministic, so a copy made by an earlier call is the same data).
D=runs/device_sim_data
if [ ! -f $D/heldout/ptr_sim_bin_sort_target.npz ]; then
  python3 -m launch.generate_data --suite=bin_sort --size=full --out_dir=$D --workers=16 \
    2>&1 | grep '^{'
  python3 -m launch.generate_data --suite=bin_sort --size=full --datasets=target --seed=1 \
    --out_dir=$D/heldout --workers=5 2>&1 | grep '^{'
fi
ls $D $D/heldout; date -u
