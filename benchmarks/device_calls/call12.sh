CALL=12; source "$(dirname "$0")/env.sh"
# Issue 9, the second call on a multi-GPU kind: the same scaling as call11.sh with FSDP
# (parameters and optimizer state split over the GPUs), `paper` and `small`.
D=/tmp/s12; mkdir -p $D
timeout 220 python3 -m benchmarks.scaling --preset paper --per-device-batch 32 --fsdp --out $D/scaling_paper_fsdp.json > $OUT/bench12.log 2>&1
timeout 150 python3 -m benchmarks.scaling --preset small --per-device-batch 32 --fsdp --out $D/scaling_small_fsdp.json >> $OUT/bench12.log 2>&1
tar czf $OUT/scaling12.tgz -C /tmp s12
grep -v Delay $OUT/bench12.log | grep -E "^ +[0-9]|device:|rror" | tail -16
