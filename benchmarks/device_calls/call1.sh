CALL=1; source "$(dirname "$0")/env.sh"
timeout 110 python3 -m benchmarks.sharding --preset small --repeats 20 --out $OUT/sharding.json > $OUT/sharding.log 2>&1
timeout 380 python3 experiments/compact_nav.py --preset small --tokens 16 --target-steps 1200 --tok-steps 800 --wm-steps 1500 --pairs 32 --closed-loop-episodes 32 --closed-loop-on compact16 --deadline 250 --no-progress --out runs/cn > $OUT/cn.log 2>&1
(cd runs/cn && find . \( -name '*.json' -o -name '*.png' -o -name '*.md' -o -name '*.jsonl' \) -not -path '*/checkpoints/*' -not -path './data/*' -not -path '*tokens*' | tar czf $OUT/cn1.tgz -T -)
tail -3 $OUT/sharding.log; tail -5 $OUT/cn.log
