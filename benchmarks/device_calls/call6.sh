CALL=6; source "$(dirname "$0")/env.sh"
# Issue 8's fix measured (fit on a mesh: no in_shardings, the batch placed by shard_batch;
# variant dp_in_shardings is the form before), then the nav experiment with shorter
# tokenizer stages so that both world models fit the deadline. Few files come back: tar.
timeout 130 python3 -m benchmarks.sharding --preset small --repeats 20 --out $OUT/sharding.json > $OUT/sharding.log 2>&1
grep -v Delay $OUT/sharding.log | tail -14
timeout 410 python3 experiments/compact_nav.py --preset small --tokens 16 --target-steps 1000 --tok-steps 700 --wm-steps 1500 --pairs 32 --closed-loop-episodes 32 --closed-loop-on compact16 --deadline 330 --no-progress --out runs/cn > $OUT/cn.log 2>&1
(cd runs/cn && find . \( -name '*.json' -o -name '*.png' -o -name '*.md' -o -name '*.jsonl' \) -not -path '*/checkpoints/*' -not -path './data/*' -not -path '*tokens*' | tar czf $OUT/cn6.tgz -T -)
grep -v Delay $OUT/cn.log | tail -12
