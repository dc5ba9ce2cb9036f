# source me: `snapshot` packs what this call has finished so far into $OUT, run from the repo root:
#   results.tgz            experiments/results (unpack in the repo root and commit)
#   run_state/NAME.tgz     the newest GRPO run's run.json, metrics.jsonl and highest checkpoint
#                          (commit as experiments/run_state/NAME.tgz; repacked only when changed,
#                          or always with `snapshot force`)
# Each archive is written under a name of its own and then renamed, so a call killed mid-pack (its
# device time ran out) still returns the last whole one (and the cut one, as NAME.PID.tmp). Every
# packed file is written atomically or read as far as it is whole (a JSON line cut short is
# skipped; a resume rebuilds the log from the checkpoint), so a snapshot taken while the run goes
# on resumes like a run killed at that moment.
_pack() {  # _pack ARCHIVE FILES...: tar to a private name, stamp it with the time tar started
  local out="$1" tmp="$1.$BASHPID.tmp" start rc; shift
  start=$(date +%s.%N)
  tar czf "$tmp" --exclude='*.tmp' "$@"; rc=$?
  # rc 1: a file grew while read (an appended log); the archive is whole, its last line may be cut
  if [ $rc -le 1 ] && touch -d "@$start" "$tmp" && mv "$tmp" "$out"; then return 0; fi
  rm -f "$tmp"; return 1
}

snapshot() {
  [ -d experiments/results ] && _pack "$OUT/results.tgz" experiments/results
  local d top name archive files=()
  d=$(ls -td runs/main/*/ 2>/dev/null | head -1)
  [ -n "$d" ] || return 0
  d=${d%/}; name=$(basename "$d"); archive="$OUT/run_state/$name.tgz"
  top=$(ls "$d/checkpoints" 2>/dev/null | grep -E '^[0-9]+$' | sort -n | tail -1)
  for f in "$d/run.json" "$d/metrics.jsonl" ${top:+"$d/checkpoints/$top"}; do [ -e "$f" ] && files+=("$f"); done
  [ ${#files[@]} -gt 0 ] || return 0
  # changed: a file written since the last pack began, or a checkpoint renamed into checkpoints/
  # (orbax's rename leaves the step directory's own time as it was, not its parent's)
  if [ "$1" = force ] || [ ! -e "$archive" ] || \
     [ -n "$(find "${files[@]}" "$d/checkpoints" -newer "$archive" -print -quit 2>/dev/null)" ]; then
    mkdir -p "$OUT/run_state" && _pack "$archive" "${files[@]}"
  fi
}

# snapshot_every SECONDS: snapshots in the background (its pid in $!); `kill PID; wait PID`
# stops it at once, or after the snapshot under way
snapshot_every() {
  # a TERM ends the wait at once; the sleep left behind holds no pipe open (the call would wait)
  ( stop=; trap 'stop=1' TERM
    while [ -z "$stop" ]; do
      sleep "$1" >/dev/null 2>&1 & sl=$!; [ -n "$stop" ] && kill $sl; wait $sl
      [ -z "$stop" ] && snapshot
    done
    exit 0 ) &
}
