CALL=19; source "$(dirname "$0")/env.sh"
# Issue 5's table on the GPU: the nav CompACT experiment's target (256 tokens at `small`) and
# CompACT-8 rows at the `small` preset's training, beside the CompACT-16 row that `call1.sh`
# ran with the same settings in the ninth session (results/nav_pipeline_small_h100_1223b.json;
# the target tokenizer is retrained here, as CompACT-8's needs it). World models on both,
# 16 held-out pairs a row; the closed loop (8 episodes) on CompACT-8 only: a 256-token act is
# ~24x a 16-token one (RESULTS.md, ~5 s), so 8 target episodes of 32 steps would take ~20 min.
# The 256-token world model trains at ~11 steps/s (push), ~6 min of the 4,000 steps.
# Resumes in /tmp/cn19 like call1.sh: it took three calls on one warm H200 (2026-12-23).
timeout 570 python3 experiments/compact_nav.py --preset small --tokens 8 --pairs 16 --closed-loop-episodes 8 --wm-on target compact8 --closed-loop-on compact8 --skip tokenizer_eval --deadline 450 --no-progress --out /tmp/cn19 > $OUT/cn19.log 2>&1
(cd /tmp/cn19 && find . \( -name '*.json' -o -name '*.png' -o -name '*.md' -o -name '*.jsonl' \) -not -path '*/checkpoints/*' -not -path './data/*' -not -path '*tokens*' | tar czf $OUT/cn19.tgz -T -)
grep -v Delay $OUT/cn19.log | tail -14
