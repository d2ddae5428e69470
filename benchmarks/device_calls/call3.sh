CALL=3; source "$(dirname "$0")/env.sh"
# The manip world model's full-head rows (the factorised ones ran on 2026-12-17/22), then the
# push pipeline at `small`. On 2026-12-22 (sixth session) its stages took: collection 50 s,
# target tokenizer (1,500 steps) 65 s, CompACT-16 (800 steps at 20.6 steps/s, 77 s of it the
# compile) 210 s, and the 430-s timeout cut the target world model (11.1 steps/s at 256
# tokens) at step 500 of 600. Shorter training here; on 2026-12-22 (seventh session) the four
# trainings finished (CompACT-16's compile 86 s) and the 430-s deadline skipped the rest. The
# run folder /tmp/cm survives the call: the same call again on the still-warm machine
# resumes with the evaluation, the IDMs and the closed loop.
timeout 90 python3 -m benchmarks.world_models --kinds manip --presets small --heads full --tokens 16 --batches 1 240 --repeats 10 --out $OUT/wm_manip.json > $OUT/wm3.log 2>&1
timeout 490 python3 experiments/compact_manip.py --task push --preset small --tokens 16 --episodes 384 --steps-per-episode 32 --heldout-episodes 64 --target-steps 800 --tok-steps 400 --wm-steps 400 --idm-steps 500 --wm-horizon 4 --wm-decode-steps 8 --batch-size 32 --horizon 4 --population 32 --elites 4 --iterations 1 --closed-loop-episodes 8 --closed-loop-steps 20 --video-windows 32 --deadline 430 --no-progress --out /tmp/cm > $OUT/cm.log 2>&1
(cd /tmp/cm && find . \( -name '*.json' -o -name '*.md' -o -name '*.png' -o -name '*.jsonl' \) -not -path './data/*' -not -path '*/checkpoints/*' | tar czf $OUT/cm.tgz -T -)
tail -3 $OUT/wm3.log; grep -v Delay $OUT/cm.log | tail -8
