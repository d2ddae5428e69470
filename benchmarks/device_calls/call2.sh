CALL=2; source "$(dirname "$0")/env.sh"
timeout 200 $B ceiling --out $OUT/ceiling.json > $OUT/bench2.log 2>&1
timeout 200 $B planning --preset small --tokens 8 16 64 --out $OUT/planning_small.json >> $OUT/bench2.log 2>&1
timeout 130 $B planning --preset paper --tokens 16 --out $OUT/planning_paper16.json >> $OUT/bench2.log 2>&1
timeout 200 $B planning --preset small --tokens 8 --costs latent --closed-loop-episodes 1000 --closed-loop-max-s 150 --out $OUT/closed_loop.json >> $OUT/bench2.log 2>&1
tail -20 $OUT/bench2.log
