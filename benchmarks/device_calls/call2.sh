CALL=2; source "$(dirname "$0")/env.sh"
# Issue 5's closed-loop rate against the number of episodes per call. On 2026-12-22 chunks of
# 32 episodes ran at 12.4 s a chunk (12.1 ms an act; one act alone 25.4 ms): small + 8 tokens,
# bf16, factorised head, 387 s per 1,000 episodes. Bigger chunks put more work in each of the
# plan's ~10,000 kernels. A chunk that runs out of memory halves itself (chunk_halved_from).
timeout 170 $B planning --preset small --tokens 8 --costs latent --heads factorized --dtype bfloat16 --closed-loop-episodes 1000 --closed-loop-head factorized --closed-loop-max-s 75 --closed-loop-chunk 128 --out $OUT/closed_loop_c128.json > $OUT/bench2.log 2>&1
timeout 170 $B planning --preset small --tokens 8 --costs latent --heads factorized --dtype bfloat16 --closed-loop-episodes 1000 --closed-loop-head factorized --closed-loop-max-s 75 --closed-loop-chunk 256 --out $OUT/closed_loop_c256.json >> $OUT/bench2.log 2>&1
timeout 170 $B planning --preset small --tokens 8 --costs latent --heads factorized --dtype bfloat16 --closed-loop-episodes 1000 --closed-loop-head factorized --closed-loop-max-s 75 --closed-loop-chunk 64 --out $OUT/closed_loop_c64.json >> $OUT/bench2.log 2>&1
grep -v Delay $OUT/bench2.log | grep -E "closed loop|^small|rror" | tail -24
