# The bin-sort data (SIZE=full, or smoke for a CPU check of these scripts) in $D, which is
# git-ignored, so a warm machine keeps it between calls; the generation is deterministic, so a
# copy made by an earlier call is the same data.
SIZE=${SIZE:-full}
D=$PWD/runs/device_sim_data
SUFFIX=$([ $SIZE = full ] || echo _$SIZE)
if [ ! -f $D/heldout/ptr_sim_bin_sort_target$SUFFIX.npz ]; then
  python3 -m launch.generate_data --suite=bin_sort --size=$SIZE --out_dir=$D --workers=16 \
    2>&1 | grep '^{'
  python3 -m launch.generate_data --suite=bin_sort --size=$SIZE --datasets=target --seed=1 \
    --out_dir=$D/heldout --workers=5 2>&1 | grep '^{'
fi
# One command per line: bash 5.2, sourcing a file inside a subshell `( ... )`, may exec the
# last command of a final `a; b` line in place of the subshell, ending it there.
ls $D $D/heldout
date -u
