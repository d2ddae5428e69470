CALL=1; source "$(dirname "$0")/env.sh"
# The nav CompACT experiment alone: on 2026-12-22 the tokenizers took 226 s of a 250-s
# deadline (CompACT at 16 tokens ~0.18 s a step) and both world models were skipped.
timeout 540 python3 experiments/compact_nav.py --preset small --tokens 16 --target-steps 1200 --tok-steps 800 --wm-steps 1500 --pairs 32 --closed-loop-episodes 32 --closed-loop-on compact16 --deadline 450 --no-progress --out runs/cn > $OUT/cn.log 2>&1
(cd runs/cn && find . \( -name '*.json' -o -name '*.png' -o -name '*.md' -o -name '*.jsonl' \) -not -path '*/checkpoints/*' -not -path './data/*' -not -path '*tokens*' | tar czf $OUT/cn1.tgz -T -)
tail -8 $OUT/cn.log
