# Sourced by callN.sh from the repository root on the device: wheels -> /tmp/site, the
# committed tree (.whl/src.tar) -> /tmp/src, CUDA; then works in /tmp/src.
ROOT=$PWD  # the carried checkout (.whl/); the call works in /tmp/src
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site $PWD/.whl/*.whl >/dev/null 2>&1
rm -rf /tmp/src; mkdir -p /tmp/src && tar xf .whl/src.tar -C /tmp/src
export PYTHONPATH=/tmp/site:/tmp/src PYTHONUNBUFFERED=1 JAX_PLATFORMS=cuda TQDM_DISABLE=1
# JAX's persistent compilation cache, outside the re-extracted tree: a later call on the same
# warm machine skips every compile it has seen (CompACT-16's training step took 86-93 s).
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
# ... and across sessions: a fresh machine unpacks the entries an earlier call packed
# (`.whl/jaxcache.tgz`: copy there the newest `jaxcache_N.tgz` a call returned; same code,
# GPU kind and jax or it is only a miss), and every call packs the largest entries at its
# exit (cache_pack.py; not when the device kills the call at its limit).
mkdir -p /tmp/jaxcache
[ -f "$ROOT/.whl/jaxcache.tgz" ] && tar xzf "$ROOT/.whl/jaxcache.tgz" -C /tmp/jaxcache && \
    echo "jaxcache: $(ls /tmp/jaxcache | grep -c -- '-cache$') entries unpacked"
trap 'python3 /tmp/src/benchmarks/device_calls/cache_pack.py /tmp/jaxcache "$OUT/jaxcache_$CALL.tgz" || true' EXIT
B="python3 -m wmplan.cli bench"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > $OUT/gpu_$CALL.txt 2>&1
cd /tmp/src
python3 benchmarks/device_calls/preflight.py | tee $OUT/preflight_$CALL.txt
