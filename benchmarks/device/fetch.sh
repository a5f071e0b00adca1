# Run here (the CPU machine), in the repository root, before the first device call of a fresh
# checkout: fills the git-ignored .whl/ and .gl/ that every call carries (carry [".whl", ".gl"]).
# The shared tool fetches mujoco, mujoco-mjx, trimesh, pyopengl, ml-collections and the GL
# loader packages; the GPU image also lacks tqdm (progress bars) and websockets (mujoco's
# viewer import), so their wheels are added at the versions of constraints.txt.
#   bash benchmarks/device/fetch.sh
set -e
bash ../shared/tools/device-carry.sh > /dev/null 2>&1
PYTHON=${PYTHON:-$(pyenv root 2>/dev/null || echo /root/.pyenv)/versions/3.12.1/bin/python}
"$PYTHON" -m pip download -q --no-deps --python-version 3.12 --only-binary=:all: -d .whl \
  $(grep -E "^(tqdm|websockets)==" constraints.txt)
ls .whl .gl
du -sh .whl .gl
