CALL=0; source "$(dirname "$0")/env.sh"
# The short call for a nearly spent budget (~3 min): the sharded path's cost (issue 8), each
# update waited for and (--stream) 50 updates back to back as fit runs them. On 2026-12-22 a
# 90-s timeout of the same run (20 repeats, 100 streamed) ended it before its first row.
timeout 170 python3 -m benchmarks.sharding --models wm --preset small --repeats 10 --stream 50 --out $OUT/sharding.json > $OUT/sharding.log 2>&1
grep -v Delay $OUT/sharding.log | tail -16
