CALL=1; source "$(dirname "$0")/env.sh"
# The nav CompACT experiment's CompACT-16 row with the `small` preset's training (2,000 /
# 2,000 / 4,000 steps), in two calls on one warm machine. The eighth session (2026-12-23) ran
# this row end to end after short training (600 / 400 / 800 steps; stage starts: collection
# 0 s, target tokenizer 48 s, CompACT-16 96 s, world model 272 s, planning 346 s, closed loop
# 471 s; the world model did not plan better than standing still). Training is the cheap
# part (60 / 26 / 106 steps/s): the longer training adds ~2 minutes, the world-model
# evaluation ~1. The tokenizer evaluation is skipped (the nav tokenizers' held-out quality is
# in results/tokenizer_eval_nav_small_*.json). The open-loop row is written before the
# closed loop.
# The run folder is /tmp/cn, outside the re-extracted tree: the same call again on a
# still-warm machine resumes at the first unfinished stage (training from its last
# checkpoint, every 500 steps; with the compilation cache).
timeout 570 python3 experiments/compact_nav.py --preset small --tokens 16 --tokenizer-eval-frames 64 --pairs 64 --closed-loop-episodes 16 --closed-loop-on compact16 --wm-on compact16 --skip tokenizer_eval --deadline 480 --no-progress --out /tmp/cn > $OUT/cn.log 2>&1
(cd /tmp/cn && find . \( -name '*.json' -o -name '*.png' -o -name '*.md' -o -name '*.jsonl' \) -not -path '*/checkpoints/*' -not -path './data/*' -not -path '*tokens*' | tar czf $OUT/cn1.tgz -T -)
grep -v Delay $OUT/cn.log | tail -14
