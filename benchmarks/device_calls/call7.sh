CALL=7; source "$(dirname "$0")/env.sh"
# The tokenizers' training step (issue 7's train rows; the nav experiment's slowest stage).
# On 2026-12-22 fit trained CompACT-16 at 29.6 steps/s and the target tokenizer at 59.3 with
# alike FLOPs (1.87 / 1.76 TFLOP a step at batch 64): CompACT at half the FLOP rate. Its
# decoder attends over 272 tokens, so time f32, bf16 and bf16 with cuDNN fused attention;
# the rows carry each step's bytes against the bandwidth measured in the same run (counted
# without a GPU: 69 GB a CompACT step, 22 GB a target one, in bf16 -40 % / -47 %).
unset JAX_COMPILATION_CACHE_DIR  # this call reports compile times: compile everything
D=/tmp/t7; mkdir -p $D
timeout 140 $B train --what target compact --preset small --tokens 16 --batch-size 64 --out $D/train_f32.json > $OUT/bench7.log 2>&1
timeout 140 $B train --what target compact --preset small --tokens 16 --batch-size 64 --dtype bfloat16 --out $D/train_bf16.json >> $OUT/bench7.log 2>&1
timeout 120 $B train --what compact --preset small --tokens 16 --batch-size 64 --dtype bfloat16 --attention cudnn --out $D/train_bf16_cudnn.json >> $OUT/bench7.log 2>&1
# CompACT-16's training step compiled in 86-93 s on an H100 (2026-12-22), most of a stage
# that trains 400 steps in 19 s: how much of that is XLA's GEMM autotuning, and what its
# absence costs a step.
XLA_FLAGS=--xla_gpu_autotune_level=0 timeout 100 $B train --what compact --preset small --tokens 16 --batch-size 64 --dtype bfloat16 --out $D/train_bf16_noautotune.json >> $OUT/bench7.log 2>&1
tar czf $OUT/train7.tgz -C /tmp t7
grep -v Delay $OUT/bench7.log | grep -E "^(target|compact)|rror" | tail -12
