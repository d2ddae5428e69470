CALL=4; source "$(dirname "$0")/env.sh"
# One full 10-minute call for issues 8 and 5: sharding overhead, plan latency (small 8/16,
# paper 16), 1,000 closed-loop episodes. Partial planning JSON survives a timeout.
timeout 100 python3 -m benchmarks.sharding --preset small --repeats 20 --out $OUT/sharding.json > $OUT/sharding.log 2>&1
timeout 140 $B planning --preset small --tokens 8 16 --out $OUT/planning_small.json > $OUT/bench4.log 2>&1
timeout 110 $B planning --preset paper --tokens 16 --out $OUT/planning_paper16.json >> $OUT/bench4.log 2>&1
timeout 190 $B planning --preset small --tokens 8 --costs latent --closed-loop-episodes 1000 --closed-loop-max-s 120 --out $OUT/closed_loop.json >> $OUT/bench4.log 2>&1
tail -3 $OUT/sharding.log; tail -20 $OUT/bench4.log
