CALL=1; source "$(dirname "$0")/env.sh"
# The nav CompACT experiment alone, with the longest deadline a call allows: on 2026-12-22
# the tokenizers took ~190 s (1,000 / 700 steps), the two world models ~130 s (1,500 steps;
# 25.8 steps/s on 256 target tokens, 155 on 16 compact ones), then evaluation and planning.
timeout 560 python3 experiments/compact_nav.py --preset small --tokens 16 --target-steps 1000 --tok-steps 700 --wm-steps 1500 --pairs 32 --closed-loop-episodes 32 --closed-loop-on compact16 --wm-on compact16 target --deadline 470 --no-progress --out runs/cn > $OUT/cn.log 2>&1
(cd runs/cn && find . \( -name '*.json' -o -name '*.png' -o -name '*.md' -o -name '*.jsonl' \) -not -path '*/checkpoints/*' -not -path './data/*' -not -path '*tokens*' | tar czf $OUT/cn1.tgz -T -)
grep -v Delay $OUT/cn.log | tail -14
