CALL=22; source "$(dirname "$0")/env.sh"
# Issue 5's plan latencies not yet measured on a GPU ("GPU commands" rows 1's 64 tokens, 2,
# 5-7 of RESULTS.md): random weights, the paper's CEM (N 80, K 5, I 1, M 3, H 8), full head,
# f32, median of 20 (fewer past --budget-s). Measured so far: small 8 (latent, pixel) and 16,
# paper 16; the trained nav models' 256 and 8 (fourteenth session, H200). Latent cost only
# for the target tokens (their pixel cost is the target decoder's, not the question). Each row
# is a `due` stage (due.sh): run the call up to three times on one warm machine.
D=/tmp/pl22; source benchmarks/device_calls/due.sh
{
due small64 $B planning --preset small --tokens 64 --costs latent --out $D/planning_small64.json
due paper8 $B planning --preset paper --tokens 8 --out $D/planning_paper8.json
due paper64 $B planning --preset paper --tokens 64 --costs latent --out $D/planning_paper64.json
due small256 $B planning --preset small --tokens 256 --costs latent --budget-s 90 --out $D/planning_small256.json
due paper256 $B planning --preset paper --tokens 256 --costs latent --budget-s 240 --breakdown-max-s 5 --out $D/planning_paper256.json
} > $OUT/pl22.log 2>&1
(cd $D && tar czf $OUT/pl22.tgz $(ls *.json *.png *.done 2>/dev/null))
grep -v Delay $OUT/pl22.log | grep -E "^==|\||rror" | tail -40
