# Source on a GPU machine before any rfusion command: installs the carried cp312 wheels
# (shared/gpu/fetch-wheels.sh puts them in .whl/) beside the image's own jax, and sets the
# environment the benchmarks expect.  `source scripts/gpu_setup.sh && rfusion ...`
if [ -d .whl ] && [ ! -d /tmp/site/mujoco ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || return 1
fi
[ -d /tmp/site ] && export PYTHONPATH=$PWD:/tmp/site
export PYTHONUNBUFFERED=1 RFUSION_NO_PROGRESS=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
rfusion() { python3 -m rfusion_jax.cli "$@"; }
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null
