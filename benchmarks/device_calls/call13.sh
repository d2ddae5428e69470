CALL=13; source "$(dirname "$0")/env.sh"
# The nav CompACT-16 row of call1.sh with CompACT's resampler reading the frozen target
# tokenizer's codes instead of a from-scratch ViT (`--compact-set features=target`,
# docs/tokenizers.md). call1.sh's row (ninth session, 2026-12-23, H100,
# results/nav_pipeline_small_h100_1223b.json: batch perplexity 73, next-frame accuracy 0.076
# against copying's 0.235, ATE 1.004 m against 0.648 standing still) is the reference; the
# tokenizer evaluation runs here (held-out PSNR and codebook count of the two encoders).
# Two calls on one warm machine, the second resumes /tmp/cnt at its first unfinished stage.
timeout 570 python3 experiments/compact_nav.py --preset small --tokens 16 --compact-set features=target --tokenizer-eval-frames 64 --pairs 64 --closed-loop-episodes 8 --closed-loop-on compact16 --wm-on compact16 --deadline 470 --no-progress --out /tmp/cnt > $OUT/cnt.log 2>&1
(cd /tmp/cnt && find . \( -name '*.json' -o -name '*.png' -o -name '*.md' -o -name '*.jsonl' \) -not -path '*/checkpoints/*' -not -path './data/*' -not -path '*tokens*' | tar czf $OUT/cnt13.tgz -T -)
grep -v Delay $OUT/cnt.log | grep -v bfc_alloc | tail -16
