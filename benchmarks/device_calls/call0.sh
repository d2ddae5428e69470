CALL=0; source "$(dirname "$0")/env.sh"
# The short call for a nearly spent device budget: what closes issue 8 first, then latencies.
timeout 110 python3 -m benchmarks.sharding --preset small --repeats 20 --out $OUT/sharding.json > $OUT/sharding.log 2>&1
timeout 60 $B ceiling --out $OUT/ceiling.json > $OUT/bench0.log 2>&1
timeout 150 $B planning --preset small --tokens 8 16 --out $OUT/planning_small.json >> $OUT/bench0.log 2>&1
tail -3 $OUT/sharding.log; tail -12 $OUT/bench0.log
