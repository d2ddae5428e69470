CALL=0; source "$(dirname "$0")/env.sh"
# The short call for a nearly spent budget (~2 min): the sharded path's cost (issue 8), each
# update waited for and (--stream) 100 updates back to back as fit runs them.
timeout 130 python3 -m benchmarks.sharding --preset small --repeats 20 --stream 100 --out $OUT/sharding.json > $OUT/sharding.log 2>&1
grep -v Delay $OUT/sharding.log | tail -16
