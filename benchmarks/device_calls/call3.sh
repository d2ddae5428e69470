CALL=3; source "$(dirname "$0")/env.sh"
# The push pipeline at `small`, trained where it was starved. On 2026-12-23 (tenth session,
# H200) the whole pipeline ran in two calls (results/push_pipeline_small_h200_1223.json):
# collection 51 s, target tokenizer (800 steps) 51 s, CompACT-16 (400 steps, 62-s compile)
# 145 s, world models 57 s (target, 400 steps at 13 steps/s) and 45 s (CompACT, 400 at
# 139 steps/s), their evaluation 55 s, IDMs ~47 s and 35 s (500 steps at 89 and 450
# steps/s), closed loops 105 s and 57 s, video 46 s. CompACT-16 then reconstructed no block
# or pusher and the IDMs stayed at the action prior (R² -0.8), so here the cheap stages
# train longer: CompACT-16 2,000 steps, its world model 3,000, the IDMs 5,000 (~1 min and
# ~15 s), the 256-token world model 1,000. The run folder /tmp/cm survives the call: the
# same call again on the still-warm machine resumes with the first unfinished stage.
# The eleventh session (2026-12-23, H200, results/push_pipeline_small_h200_1223b.json) ran
# the first call of this: CompACT-16 2,000 steps (codebook perplexity 23), its world model
# 3,000 (held-out accuracy 0.31 against copying's 0.38), the 256-token one 1,000 (0.78 against
# 0.84), and the target IDM's 5,000 steps left it at R² -0.44 (the paper trains 100K steps of
# batch 128). The twelfth session (2026-12-23, H100, results/push_pipeline_small_h100_1223c.json)
# ran it in three calls with the IDMs at 10,000 steps (as below): target IDM R² 0.84 on its
# training pairs, -0.34 held out; call16.sh follows that up.
timeout 575 python3 experiments/compact_manip.py --task push --preset small --tokens 16 --episodes 384 --steps-per-episode 32 --heldout-episodes 64 --target-steps 800 --tok-steps 2000 --wm-steps 3000 --target-wm-steps 1000 --idm-steps 10000 --wm-horizon 4 --wm-decode-steps 8 --batch-size 32 --horizon 4 --population 32 --elites 4 --iterations 1 --closed-loop-episodes 8 --closed-loop-steps 20 --video-windows 32 --deadline 470 --no-progress --out /tmp/cm > $OUT/cm.log 2>&1
(cd /tmp/cm && find . \( -name '*.json' -o -name '*.md' -o -name '*.png' -o -name '*.jsonl' \) -not -path './data/*' -not -path '*/checkpoints/*' | tar czf $OUT/cm.tgz -T -)
grep -v Delay $OUT/cm.log | grep -v bfc_allocator | tail -12
