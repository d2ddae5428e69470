CALL=21; source "$(dirname "$0")/env.sh"
# Issue 6's second task: call3.sh's pipeline on `manipulator` (the ball's (x, z) to a held-out
# goal within 3 cm) at `small`, same settings. It ran only on the CPU at `tiny` (thirteenth
# session, results/manip_pipeline_manipulator_tiny_cpu.json), where the tokenizers did not
# draw the arm. No readout and no end-effector error: the arm has no single distinct colour.
# Resumes in /tmp/cmm: run three times on one warm machine, as call3.sh.
timeout 575 python3 experiments/compact_manip.py --task manipulator --preset small --tokens 16 --episodes 384 --steps-per-episode 32 --heldout-episodes 64 --target-steps 800 --tok-steps 2000 --wm-steps 3000 --target-wm-steps 1000 --idm-steps 10000 --wm-horizon 4 --wm-decode-steps 8 --batch-size 32 --horizon 4 --population 32 --elites 4 --iterations 1 --closed-loop-episodes 8 --closed-loop-steps 20 --video-windows 32 --deadline 470 --no-progress --out /tmp/cmm > $OUT/cmm.log 2>&1
(cd /tmp/cmm && find . \( -name '*.json' -o -name '*.md' -o -name '*.png' -o -name '*.jsonl' \) -not -path './data/*' -not -path '*/checkpoints/*' | tar czf $OUT/cmm.tgz -T -)
grep -v Delay $OUT/cmm.log | grep -v bfc_allocator | tail -12
