CALL=24; source "$(dirname "$0")/env.sh"
# What issue 7 still needs on a GPU after the eighteenth session (2026-12-24; every sweep has
# run: horizon and agents on an H200 in the seventeenth, precision and size on an H100 in the
# eighteenth, as did the `scaled` 8-token plan on an H200: results/planning_scaled_h200_partial.json):
# "GPU commands" rows 8 (the scaled model's 16-token plan), 15 (manip context K/V once a
# window), 12 and 13 (training throughput). Each is a `due` stage (due.sh): run the call up to
# three times on one warm machine; a fresh machine starts over, so drop the stages RESULTS.md
# already has before running it again on one.
D=/tmp/sw; source benchmarks/device_calls/due.sh
mkdir -p /tmp/g24
{
D=/tmp/g24
due scaled $B planning --preset scaled --tokens 16 --costs latent --out $D/planning_scaled16.json
due manip_ctxkv python3 -m benchmarks.world_models --kinds manip --presets small --heads factorized full --tokens 16 64 --batches 1 240 --repeats 10 --out $D/world_models_manip_small_ctxkv.json
due train_small $B train --what target compact world-model --preset small --batch-size 64 --out $D/train_small.json
due train_wm $B train --what world-model --preset paper scaled --batch-size 64 --out $D/train_wm.json
due train_tok_paper $B train --what target compact --preset paper --batch-size 32 --out $D/train_tok_paper.json
} > $OUT/c24.log 2>&1
(cd /tmp/sw && tar czf $OUT/sw.tgz $(ls *.json *.png *.done 2>/dev/null))
(cd /tmp/g24 && tar czf $OUT/g24.tgz $(ls *.json *.png *.done 2>/dev/null) 2>/dev/null)
grep -v Delay $OUT/c24.log | grep -E "^==|\||rror" | tail -50
