CALL=4; source "$(dirname "$0")/env.sh"
# One full 10-minute call for issues 8, 4 and 5. First the sharded path's cost as fit runs it,
# world model only (the tokenizer was within 3 % on every machine)
# (--stream: updates back to back; on 2026-12-22 two H100 machines ranked the two ways of
# writing the sharded step in opposite order when every update was waited for), then the nav
# experiment end to end: on 2026-12-22 a 330-s deadline trained both world models and
# skipped their evaluation and planning. The compact world model goes first (--wm-on), so a
# cut run still has CompACT's row. At most 8 files come back: run folders as one .tgz.
timeout 90 python3 -m benchmarks.sharding --models wm --preset small --repeats 20 --stream 100 --out $OUT/sharding.json > $OUT/sharding.log 2>&1
grep -v Delay $OUT/sharding.log | tail -16
timeout 470 python3 experiments/compact_nav.py --preset small --tokens 16 --target-steps 1000 --tok-steps 700 --wm-steps 1000 --pairs 32 --closed-loop-episodes 32 --closed-loop-on compact16 --wm-on compact16 target --deadline 390 --no-progress --out runs/cn > $OUT/cn.log 2>&1
(cd runs/cn && find . \( -name '*.json' -o -name '*.png' -o -name '*.md' -o -name '*.jsonl' \) -not -path '*/checkpoints/*' -not -path './data/*' -not -path '*tokens*' | tar czf $OUT/cn4.tgz -T -)
grep -v Delay $OUT/cn.log | tail -14
