CALL=4; source "$(dirname "$0")/env.sh"
# One full 10-minute call for issues 8 and 5. The sharding run of 2026-12-22 left the nav
# world model at +25 % on a 1-device mesh: this one says where (dispatch, device-batch time,
# compiled-HLO fingerprints; the HLO itself comes back in hlo.tgz). Then the closed loop and
# the plan latencies in the fastest measured configuration (bf16, factorised head); the
# closed loop rewrites its JSON after every chunk, so a timeout keeps the rate so far.
timeout 130 python3 -m benchmarks.sharding --preset small --repeats 20 --hlo-dir /tmp/hlo --out $OUT/sharding.json > $OUT/sharding.log 2>&1
tar czf $OUT/hlo.tgz -C /tmp hlo
timeout 200 $B planning --preset small --tokens 8 --costs latent --heads factorized --dtype bfloat16 --closed-loop-episodes 1000 --closed-loop-head factorized --closed-loop-max-s 120 --out $OUT/closed_loop.json > $OUT/bench4.log 2>&1
timeout 110 $B planning --preset paper --tokens 16 --costs latent --heads factorized --dtype bfloat16 --out $OUT/planning_paper16_fact_bf16.json >> $OUT/bench4.log 2>&1
# Last (it changes XLA_FLAGS): the small 8-token plan is bound by ~thousands of small kernels
# in a row; CUDA graphs over the whole while loop (WHILE, CONDITIONAL) may remove the launch
# cost. Its baseline is the planning row of the closed-loop command above.
export XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL"
timeout 70 $B planning --preset small --tokens 8 --costs latent --heads factorized --dtype bfloat16 --out $OUT/planning_small8_fact_bf16_cmdbuf.json >> $OUT/bench4.log 2>&1
tail -12 $OUT/sharding.log; grep -v Delay $OUT/bench4.log | tail -20
