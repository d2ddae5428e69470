CALL=9; source "$(dirname "$0")/env.sh"
# A/B of the fused gradient norm (commit 4924c93: one reduction over the concatenated
# gradients instead of one a leaf; counted without a GPU, 12-16 % fewer kernels a training
# step: CompACT-16 3,115 -> 2,669, target tokenizer 1,041 -> 914, nav world model 1,050 ->
# 886), HEAD against the tree before it in one call: `git archive --format=tar 98b672a -o
# .whl/src_base9.tar`. On 2026-12-22 the many-kernel steps trained 27-37 % slower on the
# hosts that compiled slower (benchmarks/RESULTS.md, "The same steps on three H100 hosts"),
# so the blocked steps of `bench train` (host launch exposed) and the streamed updates of
# benchmarks.sharding (as fit runs) are both timed. Compile times are reported: no cache.
unset JAX_COMPILATION_CACHE_DIR
D=/tmp/ab9; mkdir -p $D
if [ ! -f $ROOT/.whl/src_base9.tar ]; then echo "no .whl/src_base9.tar" | tee $OUT/bench9.log; exit 1; fi
rm -rf /tmp/base9; mkdir -p /tmp/base9 && tar xf $ROOT/.whl/src_base9.tar -C /tmp/base9
base() { (cd /tmp/base9 && PYTHONPATH=/tmp/site:/tmp/base9 "$@"); }
TW="train --what target world-model --preset small --tokens 16 --batch-size 64"
base timeout 80 $B $TW --out $D/train_tw_base.json > $OUT/bench9.log 2>&1
timeout 80 $B $TW --out $D/train_tw_new.json >> $OUT/bench9.log 2>&1
base timeout 100 python3 -m benchmarks.sharding --models wm --preset small --repeats 10 --stream 50 --out $D/sharding_base.json >> $OUT/bench9.log 2>&1
timeout 100 python3 -m benchmarks.sharding --models wm --preset small --repeats 10 --stream 50 --out $D/sharding_new.json >> $OUT/bench9.log 2>&1
TC="train --what compact --preset small --tokens 16 --batch-size 64"
base timeout 110 $B $TC --out $D/train_c_base.json >> $OUT/bench9.log 2>&1
timeout 110 $B $TC --out $D/train_c_new.json >> $OUT/bench9.log 2>&1
tar czf $OUT/ab9.tgz -C /tmp ab9
grep -v Delay $OUT/bench9.log | grep -E "^(target|compact|world|nav world)|back to back|rror|no .whl" | tail -16
