CALL=11; source "$(dirname "$0")/env.sh"
# Issue 9, for a kind with several GPUs of one host (nvidia-h100-x2 / -x4 / -x8; leave NVLink
# multicast off): data-parallel scaling of the nav world model's training step at the same
# per-device batch, each k-device update checked against the 1-device update of the same
# global batch (benchmarks/scaling.py). Goal: >= 90 % efficiency at `paper`.
D=/tmp/s11; mkdir -p $D
timeout 200 python3 -m benchmarks.scaling --preset small --per-device-batch 32 --out $D/scaling_small.json > $OUT/bench11.log 2>&1
timeout 250 python3 -m benchmarks.scaling --preset paper --per-device-batch 32 --out $D/scaling_paper.json >> $OUT/bench11.log 2>&1
timeout 100 python3 -m benchmarks.scaling --preset paper --per-device-batch 32 --fsdp --no-check --out $D/scaling_paper_fsdp.json >> $OUT/bench11.log 2>&1
tar czf $OUT/scaling11.tgz -C /tmp s11
grep -v Delay $OUT/bench11.log | grep -E "^ +[0-9]|device:|rror" | tail -20
