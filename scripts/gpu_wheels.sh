#!/usr/bin/env bash
# Wheels for the GPU machine, into .whl/: the shared cp312 set (shared/gpu/fetch-wheels.sh, given
# as the argument), with MuJoCo and MJX raised to the version this checkout's Python runs (the
# CPU and CI use it, so GPU numbers come from the same physics: MuJoCo 4.0.1 C settled the
# validity scenes to 5.3 mm where 4.1 gives 3.3 mm), and orbax / tensorstore dropped (nothing
# imports them: 23 MB of the 64 MiB a call may carry).
#   bash scripts/gpu_wheels.sh ../shared/gpu/fetch-wheels.sh   (PYTHON=.venv/bin/python ...)
set -euo pipefail
fetch=${1:?usage: gpu_wheels.sh PATH/TO/fetch-wheels.sh}
py=${PYTHON:-python3}
bash "$fetch" .whl
v=$("$py" -c "import importlib.metadata as m; print(m.version('mujoco'))")
rm -f .whl/mujoco-[0-9]*.whl .whl/mujoco_core-*.whl .whl/mujoco_mjx-*.whl \
  .whl/tensorstore-*.whl .whl/orbax_checkpoint-*.whl
"$py" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --abi cp312 --abi abi3 --abi none --platform manylinux_2_28_x86_64 \
  --platform manylinux_2_27_x86_64 --platform any -d .whl \
  "mujoco==$v" "mujoco-core==$v" "mujoco-mjx==$v"
du -sh .whl
