CALL=0; source "$(dirname "$0")/env.sh"
# The short call for a nearly spent budget: where the sharded path's overhead comes from
# (issue 8), then the closed-loop rate in the fastest measured configuration (issue 5).
timeout 130 python3 -m benchmarks.sharding --preset small --repeats 20 --hlo-dir /tmp/hlo --out $OUT/sharding.json > $OUT/sharding.log 2>&1
tar czf $OUT/hlo.tgz -C /tmp hlo
timeout 150 $B planning --preset small --tokens 8 --costs latent --heads factorized --dtype bfloat16 --closed-loop-episodes 1000 --closed-loop-head factorized --closed-loop-max-s 60 --out $OUT/closed_loop.json > $OUT/bench0.log 2>&1
tail -12 $OUT/sharding.log; grep -v Delay $OUT/bench0.log | tail -12
