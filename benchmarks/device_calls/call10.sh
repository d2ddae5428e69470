CALL=10; source "$(dirname "$0")/env.sh"
# The training steps' host launch work, XLA's command buffers (CUDA graphs) off against its
# default. On 2026-12-22 a blocked nav world-model update took 17.7 ms with 15 ms of host
# time before the call returned, against 8.8 ms streamed, and the many-kernel steps trained
# 27-37 % slower on slower hosts: if the default already records the step's kernels into
# graphs, turning them off shows what they save; if it does not, the two match and fewer
# kernels (call9.sh) are the lever. Compile times are reported: no cache.
unset JAX_COMPILATION_CACHE_DIR
D=/tmp/c10; mkdir -p $D
TW="train --what world-model target --preset small --tokens 16 --batch-size 64"
timeout 80 $B $TW --out $D/train_default.json > $OUT/bench10.log 2>&1
XLA_FLAGS=--xla_gpu_enable_command_buffer= timeout 80 $B $TW --out $D/train_nocmdbuf.json >> $OUT/bench10.log 2>&1
timeout 100 python3 -m benchmarks.sharding --models wm --preset small --repeats 10 --stream 50 --out $D/sharding_default.json >> $OUT/bench10.log 2>&1
XLA_FLAGS=--xla_gpu_enable_command_buffer= timeout 100 python3 -m benchmarks.sharding --models wm --preset small --repeats 10 --stream 50 --out $D/sharding_nocmdbuf.json >> $OUT/bench10.log 2>&1
TC="train --what compact --preset small --tokens 16 --batch-size 64"
XLA_FLAGS=--xla_gpu_enable_command_buffer= timeout 110 $B $TC --out $D/train_c_nocmdbuf.json >> $OUT/bench10.log 2>&1
tar czf $OUT/c10.tgz -C /tmp c10
grep -v Delay $OUT/bench10.log | grep -E "^(target|compact|world|nav world)|back to back|rror" | tail -16
