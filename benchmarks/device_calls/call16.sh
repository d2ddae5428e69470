CALL=16; source "$(dirname "$0")/env.sh"
# Issue 6: why the push IDM memorises. In the twelfth session (2026-12-23, H100,
# results/push_pipeline_small_h100_1223c.json) the target IDM (10,000 steps on the 12,288 pairs
# of 384 episodes) scored R² 0.84 on its training pairs and -0.34 on held-out ones, while the
# pusher read off the same tokenizer's reconstructions scores 0.94. Two levers, each against
# the default on the same tokenizer: four times the episodes (1,536; episode i depends only on
# (seed, i), so the 384 are its first quarter) and the frame encoder that is given the grid's
# geometry (pos_embed=sincos frame_fusion=channels); the data first, as on a synthetic grid
# (docs/idm.md) fewer pairs opened the same gap and the options did not help. Every stage
# resumes (push_idm_stages.sh), so the same call again on a warm machine (or a fresh one: it
# starts over) goes on.
D=${D:-/tmp/ci}; DEADLINE=${DEADLINE:-470}; IDM_STEPS=${IDM_STEPS:-10000}; IB=${IB:-64}
source "$(dirname "$0")/push_idm_stages.sh"
{
stage "collect 384 training episodes" col push_a $EA 0
stage "collect 1536 training episodes" col push_b $EB 0
stage "collect 64 held-out episodes" col push_heldout $EH 1
stage "target tokenizer on the 1536" tok push_b
stage "IDM, default, 384 episodes" idm a push_a
stage "IDM, default, 1536 episodes" idm b push_b
stage "score both on held-out pairs" ev heldout push_heldout $D/idm_a $D/idm_b
stage "score both on the 384 episodes' pairs (training pairs of both)" ev train_a push_a $D/idm_a $D/idm_b
stage "IDM, sincos + channels, 384 episodes" idm a_sc push_a $SC
stage "score it on held-out pairs" ev a_sc push_heldout $D/idm_a_sc
stage "... on its training pairs" ev train_a_sc push_a $D/idm_a_sc
stage "IDM, sincos + channels, 1536 episodes" idm b_sc push_b $SC
stage "score it" ev b_sc push_heldout $D/idm_b_sc
} > $OUT/ci.log 2>&1
kill $WATCHDOG 2>/dev/null
pack $OUT/ci.tgz
grep -v Delay $OUT/ci.log | grep -E "^==|r2|rror" | tail -20
