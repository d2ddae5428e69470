CALL=20; source "$(dirname "$0")/env.sh"
# Issue 6, after call16.sh (thirteenth session, results/push_idm_levers_h100_1223d.json): on
# 1,536 push episodes the target IDM stopped memorising (R² -0.03 on a quarter of its
# training pairs, -0.21 held out) but its ε-MSE stopped falling at step ~4,000 of 10,000 at
# batch 64 (640 K examples; the paper trains 12.8 M). Here the same data and tokenizer (same
# seeds, so the same episodes), the IDM at batch 256 for 12,000 steps (3.1 M examples, ~5x;
# 10 min at batch 64's 4,900 examples/s, less if the bigger batch uses the GPU better), the
# default encoder and `pos_embed=sincos frame_fusion=channels` with the place embedding now
# at the token rows' scale (it buried the tokens in call16.sh's run); each scored held out and
# on the first 384 episodes' pairs. Stages resume (push_idm_stages.sh): two or three calls
# on one machine.
D=${D:-/tmp/ci20}; DEADLINE=${DEADLINE:-420}; IDM_STEPS=${IDM_STEPS:-12000}; IB=${IB:-256}
source "$(dirname "$0")/push_idm_stages.sh"
{
stage "collect 1536 training episodes" col push_b $EB 0
stage "collect 64 held-out episodes" col push_heldout $EH 1
stage "target tokenizer on the 1536" tok push_b
stage "IDM, sincos + channels, 1536 episodes, batch 256" idm sc push_b $SC
stage "score it on held-out pairs" ev sc push_heldout $D/idm_sc
stage "IDM, default, 1536 episodes, batch 256" idm def push_b
stage "score it on held-out pairs" ev def push_heldout $D/idm_def
stage "collect the first 384 training episodes again" col push_a $EA 0
stage "score both on the 384 episodes' pairs" ev train_a push_a $D/idm_sc $D/idm_def
} > $OUT/ci20.log 2>&1
kill $WATCHDOG 2>/dev/null
pack $OUT/ci20.tgz
grep -v Delay $OUT/ci20.log | grep -E "^==|r2|rror" | tail -20
