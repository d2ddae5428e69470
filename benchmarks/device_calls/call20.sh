CALL=20; source "$(dirname "$0")/env.sh"
# Issue 6, after call16.sh (thirteenth session, results/push_idm_levers_h100_1223d.json): on
# 1,536 push episodes the target IDM stopped memorising (R² -0.03 on a quarter of its
# training pairs, -0.21 held out) but its ε-MSE stopped falling at step ~4,000 of 10,000 at
# batch 64 (640 K examples; the paper trains 12.8 M). Here the same data and tokenizer (same
# seeds, so the same episodes), the IDM at batch 256 for 12,000 steps (3.1 M examples, ~5x;
# 10 min at batch 64's 4,900 examples/s, less if the bigger batch uses the GPU better), the
# default encoder and `pos_embed=sincos frame_fusion=channels` with the place embedding now
# at the token rows' scale (it buried the tokens in call16.sh's run); each scored held out and
# on the first 384 episodes' pairs. Stages resume (as call16.sh: a watchdog at $CAP s, no
# stage after $DEADLINE s, finished scores not redone): two or three calls on one machine.
W="python3 -m wmplan.cli"; D=${D:-/tmp/ci20}; DEADLINE=${DEADLINE:-420}; PRESET=${PRESET:-small}
EA=${EA:-384}; EB=${EB:-1536}; EH=${EH:-64}; S=${S:-32}; PX=${PX:-64}; CAP=${CAP:-560}
TOK_STEPS=${TOK_STEPS:-800}; IDM_STEPS=${IDM_STEPS:-12000}; SAMPLE=${SAMPLE:-50}
SC="--set pos_embed=sincos --set frame_fusion=channels"
stage() { if [ $SECONDS -lt $DEADLINE ] && [ $SECONDS -lt $CAP ]; then echo "== [$SECONDS s] $1"; shift; "$@"; else echo "== deadline reached; skipping: $1"; fi; }
col() { $W collect --task push --episodes $2 --steps $S --out $D/$1 --seed $3 --set image_size=$PX --no-progress; }
idm() { $W train idm --tokenizer $D/tok --data $D/$2 --out $D/idm_$1 --preset $PRESET --steps $IDM_STEPS --batch-size ${IB:-256} --lr 3e-4 --log-every 100 --ckpt-every 500 --no-progress "${@:3}"; }
ev() { [ -f $D/eval_$1/idm_eval.json ] && echo "(done before)" || $W eval idm "${@:3}" --data $D/$2 --out $D/eval_$1 --steps $SAMPLE; }
(sleep $CAP; pkill -f wmplan.cli) & WATCHDOG=$!
{
stage "collect 1536 training episodes" col push_b $EB 0
stage "collect 64 held-out episodes" col push_heldout $EH 1
stage "target tokenizer on the 1536" $W train tokenizer --kind target --preset $PRESET --data $D/push_b --out $D/tok --steps $TOK_STEPS --batch-size 32 --lr 3e-4 --log-every 100 --ckpt-every 500 --set image_size=$PX --no-progress
stage "IDM, sincos + channels, 1536 episodes, batch 256" idm sc push_b $SC
stage "score it on held-out pairs" ev sc push_heldout $D/idm_sc
stage "IDM, default, 1536 episodes, batch 256" idm def push_b
stage "score it on held-out pairs" ev def push_heldout $D/idm_def
stage "collect the first 384 training episodes again" col push_a $EA 0
stage "score both on the 384 episodes' pairs" ev train_a push_a $D/idm_sc $D/idm_def
} > $OUT/ci20.log 2>&1
kill $WATCHDOG 2>/dev/null
(cd $D && find . \( -name '*.json' -o -name '*.jsonl' \) -not -path './push_*' -not -path '*/checkpoints/*' -not -path '*/tokens/*' | tar czf $OUT/ci20.tgz -T -)
grep -v Delay $OUT/ci20.log | grep -E "^==|r2|rror" | tail -20
