CALL=5; source "$(dirname "$0")/env.sh"
# Kernel experiments for issue 5's latencies, every variant against its baseline in this one
# call: cuDNN fused attention (`--attention cudnn`) and CUDA graphs over whole loops (XLA
# command buffers incl. WHILE/CONDITIONAL), at `small` 8 tokens (launch-bound, 11 % of the
# ceiling) and `paper` 16 tokens (36 %). Results: latency5.tgz (JSON + pictures) and bench5.log.
D=/tmp/l5; mkdir -p $D
timeout 60 $B planning --costs latent --dtype bfloat16 --preset small --tokens 8 --heads factorized --out $D/small8_xla.json > $OUT/bench5.log 2>&1
timeout 60 $B planning --costs latent --dtype bfloat16 --preset small --tokens 8 --heads factorized --attention cudnn --out $D/small8_cudnn.json >> $OUT/bench5.log 2>&1
timeout 140 $B planning --costs latent --dtype bfloat16 --preset paper --tokens 16 --heads full factorized --out $D/paper16_xla.json >> $OUT/bench5.log 2>&1
timeout 140 $B planning --costs latent --dtype bfloat16 --preset paper --tokens 16 --heads full factorized --attention cudnn --out $D/paper16_cudnn.json >> $OUT/bench5.log 2>&1
export XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL"
timeout 60 $B planning --costs latent --dtype bfloat16 --preset small --tokens 8 --heads factorized --out $D/small8_xla_cmdbuf.json >> $OUT/bench5.log 2>&1
timeout 60 $B planning --costs latent --dtype bfloat16 --preset small --tokens 8 --heads factorized --attention cudnn --out $D/small8_cudnn_cmdbuf.json >> $OUT/bench5.log 2>&1
tar czf $OUT/latency5.tgz -C /tmp l5
grep -v Delay $OUT/bench5.log | grep -E "^(small|paper)|error|Error" | tail -20
