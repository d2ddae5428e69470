# Sourced by callN.sh after env.sh, with D (the results folder, outside the re-extracted tree)
# set: `due NAME CMD...` runs CMD unless NAME finished in an earlier call on this machine
# ($D/NAME.done) or $DEADLINE s of this call have passed, under a timeout that ends at $CAP s,
# so that the results are packed before the device's 600-s limit. A call that stops early is
# run again on the warm machine and redoes only what it found unfinished.
mkdir -p $D; DEADLINE=${DEADLINE:-330}; CAP=${CAP:-560}
due() {
    local name=$1; shift
    if [ -f $D/$name.done ]; then echo "== $name: done before"
    elif [ $SECONDS -ge $DEADLINE ]; then echo "== deadline reached; skipping: $name"
    else echo "== [$SECONDS s] $name"; timeout $((CAP - SECONDS)) "$@" && touch $D/$name.done; fi
}
