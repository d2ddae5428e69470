CALL=15; source "$(dirname "$0")/env.sh"
# call13.sh's nav CompACT-16 row (resampler over the target tokenizer's codes) on 4x the data:
# 4,096 training episodes instead of 1,024, which cover ~98 % of the env's 1,000 training
# layouts instead of ~64 %. Same steps and seeds. On held-out layouts the world models fit
# what they saw and did not carry over: the ninth session's (H100) trained to 0.79 masked
# accuracy and scored 0.076 next-frame accuracy on held-out layouts against copying's 0.235;
# call13's scored 0.094 against 0.191; on the CPU quickstart (64 episodes) WMs and IDMs
# memorised every layout (docs/world_models.md, docs/idm.md). Collection took ~50 s per 1,024
# episodes, so ~200 s here; run up to three times, each resumes /tmp/cne at its first
# unfinished stage. The tokenizer evaluation is skipped (call13's).
timeout 560 python3 experiments/compact_nav.py --preset small --tokens 16 --episodes 4096 --compact-set features=target --pairs 64 --closed-loop-episodes 8 --closed-loop-on compact16 --wm-on compact16 --skip tokenizer_eval --deadline 430 --no-progress --out /tmp/cne > $OUT/cne.log 2>&1
(cd /tmp/cne && find . \( -name '*.json' -o -name '*.png' -o -name '*.md' -o -name '*.jsonl' \) -not -path '*/checkpoints/*' -not -path './data/*' -not -path '*tokens*' | tar czf $OUT/cne15.tgz -T -)
grep -v Delay $OUT/cne.log | grep -v bfc_alloc | tail -16
