CALL=1; source "$(dirname "$0")/env.sh"
# The nav CompACT experiment's CompACT row end to end in one call. Four calls on 2026-12-22
# ran out of their deadline before the world models' evaluation and planning: the stages
# took collection 47 s, target tokenizer (1,000 steps) 55 s, CompACT-16 (700 steps) 193 s
# (77 s of it compiling the training step), tokenizer evaluation 52 s, the compact world
# model (1,000 steps) 72 s. On 2026-12-22 (seventh session) this call got through the world
# model's evaluation (476 s) and was still compiling the planning stage at 570 s. So the
# evaluations the seventh session recorded (tokenizers, world model) are skipped here, and
# the open-loop row (ATE, RPE, latency, pictures) is written before the closed loop starts.
# The run folder is /tmp/cn, outside the re-extracted tree: the same call again on a
# still-warm machine resumes at the first unfinished stage (with the compilation cache).
timeout 570 python3 experiments/compact_nav.py --preset small --tokens 16 --target-steps 600 --tok-steps 400 --wm-steps 800 --tokenizer-eval-frames 64 --pairs 16 --closed-loop-episodes 16 --closed-loop-on compact16 --wm-on compact16 --skip tokenizer_eval wm_eval --deadline 500 --no-progress --out /tmp/cn > $OUT/cn.log 2>&1
(cd /tmp/cn && find . \( -name '*.json' -o -name '*.png' -o -name '*.md' -o -name '*.jsonl' \) -not -path '*/checkpoints/*' -not -path './data/*' -not -path '*tokens*' | tar czf $OUT/cn1.tgz -T -)
grep -v Delay $OUT/cn.log | tail -14
