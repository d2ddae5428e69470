CALL=8; source "$(dirname "$0")/env.sh"
# One call for issue 8 and the A/B of the last plan-latency change, both against a baseline
# in the same call. First the sharded path's cost as fit runs it (--stream; on 2026-12-22 a
# 90-s timeout ended it with no row), then HEAD (src.tar) against the tree of the commit in
# src_base.tar: `git archive --format=tar 560da0f -o .whl/src_base.tar` for the sixth
# session's change (dense weights cast to bf16 once a rollout, adaLN conditioning once a
# frame, its gates stored broadcast: 30-34 % fewer kernels an unmasking iteration, 11-42 %
# fewer bytes, counted without a GPU). The previous A/B (3e112b1 -> a7b0c19, the
# heads-major cache) gave -2.3 % / -0.7 %.
timeout 170 python3 -m benchmarks.sharding --models wm --preset small --repeats 10 --stream 50 --out $OUT/sharding.json > $OUT/sharding.log 2>&1
grep -v Delay $OUT/sharding.log | tail -12
D=/tmp/ab8; mkdir -p $D
if [ ! -f $ROOT/.whl/src_base.tar ]; then echo "no .whl/src_base.tar" | tee $OUT/bench8.log; exit 1; fi
rm -rf /tmp/base; mkdir -p /tmp/base && tar xf $ROOT/.whl/src_base.tar -C /tmp/base
base() { (cd /tmp/base && PYTHONPATH=/tmp/site:/tmp/base "$@"); }
S8="planning --costs latent --dtype bfloat16 --preset small --tokens 8 --heads factorized --breakdown-max-s 0"
P16="planning --costs latent --dtype bfloat16 --preset paper --tokens 16 --heads factorized --breakdown-max-s 0"
base timeout 75 $B $S8 --out $D/small8_base.json > $OUT/bench8.log 2>&1
timeout 75 $B planning --costs latent --dtype bfloat16 --preset small --tokens 8 --heads factorized --breakdown-max-s 0 --out $D/small8_new.json >> $OUT/bench8.log 2>&1
base timeout 130 $B $P16 --out $D/paper16_base.json >> $OUT/bench8.log 2>&1
timeout 130 $B planning --costs latent --dtype bfloat16 --preset paper --tokens 16 --heads factorized --breakdown-max-s 0 --out $D/paper16_new.json >> $OUT/bench8.log 2>&1
tar czf $OUT/ab8.tgz -C /tmp ab8
grep -v Delay $OUT/bench8.log | grep -E "^(small|paper)|rror|no .whl" | tail -12
