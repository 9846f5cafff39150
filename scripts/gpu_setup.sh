# Source on a GPU machine before any rfusion command: installs the carried cp312 wheels
# (shared/gpu/fetch-wheels.sh puts them in .whl/) beside the image's own jax, and sets the
# environment the benchmarks expect.  `source scripts/gpu_setup.sh && rfusion ...`
if [ -d .whl ] && [ ! -d /tmp/site/mujoco ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || return 1
fi
[ -d /tmp/site ] && export PYTHONPATH=$PWD:/tmp/site
export PYTHONUNBUFFERED=1 RFUSION_NO_PROGRESS=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
rfusion() { python3 -m rfusion_jax "$@"; }
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null
# XLA's persistent cache lives in .jax_cache/ (ignored): name it in `carry` to reuse the compiles
# of an earlier call on the same GPU kind (MJX settles compile for 85-117 s per batch size), and
# end a call with `save_jax_cache` to get it back as one file ($OUT/jax_cache.tgz; unpack it into
# .jax_cache/ here). Room in the 64 MiB carry: scripts/gpu_wheels.sh leaves out orbax and
# tensorstore (nothing imports them), 23 MB of the shared wheel set.
export RFUSION_JAX_CACHE=$PWD/.jax_cache
mkdir -p "$RFUSION_JAX_CACHE"
save_jax_cache() { tar czf "${OUT:-/tmp}/jax_cache.tgz" -C "$RFUSION_JAX_CACHE" . && du -h "${OUT:-/tmp}/jax_cache.tgz"; }
# The device tool returns at most 8 files from $OUT: `pack_out DIR` packs a run folder under
# $OUT into one $OUT/NAME.tgz (pile banks left out: rebuilt or carried; checkpoints kept, so a
# run cut short can still be exported here) and removes the folder.
pack_out() {
  local d="${1%/}"
  tar czf "$d.tgz" --exclude='bank-*.npz' -C "$(dirname "$d")" "$(basename "$d")" && rm -rf "$d" && du -h "$d.tgz"
}
