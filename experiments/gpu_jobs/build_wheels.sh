#!/usr/bin/env bash
# The wheels the GPU image lacks (Python 3.12, manylinux x86-64), into the ignored .whl/ folder:
# .whl/core (mujoco, mujoco-mjx, trimesh, tensorboardX, glfw) for every job, .whl/hf (diffusers and
# what it needs beyond the image) only for the sampling jobs' PyTorch baseline.
#   bash experiments/gpu_jobs/build_wheels.sh [DEST]   # DEST defaults to .whl
set -euo pipefail
cd "$(dirname "$0")/../.."
dest=${1:-.whl}
plat=(--only-binary=:all: --python-version 3.12 --implementation cp --platform manylinux2014_x86_64
      --platform manylinux_2_17_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_28_x86_64)
pip download -q --no-deps "${plat[@]}" -d "$dest/core" \
    mujoco==4.0.1 mujoco-core==4.0.1 mujoco-mjx==3.17.0 trimesh==5.2.5 tensorboardX==2.6.5 glfw==2.11.1
# mujoco-mjx's test models (6.5 of its 7.2 MB; only its own tests read them) leave more of a call's
# 64 MiB to the jax cache
python - "$dest"/core/mujoco_mjx-*.whl <<'PY'
import os, sys, zipfile
wheel, drop = sys.argv[1], "mujoco/mjx/test_data/"
with zipfile.ZipFile(wheel) as src, zipfile.ZipFile(wheel + ".tmp", "w", zipfile.ZIP_DEFLATED) as dst:
    for info in src.infolist():
        if info.filename.startswith(drop):
            continue
        data = src.read(info)
        if info.filename.endswith(".dist-info/RECORD"):
            data = b"".join(line for line in data.splitlines(True) if not line.startswith(drop.encode()))
        dst.writestr(info, data)
os.replace(wheel + ".tmp", wheel)
PY
pip download -q "${plat[@]}" -d "$dest/hf" diffusers==0.43.0
rm -f "$dest"/hf/numpy-* "$dest"/hf/pillow-* "$dest"/hf/hf_xet-*  # the image has numpy and pillow; hf_xet is not needed
du -sh "$dest"/core "$dest"/hf
