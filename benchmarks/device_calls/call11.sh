CALL=11; source "$(dirname "$0")/env.sh"
# Issue 9, for a kind with several GPUs of one host (nvidia-h100-x2 / -x4 / -x8; leave NVLink
# multicast off): data-parallel scaling of the nav world model's training step at the same
# per-device batch, each k-device update checked against the 1-device update of the same
# global batch (benchmarks/scaling.py). Goal: >= 90 % efficiency at `paper`. FSDP: call12.sh.
D=/tmp/s11; mkdir -p $D
timeout 110 python3 -m benchmarks.scaling --preset small --per-device-batch 32 --out $D/scaling_small.json > $OUT/bench11.log 2>&1
timeout 180 python3 -m benchmarks.scaling --preset paper --per-device-batch 32 --out $D/scaling_paper.json >> $OUT/bench11.log 2>&1
# The closed loop (issue 5's rate) on one GPU and split over all of them, 64 episodes a GPU.
N=$(nvidia-smi -L | wc -l)
C=$((64 * N))
CL="planning --preset small --tokens 8 --costs latent --heads factorized --dtype bfloat16 --closed-loop-episodes 1000 --closed-loop-head factorized --closed-loop-max-s 30"
timeout 125 $B $CL --closed-loop-chunk 64 --out $D/closed_loop_1gpu.json >> $OUT/bench11.log 2>&1
timeout 125 $B $CL --closed-loop-chunk $C --closed-loop-devices $N --out $D/closed_loop_all.json >> $OUT/bench11.log 2>&1
tar czf $OUT/scaling11.tgz -C /tmp s11
grep -v Delay $OUT/bench11.log | grep -E "^ +[0-9]|device:|closed loop|rror" | tail -24
