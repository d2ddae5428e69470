CALL=3; source "$(dirname "$0")/env.sh"
timeout 120 python3 -m benchmarks.world_models --kinds manip --presets small --heads factorized full --tokens 16 64 --batches 1 240 --repeats 10 --out $OUT/wm_manip.json > $OUT/wm3.log 2>&1
timeout 430 python3 experiments/compact_manip.py --task push --preset small --tokens 16 --episodes 512 --steps-per-episode 32 --heldout-episodes 64 --target-steps 1500 --tok-steps 800 --wm-steps 600 --idm-steps 800 --wm-horizon 4 --wm-decode-steps 8 --batch-size 32 --horizon 4 --population 32 --elites 4 --iterations 1 --closed-loop-episodes 8 --closed-loop-steps 20 --video-windows 32 --deadline 340 --no-progress --out /tmp/cm > $OUT/cm.log 2>&1
(cd /tmp/cm && find . \( -name '*.json' -o -name '*.md' -o -name '*.png' -o -name '*.jsonl' \) -not -path './data/*' -not -path '*/checkpoints/*' | tar czf $OUT/cm.tgz -T -)
tail -3 $OUT/wm3.log; tail -8 $OUT/cm.log
