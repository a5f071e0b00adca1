# Run here (the CPU machine), in the repository root, before the first device call of a fresh
# checkout: fills the git-ignored .whl/ and .gl/ that every call carries (carry [".whl", ".gl"]).
# The shared tool fetches mujoco, mujoco-mjx, trimesh, pyopengl, ml-collections and the GL
# loader packages; the GPU image also lacks tqdm (progress bars) and websockets (mujoco's
# viewer import), so their wheels are added at the versions of constraints.txt. The mujoco
# wheel is carried without mujoco/experimental/ (its studio viewer: 15.7 of its 26.6 MB, never
# imported here), which keeps the carry plus the tracked tree under the tool's 64 MiB.
#   bash benchmarks/device/fetch.sh
set -e
bash ../shared/tools/device-carry.sh > /dev/null 2>&1
PYTHON=${PYTHON:-$(pyenv root 2>/dev/null || echo /root/.pyenv)/versions/3.12.1/bin/python}
"$PYTHON" -m pip download -q --no-deps --python-version 3.12 --only-binary=:all: -d .whl \
  $(grep -E "^(tqdm|websockets)==" constraints.txt)
"$PYTHON" - <<'EOF'
import glob, os, zipfile
(path,) = glob.glob(".whl/mujoco-*.whl")
with zipfile.ZipFile(path) as src:
  kept = [i for i in src.infolist() if not i.filename.startswith("mujoco/experimental/")]
  if len(kept) < len(src.infolist()):
    with zipfile.ZipFile(path + ".tmp", "w", zipfile.ZIP_DEFLATED) as dst:
      for info in kept:
        data = src.read(info)
        if info.filename.endswith(".dist-info/RECORD"):
          data = b"".join(line + b"\n" for line in data.splitlines()
                          if not line.startswith(b"mujoco/experimental/"))
        dst.writestr(info, data)
    os.replace(path + ".tmp", path)
EOF
ls .whl .gl
du -sh .whl .gl
