CALL=18; source "$(dirname "$0")/env.sh"
# Issue 7's sweeps ("GPU commands" rows 9-11 of RESULTS.md), one process per sweep, into
# /tmp/sw outside the re-extracted tree. The thirteenth session (2026-12-23, H100) ran the
# population sweep (6 rows in ~330 s: ~18 s of compile a row, results/sweep_population_h100.json)
# and the first rollouts row. Each sweep is a `due` stage (due.sh): run the call three
# times on one warm machine (two sweeps a call, ~5 min each).
D=/tmp/sw; source benchmarks/device_calls/due.sh
{
due rollouts $B sweep --sweeps rollouts --out $D
due horizon $B sweep --sweeps horizon --out $D
due wm_steps $B sweep --sweeps wm_steps --out $D
due size $B sweep --sweeps size --out $D
due agents $B sweep --sweeps agents --heads factorized --out $D
due precision $B sweep --sweeps precision --preset small paper --out $D
} > $OUT/sw.log 2>&1
(cd $D && tar czf $OUT/sw.tgz $(ls *.json *.png *.done 2>/dev/null))
grep -v Delay $OUT/sw.log | grep -E "^==|=|rror" | tail -40
