CALL=14; source "$(dirname "$0")/env.sh"
# call13.sh's nav CompACT-16 row (resampler over the frozen target tokenizer's codes) with the
# world model's input embedding over the FSQ digits (`--wm-set token_embed=digits`,
# wmplan/nn/token_embed.py) instead of one row per id. Same seeds and steps, so the
# tokenizers are call13's; only the world model differs. call13.sh's row (eleventh session,
# 2026-12-23, H200, results/nav_pipeline_features_target_small_h200_1223.json): next-frame
# accuracy 0.094 against copying's 0.191 on held-out layouts, ATE 0.934 m against 0.648
# standing still, closed loop 0/8. A CompACT code occurs ~8 times in the training frames, too
# few for a row of its own; digit rows are shared between codes. On the CPU quickstart
# (docs/world_models.md) the digits model memorised less and its held-out code distance fell
# from 2.15 to 1.71 at equal accuracy. The tokenizer evaluation is skipped (call13's). Two
# calls on one warm machine; the second resumes /tmp/cnd at its first unfinished stage.
timeout 570 python3 experiments/compact_nav.py --preset small --tokens 16 --compact-set features=target --wm-set token_embed=digits --pairs 64 --closed-loop-episodes 8 --closed-loop-on compact16 --wm-on compact16 --skip tokenizer_eval --deadline 440 --no-progress --out /tmp/cnd > $OUT/cnd.log 2>&1
(cd /tmp/cnd && find . \( -name '*.json' -o -name '*.png' -o -name '*.md' -o -name '*.jsonl' \) -not -path '*/checkpoints/*' -not -path './data/*' -not -path '*tokens*' | tar czf $OUT/cnd14.tgz -T -)
grep -v Delay $OUT/cnd.log | grep -v bfc_alloc | tail -16
