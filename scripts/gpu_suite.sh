#!/usr/bin/env bash
# Run benchmarks on a GPU machine in one call: install the carried wheels (gpu_setup.sh),
# then `rfusion bench NAME` for each NAME given, each under its own time limit (NAME:SECONDS,
# or NAME:SECONDS:key=value,key=value with config overrides), writing JSON and logs to $OUT
# (or bench/results).
set -u
out=${OUT:-bench/results}
source "$(dirname "$0")/gpu_setup.sh" || exit 1
for spec in "$@"; do
  IFS=: read -r name secs ovr <<< "$spec"; secs=${secs:-300}
  echo "=== bench $name (limit ${secs}s) ${ovr} $(date -u +%T)"
  timeout "$secs" python3 -m rfusion_jax.cli bench "$name" ${ovr//,/ } --out "$out" > "$out/$name.log" 2>&1
  echo "rc=$? $(date -u +%T)"; grep -v -i warning "$out/$name.log" | tail -25
done
