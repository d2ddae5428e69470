# Sourced by call16.sh and call20.sh after they set D, DEADLINE, IDM_STEPS and IB: the sizes
# (variables, so that a CPU smoke run can shrink them) and the stages of a push IDM run.
# `stage NAME CMD...` runs CMD unless $DEADLINE or $CAP s have passed; at $CAP s a watchdog
# stops the wmplan command still running (stages resume from their checkpoints), so that the
# results are packed before the device's limit; `ev` does not redo a finished score.
W="python3 -m wmplan.cli"; PRESET=${PRESET:-small}; CAP=${CAP:-560}
EA=${EA:-384}; EB=${EB:-1536}; EH=${EH:-64}; S=${S:-32}; PX=${PX:-64}
TOK_STEPS=${TOK_STEPS:-800}; SAMPLE=${SAMPLE:-50}
SC="--set pos_embed=sincos --set frame_fusion=channels"
stage() { if [ $SECONDS -lt $DEADLINE ] && [ $SECONDS -lt $CAP ]; then echo "== [$SECONDS s] $1"; shift; "$@"; else echo "== deadline reached; skipping: $1"; fi; }
col() { $W collect --task push --episodes $2 --steps $S --out $D/$1 --seed $3 --set image_size=$PX --no-progress; }
tok() { $W train tokenizer --kind target --preset $PRESET --data $D/$1 --out $D/tok --steps $TOK_STEPS --batch-size 32 --lr 3e-4 --log-every 100 --ckpt-every 500 --set image_size=$PX --no-progress; }
idm() { $W train idm --tokenizer $D/tok --data $D/$2 --out $D/idm_$1 --preset $PRESET --steps $IDM_STEPS --batch-size $IB --lr 3e-4 --log-every 100 --ckpt-every 500 --no-progress "${@:3}"; }
ev() { [ -f $D/eval_$1/idm_eval.json ] && echo "(done before)" || $W eval idm "${@:3}" --data $D/$2 --out $D/eval_$1 --steps $SAMPLE; }
pack() { (cd $D && find . \( -name '*.json' -o -name '*.jsonl' \) -not -path './push_*' -not -path '*/checkpoints/*' -not -path '*/tokens/*' | tar czf $1 -T -); }
(sleep $CAP; pkill -f wmplan.cli) & WATCHDOG=$!
