CALL=23; source "$(dirname "$0")/env.sh"
# For a scarce budget (the fifteenth session's first hour: seven refusals, ~1,200 s left):
# call22.sh's issue-5 plan latencies and call18.sh's issue-7 sweeps interleaved, the cheapest
# and most wanted first, in the same resumable `due` stages and folders as those two calls
# (a stage either finished here counts as done there). Run it up to three times on one warm
# machine.
D=/tmp/pl22; source benchmarks/device_calls/due.sh  # defines `due`; D is switched per block
mkdir -p /tmp/sw
{
due small64 $B planning --preset small --tokens 64 --costs latent --out $D/planning_small64.json
due paper8 $B planning --preset paper --tokens 8 --out $D/planning_paper8.json
due paper64 $B planning --preset paper --tokens 64 --costs latent --out $D/planning_paper64.json
due small256 $B planning --preset small --tokens 256 --costs latent --budget-s 90 --out $D/planning_small256.json
D=/tmp/sw; mkdir -p $D
due wm_steps $B sweep --sweeps wm_steps --out $D
due rollouts $B sweep --sweeps rollouts --out $D
D=/tmp/pl22
due paper256 $B planning --preset paper --tokens 256 --costs latent --budget-s 240 --breakdown-max-s 5 --out $D/planning_paper256.json
D=/tmp/sw
due horizon $B sweep --sweeps horizon --out $D
due size $B sweep --sweeps size --out $D
due agents $B sweep --sweeps agents --heads factorized --out $D
due precision $B sweep --sweeps precision --preset small paper --out $D
} > $OUT/c23.log 2>&1
(cd /tmp/pl22 && tar czf $OUT/pl22.tgz $(ls *.json *.png *.done 2>/dev/null))
(cd /tmp/sw && tar czf $OUT/sw.tgz $(ls *.json *.png *.done 2>/dev/null))
grep -v Delay $OUT/c23.log | grep -E "^==|\||rror" | tail -50
