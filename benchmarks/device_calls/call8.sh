CALL=8; source "$(dirname "$0")/env.sh"
# A/B of the nav world model's history cache in this one call: heads-major, one array a
# layer (commit a7b0c19, the tree in src.tar) against the stacked [L, Bh, S, H, Dh] cache of
# its parent 3e112b1 (src_base.tar: `git archive --format=tar 3e112b1 -o .whl/src_base.tar`).
# The CPU count gives the new cache 15-17 % fewer bytes an unmasking iteration (no copy of K
# and V per layer and iteration). Each variant twice, interleaved; the rows carry the bytes
# the rollouts move against the bandwidth measured in the same run (GB roll, % bw).
D=/tmp/ab8; mkdir -p $D
if [ ! -f $ROOT/.whl/src_base.tar ]; then echo "no .whl/src_base.tar" | tee $OUT/bench8.log; exit 1; fi
rm -rf /tmp/base; mkdir -p /tmp/base && tar xf $ROOT/.whl/src_base.tar -C /tmp/base
base() { (cd /tmp/base && PYTHONPATH=/tmp/site:/tmp/base "$@"); }
S8="planning --costs latent --dtype bfloat16 --preset small --tokens 8 --heads factorized --breakdown-max-s 0"
P16="planning --costs latent --dtype bfloat16 --preset paper --tokens 16 --heads factorized --breakdown-max-s 0"
base timeout 75 $B $S8 --out $D/small8_base1.json > $OUT/bench8.log 2>&1
timeout 75 $B planning --costs latent --dtype bfloat16 --preset small --tokens 8 --heads factorized --breakdown-max-s 0 --out $D/small8_new1.json >> $OUT/bench8.log 2>&1
base timeout 75 $B $S8 --out $D/small8_base2.json >> $OUT/bench8.log 2>&1
timeout 75 $B planning --costs latent --dtype bfloat16 --preset small --tokens 8 --heads factorized --breakdown-max-s 0 --out $D/small8_new2.json >> $OUT/bench8.log 2>&1
base timeout 130 $B $P16 --out $D/paper16_base.json >> $OUT/bench8.log 2>&1
timeout 130 $B planning --costs latent --dtype bfloat16 --preset paper --tokens 16 --heads factorized --breakdown-max-s 0 --out $D/paper16_new.json >> $OUT/bench8.log 2>&1
tar czf $OUT/ab8.tgz -C /tmp ab8
grep -v Delay $OUT/bench8.log | grep -E "^(small|paper)|rror|no .whl" | tail -12
