# The data of SUITE (default bin_sort; SIZE=full, or smoke for a CPU check of these scripts) in
# $D, which is git-ignored, so a warm machine keeps it between calls; the generation is
# deterministic on one machine, so a copy made by an earlier call is the same data.
# DATASETS=target makes the target datasets only (methods that read no prior). IMAGE_SIZE
# (default 128, the table's) renders the frames at another size; each size has its own folder
# ($PX in its name; the table's config trains on 128, and refuses smaller frames).
SIZE=${SIZE:-full}
SUITE=${SUITE:-bin_sort}
PX=_${IMAGE_SIZE:-128}px
D=$PWD/runs/device_sim_data$([ $SUITE = bin_sort ] || echo _$SUITE)$PX
read -r PRIOR TARGET <<< "$(python3 -c "from experiments.configs.ptr_sim import SUITE_DATASETS \
as S; print(*S['$SUITE'])")"
SUFFIX=$([ $SIZE = full ] || echo _$SIZE)
# A dataset's name fixes its content, so another suite's copy of the same prior or target (same
# size and image size) is linked instead of generated again; what is still missing is generated.
mkdir -p $D/heldout
for F_ in $PRIOR$SUFFIX.npz $TARGET$SUFFIX.npz heldout/$TARGET$SUFFIX.npz; do
  COPY=$(ls runs/device_sim_data*$PX/$F_ 2> /dev/null | head -1)
  [ -e $D/$F_ ] || [ -z "$COPY" ] || ln $COPY $D/$F_
done
MISSING=""
[ "$DATASETS" = target ] || [ -e $D/$PRIOR$SUFFIX.npz ] || MISSING=prior
[ -e $D/$TARGET$SUFFIX.npz ] || MISSING=${MISSING:+$MISSING,}target
if [ -n "$MISSING" ]; then
  python3 -m launch.generate_data --suite=$SUITE --size=$SIZE --out_dir=$D --workers=16 \
    --image_size=${IMAGE_SIZE:-128} --datasets=$MISSING 2>&1 | grep '^{'
fi
if [ ! -e $D/heldout/$TARGET$SUFFIX.npz ]; then
  python3 -m launch.generate_data --suite=$SUITE --size=$SIZE --datasets=target --seed=1 \
    --image_size=${IMAGE_SIZE:-128} --out_dir=$D/heldout --workers=16 2>&1 | grep '^{'
fi
# One command per line: bash 5.2, sourcing a file inside a subshell `( ... )`, may exec the
# last command of a final `a; b` line in place of the subshell, ending it there.
ls $D $D/heldout
date -u
